"""The unseen-object-family table of docs/BENCHMARKS.md 11.9 (issue 13) from clutter-removal logs.

    python benchmarks/unseen_families.py --rounds 10 \\
        vgn_packed_test:map6=RUN_DIR vgn_packed_test:vgn=RUN_DIR \\
        random_urdfs_test:map6=RUN_DIR ... household_procedural:vgn=RUN_DIR

Each ``SET:PLANNER=DIR`` names a ``bayesgrasp benchmark`` output folder (its ``rounds.csv``).
Only the first ``--rounds`` rounds of every seed count (so longer runs of the standard set
can be cut to the same length).  Per set and planner: GSR and DR, mean +- sample std over
seeds (GSR = successes / attempts, DR = successes / objects, per seed), and the GSR lost
against the first set (the standard test set): the difference of the means +- its standard
error, sqrt(s1^2 / n1 + s2^2 / n2), unpaired because rounds of different sets share no scene.
With ``--kinds``, runs on ``household_procedural`` also get a table of objects placed and removed per
kind (the packed scenes are rebuilt from their logged seeds to name the objects).
"""

from __future__ import annotations

import argparse
import csv
import math
from collections import defaultdict
from pathlib import Path


def per_seed(run: Path, rounds: int) -> dict[int, tuple[float, float, int, int]]:
    """seed -> (GSR %, DR %, rounds, attempts) over the first ``rounds`` rounds of each seed."""
    acc: dict[int, list[int]] = defaultdict(lambda: [0, 0, 0, 0])
    with open(run / "rounds.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if int(r["round_id"]) >= rounds:
                continue
            a = acc[int(r["seed"])]
            a[0] += int(r["n_objects"])
            a[1] += int(r["n_attempts"])
            a[2] += int(r["n_successes"])
            a[3] += 1
    return {s: (100.0 * a[2] / a[1] if a[1] else math.nan, 100.0 * a[2] / a[0], a[3], a[1])
            for s, a in sorted(acc.items())}


def per_kind(run: Path, rounds: int, objects) -> dict[str, list[int]]:
    """kind -> [placed, removed] over the first ``rounds`` rounds of each seed (object names ``07_wedge``)."""
    from bayesgrasp.sim import generate_scene

    removed: dict[tuple[int, int], list[int]] = defaultdict(list)
    with open(run / "grasps.csv", newline="") as fh:
        for g in csv.DictReader(fh):
            if int(g["label"]) and int(g["object_id"]) >= 0:
                removed[(int(g["seed"]), int(g["round_id"]))].append(int(g["object_id"]))
    out: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    with open(run / "rounds.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if int(r["round_id"]) >= rounds or int(r["n_objects"]) == 0:
                continue
            record = generate_scene("packed", int(r["scene_seed"]), objects, mode="eval",
                                    n_objects=5)
            assert len(record.objects) == int(r["n_objects"]), "not the logged scene"
            for i, o in enumerate(record.objects):
                kind = o.name.split("_", 1)[1]
                out[kind][0] += 1
                out[kind][1] += i in removed[(int(r["seed"]), int(r["round_id"]))]
    return dict(sorted(out.items()))


def mean_std(values: list[float]) -> tuple[float, float]:
    v = [x for x in values if math.isfinite(x)]
    m = sum(v) / len(v)
    s = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return m, s


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="SET:PLANNER=DIR (the first set is the reference)")
    p.add_argument("--rounds", type=int, default=10, help="rounds per seed that count (default 10)")
    p.add_argument("--kinds", action="store_true", help="per-kind removal on household_procedural runs")
    args = p.parse_args()
    rows = []
    for spec in args.runs:
        key, _, folder = spec.partition("=")
        name, _, planner = key.partition(":")
        seeds = per_seed(Path(folder).expanduser(), args.rounds)
        gsr = mean_std([v[0] for v in seeds.values()])
        dr = mean_std([v[1] for v in seeds.values()])
        rows.append((name, planner, len(seeds), sum(v[2] for v in seeds.values()),
                     sum(v[3] for v in seeds.values()), gsr, dr))
    ref = {planner: (gsr, n) for name, planner, n, _, _, gsr, _ in rows if name == rows[0][0]}
    print("| object set | planner | seeds | rounds | attempts | GSR (%) | DR (%) | GSR lost vs "
          f"{rows[0][0]} (points) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, planner, n, n_rounds, n_att, (g, gs), (d, ds) in rows:
        if name == rows[0][0] or planner not in ref:
            lost = "-"
        else:
            (rg, rs), rn = ref[planner]
            lost = f"{rg - g:+.1f} +- {math.sqrt(rs**2 / rn + gs**2 / n):.1f}"
        print(f"| {name} | {planner} | {n} | {n_rounds} | {n_att} | {g:.1f} +- {gs:.1f} | {d:.1f} +- {ds:.1f} | "
              f"{lost} |")
    if args.kinds:
        from bayesgrasp.sim import get_object_set

        objects = get_object_set("household_procedural")
        runs = [(s.partition("=")[0].partition(":")[2], Path(s.partition("=")[2]).expanduser())
                for s in args.runs if s.startswith("household_procedural:")]
        tallies = {planner: per_kind(folder, args.rounds, objects) for planner, folder in runs}
        kinds = sorted({k for t in tallies.values() for k in t})
        print()
        print("| kind | " + " | ".join(f"{p}: removed / placed" for p in tallies) + " |")
        print("|---|" + "---|" * len(tallies))
        for k in kinds:
            cells = [f"{t[k][1]} / {t[k][0]} ({100 * t[k][1] / t[k][0]:.0f} %)" if k in t else "-"
                     for t in tallies.values()]
            print(f"| {k} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
