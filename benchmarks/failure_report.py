"""Where a benchmark run's grasps fail: by reason, approach tilt, objects left, and after a failure.

Usage: python benchmarks/failure_report.py RUN_FOLDER [RUN_FOLDER ...]   (folders of ``bayesgrasp benchmark``)

Reads ``grasps.csv`` and ``rounds.csv`` and prints, per folder: the reasons, the success rate by the approach
axis' tilt from straight down and by the number of objects left on the table, how often the attempt after a
failure fails too, and how far apart (position) two failed grasps in a row are.  Not a test.
"""
from __future__ import annotations

import collections
import csv
import sys

import numpy as np


def _tilt_deg(q: np.ndarray) -> np.ndarray:
    """Angle (degrees) of each grasp's approach axis (its z, rotated by the quaternion x, y, z, w) from world -z."""
    x, y, z, w = q.T
    zz = 1.0 - 2.0 * (x * x + y * y)  # the world z component of R e_z
    return np.degrees(np.arccos(np.clip(-zz, -1.0, 1.0)))


def report(folder: str) -> None:
    rows = list(csv.DictReader(open(f"{folder}/grasps.csv")))
    rounds = list(csv.DictReader(open(f"{folder}/rounds.csv")))
    ok = np.array([r["reason"] == "success" for r in rows])
    print(f"{folder}: {len(rows)} grasps, {len(rounds)} rounds, success {ok.mean():.3f}")
    print("  reasons:", dict(collections.Counter(r["reason"] for r in rows).most_common()))
    print("  round ends:", dict(collections.Counter(r["end_reason"] for r in rounds).most_common()))
    tilt = _tilt_deg(np.array([[float(r[k]) for k in ("qx", "qy", "qz", "qw")] for r in rows]))
    for lo, hi in ((0, 15), (15, 30), (30, 60), (60, 180)):
        m = (tilt >= lo) & (tilt < hi)
        if m.any():
            print(f"  tilt {lo}-{hi} deg: {m.sum()} grasps ({m.mean():.1%}), success {ok[m].mean():.2f}")
    left = np.array([int(r["n_objects_left"]) for r in rows])
    for k in sorted(set(left.tolist())):
        m = left == k
        print(f"  {k} object(s) left: {m.sum()} grasps, success {ok[m].mean():.2f}")
    by = {(r["seed"], r["round_id"], int(r["attempt"])): r for r in rows}
    after = [(r, by.get((k[0], k[1], k[2] + 1))) for k, r in by.items() if r["reason"] != "success"]
    after = [(a, b) for a, b in after if b is not None]
    both = [(a, b) for a, b in after if b["reason"] != "success"]
    dist = np.array([np.linalg.norm([float(a[c]) - float(b[c]) for c in "xyz"]) for a, b in both])
    print(f"  after a failure the next attempt fails: {len(both)} / {len(after)}"
          + (f"; two failures in a row lie {np.median(dist):.3f} m apart (median), within 2 cm {np.mean(dist < 0.02):.2f}"
             if len(dist) else ""))


if __name__ == "__main__":
    for f in sys.argv[1:]:
        report(f)
