"""Behaviour-equivalence check for refactors: the same fixed-seed outputs from two source trees.

Not a test and not a timing: a refactor that claims to keep behaviour identical runs this on
the tree before the change (``--src`` of a git worktree of the old commit) and on the tree
after it, then ``--compare`` the two output folders. Recorded per tree:

- ``bench_<planner>/grasps.csv``: ``bayesgrasp benchmark`` (packed scenes, the side view, dex
  noise, benchmark seed 0, ``--rounds`` rounds) for the planners vgn, antipodal, occupancy6,
  map4 and map6 with the shipped weights;
- ``gen<dof>/``: ``bayesgrasp generate`` of two scenes whose proposal mixes the occupancy prior
  with the posterior of the shipped model (the sequential-round proposal), 4- and 6-DoF;
- ``plan.json``: ``plan()`` on held-out observations with the shipped 4- and 6-DoF models (best
  grasp pose, probabilities and start ranking).

Timing columns (``planning_time_s``, per-shard ``timings``) are left out of the comparison;
everything else must agree to ``--atol`` (default 1e-9: identical up to float formatting).

Usage:
    python benchmarks/golden_outputs.py --src /work/base/src --out ~/runs/golden/before
    python benchmarks/golden_outputs.py --src src --out ~/runs/golden/after
    python benchmarks/golden_outputs.py --compare ~/runs/golden/before ~/runs/golden/after
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

PLANNERS = ("vgn", "antipodal", "occupancy6", "map4", "map6")
TIMING_KEYS = {"planning_time_s", "timings", "timing", "created", "elapsed_s", "wall_s"}


def _env(src: Path) -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(src.resolve()), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def _run(cmd: list[str], src: Path) -> None:
    subprocess.run(cmd, check=True, env=_env(src), stdout=subprocess.DEVNULL)


def record(src: Path, out: Path, rounds: int, only: set[str] | None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    exe = [sys.executable, "-m", "bayesgrasp.cli"]
    for planner in PLANNERS:
        if only and planner not in only:
            continue
        _run(exe + ["benchmark", "--planner", planner, "--rounds", str(rounds), "--seeds", "0", "--noise", "dex",
                    "--out", str(out / f"bench_{planner}"), "--fresh", "--no-progress"], src)
    for dof in (4, 6):
        if only and f"gen{dof}" not in only:
            continue
        _run(exe + ["generate", "--config", f"grasp{dof}_vgn_packed", "--posterior-of", "default",
                    "--prior-weight", "0.3", "--scenes", "2", "--grasps-per-scene", "16", "--shard-size", "2",
                    "--seed-offset", "777000", "--out", str(out / f"gen{dof}"), "--no-progress"], src)
    if not only or "plan" in only:
        subprocess.run([sys.executable, __file__, "--plan-worker", str(out / "plan.json")], check=True, env=_env(src))


def plan_worker(path: Path) -> None:
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_plan_speed import make_observations

    from bayesgrasp.benchmark.map_planner import planning_observation
    from bayesgrasp.models import load_default_grasp_model
    from bayesgrasp.planning import plan

    observations = make_observations(4, 900)
    res: dict[str, Any] = {}
    for dof in (4, 6):
        model = load_default_grasp_model(dof)
        rows = []
        for i, obs in enumerate(observations):
            r = plan(planning_observation(obs), model, generator=i)
            rows.append({"h": r.best.h.tolist(), "start_index": r.map_result.start_index.tolist(),
                         "p": float(r.best.success_probability), "log_posterior": float(r.best.log_posterior),
                         "grasps": [g.h.tolist() for g in r.grasps]})
        res[str(dof)] = rows
    path.write_text(json.dumps(res, indent=1))


def _num(x: str) -> float | str:
    try:
        return float(x)
    except ValueError:
        return x


def _cmp_values(a: Any, b: Any, atol: float, where: str, errs: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in TIMING_KEYS:
                continue
            if k not in a or k not in b:
                errs.append(f"{where}.{k}: only in {'after' if k not in a else 'before'}")
                continue
            _cmp_values(a[k], b[k], atol, f"{where}.{k}", errs)
    elif isinstance(a, list) and isinstance(b, list) and any(isinstance(x, dict) for x in a + b):
        if len(a) != len(b):
            errs.append(f"{where}: {len(a)} vs {len(b)} rows")
        for i, (ra, rb) in enumerate(zip(a, b)):  # rows (CSV lines, plans): field by field, to atol
            _cmp_values(ra, rb, atol, f"{where}[{i}]", errs)
    elif isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        a_arr, b_arr = np.asarray(a), np.asarray(b)
        if a_arr.shape != b_arr.shape:
            errs.append(f"{where}: shape {a_arr.shape} vs {b_arr.shape}")
        elif a_arr.dtype.kind in "fc" or b_arr.dtype.kind in "fc":
            if not np.allclose(a_arr, b_arr, atol=atol, rtol=0, equal_nan=True):
                errs.append(f"{where}: max diff {np.nanmax(np.abs(a_arr - b_arr)):.3g}")
        elif not np.array_equal(a_arr, b_arr):
            errs.append(f"{where}: differs")
    elif isinstance(a, float) or isinstance(b, float):
        if not (abs(float(a) - float(b)) <= atol or (np.isnan(a) and np.isnan(b))):
            errs.append(f"{where}: {a} vs {b}")
    elif a != b:
        errs.append(f"{where}: {a!r} vs {b!r}")


def _csv_rows(path: Path) -> list[dict[str, Any]]:
    with path.open() as fh:
        return [{k: _num(v) for k, v in row.items() if k not in TIMING_KEYS} for row in csv.DictReader(fh)]


def _h5_tree(folder: Path) -> dict[str, Any]:
    import h5py

    tree: dict[str, Any] = {}
    for shard in sorted(folder.glob("*.h5")):
        with h5py.File(shard, "r") as f:
            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset) and name.split("/")[-1] not in TIMING_KEYS:
                    tree[f"{shard.name}/{name}"] = obj[()]
            f.visititems(visit)
    return tree


def compare(a: Path, b: Path, atol: float) -> int:
    errs: list[str] = []
    n = 0
    for sub in sorted(p.name for p in a.iterdir()):
        if sub.startswith("bench_"):
            for log in ("rounds.csv", "grasps.csv"):  # a run without a single attempt writes no grasps.csv
                fa, fb = a / sub / log, b / sub / log
                if fa.exists() != fb.exists():
                    errs.append(f"{sub}/{log}: only in {'before' if fa.exists() else 'after'}")
                elif fa.exists():
                    _cmp_values(_csv_rows(fa), _csv_rows(fb), atol, f"{sub}/{log}", errs)
        elif sub.startswith("gen"):
            _cmp_values(_h5_tree(a / sub), _h5_tree(b / sub), atol, sub, errs)
        elif sub == "plan.json":
            _cmp_values(json.loads((a / sub).read_text()), json.loads((b / sub).read_text()), atol, "plan", errs)
        else:
            continue
        n += 1
    for e in errs[:50]:
        print("DIFF", e)
    print(f"{n} outputs compared, {len(errs)} differences (atol {atol:g})")
    return 1 if errs else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, help="src folder of the tree to record")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", help="comma-separated subset: vgn,antipodal,occupancy6,map4,map6,gen4,gen6,plan")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    ap.add_argument("--atol", type=float, default=1e-9)
    ap.add_argument("--plan-worker", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.plan_worker:
        plan_worker(args.plan_worker)
    elif args.compare:
        sys.exit(compare(*args.compare, args.atol))
    else:
        if args.src is None or args.out is None or not (args.src / "bayesgrasp").is_dir():
            ap.error("--src (a tree's src folder holding bayesgrasp/) and --out are required")
        record(args.src, args.out, args.rounds, set(args.only.split(",")) if args.only else None)


if __name__ == "__main__":
    main()
