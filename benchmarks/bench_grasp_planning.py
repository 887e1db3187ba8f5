"""Held-out evaluation of grasp planning: first-grasp success on simulated packed scenes: not a test.

For each of ``--scenes`` packed scenes (5 objects of the held-out
``random_urdfs_test`` set, evaluation object-count law) and each method, plan on
one side view with dex depth noise (the clutter benchmark's packed side
setting, ``bayesgrasp.benchmark.rounds.RoundConfig(noise="dex")``), execute
ONLY the first (top-ranked) grasp with the lift test in a fresh copy of the
scene (a new World rebuilt from the scene record, so no method sees another's
physics history) and record success.

Methods per DoF d in ``--dofs``:
  uniform{d}    uniform prior sample (``UniformPriorPlanner``)
  occupancy{d}  occupancy prior sample p_0(h | o = 1, P) (``OccupancyPriorPlanner``
                with the grasp model's occupancy network, box and fingertip offset)
  mle{d}        argmax r(S = 1 | h, obs) (``plan(..., objective="ratio")``)
  map{d}        MAP of p(h | S = 1, o = 1, P) (``plan(...)``)

Held-out scenes: scene i has seed ``bayesgrasp.benchmark.rounds.scene_seed(900, i)``
(``--bench-seed``): the evaluation SeedSequence domain with benchmark seed 900,
disjoint from training scenes (small consecutive seeds in their own domain)
and from the clutter benchmark's seeds 0-4. Planner seeds and the depth noise
derive from the scene seed, so every method sees the same observation and a
rerun gives the same rows.

Per scene and method the CSV row holds: scene seed, success, failure reason,
planning time (wall and CPU), the model's p(S = 1 | h, obs) estimate of the
executed grasp (for the prior samples too: the grasp model evaluated at that
grasp), the grasp pose. The run is resumable: rows are appended to
``OUT/rows.csv`` after each scene and scenes already there are skipped (the
settings are pinned in ``OUT/config.json``; a run with other settings is
refused). ``OUT/results.json`` and ``OUT/results.md`` hold per method the
success rate with a 95 % Wilson interval, the median / p95 planning time, the
budget (scenes, total CPU seconds), the CPU and the exact command.

Usage:
    python benchmarks/bench_grasp_planning.py --out runs/heldout [--scenes 200] [--dofs 4,6]
        [--model4 STEM] [--model6 STEM] [--n-prior 1000 --k 10 --steps 50] [--methods map,mle]
Smoke test (untrained model saved with bayesgrasp.nre.checkpoint.save):
    python benchmarks/bench_grasp_planning.py --out /tmp/smoke --scenes 3 --dofs 6 --model6 /tmp/tiny6
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import shlex
import statistics
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import cpu_name  # benchmarks/ is on sys.path when run as a script

#: Methods evaluated per DoF, in table order.
METHODS: tuple[str, ...] = ("uniform", "occupancy", "mle", "map")
#: Benchmark setting: packed, GIGA's single side view, dex noise, 5 objects, held-out objects.
SETTING = {"scene": "packed", "views": "side", "noise": "dex", "n_objects": 5, "object_set": "random_urdfs_test"}
SEED_RULE = "scene i: bayesgrasp.benchmark.rounds.scene_seed(seed={bench_seed}, round_id=i)"
_STREAM_NOISE, _STREAM_PLANNER, _STREAM_POSTERIOR = 1, 2, 3


@dataclass
class Row:
    """One (scene, method) outcome."""

    scene_index: int
    scene_seed: int
    dof: int
    method: str
    planner_seed: int
    n_objects: int
    success: int
    reason: str
    planning_time_s: float
    planning_cpu_s: float
    cpu_s: float
    p_success: float
    score: float
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float


def derive(*keys: int) -> int:
    """A 63-bit seed from integer keys (SeedSequence; the same rule as the benchmark's rounds)."""
    state = np.random.SeedSequence([int(k) for k in keys]).generate_state(1, dtype=np.uint64)[0]
    return int(state) & ((1 << 63) - 1)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % (default ``z``) Wilson score interval of a binomial proportion; (nan, nan) for n = 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}, {n}")
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 (k = n) the bound is exactly 0 (1); the formula leaves rounding residue there.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


# ---------------------------------------------------------------------------- io
def read_rows(path: Path) -> list[Row]:
    if not path.exists():
        return []
    types = {f.name: f.type for f in fields(Row)}
    rows = []
    with path.open(newline="") as fh:
        for rec in csv.DictReader(fh):
            conv: dict[str, Any] = {}
            for k, t in types.items():
                v = rec[k]
                conv[k] = int(v) if t in ("int", int) else float(v) if t in ("float", float) else v
            rows.append(Row(**conv))
    return rows


def append_rows(path: Path, rows: list[Row]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[f.name for f in fields(Row)])
        if new:
            w.writeheader()
        for r in rows:
            w.writerow(asdict(r))
        fh.flush()


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---------------------------------------------------------------------- methods
def model_stem(dof: int, stem: str | None) -> Path:
    """The checkpoint stem that ``--model{dof}`` names (a trailing .pt / .json dropped), or the shipped one."""
    from bayesgrasp.models import default_grasp_stem

    if stem is None:
        return default_grasp_stem(dof)
    path = Path(stem)
    return path.with_suffix("") if path.suffix in (".pt", ".json") else path


def grasp_h(grasp: Any, dof: int) -> torch.Tensor:
    """``(1, 5 | 7)`` h of a benchmark Grasp (world = workspace frame): (x, cos a, sin a) or (x, quat_xyzw)."""
    from bayesgrasp.geometry.rotations import angle_to_s1, quat_xyzw_to_top_down_angle

    x = torch.as_tensor(grasp.position, dtype=torch.float64)
    q = torch.as_tensor(grasp.quat_xyzw, dtype=torch.float64)
    if dof == 6:
        return torch.cat([x, q])[None]
    return torch.cat([x, angle_to_s1(quat_xyzw_to_top_down_angle(q, max_tilt=1e-3))])[None]


def make_planners(dof: int, model: Any, planner_seed: dict[str, int], plan_options: dict[str, Any]) -> dict[str, Any]:
    from bayesgrasp.benchmark.map_planner import MAPPlanner
    from bayesgrasp.benchmark.prior_planner import (
        OccupancyPriorPlanner,
        UniformPriorPlanner,
    )

    box = {"low": model.prior_low, "high": model.prior_high, "fingertip_offset": model.fingertip_offset}
    return {
        f"uniform{dof}": UniformPriorPlanner(planner_seed[f"uniform{dof}"], dof=dof, **box),
        f"occupancy{dof}": OccupancyPriorPlanner(planner_seed[f"occupancy{dof}"], network=model.occupancy, dof=dof,
                                                 n_points=model.n_points, **box),
        f"mle{dof}": MAPPlanner(model, seed=planner_seed[f"mle{dof}"], objective="ratio", **plan_options),
        f"map{dof}": MAPPlanner(model, seed=planner_seed[f"map{dof}"], **plan_options),
    }


def execute_first(record: Any, grasp: Any) -> tuple[bool, str]:
    """Lift-test ``grasp`` in a fresh world rebuilt from ``record`` (contact on the approach allowed)."""
    from bayesgrasp.sim import World
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test

    with World() as world:
        record.build(world)
        gripper = Gripper(world, PandaHand())
        result = lift_test(world, gripper, grasp.T_world_grasp, abort_on_contact=False, restore=False)
        success = bool(result.label) and result.object_id in world.bodies
    reason = result.reason if success or result.reason != "success" else "object_not_held"
    return success, reason


def evaluate_scene(index: int, sseed: int, objects: Any, models: dict[int, Any], todo: set[str],
                   plan_options: dict[str, Any], n_success_samples: int | None) -> list[Row]:
    """Rows of the methods ``todo`` on held-out scene ``index`` (seed ``sseed``)."""
    from bayesgrasp.benchmark.planner import run_planner
    from bayesgrasp.benchmark.rounds import RoundConfig, observe
    from bayesgrasp.planning.posterior import GraspPosterior
    from bayesgrasp.sim import World, generate_scene

    config = RoundConfig(scene=SETTING["scene"], n_objects=SETTING["n_objects"], object_set=SETTING["object_set"],
                         views=SETTING["views"], noise=SETTING["noise"])
    with World() as world:
        record = generate_scene(config.scene, sseed, objects, mode="eval", n_objects=config.n_objects, world=world)
        n_objects = len(world.bodies)
        # The same noise stream as attempt 0 of a benchmark round on this scene.
        obs = observe(world, config, derive(sseed, _STREAM_NOISE, 0))
    empty = obs.is_empty(config.min_points)
    rows = []
    for dof, model in models.items():
        names = [f"{m}{dof}" for m in METHODS]
        if not todo & set(names):
            continue
        seeds = {name: derive(sseed, _STREAM_PLANNER, dof, i) for i, name in enumerate(names)}
        planners = make_planners(dof, model, seeds, plan_options)
        posterior = rate = None
        for name in names:
            if name not in todo:
                continue
            c0 = time.process_time()
            nan_pose = {"x": math.nan, "y": math.nan, "z": math.nan, "qx": math.nan, "qy": math.nan, "qz": math.nan, "qw": math.nan}
            base = {"scene_index": index, "scene_seed": sseed, "dof": dof, "method": name, "planner_seed": seeds[name],
                        "n_objects": n_objects}
            if empty:
                rows.append(Row(**base, success=0, reason="empty_observation", planning_time_s=0.0, planning_cpu_s=0.0,
                                cpu_s=time.process_time() - c0, p_success=math.nan, score=math.nan, **nan_pose))
                continue
            planner = planners[name]
            out = run_planner(planner, obs)
            planning_cpu = time.process_time() - c0
            g = out.best
            if g is None:
                rows.append(Row(**base, success=0, reason="no_grasp", planning_time_s=out.planning_time_s,
                                planning_cpu_s=planning_cpu, cpu_s=time.process_time() - c0, p_success=math.nan,
                                score=math.nan, **nan_pose))
                continue
            if name.startswith(("map", "mle")):
                p_success = planner.last_plan.grasps[0].success_probability
            else:
                # The grasp model's estimate at a prior sample: shows how well it ranks what it did not pick.
                if posterior is None:
                    from bayesgrasp.benchmark.map_planner import planning_observation

                    posterior = GraspPosterior.from_model(model, planning_observation(obs),
                                                          rng=derive(sseed, _STREAM_POSTERIOR, dof))
                    rate = posterior.estimate_success_rate(n_success_samples or 2000,
                                                           generator=derive(sseed, _STREAM_POSTERIOR, dof, 1))
                with torch.no_grad():
                    h = grasp_h(g, dof).to(next(model.parameters()).dtype)
                    p_success = float(posterior.success_probability(h, rate.success_rate)[0]) \
                        if math.isfinite(rate.success_rate) else math.nan
            success, reason = execute_first(record, g)
            rows.append(Row(**base, success=int(success), reason=reason, planning_time_s=out.planning_time_s,
                            planning_cpu_s=planning_cpu, cpu_s=time.process_time() - c0, p_success=p_success,
                            score=g.score, x=float(g.position[0]), y=float(g.position[1]), z=float(g.position[2]),
                            qx=float(g.quat_xyzw[0]), qy=float(g.quat_xyzw[1]), qz=float(g.quat_xyzw[2]),
                            qw=float(g.quat_xyzw[3])))
    return rows


# ---------------------------------------------------------------------- summary
def summarize(rows: list[Row], methods: list[str]) -> list[dict[str, Any]]:
    out = []
    for name in methods:
        mine = [r for r in rows if r.method == name]
        n, k = len(mine), sum(r.success for r in mine)
        lo, hi = wilson_interval(k, n)
        times = [r.planning_time_s for r in mine if r.reason not in ("empty_observation",)]
        preds = [r.p_success for r in mine if math.isfinite(r.p_success)]
        reasons: dict[str, int] = {}
        for r in mine:
            if not r.success:
                reasons[r.reason] = reasons.get(r.reason, 0) + 1
        out.append({
            "method": name, "n": n, "successes": k, "success_rate": k / n if n else math.nan,
            "wilson95": [lo, hi], "planning_time_median_s": statistics.median(times) if times else math.nan,
            "planning_time_p95_s": percentile(times, 95), "mean_p_success": float(np.mean(preds)) if preds else math.nan,
            "cpu_s": sum(r.cpu_s for r in mine), "failures": dict(sorted(reasons.items())),
        })
    return out


def markdown(summary: list[dict[str, Any]], header: list[str]) -> str:
    lines = header + [
        "",
        "| method | scenes | success | rate | 95% Wilson | plan median (s) | plan p95 (s) | mean predicted p(S=1) | failures |",
        "|---|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    for s in summary:
        lo, hi = s["wilson95"]
        fail = ", ".join(f"{k} {v}" for k, v in s["failures"].items()) or "-"
        lines.append(f"| {s['method']} | {s['n']} | {s['successes']} | {s['success_rate']:.3f} | [{lo:.3f}, {hi:.3f}] | "
                     f"{s['planning_time_median_s']:.3f} | {s['planning_time_p95_s']:.3f} | {s['mean_p_success']:.3f} | {fail} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="output folder (rows.csv, config.json, results.*)")
    parser.add_argument("--scenes", type=int, default=200, help="held-out scenes (default 200)")
    parser.add_argument("--dofs", default="4,6", help="comma-separated DoFs: 4, 6 or 4,6 (default)")
    parser.add_argument("--model4", default=None, metavar="STEM", help="4-DoF GraspModel checkpoint (default shipped)")
    parser.add_argument("--model6", default=None, metavar="STEM", help="6-DoF GraspModel checkpoint (default shipped)")
    parser.add_argument("--bench-seed", type=int, default=900,
                        help="benchmark seed of the held-out scene list (default 900; the clutter benchmark uses 0-4)")
    parser.add_argument("--n-prior", type=int, default=1000, help="MAP/MLE prior samples (default 1000, as plan())")
    parser.add_argument("--k", type=int, default=10, help="MAP/MLE optimised starts (default 10)")
    parser.add_argument("--steps", type=int, default=50, help="MAP/MLE optimiser steps (default 50)")
    parser.add_argument("--n-success-samples", type=int, default=None,
                        help="fresh prior samples for p(S = 1 | obs) (default: reuse the --n-prior draws)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help=f"comma-separated subset of {','.join(METHODS)} (default all)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    try:
        args.dofs = sorted({int(v) for v in args.dofs.split(",")})
    except ValueError:
        parser.error(f"--dofs must be 4, 6 or 4,6, got {args.dofs!r}")
    if not args.dofs or not set(args.dofs) <= {4, 6}:
        parser.error(f"--dofs must be 4, 6 or 4,6, got {args.dofs!r}")
    if args.scenes < 1:
        parser.error(f"--scenes must be >= 1, got {args.scenes}")
    if args.bench_seed < 0:
        parser.error(f"--bench-seed must be >= 0, got {args.bench_seed}")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    from tqdm import tqdm

    from bayesgrasp.benchmark.rounds import scene_seed
    from bayesgrasp.cli.benchmark import load_grasp_model
    from bayesgrasp.sim import get_object_set

    torch.set_num_threads(args.threads)
    command = "python benchmarks/bench_grasp_planning.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    models, model_info = {}, {}
    for dof in args.dofs:
        stem = getattr(args, f"model{dof}")
        models[dof] = load_grasp_model(dof, stem, option=f"--model{dof}")
        base = model_stem(dof, stem)
        model_info[str(dof)] = {"stem": str(base), "sha256": sha256(base.with_name(base.name + ".pt"))}
    plan_options = {"n_prior": args.n_prior, "k": args.k, "steps": args.steps,
                    "n_success_samples": args.n_success_samples}
    config = {"setting": SETTING, "bench_seed": args.bench_seed,
              "seed_rule": SEED_RULE.format(bench_seed=args.bench_seed), "plan_options": plan_options,
              "models": model_info}

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cfg_path, rows_path = out / "config.json", out / "rows.csv"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        for key in ("setting", "bench_seed", "plan_options"):
            if old.get(key) != config[key]:
                raise SystemExit(f"{cfg_path}: {key} was {old.get(key)!r}, now {config[key]!r}: use another --out")
        for dof, info in model_info.items():
            if dof in old.get("models", {}) and old["models"][dof]["sha256"] != info["sha256"]:
                raise SystemExit(f"{cfg_path}: the {dof}-DoF model differs from the one of the earlier rows "
                                 f"({old['models'][dof]['stem']}): use another --out")
        config["models"] = {**old.get("models", {}), **model_info}
    cfg_path.write_text(json.dumps(config, indent=2) + "\n")

    chosen = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not chosen or not set(chosen) <= set(METHODS):
        raise SystemExit(f"--methods must be a subset of {','.join(METHODS)}, got {args.methods!r}")
    methods = [f"{m}{d}" for d in args.dofs for m in METHODS if m in chosen]
    done: dict[int, set[str]] = {}
    for r in read_rows(rows_path):
        done.setdefault(r.scene_index, set()).add(r.method)
    objects = get_object_set(SETTING["object_set"])
    wall0, cpu0 = time.perf_counter(), time.process_time()
    bar = tqdm(range(args.scenes), unit="scene", disable=args.no_progress, file=sys.stderr, dynamic_ncols=True,
               desc="held-out scenes")
    new_rows: list[Row] = []
    for i in bar:
        todo = set(methods) - done.get(i, set())
        if not todo:
            continue
        rows = evaluate_scene(i, scene_seed(args.bench_seed, i), objects, models, todo, plan_options,
                              args.n_success_samples)
        append_rows(rows_path, rows)
        new_rows.extend(rows)
        bar.set_postfix_str(" ".join(f"{m}={np.mean([r.success for r in new_rows if r.method == m]):.2f}"
                                     for m in methods if any(r.method == m for r in new_rows)))
    bar.close()

    all_rows = [r for r in read_rows(rows_path) if r.scene_index < args.scenes and r.method in methods]
    summary = summarize(all_rows, methods)
    scenes = sorted({r.scene_index for r in all_rows})
    budget = {"scenes": len(scenes), "cpu_s_total": sum(r.cpu_s for r in all_rows),
              "this_run_wall_s": time.perf_counter() - wall0, "this_run_cpu_s": time.process_time() - cpu0,
              "threads": args.threads}
    result = {"command": command, "cpu": cpu_name(), "torch": torch.__version__, **config, "budget": budget,
              "summary": summary}
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    header = [
        (f"# Held-out first-grasp success ({SETTING['scene']}, {SETTING['views']} view, {SETTING['noise']} noise, "
         f"{SETTING['n_objects']} objects of {SETTING['object_set']})"),
        "",
        f"- command: `{command}`",
        f"- scenes: {len(scenes)} ({config['seed_rule']}, i = 0..{args.scenes - 1}); only the first grasp is executed",
        "- models: " + "; ".join(f"{d}-DoF {v['stem']} (sha256 {v['sha256'][:12]})" for d, v in config["models"].items()
                                  if int(d) in args.dofs),
        f"- plan options: {plan_options}",
        (f"- budget: {budget['cpu_s_total']:.1f} CPU s in all rows (planning + execution), this run "
         f"{budget['this_run_wall_s']:.1f} s wall, {budget['this_run_cpu_s']:.1f} CPU s; {args.threads} torch thread(s)"),
        f"- CPU: {cpu_name()}; torch {torch.__version__}",
    ]
    text = markdown(summary, header)
    (out / "results.md").write_text(text)
    print(text, end="")
    return result


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as err:  # bad model / arguments: a message, not a traceback
        raise SystemExit(f"error: {err}") from None
