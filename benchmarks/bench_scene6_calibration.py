"""Calibration of the Ch. 8 planner's p(S = 1 | h, V) on its lift-tested evaluation attempts: not a test.

Input: a Ch. 8 study folder (``--run``, default ``/root/runs/ch8/reduced``) with its
``config.json`` and the evaluation records ``eval/{seen,unseen}.jsonl`` (one lift-tested
attempt per strategy per scene: a prior sample, MAP and MLE; ``h``, ``label``,
``strategy``, ``scene_seed``), and the Scene6Model that evaluation used (default: the
shipped ``scene6_default``; any calibrator it carries is set aside, so the raw number is
what is measured and fitted).  No lift test is rerun: each scene is rebuilt with
``open_scene(scene_seed, objects, n_views, camera_scale)`` (the evaluation's own observation
model, bit for bit), its TSDF embedded once, and each attempt's executed h gets the model's
raw p(S = 1 | h, V) (:meth:`~bayesgrasp.planning.scene6.Scene6Model.success_probability`:
the mean over the members of sigmoid(logit + logit base rate)).  As a check that the
observations are the evaluation's, the recomputed objective (log r, plus log p(h) for the
prior sample and MAP) is compared with each record's ``value``.

Each calibrator in ``--kinds`` is fitted on the attempts of the first ``--fit-scenes`` scenes
of the "seen" set (training objects, scenes the model never saw) and the 10-bin ECE is
measured, raw and calibrated, per strategy (prior sample, MAP, MLE) and over all attempts, on
the remaining "seen" scenes and on the "unseen" set (objects never trained on).

Outputs in ``--out``: ``attempts.csv`` (set, scene seed, strategy, label, p_raw, the members'
p, the objective check, split), ``results.json`` (command, settings, reliabilities, fitted
calibrators as ``to_dict()``), ``results.md`` (the table) and ``reliability.png``
(:func:`bayesgrasp.viz.calibration.reliability_comparison`: raw and calibrated on both
measurement sets, all strategies).  ``--save-model STEM`` writes the model with the
``--save-kind`` calibrator (default isotonic) in its config (weights unchanged; the
calibrator is covered by the checkpoint's checksum); the shipped files are never modified.
``--reuse`` reads ``attempts.csv`` from ``--out`` instead of rebuilding the scenes.

Usage (the shipped calibrator; ~2000 scenes rebuilt, ~5 CPU minutes on one core):
    python benchmarks/bench_scene6_calibration.py --run /root/runs/ch8/reduced --out runs/scene6_cal \\
        --save-model runs/scene6_cal/scene6_default
    cp runs/scene6_cal/scene6_default.json src/bayesgrasp/models/   # the .pt is the shipped one
Smoke run (a few scenes):
    python benchmarks/bench_scene6_calibration.py --out /tmp/s6cal --max-scenes 30 --fit-scenes 20 --min-fit 20
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import cpu_name, parse_kinds  # benchmarks/ is on sys.path when run as a script

KINDS = ("isotonic", "temperature")
STRATEGIES = ("prior_sample", "map", "mle")
SETS = ("seen", "unseen")


def predict(run: Path, model: Any, max_scenes: int | None, progress: bool) -> list[dict[str, Any]]:
    """Every attempt of ``run/eval/{seen,unseen}.jsonl`` with the model's raw p(S = 1 | h, V).

    Returns one dict per attempt: ``set``, ``scene_index``, ``scene_seed``, ``strategy``, ``label``
    (0/1), ``p_raw``, ``p_members`` (K,), ``objective`` (recomputed) and ``value`` (recorded).
    """
    from bayesgrasp.experiments.ch7.evaluate import read_attempts
    from bayesgrasp.experiments.ch8.config import Ch8Config
    from bayesgrasp.experiments.ch8.data import EVAL_OFFSETS
    from bayesgrasp.experiments.ch8.scene import open_scene
    from bayesgrasp.planning.scene6 import scene_prior
    from bayesgrasp.sim import get_object_set

    cfg = Ch8Config.from_dict(json.loads((run / "config.json").read_text()))
    out: list[dict[str, Any]] = []
    for set_name in SETS:
        by_scene: dict[int, list[dict[str, Any]]] = defaultdict(list)
        for r in read_attempts(run / "eval" / f"{set_name}.jsonl"):
            if r.get("strategy"):
                by_scene[int(r["scene_seed"])].append(r)
        objects = get_object_set(cfg.objects_seen if set_name == "seen" else cfg.objects_unseen)
        base = int(cfg.seed) * 10**7 + EVAL_OFFSETS[set_name]
        seeds = sorted(by_scene)
        if max_scenes is not None:
            seeds = [s for s in seeds if s - base < max_scenes]
        for j, seed in enumerate(seeds):
            recs = by_scene[seed]
            with open_scene(seed, objects, cfg.n_views, cfg.camera_scale) as scene:
                h = torch.tensor([r["h"] for r in recs], dtype=torch.float32)
                with torch.no_grad():
                    emb = model.ensemble.embed_x(scene.x)
                    sp = model.success_probability(h, emb)
                    lr = model.ensemble.embedded_evaluator(emb)(h)
                    lp = scene_prior(scene.box_low, scene.box_high, cfg.kappa).log_prob(h)
            for i, r in enumerate(recs):
                obj = float(lr[i]) + (0.0 if r["strategy"] == "mle" else float(lp[i]))
                out.append({"set": set_name, "scene_index": seed - base, "scene_seed": seed,
                            "strategy": r["strategy"], "label": int(bool(r["label"])), "p_raw": float(sp.raw[i]),
                            "p_members": [float(v) for v in sp.members_raw[:, i]], "objective": obj,
                            "value": float(r["value"])})
            if progress and (j + 1) % 100 == 0:
                print(f"  {set_name}: {j + 1}/{len(seeds)} scenes", file=sys.stderr)
    return out


def read_csv(path: Path) -> list[dict[str, Any]]:
    """``attempts.csv`` back as :func:`predict`'s records."""
    out = []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            out.append({"set": row["set"], "scene_index": int(row["scene_index"]), "scene_seed": int(row["scene_seed"]),
                        "strategy": row["strategy"], "label": int(row["label"]), "p_raw": float(row["p_raw"]),
                        "p_members": json.loads(row["p_members"]), "objective": float(row["objective"]),
                        "value": float(row["value"])})
    return out


def evaluate(rows: list[dict[str, Any]], kinds: list[str], fit_scenes: int, n_bins: int,
             min_fit: int) -> tuple[dict[str, Any], dict[str, Any], np.ndarray]:
    """Fit on the seen scenes with index < ``fit_scenes``, measure on the other seen scenes and on unseen.

    Returns (report, calibrators as dicts, fit mask (A,)).
    """
    from bayesgrasp.inference.calibration import IsotonicCalibrator, TemperatureCalibrator, expected_calibration_error

    st = np.array([r["set"] for r in rows])
    idx = np.array([r["scene_index"] for r in rows])
    strat = np.array([r["strategy"] for r in rows])
    p = np.array([r["p_raw"] for r in rows], dtype=np.float64)
    y = np.array([r["label"] for r in rows], dtype=np.int64)
    fit = (st == "seen") & (idx < fit_scenes)
    if int(fit.sum()) < min_fit:
        raise SystemExit(f"only {int(fit.sum())} attempts to fit on (--min-fit {min_fit})")
    maps: dict[str, Any] = {"raw": lambda q: q}
    stored: dict[str, Any] = {}
    for kind in kinds:
        cal = {"isotonic": IsotonicCalibrator, "temperature": TemperatureCalibrator}[kind]().fit(p[fit], y[fit])
        maps[kind], stored[kind] = cal, cal.to_dict()
    seeds = np.array([r["scene_seed"] for r in rows])
    parts = {"seen_held_out": (st == "seen") & ~fit, "unseen": st == "unseen", "fit": fit}
    report: dict[str, Any] = {
        "n_attempts": int(len(rows)), "n_fit": int(fit.sum()),
        "scenes": {name: int(len(np.unique(seeds[sel]))) for name, sel in parts.items()},
        "max_objective_error": float(np.max(np.abs(np.array([r["objective"] - r["value"] for r in rows])))),
    }
    for name, sel in parts.items():
        report[name] = {}
        for group in ("all", *STRATEGIES):
            g = sel if group == "all" else sel & (strat == group)
            if g.any():
                report[name][group] = {kind: expected_calibration_error(m(p[g]), y[g], n_bins).to_dict()
                                       for kind, m in maps.items()}
    return report, stored, fit


def _means(r: dict[str, Any]) -> tuple[float, float]:
    counts = np.array(r["counts"])
    mp = np.array([np.nan if v is None else v for v in r["mean_predicted"]])
    ob = np.array([np.nan if v is None else v for v in r["observed_rate"]])
    full = counts > 0
    return float(np.sum(mp[full] * counts[full]) / counts.sum()), float(np.sum(ob[full] * counts[full]) / counts.sum())


def markdown(report: dict[str, Any], header: list[str]) -> str:
    lines = header + ["", "| set | strategy | map | attempts | ECE (10 bins) | mean predicted | observed |",
                      "|---|---|---|---:|---:|---:|---:|"]
    for name in ("seen_held_out", "unseen"):
        for group, by_kind in report[name].items():
            for kind, r in by_kind.items():
                mp, ob = _means(r)
                lines.append(f"| {name} | {group} | {kind} | {r['n']} | {r['ece']:.4f} | {mp:.3f} | {ob:.3f} |")
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, default=Path("/root/runs/ch8/reduced"), help="Ch. 8 study folder")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--model", default=None, metavar="STEM", help="Scene6Model checkpoint (default: shipped)")
    parser.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated subset of {','.join(KINDS)}")
    parser.add_argument("--fit-scenes", type=int, default=400, help="seen scenes 0..N-1 to fit on (default 400)")
    parser.add_argument("--max-scenes", type=int, default=None, help="first scenes of each set only")
    parser.add_argument("--n-bins", type=int, default=10, help="reliability bins (default 10)")
    parser.add_argument("--min-fit", type=int, default=200, help="refuse to fit on fewer attempts (default 200)")
    parser.add_argument("--save-model", default=None, metavar="STEM", help="write the model with a calibrator")
    parser.add_argument("--save-kind", default="isotonic", choices=KINDS, help="its calibrator (default isotonic)")
    parser.add_argument("--reuse", action="store_true", help="read --out/attempts.csv instead of rebuilding scenes")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    kinds = parse_kinds(parser, args.kinds, KINDS)
    if args.save_model and args.save_kind not in kinds:
        parser.error(f"--save-kind {args.save_kind} is not among --kinds {args.kinds}")
    args.kinds = kinds
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    from bayesgrasp.inference.calibration import Reliability, calibrator_from_dict
    from bayesgrasp.models import DEFAULT_SCENE6_STEM, checkpoint, load_default_scene6_model
    from bayesgrasp.viz.calibration import reliability_comparison

    t0, c0 = time.perf_counter(), time.process_time()
    model = (load_default_scene6_model() if args.model is None else checkpoint.load(args.model)).eval()
    model.calibrator = None  # measure (and fit on) the raw estimate
    args.out.mkdir(parents=True, exist_ok=True)
    csv_path = args.out / "attempts.csv"
    rows = read_csv(csv_path) if args.reuse else predict(args.run, model, args.max_scenes, not args.no_progress)
    report, stored, fit = evaluate(rows, args.kinds, args.fit_scenes, args.n_bins, args.min_fit)
    if not args.reuse:
        with open(csv_path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["set", "scene_index", "scene_seed", "strategy", "label", "p_raw", "p_members", "objective",
                        "value", "split"])
            for r, f in zip(rows, fit):
                w.writerow([r["set"], r["scene_index"], r["scene_seed"], r["strategy"], r["label"], repr(r["p_raw"]),
                            json.dumps(r["p_members"]), repr(r["objective"]), repr(r["value"]),
                            "fit" if f else "measure"])
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
    results = {"command": command, "cpu": cpu_name(), "wall_s": time.perf_counter() - t0,
               "cpu_s": time.process_time() - c0, "model": str(args.model or DEFAULT_SCENE6_STEM),
               "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "calibrators": stored, **report}
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    sc = report["scenes"]
    header = ["# Calibration of the Ch. 8 planner's p(S = 1 | h, V)", "", f"`{command}`", "",
              f"fit: {report['n_fit']} attempts of {sc['fit']} seen scenes; measured on {sc['seen_held_out']} other "
              f"seen scenes and {sc['unseen']} unseen scenes; recomputed objective vs recorded value: max "
              f"|diff| {report['max_objective_error']:.2e}; CPU {cpu_name()}, {results['cpu_s']:.0f} CPU s"]
    (args.out / "results.md").write_text(markdown(report, header))

    def rel(r: dict[str, Any]) -> Reliability:
        return Reliability(r["ece"], np.array(r["edges"]), np.array(r["counts"]),
                           np.array([np.nan if v is None else v for v in r["mean_predicted"]]),
                           np.array([np.nan if v is None else v for v in r["observed_rate"]]), r["n"])

    shown = ["raw", args.save_kind if args.save_kind in args.kinds else args.kinds[0]]
    panels = [(name, kind) for name in ("seen_held_out", "unseen") for kind in shown]
    reliability_comparison([rel(report[name]["all"][kind]) for name, kind in panels],
                           [f"{name.replace('_', ' ')}, {kind}" for name, kind in panels],
                           path=args.out / "reliability.png")
    if args.save_model:
        model.calibrator = calibrator_from_dict(stored[args.save_kind])
        pt, js = checkpoint.save(model, args.save_model)
        print(f"saved {pt} and {js} (calibrator {args.save_kind})")
    print((args.out / "results.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
