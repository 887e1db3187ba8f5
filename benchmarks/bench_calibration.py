"""Calibration of a grasp model's p(S = 1 | h, obs) on held-out simulated grasps: not a test.

Input: one or more dataset folders written by ``bayesgrasp generate`` with a point-cloud
configuration of the model's DoF (e.g. ``grasp4_vgn_packed`` / ``grasp6_vgn_packed``) on
scenes the model was not trained on (``--seed-offset`` far from the training seeds), and a
grasp model (default: the shipped one of the data's DoF).

For every scene: the model's posterior is built from the scene's stored point cloud
(``GraspPosterior.from_model``), p(S = 1 | obs) is estimated from ``--n-success-samples``
prior draws, and every valid labelled grasp gets the model's raw p(S = 1 | h, obs)
(``GraspPosterior.success_probability``; a calibrator the checkpoint may carry is set
aside, so the raw estimate is what is measured and fitted).  The scenes are split in
two halves (``bayesgrasp.inference.calibration.split_groups``, seeded by ``--seed``):
each calibrator in ``--kinds`` is fitted on the grasps of the first half and the
reliability (10-bin ECE, per-bin counts, mean predicted and observed rates) is
reported on the grasps of the other half, before and after, overall and per proposal
component (the grasps' ``proposal`` names).  Grasps are counted unweighted: what is
measured is calibration on the data's proposal distribution (generate with a prior,
posterior or mixture proposal to measure it there).

Outputs in ``--out``: ``grasps.csv`` (scene seed, grasp index, proposal, label, p_raw,
split), ``results.json`` (settings, the command, reliabilities, fitted calibrators as
``to_dict()``), ``results.md`` (a table) and ``reliability.png`` (raw / each calibrator
on the held-out half).  ``--save-model STEM`` also writes the model with the
best-measuring calibrator (lowest held-out ECE) as a new checkpoint (the calibrator
is in its checksummed config); the shipped files are never modified.

Usage:
    bayesgrasp generate --config grasp4_vgn_packed --out data/heldout4 --scenes 200 \\
        --grasps-per-scene 100 --seed-offset 500000 --workers 2
    python benchmarks/bench_calibration.py --data data/heldout4 --out runs/calibration4 \\
        [--model STEM] [--kinds temperature,isotonic] [--save-model models/grasp4_calibrated]
Smoke run (2 scenes x 20 grasps, about a minute to generate):
    bayesgrasp generate --config grasp4_vgn_packed --out /tmp/cal4 --scenes 2 --grasps-per-scene 20 \\
        --seed-offset 500000
    python benchmarks/bench_calibration.py --data /tmp/cal4 --out /tmp/cal4_out --min-fit 10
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
from _common import cpu_name, parse_kinds  # benchmarks/ is on sys.path when run as a script

KINDS = ("temperature", "isotonic")
_STREAM_CLOUD, _STREAM_SUCCESS = 11, 12


def derive(*keys: int) -> int:
    """A 63-bit seed from integer keys (SeedSequence)."""
    state = np.random.SeedSequence([int(k) for k in keys]).generate_state(1, dtype=np.uint64)[0]
    return int(state) & ((1 << 63) - 1)


def predict(folders: list[Path], model: Any, n_success_samples: int, seed: int,
            max_scenes: int | None, progress: bool) -> dict[str, np.ndarray]:
    """The model's raw p(S = 1 | h, obs) for every valid grasp of the folders' scenes.

    Returns (G,) arrays: ``scene_seed``, ``grasp_index`` (row in its folder), ``folder``
    (index into ``folders``), ``proposal`` (str), ``label`` (0/1), ``p_raw``, ``success_rate``
    (the scene's p(S = 1 | obs) estimate).
    """
    from bayesgrasp.data import GraspDataset
    from bayesgrasp.planning.posterior import GraspPosterior
    from bayesgrasp.planning.training import _estimator_h

    dtype = next(model.parameters()).dtype
    cols: dict[str, list[Any]] = {k: [] for k in ("scene_seed", "grasp_index", "folder", "proposal", "label",
                                                    "p_raw", "success_rate")}
    seen: set[int] = set()
    for f, folder in enumerate(folders):
        ds = GraspDataset(folder)
        if ds.dof != model.dof:
            raise SystemExit(f"{folder} holds {ds.dof}-DoF grasps, the model is {model.dof}-DoF")
        if "points" not in ds.observation_keys:
            raise SystemExit(f"{folder} has no point clouds (generate with a point_cloud configuration)")
        n = len(ds) if max_scenes is None else min(len(ds), max_scenes)
        for i in range(n):
            sseed = int(ds.scene_seeds[i])
            if sseed in seen:
                raise SystemExit(f"scene seed {sseed} occurs twice across {folders}")
            seen.add(sseed)
            idx = ds.scene_grasp_indices(i)
            idx = idx[ds.grasp_arrays["valid"][idx]]
            if len(idx) == 0:
                continue
            points = ds.observation(i)["points"].to(torch.float64).numpy()
            post = GraspPosterior.from_model(model, points, rng=derive(seed, sseed, _STREAM_CLOUD))
            post.calibrator = None  # measure (and fit on) the raw estimate
            rate = post.estimate_success_rate(n_success_samples, generator=derive(seed, sseed, _STREAM_SUCCESS))
            h = _estimator_h(ds.h(idx).to(torch.float64), ds.dof).to(dtype)
            p = post.success_probability(h, rate.success_rate).numpy() if math.isfinite(rate.success_rate) \
                else np.full(len(idx), np.nan)
            cols["scene_seed"] += [sseed] * len(idx)
            cols["grasp_index"] += idx.tolist()
            cols["folder"] += [f] * len(idx)
            cols["proposal"] += [str(v) for v in ds.grasp_arrays["proposal"][idx]]
            cols["label"] += ds.grasp_arrays["label"][idx].astype(int).tolist()
            cols["p_raw"] += p.astype(np.float64).tolist()
            cols["success_rate"] += [rate.success_rate] * len(idx)
            if progress:
                print(f"  scene {i + 1}/{n} of {folder.name}: {len(idx)} grasps, p(S=1|obs) = {rate.success_rate:.3f}",
                      file=sys.stderr)
    return {k: np.asarray(v) for k, v in cols.items()}


def evaluate(data: dict[str, np.ndarray], kinds: list[str], fraction: float, seed: int,
             n_bins: int, min_fit: int) -> tuple[dict[str, Any], dict[str, Any], np.ndarray]:
    """Fit each calibrator on one part of the scenes, measure on the other.

    Returns (report, calibrators as dicts, fit mask (G,)); exits when the fitting part
    holds fewer than ``min_fit`` grasps.
    """
    from bayesgrasp.inference.calibration import (
        IsotonicCalibrator,
        TemperatureCalibrator,
        expected_calibration_error,
        split_groups,
    )

    ok = np.isfinite(data["p_raw"])
    fit, held = split_groups(data["scene_seed"], fraction, rng=seed)
    fit, held = fit & ok, held & ok
    if int(fit.sum()) < min_fit:
        raise SystemExit(f"only {int(fit.sum())} grasps in the fitting part (--min-fit {min_fit}): generate more scenes")
    p, y = data["p_raw"], data["label"]
    report: dict[str, Any] = {"n_grasps": int(ok.sum()), "n_nan": int((~ok).sum()),
                              "n_scenes": int(len(np.unique(data["scene_seed"]))),
                              "n_fit": int(fit.sum()), "n_held_out": int(held.sum()),
                              "positive_rate_held_out": float(y[held].mean()) if held.any() else math.nan}
    maps: dict[str, Any] = {"raw": lambda q: q}
    stored: dict[str, Any] = {}
    for kind in kinds:
        cal = {"temperature": TemperatureCalibrator, "isotonic": IsotonicCalibrator}[kind]().fit(p[fit], y[fit])
        maps[kind] = cal
        stored[kind] = cal.to_dict()
    groups = {"all": held, **{f"proposal={name}": held & (data["proposal"] == name)
                              for name in sorted(set(data["proposal"].tolist()))}}
    report["held_out"] = {
        name: {kind: expected_calibration_error(m(p[sel]), y[sel], n_bins).to_dict() for kind, m in maps.items()}
        for name, sel in groups.items() if sel.any()
    }
    report["fit_split"] = {kind: expected_calibration_error(m(p[fit]), y[fit], n_bins).to_dict()
                           for kind, m in maps.items()}
    return report, stored, fit


def markdown(report: dict[str, Any], header: list[str]) -> str:
    lines = header + ["", "| held-out grasps | map | n | ECE (10 bins) | mean predicted | observed |",
                      "|---|---|---:|---:|---:|---:|"]
    for group, by_kind in report["held_out"].items():
        for kind, r in by_kind.items():
            counts = np.array(r["counts"])
            mp = np.array([np.nan if v is None else v for v in r["mean_predicted"]])
            ob = np.array([np.nan if v is None else v for v in r["observed_rate"]])
            full = counts > 0
            mean_p = float(np.sum(mp[full] * counts[full]) / counts.sum())
            mean_y = float(np.sum(ob[full] * counts[full]) / counts.sum())
            lines.append(f"| {group} | {kind} | {r['n']} | {r['ece']:.4f} | {mean_p:.3f} | {mean_y:.3f} |")
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="held-out dataset folder(s), one DoF")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--model", default=None, metavar="STEM", help="GraspModel checkpoint (default: shipped)")
    parser.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated subset of {','.join(KINDS)}")
    parser.add_argument("--fit-fraction", type=float, default=0.5, help="share of the scenes to fit on (default 0.5)")
    parser.add_argument("--n-success-samples", type=int, default=2000,
                        help="prior draws per scene for p(S = 1 | obs) (default 2000)")
    parser.add_argument("--n-bins", type=int, default=10, help="reliability bins (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the split and the per-scene estimates")
    parser.add_argument("--max-scenes", type=int, default=None, help="first scenes of each folder only")
    parser.add_argument("--min-fit", type=int, default=200,
                        help="refuse to fit on fewer grasps than this (default 200; the library's floor is 20)")
    parser.add_argument("--save-model", default=None, metavar="STEM",
                        help="write the model with the lowest-ECE calibrator as a new checkpoint")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no per-scene lines on stderr")
    args = parser.parse_args(argv)
    kinds = parse_kinds(parser, args.kinds, KINDS)
    args.kinds = kinds
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    from bayesgrasp.data import GraspDataset
    from bayesgrasp.inference.calibration import Reliability, calibrator_from_dict
    from bayesgrasp.models import checkpoint, default_grasp_stem, load_grasp_model
    from bayesgrasp.viz.calibration import reliability_comparison

    t0, c0 = time.perf_counter(), time.process_time()
    dof = GraspDataset(args.data[0], verify=False).dof
    model = load_grasp_model(dof, args.model).eval()
    data = predict(list(args.data), model, args.n_success_samples, args.seed, args.max_scenes, not args.no_progress)
    report, stored, fit = evaluate(data, args.kinds, args.fit_fraction, args.seed, args.n_bins, args.min_fit)

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "grasps.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["folder", "scene_seed", "grasp_index", "proposal", "label", "p_raw", "success_rate", "split"])
        for j in range(len(data["p_raw"])):
            w.writerow([str(args.data[int(data["folder"][j])]), int(data["scene_seed"][j]), int(data["grasp_index"][j]),
                        data["proposal"][j], int(data["label"][j]), repr(float(data["p_raw"][j])),
                        repr(float(data["success_rate"][j])), "fit" if fit[j] else "held_out"])
    overall = report["held_out"]["all"]
    best = min(args.kinds, key=lambda k: overall[k]["ece"])
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
    results = {"command": command, "cpu": cpu_name(), "wall_s": time.perf_counter() - t0,
               "cpu_s": time.process_time() - c0, "dof": dof,
               "model": str(args.model or default_grasp_stem(dof)),
               "data": [str(d) for d in args.data], "settings": {k: (str(v) if isinstance(v, Path) else v)
                                                                 for k, v in vars(args).items() if k != "data"},
               "best": best, "calibrators": stored, **report}
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    header = [f"# Calibration of p(S = 1 | h, obs), {dof}-DoF", "", f"`{command}`", "",
              f"{report['n_scenes']} scenes, {report['n_grasps']} grasps ({report['n_fit']} fit, "
              f"{report['n_held_out']} held out); best on held-out: {best}; CPU {cpu_name()}"]
    (args.out / "results.md").write_text(markdown(report, header))
    rel = [Reliability(r["ece"], np.array(r["edges"]), np.array(r["counts"]),
                       np.array([np.nan if v is None else v for v in r["mean_predicted"]]),
                       np.array([np.nan if v is None else v for v in r["observed_rate"]]), r["n"])
           for r in overall.values()]
    reliability_comparison(rel, [f"{dof}-DoF held-out, {k}" for k in overall], path=args.out / "reliability.png")
    if args.save_model:
        model.calibrator = calibrator_from_dict(stored[best])
        pt, js = checkpoint.save(model, args.save_model)
        print(f"saved {pt} and {js} (calibrator {best})")
    print((args.out / "results.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
