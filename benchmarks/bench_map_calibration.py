"""Calibration of the probabilities ``plan()`` reports for its own optimised grasps: not a test.

A local maximum of the learned ratio is where it is most over-confident (the winner's curse):
a calibrator fitted on prior and posterior draws of held-out scenes (``bench_calibration.py``)
maps the MAP grasps of the benchmark's unseen objects to 0.77 where 0.56 succeed
(docs/BENCHMARKS.md section 11.6). This script fits a second calibrator, the model's
``optimum_calibrator`` (applied by ``plan()`` to the grasps it optimised), on the executed MAP
grasps of benchmark runs, and measures it on other runs.

Inputs:
- ``--fit-runs``: ``bayesgrasp benchmark`` output folders (``grasps.csv``) whose logged
  ``p_success`` is the model's *raw* probability (run them with an uncalibrated copy of the
  model's weights: the plans are identical, only the logged number differs), on scenes that are
  not the measure's (e.g. the training objects, ``--objects vgn_packed_train``, other seeds);
- ``--measure-runs``: such folders on the scenes to measure (e.g. the standard test set);
- ``--reported`` instead of ``--fit-runs``: the measure runs' logged ``p_success`` is what
  ``plan()`` reported with the model as shipped (its calibrators applied): nothing is fitted, the
  MAP grasps are measured as a user saw them, together with the ``--measure-data`` draws through
  the general calibrator (the 4-DoF model, which ships no optimum calibrator, is measured so);
- ``--measure-data`` (optional): dataset folders (``bayesgrasp generate``) of held-out prior and
  posterior grasps, to report the calibration of every kind of grasp a user sees together:
  their probabilities go through the model's general calibrator, the MAP grasps' through the
  optimum calibrator;
- ``--model``: the model the runs planned with (its general calibrator is the "before" of the
  MAP grasps, and ``--save-model`` writes it with the fitted optimum calibrator).

Every attempt of the runs counts (all planners' rows whose ``p_success`` is in [0, 1]). Outputs
in ``--out``: ``results.json`` (the command, settings, reliabilities, calibrators),
``results.md`` and ``reliability.png``.

Usage:
    python benchmarks/bench_map_calibration.py --fit-runs runs/map6_train_objects \\
        --measure-runs runs/std/packed-side-dex/map6 --measure-data data/g6_r1_test_heldout \\
        --model grasp6_r1 --out runs/mapcal [--save-model runs/mapcal/grasp6_r1]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import cpu_name  # benchmarks/ is on sys.path when run as a script

KINDS = ("isotonic", "temperature")


def read_runs(folders: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    """(raw p (G,), label (G,)) of every attempt with a probability in the folders' ``grasps.csv``.

    An attempt logged in two folders (the same planner, seed, round, attempt and grasp pose: runs
    that share rounds) counts once."""
    p: list[float] = []
    y: list[int] = []
    seen: set[tuple[str, ...]] = set()
    for folder in folders:
        path = folder / "grasps.csv"
        if not path.is_file():
            raise SystemExit(f"{path}: no such file (a `bayesgrasp benchmark --out` folder is needed)")
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                key = tuple(row[k] for k in ("planner", "seed", "round_id", "attempt", "x", "y", "z", "qx", "qy", "qz", "qw"))
                if key in seen:
                    continue
                seen.add(key)
                v = float(row.get("p_success", -1.0))
                if 0.0 <= v <= 1.0:
                    p.append(v)
                    y.append(int(row["label"]))
    if not p:
        raise SystemExit(f"no attempt with a probability in {', '.join(map(str, folders))}")
    return np.asarray(p, dtype=np.float64), np.asarray(y, dtype=np.int64)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fit-runs", type=Path, nargs="+", default=None)
    ap.add_argument("--reported", action="store_true",
                    help="the measure runs logged the shipped model's reported probability: fit nothing")
    ap.add_argument("--measure-runs", type=Path, nargs="+", required=True)
    ap.add_argument("--measure-data", type=Path, nargs="*", default=[])
    ap.add_argument("--model", default=None, help="the runs' model (stem or shipped name); default: the shipped one")
    ap.add_argument("--dof", type=int, default=6, choices=(4, 6))
    ap.add_argument("--kind", default="isotonic", choices=KINDS, help="the calibrator saved (both are reported)")
    ap.add_argument("--n-bins", type=int, default=10)
    ap.add_argument("--n-success-samples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--save-model", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if (args.fit_runs is None) == (not args.reported):
        raise SystemExit("give either --fit-runs (runs logging the raw probability) or --reported")
    if args.reported and args.save_model:
        raise SystemExit("--save-model needs --fit-runs (nothing is fitted with --reported)")
    torch.set_num_threads(args.threads)
    from bench_calibration import predict

    from bayesgrasp.inference.calibration import (
        IsotonicCalibrator,
        Reliability,
        TemperatureCalibrator,
        expected_calibration_error,
    )
    from bayesgrasp.models import checkpoint, load_grasp_model
    from bayesgrasp.viz.calibration import reliability_comparison

    t0, c0 = time.perf_counter(), time.process_time()
    model = load_grasp_model(args.dof, args.model).eval()
    general = model.calibrator
    identity = lambda q: q  # noqa: E731
    p_map, y_map = read_runs(args.measure_runs)
    if args.reported:
        # The logged numbers are already what plan() reported: measure them as they are.
        p_fit, y_fit = np.zeros(0), np.zeros(0, dtype=np.int64)
        fitted: dict[str, Any] = {}
        maps: dict[str, Any] = {"as reported by plan()": identity}
        at_map: Any = identity
    else:
        p_fit, y_fit = read_runs(args.fit_runs)
        fitted = {"isotonic": IsotonicCalibrator().fit(p_fit, y_fit),
                  "temperature": TemperatureCalibrator().fit(p_fit, y_fit)}
        maps = {"raw": identity, "general calibrator": general or identity,
                **{f"optimum calibrator ({k})": c for k, c in fitted.items()}}
        at_map = fitted[args.kind]
    rel: dict[str, Reliability] = {name: expected_calibration_error(np.asarray(m(p_map)), y_map, args.n_bins)
                                   for name, m in maps.items()}
    rel_fit = {name: expected_calibration_error(np.asarray(m(p_fit)), y_fit, args.n_bins)
               for name, m in maps.items()} if len(p_fit) else {}
    auc = _auc(p_map, y_map)
    combined: dict[str, Any] = {}
    if args.measure_data:
        data = predict(list(args.measure_data), model, args.n_success_samples, args.seed, None, False)
        ok = np.isfinite(data["p_raw"])
        p_d = np.asarray((general or identity)(data["p_raw"][ok]))
        y_d, prop = data["label"][ok], data["proposal"][ok]
        p_all = np.concatenate([p_d, np.asarray(at_map(p_map))])
        y_all = np.concatenate([y_d, y_map])
        combined = {"held_out_samples": expected_calibration_error(p_d, y_d, args.n_bins).to_dict(),
                    **{f"proposal={k}": expected_calibration_error(p_d[prop == k], y_d[prop == k], args.n_bins).to_dict()
                       for k in sorted(set(prop.tolist()))},
                    "map_grasps": expected_calibration_error(np.asarray(at_map(p_map)), y_map, args.n_bins).to_dict(),
                    "all": expected_calibration_error(p_all, y_all, args.n_bins).to_dict()}
        if not args.reported:
            combined["all_with_general_calibrator_at_map"] = expected_calibration_error(
                np.concatenate([p_d, np.asarray((general or identity)(p_map))]), y_all, args.n_bins).to_dict()
        # The reliability diagram of everything a user sees, with its parts.
        rel_all = {"all held-out grasps": expected_calibration_error(p_all, y_all, args.n_bins),
                   "prior + posterior draws": expected_calibration_error(p_d, y_d, args.n_bins),
                   "executed MAP grasps": expected_calibration_error(np.asarray(at_map(p_map)), y_map, args.n_bins)}
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
    results = {"command": command, "cpu": cpu_name(), "wall_s": time.perf_counter() - t0,
               "cpu_s": time.process_time() - c0, "model": str(args.model), "n_fit": int(len(p_fit)),
               "n_measure": int(len(p_map)), "fit_positive_rate": float(y_fit.mean()) if len(y_fit) else None,
               "measure_positive_rate": float(y_map.mean()), "auc_raw_measure": auc,
               "measure": {k: r.to_dict() for k, r in rel.items()},
               "fit": {k: r.to_dict() for k, r in rel_fit.items()},
               "combined": combined, "calibrators": {k: c.to_dict() for k, c in fitted.items()},
               "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    fit_line = (f"fit: {len(p_fit)} executed MAP grasps ({y_fit.mean():.3f} succeeded); measured on {len(p_map)} others"
                if len(p_fit) else f"nothing fitted (the probabilities plan() reported); measured on {len(p_map)} MAP grasps")
    lines = ["# Calibration of plan()'s optimised grasps", "", f"`{command}`", "",
             f"{fit_line} ({y_map.mean():.3f} succeeded); AUC of the logged probability there {auc:.3f}; "
             f"CPU {cpu_name()}", "",
             "| MAP grasps measured | n | ECE (10 bins) | mean predicted | observed |", "|---|---:|---:|---:|---:|"]
    for name, r in rel.items():
        lines.append(f"| {name} | {r.n} | {r.ece:.3f} | {_mean_predicted(r):.3f} | {y_map.mean():.3f} |")
    if combined:
        lines += ["", "| held-out grasps (general calibrator for samples, MAP grasps as in the table above) "
                  "| n | ECE (10 bins) | mean predicted | observed |", "|---|---:|---:|---:|---:|"]
        for name, r in combined.items():
            lines.append(f"| {name} | {r['n']} | {r['ece']:.3f} | {_weighted_dict(r, 'mean_predicted'):.3f} | "
                         f"{_weighted_dict(r, 'observed_rate'):.3f} |")
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    reliability_comparison(list(rel.values()), [f"MAP grasps, {k}" for k in rel], path=args.out / "reliability.png")
    if combined:
        reliability_comparison(list(rel_all.values()), list(rel_all), path=args.out / "reliability_all.png")
    if args.save_model:
        model.optimum_calibrator = fitted[args.kind]
        pt, js = checkpoint.save(model, args.save_model)
        print(f"saved {pt} and {js} (optimum calibrator: {args.kind})")
    print((args.out / "results.md").read_text())
    return 0


def _mean_predicted(r: Any) -> float:
    """The count-weighted mean prediction of a reliability's bins."""
    counts = np.asarray(r.counts, dtype=np.float64)
    means = np.nan_to_num(np.asarray(r.mean_predicted, dtype=np.float64))
    return float((counts * means).sum() / max(counts.sum(), 1.0))


def _weighted_dict(r: dict[str, Any], key: str) -> float:
    """The count-weighted mean of a per-bin list (``mean_predicted`` or ``observed_rate``) of a
    :meth:`Reliability.to_dict` (empty bins are None)."""
    counts = np.asarray(r["counts"], dtype=np.float64)
    values = np.asarray([0.0 if v is None else v for v in r[key]], dtype=np.float64)
    return float((counts * values).sum() / max(counts.sum(), 1.0))


def _auc(p: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve of ``p`` for ``y`` (ties count half); NaN with one class only."""
    pos, neg = p[y == 1], p[y == 0]
    if len(pos) == 0 or len(neg) == 0:
        return math.nan
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order), dtype=np.float64)
    values = np.concatenate([pos, neg])[order]
    i = 0
    while i < len(values):  # average ranks over ties
        j = i
        while j + 1 < len(values) and values[j + 1] == values[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0) / (len(pos) * len(neg)))


if __name__ == "__main__":
    sys.exit(main())
