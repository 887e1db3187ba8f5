"""Lift tests per second on one core, with and without early exits, side by side.

Every grasp is executed twice on the same scene state, once with early exits
and once with full simulation, so the two columns see identical grasps and
the label agreement between them is measured too.

Proposals (Panda hand, packed scenes of ``random_urdfs`` objects, 5 a scene):

- ``uniform``: grasp-frame position ~ U[0, 0.3]^3 (the workspace), orientation
  uniform on SO(3);
- ``on-object``: top-down at an object's AABB centre (the closed fingertip
  pads, grasp z = +0.04, at the centre), yaw ~ U[0, 2 pi).

Run:  python benchmarks/bench_lift.py --scenes 3 --grasps 60
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from collections import Counter, defaultdict

import numpy as np

from bayesgrasp.rng import numpy_rng
from bayesgrasp.sim.gripper import Gripper, PandaHand
from bayesgrasp.sim.lift import REASONS, LiftResult, lift_test
from bayesgrasp.sim.objects import get_object_set
from bayesgrasp.sim.scenes import generate_scene
from bayesgrasp.sim.world import WORKSPACE_SIZE, World

#: Grasp-frame z of the closed fingertip pads' centre (Panda): where "on-object" puts the centre.
PAD_Z = 0.04


def uniform_grasp(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) grasp with position ~ U[0, 0.3]^3 and a uniform SO(3) rotation."""
    q = rng.normal(size=4)
    x, y, z, w = q / np.linalg.norm(q)
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.uniform(0.0, WORKSPACE_SIZE, size=3)
    return T


def on_object_grasp(rng: np.random.Generator, world: World) -> np.ndarray:
    """(4, 4) top-down grasp with its pads at a random object's AABB centre, random yaw."""
    body = world.bodies[int(rng.integers(len(world.bodies)))]
    lo, hi = world.get_aabb(body)
    centre = 0.5 * (lo + hi)
    yaw = rng.uniform(0.0, 2 * math.pi)
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = centre + np.array([0.0, 0.0, PAD_Z])
    return T


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=3, help="packed scenes (seeds 0..n-1)")
    ap.add_argument("--grasps", type=int, default=60, help="grasps per proposal per scene")
    ap.add_argument("--objects", default="random_urdfs_train")
    ap.add_argument("--seed", type=int, default=0, help="seed of the grasp proposals")
    args = ap.parse_args(argv)

    objects = get_object_set(args.objects)
    rng = numpy_rng(args.seed)
    # results[proposal][mode] -> list of (LiftResult, CPU seconds of the call)
    results: dict[str, dict[str, list[tuple[LiftResult, float]]]] = defaultdict(lambda: defaultdict(list))
    disagree: Counter[str] = Counter()
    t_start = time.perf_counter()
    for scene_seed in range(args.scenes):
        with World() as world:
            record = generate_scene("packed", scene_seed, objects, mode="eval", world=world)
            hand = Gripper(world, PandaHand())
            force = record.finger_torque
            for proposal in ("uniform", "on-object"):
                for _ in range(args.grasps):
                    T = uniform_grasp(rng) if proposal == "uniform" else on_object_grasp(rng, world)
                    t0 = time.process_time()
                    fast = lift_test(world, hand, T, finger_force=force)
                    t1 = time.process_time()
                    full = lift_test(world, hand, T, finger_force=force, early_exit=False)
                    t2 = time.process_time()
                    results[proposal]["early exits"].append((fast, t1 - t0))
                    results[proposal]["full"].append((full, t2 - t1))
                    if fast.label != full.label:
                        disagree[proposal] += 1
    wall = time.perf_counter() - t_start

    cmd = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    lines = [
        f"Command: `{cmd}`  ",
        f"Budget: {args.scenes} packed scenes x {args.grasps} grasps per proposal, each grasp run in both modes; "
        f"wall {wall:.1f} s (scene generation included) on {platform.processor() or platform.machine()}, "
        "one process.  ",
        "Times are CPU time of the lift_test call (time.process_time), robust to a shared machine; "
        "the wall-clock total per trial is in LiftResult.time_s.",
        "",
        "| proposal | mode | trials | positives | trials/s | positives/s | ms/trial failed | ms/trial success | "
        "failed cheaper by | reasons (share of trials; * = decided without stepping) | label disagreements |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for proposal, modes in results.items():
        for mode, pairs in modes.items():
            rs = [r for r, _ in pairs]
            n = len(rs)
            total = sum(t for _, t in pairs)
            pos = [r for r in rs if r.label]
            neg = [r for r in rs if not r.label]
            ms_f = 1e3 * np.mean([t for r, t in pairs if not r.label]) if neg else float("nan")
            ms_s = 1e3 * np.mean([t for r, t in pairs if r.label]) if pos else float("nan")
            # nan prints as "nan": no trial of that kind in this run.
            counts = Counter(r.reason for r in rs)
            early = Counter(r.reason for r in rs if r.early_exit)
            reasons = ", ".join(
                f"{k} {100 * counts[k] / n:.1f}%{'*' if early[k] == counts[k] and counts[k] else ''}"
                + (f" ({100 * early[k] / n:.1f}% early)" if 0 < early[k] < counts[k] else "")
                for k in REASONS if counts[k]
            )
            lines.append(
                f"| {proposal} | {mode} | {n} | {len(pos)} | {n / total:.1f} | {len(pos) / total:.2f} | {ms_f:.2f} | "
                f"{ms_s:.1f} | {f'{ms_s / ms_f:.1f}x' if pos and neg else '-'} | {reasons} | "
                f"{disagree[proposal] if mode == 'early exits' else '-'} |"
            )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
