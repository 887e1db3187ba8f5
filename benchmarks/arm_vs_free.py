"""Free hand vs arm on the same benchmark rounds: failure reasons, the arm's failure split and times.

Reads benchmark folders written by ``bayesgrasp benchmark`` (one free-hand run, any number of
``--arm`` runs on the same seeds / rounds) and prints: whether they played identical scene
seeds, per run the attempts by ``grasps.csv`` reason, and for arm runs the outcome split of
``arm.csv`` (with what made grasps unreachable), replans, and medians / maxima of the
motion-planning, path and simulated motion times.

Run:  python benchmarks/arm_vs_free.py runs/arm18c/free runs/arm18c/panda runs/arm18c/ur5
"""

from __future__ import annotations

import argparse
import re
from collections import Counter
from pathlib import Path

import numpy as np

from bayesgrasp.benchmark.arm_execution import ArmAttemptRecord
from bayesgrasp.benchmark.metrics import read_grasp_log, read_log, read_round_log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    args = ap.parse_args(argv)
    seeds = {}
    for folder in args.folders:
        rounds = read_round_log(folder / "rounds.csv")
        seeds[folder.name] = [(r.seed, r.round_id, r.scene_seed, r.n_objects) for r in rounds]
    first = next(iter(seeds.values()))
    print(f"identical scenes (seed, round, scene seed, objects placed): {all(v == first for v in seeds.values())}"
          f" ({len(first)} rounds, {sum(r[3] for r in first)} objects)")
    for folder in args.folders:
        grasps = read_grasp_log(folder / "grasps.csv")
        reasons = Counter(g.reason for g in grasps)
        print(f"\n{folder}: {len(grasps)} attempts; reasons: " + ", ".join(f"{k} {v}" for k, v in reasons.most_common()))
        arm_csv = folder / "arm.csv"
        if not arm_csv.exists():
            continue
        rows = read_log(arm_csv, ArmAttemptRecord)
        out = Counter(r.outcome for r in rows)
        print("  outcomes: " + ", ".join(f"{k} {v}" for k, v in out.most_common()))
        causes = Counter()
        for r in rows:
            if r.outcome in ("unreachable", "no_path"):
                for part in re.findall(r"rank \d+: (\w+) \(([^)]*(?:\([^)]*\))?[^)]*)\)", r.reason):
                    for c in part[1].split("; "):
                        causes[f"{part[0]}: {c.split(' (')[0]}"] += 1
                if not r.reason.startswith("rank"):
                    causes[r.reason] += 1
        if causes:
            print("  failed motions by cause (every grasp tried in those attempts): "
                  + "; ".join(f"{k} x{v}" for k, v in causes.most_common()))
        print(f"  executed grasp's rank: {dict(sorted(Counter(r.grasp_rank for r in rows if r.grasp_rank >= 0).items()))}"
              f"; attempts with a skipped (IK) grasp {sum(r.n_skipped > 0 for r in rows)}, with a replan "
              f"{sum(r.n_replans > 0 for r in rows)}")
        mp = np.array([r.motion_planning_time_s for r in rows])
        ex = [r for r in rows if r.outcome in ("success", "grasp_failed")]
        pt = np.array([r.path_time_s for r in ex])
        mt = np.array([r.motion_time_s for r in ex])
        print(f"  motion planning per attempt: median {np.median(mp):.3f} s, max {mp.max():.2f} s; "
              f"path (OMPL or the straight segment) median {np.median(pt):.3f} s, max {pt.max():.2f} s; "
              f"executed motion median {np.median(mt):.2f} s simulated")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
