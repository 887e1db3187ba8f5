"""The table from the observation under GIGA's dex noise: depth-scale recovery and "anything to grasp?".

Dex noise multiplies each depth image by one Gamma(1000, 0.001) draw k (about +-3 %), which moves
the table plane of a side view by about k - 1 times 35 cm along z. Per scene (packed, evaluation
mode, side view, dex noise seeded by the scene index, so the true k is known) this prints

- the table-height error of trusting the known table (``|k - 1| (c_z - 0.05)``) and of the fitted,
  scale-corrected table (``perception.table.estimate_table``), and the error of the estimated k;
- how often a lone object (each object of the scene with the others removed) is judged empty by
  the earlier rule (fewer than 10 points above the known table + 5 mm) and by the present one
  (``planning.Observation.is_empty``: a cluster standing >= 1 cm above the fitted table);
- how often an empty table is judged non-empty by each rule (table points taken for matter);
- the same height error of the fast fit (``perception.table.FAST_TABLE_FIT``: every second
  pixel, RANSAC on 5,000 candidates; not the planner's default) and the thread CPU time of each
  fit (issue 16).

Run:  python benchmarks/bench_table.py --scenes 50       (about 5 minutes on one core)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import cpu_name  # benchmarks/ is on sys.path when run as a script
from bayesgrasp.benchmark.planner import Observation
from bayesgrasp.benchmark.rounds import scene_seed
from bayesgrasp.perception import crop_box, depth_to_points
from bayesgrasp.perception.table import FAST_TABLE_FIT, estimate_table
from bayesgrasp.sim import World, generate_scene, get_object_set, render
from bayesgrasp.sim.camera import CameraIntrinsics, side_view
from bayesgrasp.sim.noise import dex


def old_is_empty(depth: np.ndarray, K: np.ndarray, T: np.ndarray, min_points: int = 10) -> bool:
    """The rule before the table fit: points above the known table (z > 0.055) in the crop."""
    p = depth_to_points(np.where(depth > 0, depth, np.nan).astype(np.float32), K, T)
    return crop_box(np.asarray(p))[0].shape[0] < min_points


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--objects", default="vgn_packed_test")
    args = ap.parse_args()
    objects = get_object_set(args.objects)
    intr, T = CameraIntrinsics.benchmark(), side_view()
    cz = float(T[2, 3])
    h_known, h_fit, k_err = [], [], []
    h_fast, t_full, t_fast = [], [], []
    lone = {"old": 0, "new": 0, "n": 0}
    empty = {"old": 0, "new": 0, "n": 0}
    for s in range(args.scenes):
        noise_seed = [0xDE7, s]
        k_true = float(np.random.default_rng(noise_seed).gamma(1000.0, 0.001))  # dex's first draw
        with World() as world:
            generate_scene("packed", scene_seed(0, s), objects, mode="eval", world=world)
            depth = dex(render(world, intr, T).depth, np.random.default_rng(noise_seed))
            d_nan = np.where(depth > 0, depth, np.nan)
            t0 = time.thread_time()
            est = estimate_table(d_nan, intr.K, T)
            t1 = time.thread_time()
            fast = estimate_table(d_nan, intr.K, T, **FAST_TABLE_FIT)
            t_full.append(t1 - t0)
            t_fast.append(time.thread_time() - t1)
            h_fast.append(abs(fast.scale - k_true) / k_true * (cz - 0.05))
            h_known.append(abs(k_true - 1.0) * (cz - 0.05))
            h_fit.append(abs(est.scale - k_true) / k_true * (cz - 0.05))
            k_err.append(abs(est.scale - k_true) / k_true)
            bodies = list(world.bodies)
            poses = {b: world.get_pose(b) for b in bodies}
            for i, b in enumerate(bodies):
                for o in bodies:  # only b on the table: the others parked far away
                    world.set_pose(o, poses[o][0] if o == b else (10.0 + o, 10.0, 1.0), poses[o][1])
                d = dex(render(world, intr, T).depth, np.random.default_rng([*noise_seed, i]))
                obs = Observation(np.where(d > 0, d, np.nan)[None], intr.K, T[None])
                lone["old"] += old_is_empty(d, intr.K, T)
                lone["new"] += obs.is_empty()
                lone["n"] += 1
            for o in bodies:
                world.set_pose(o, (10.0 + o, 10.0, 1.0), poses[o][1])
            d = dex(render(world, intr, T).depth, np.random.default_rng([*noise_seed, 99]))
            obs = Observation(np.where(d > 0, d, np.nan)[None], intr.K, T[None])
            empty["old"] += not old_is_empty(d, intr.K, T)
            empty["new"] += not obs.is_empty()
            empty["n"] += 1
    mm = lambda v: f"median {1000 * np.median(v):.2f} mm, max {1000 * np.max(v):.2f} mm"  # noqa: E731
    print(f"CPU: {cpu_name()}; {args.scenes} packed scenes of {args.objects}, side view, dex noise")
    print("| quantity | known table (before) | fitted table (now) |")
    print("|---|---|---|")
    print(f"| table-height error | {mm(h_known)} | {mm(h_fit)} |")
    print(f"| depth-scale error | - | median {100 * np.median(k_err):.3f} %, max {100 * np.max(k_err):.3f} % |")
    print(f"| lone object judged empty | {lone['old']} / {lone['n']} | {lone['new']} / {lone['n']} |")
    print(f"| empty table judged non-empty | {empty['old']} / {empty['n']} | {empty['new']} / {empty['n']} |")
    print()
    print("| table fit | table-height error | thread CPU per fit (median) |")
    print("|---|---|---:|")
    print(f"| every pixel (estimate_table's default: the planner and the data configs) | {mm(h_fit)} | {1000 * np.median(t_full):.1f} ms |")
    print(f"| FAST_TABLE_FIT | {mm(h_fast)} | {1000 * np.median(t_fast):.1f} ms |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
