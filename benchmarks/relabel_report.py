"""What ``bayesgrasp relabel`` changed: labels of a dataset and its relabelled copy, by proposal component.

Reads both folders (no simulation) and prints a Markdown table per pair: rows, the
rows the data labelled ``contact_on_approach`` (a touch on the approach, a failure
in data generation's convention), how many of those succeed when the approach may
stop at the contact and close (the benchmark's execution), and the positive rate
before and after.  Also checks that no other row changed.

Run:  python benchmarks/relabel_report.py ~/runs/r7/data/g6_packed_r7 ~/runs/r8/data/g6_packed_r7c \
          ~/runs/r7/data/g6_pile_r7 ~/runs/r8/data/g6_pile_r7c
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.data.generation import reason_names


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="+", help="pairs: SOURCE RELABELLED [SOURCE RELABELLED ...]")
    args = ap.parse_args(argv)
    if len(args.folders) % 2:
        sys.exit("give the folders in pairs: SOURCE RELABELLED ...")
    touch = reason_names().index("contact_on_approach")
    print("| data | proposal | rows | touched on the approach | of them succeed when allowed | positive rate before -> after |")
    print("|---|---|---:|---:|---:|---|")
    for src, out in zip(args.folders[::2], args.folders[1::2]):
        a, b = GraspDataset(src), GraspDataset(out)
        ga, gb = a.grasp_arrays, b.grasp_arrays
        if not np.array_equal(ga["grasp_seed"], gb["grasp_seed"]) or not np.array_equal(ga["position"], gb["position"]):
            sys.exit(f"{out} is not a relabelling of {src}: the grasps differ")
        hit = ga["reason"] == touch
        other_changed = int(((ga["label"] != gb["label"]) & ~hit).sum())
        if other_changed:
            sys.exit(f"{out}: {other_changed} rows that did not touch on the approach changed label")
        comp = np.asarray([str(c) for c in ga["proposal"]])
        for name in [*sorted(set(comp)), "all"]:
            m = np.ones(len(comp), bool) if name == "all" else comp == name
            n, k = int(m.sum()), int((m & hit).sum())
            f = int((m & hit & gb["label"]).sum())
            print(f"| {src.name} | {name} | {n} | {k} ({100 * k / n:.1f} %) | {f} ({100 * f / max(k, 1):.1f} %) | "
                  f"{100 * ga['label'][m].mean():.1f} % -> {100 * gb['label'][m].mean():.1f} % |")


if __name__ == "__main__":
    main()
