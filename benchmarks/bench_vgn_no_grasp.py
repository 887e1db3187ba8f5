"""Why VGN's public weights clear fewer objects here than VGN's paper: the rounds that end with no grasp.

Plays the benchmark's packed rounds (VGN's six views, no noise, the standard test set) with
VGN's planner at its 0.9 threshold, exactly as ``bayesgrasp benchmark --planner vgn --views six``
does (same scenes, same outcomes), and on every observation also records the best smoothed
quality among the voxels that pass VGN's other filters (free space next to a surface, width in
1-7 cm) with no threshold. For the rounds that end ``no_grasp`` it prints how many objects were
left and how close their best peak came to the threshold: the DR those rounds cost, and how much
a slightly less confident network (the paper's weights, or a lower threshold) would recover.

Run:  python benchmarks/bench_vgn_no_grasp.py --seeds 0-1 --rounds 20     (about 5 minutes)
"""

from __future__ import annotations

import argparse

import numpy as np

from _common import cpu_name  # benchmarks/ is on sys.path when run as a script
from bayesgrasp.benchmark.planner import Observation
from bayesgrasp.benchmark.rounds import RoundConfig, run_round
from bayesgrasp.benchmark.vgn import VGNPlanner, _as_grid, vgn_postprocess


class RecordingVGN(VGNPlanner):
    """VGN at its threshold, also recording each observation's best sub-threshold peak quality."""

    def __init__(self) -> None:
        super().__init__()
        self.best_quality: list[float] = []

    def __call__(self, observation: Observation):  # type: ignore[override]
        grid = observation.tsdf().vgn_grid()
        quality, quat, width = self.predict(grid)
        *_, scores = vgn_postprocess(_as_grid(grid), quality, quat, width, threshold=0.0, max_grasps=1)
        self.best_quality.append(float(scores[0]) if len(scores) else 0.0)
        return self.plan_grid(grid)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-1")
    ap.add_argument("--rounds", type=int, default=20)
    args = ap.parse_args()
    lo, _, hi = args.seeds.partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    config = RoundConfig(scene="packed", views="six", noise="none")
    rows = []
    for seed in seeds:
        for r in range(args.rounds):
            planner = RecordingVGN()
            rnd, grasps = run_round(planner, config, seed, r, name="vgn")
            left = rnd.n_objects - rnd.n_successes
            rows.append((rnd.end_reason, rnd.n_objects, rnd.n_successes, left, planner.best_quality[-1]
                         if planner.best_quality else float("nan")))
    placed = sum(r[1] for r in rows)
    removed = sum(r[2] for r in rows)
    ng = [r for r in rows if r[0] == "no_grasp"]
    q = np.array([r[4] for r in ng])
    print(f"CPU: {cpu_name()}; packed-six-none, {config.object_set}, seeds {args.seeds} x {args.rounds} rounds")
    print(f"rounds {len(rows)}, objects placed {placed}, removed {removed} (DR {100 * removed / placed:.1f} %)")
    print(f"rounds ending no_grasp: {len(ng)}, objects left in them: {sum(r[3] for r in ng)} "
          f"({100 * sum(r[3] for r in ng) / placed:.1f} DR points)")
    if len(ng):
        print("best peak quality at the no-grasp observation: "
              f"median {np.median(q):.3f}; in [0.8, 0.9): {int(((q >= 0.8) & (q < 0.9)).sum())}, "
              f"[0.5, 0.8): {int(((q >= 0.5) & (q < 0.8)).sum())}, < 0.5: {int((q < 0.5).sum())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
