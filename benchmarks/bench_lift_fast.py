"""The fast lift test against the full one: label agreement and cost, on identical grasps.

Every grasp is executed on the same scene state by the full lift test
(``LiftConfig()``, the protocol) and by each fast variant (data generation's
setting, ``abort_on_contact=True``); ``lift_test`` restores the world after
each trial, so all variants see the same start.  Grasps decided by the early
exits before any stepping are identical in every variant and are left out of
the agreement count (they are counted in the cost).

Grasps: the antipodal heuristic (:func:`bayesgrasp.benchmark.heuristic.antipodal_grasps`)
on the noise-free six-view cloud of each scene (one view sees no antipodal pairs) (most succeed), and the same
grasps jittered twice (position N(0, ``--jitter`` m) per axis, rotation by a random
axis-angle of N(0, 0.4 rad)) and pulled back twice by U(1.5, 4) cm along the approach
(the fingertips catch an edge), so failures that need simulation are common too.
Scenes: the standard test sets (``vgn_packed_test``, ``vgn_pile_test``), seeds from
``--seed-offset``; the constants of :data:`bayesgrasp.sim.lift.FAST_LIFT` were chosen on
train-set scenes (``--sets vgn_packed_train --seed-offset 0``), never on these.

The run stops once ``--positives`` full-test successes and ``--negatives``
simulated full-test failures have been seen.  Prints a Markdown table: per
variant, disagreements (full success -> fast failure, and the reverse), mean
steps and milliseconds per simulated trial, and positives labelled per
CPU-second over all trials compared or decided early (the mix of this grasp set, not of a dataset).

Run:  python benchmarks/bench_lift_fast.py --positives 1000 --negatives 1000 --variants fast
Tuning run (train scenes, every variant; a fourth one, skipping a free approach, was measured in
the tuning run of docs/BENCHMARKS.md 11.1 and then removed from the lift test):
      python benchmarks/bench_lift_fast.py --sets vgn_packed_train vgn_pile_train --seed-offset 0 \
          --positives 150 --negatives 150 --grasps-per-scene 8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time

import numpy as np

from bayesgrasp.benchmark.heuristic import antipodal_grasps
from bayesgrasp.benchmark.rounds import RoundConfig, observe
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.rng import numpy_rng
from bayesgrasp.sim.gripper import Gripper, PandaHand, pose_to_matrix
from bayesgrasp.sim.lift import FAST_LIFT, LiftConfig, lift_test
from bayesgrasp.sim.objects import get_object_set
from bayesgrasp.sim.scenes import EmptySceneError, generate_scene
from bayesgrasp.sim.world import World

import torch

#: Variants timed and checked beside the full test (name -> config); ``--variants`` picks some.
VARIANTS = {
    "full": LiftConfig(),
    "fast": FAST_LIFT,
    "fast, 2 cm clearance": dataclasses.replace(FAST_LIFT, success_clearance=0.02),
    "settle only": LiftConfig(close_settle_steps=FAST_LIFT.close_settle_steps),
    "clear 2 cm + slip only": LiftConfig(success_clearance=0.02, early_slip=True),
    "clear 1 cm + slip only": LiftConfig(success_clearance=0.01, early_slip=True),
}


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    a = float(np.linalg.norm(v))
    if a < 1e-12:
        return np.eye(3)
    k = v / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def scene_grasps(world: World, seed: int, jitter: float, n_max: int) -> list[np.ndarray]:
    """(4, 4) grasps for one scene: antipodal ones and jittered copies (seeded by ``seed``)."""
    rng = numpy_rng(seed)
    obs = observe(world, RoundConfig(views="six"), rng)
    points, normals = obs.points_with_normals()
    if len(points) < 20:
        return []
    gs = antipodal_grasps(points, normals, rng=rng, n_samples=300)[:n_max]
    out = []
    for g in gs:
        T = pose_to_matrix(g.position, g.quat_xyzw)
        out.append(T)
        for _ in range(2):
            Tj = T.copy()
            Tj[:3, 3] += rng.normal(0.0, jitter, 3)
            Tj[:3, :3] = _rotvec_matrix(rng.normal(0.0, 0.4, 3)) @ T[:3, :3]
            out.append(Tj)
            # Shallow: pulled back along the approach, the fingertips catch an edge (slips are common).
            Ts = T.copy()
            Ts[:3, 3] -= rng.uniform(0.015, 0.04) * T[:3, 2]
            out.append(Ts)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", nargs="+", default=["vgn_packed_test", "vgn_pile_test"])
    ap.add_argument("--seed-offset", type=int, default=1000)
    ap.add_argument("--positives", type=int, default=1000)
    ap.add_argument("--negatives", type=int, default=1000)
    ap.add_argument("--grasps-per-scene", type=int, default=20, help="antipodal grasps per scene (x5 with jittered and pulled-back copies)")
    ap.add_argument("--jitter", type=float, default=0.02)
    ap.add_argument("--max-scenes", type=int, default=2000)
    ap.add_argument("--json", default=None, help="write per-grasp records here")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS),
                    help="variants compared with the full test (default: all)")
    args = ap.parse_args(argv)
    variants = {v: VARIANTS[v] for v in ["full", *[x for x in args.variants if x != "full"]]}
    torch.set_num_threads(1)

    sets = {name: get_object_set(name) for name in args.sets}
    stats = {v: {"n": 0, "steps": 0, "time": 0.0, "time_all": 0.0, "pos": 0, "lost": 0, "gained": 0,
                 "reason_diff": 0} for v in variants}
    n_pos = n_neg = n_early = n_scenes = 0
    records = []
    t_start = time.perf_counter()
    seed = args.seed_offset
    while (n_pos < args.positives or n_neg < args.negatives) and n_scenes < args.max_scenes:
        name = args.sets[n_scenes % len(args.sets)]
        kind = "pile" if "pile" in name else "packed"
        with World() as world:
            try:
                generate_scene(kind, seed, sets[name], mode="eval", n_objects=5, world=world)
            except EmptySceneError:
                seed += 1
                continue
            grasps = scene_grasps(world, seed, args.jitter, args.grasps_per_scene)
            gripper = Gripper(world, PandaHand())
            for gi, T in enumerate(grasps):
                full = lift_test(world, gripper, T, abort_on_contact=True, config=VARIANTS["full"])
                if full.early_exit:
                    # Decided before any stepping: the same in every variant.
                    n_early += 1
                    for v in variants:
                        stats[v]["time_all"] += full.time_s
                    continue
                if (n_pos >= args.positives) if full.label else (n_neg >= args.negatives):
                    continue  # enough of this kind: not compared, not counted
                res = {"full": full}
                for v, cfg in variants.items():
                    if v != "full":
                        res[v] = lift_test(world, gripper, T, abort_on_contact=True, config=cfg)
                for v, r in res.items():
                    stats[v]["time_all"] += r.time_s
                    stats[v]["pos"] += int(r.label)
                n_pos += int(full.label)
                n_neg += int(not full.label)
                for v, r in res.items():
                    s = stats[v]
                    s["n"] += 1
                    s["steps"] += r.n_steps
                    s["time"] += r.time_s
                    s["lost"] += int(full.label and not r.label)
                    s["gained"] += int(r.label and not full.label)
                    s["reason_diff"] += int(r.reason != full.reason)
                records.append({"set": name, "scene_seed": seed, "grasp": gi, "T_world_grasp": T.tolist(),
                                **{v: {"label": r.label, "reason": r.reason, "steps": r.n_steps} for v, r in res.items()}})
        n_scenes += 1
        seed += 1
        print(f"scenes {n_scenes}  positives {n_pos}  simulated failures {n_neg}  early exits {n_early}  "
              f"{time.perf_counter() - t_start:.0f} s", end="\r" if sys.stderr.isatty() else "\n",
              file=sys.stderr, flush=True)

    print(f"# Fast lift test vs full ({platform.machine()}, python {platform.python_version()}, one process)")
    print(f"sets {args.sets}, scene seeds {args.seed_offset}..{seed - 1} ({n_scenes} scenes), "
          f"{n_pos} full-test successes + {n_neg} simulated full-test failures compared; "
          f"{n_early} early exits (identical in every variant) counted in the cost only; "
          f"wall {time.perf_counter() - t_start:.0f} s")
    print()
    print("| variant | successes lost | failures turned success | agreement | reason differs | steps / trial | ms / trial | positives / CPU-s (all trials) |")
    print("|---|---|---|---|---|---|---|---|")
    for v, s in stats.items():
        n = max(s["n"], 1)
        agree = 1.0 - (s["lost"] + s["gained"]) / n
        pps = s["pos"] / s["time_all"] if s["time_all"] else float("nan")
        print(f"| {v} | {s['lost']} / {n_pos} | {s['gained']} / {n_neg} | {100 * agree:.2f} % | {s['reason_diff']} | "
              f"{s['steps'] / n:.0f} | {1000 * s['time'] / n:.1f} | {pps:.1f} |")
    print()
    print("FAST_LIFT =", json.dumps({k: v for k, v in dataclasses.asdict(FAST_LIFT).items()
                                    if v != getattr(LiftConfig(), k)}))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(records, f)


if __name__ == "__main__":
    main()
