"""``bayesgrasp snre``: sequential rounds of simulation and retraining (the seed's SNRE).

Starts from round-0 data and a model trained on it (``bayesgrasp generate``
with ``grasp4_packed``/``grasp6_packed``, then ``bayesgrasp train-grasp``);
each round generates scenes from ``0.5 p_0 + 0.5 posterior(previous model)``,
retrains on the pooled rounds and records the positive rate of each
component.  Resumable: a round whose data and model exist is skipped, a
half-generated round resumes shard by shard.  Writes ``OUT/snre.json`` and
``OUT/snre.md`` (the seed's Table II beside this run's rates).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

#: The seed's Table II (Ch. 10): positive rate of sampling from each distribution.
SEED_TABLE_II: dict[str, float] = {"uniform": 0.0005, "p_0": 0.0096, "p_1": 0.14, "p_2": 0.1962}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "snre",
        help="sequential rounds: simulate from the posterior, retrain, record positive rates",
        description="Sequential neural ratio estimation rounds. Example: bayesgrasp snre --config grasp6_packed "
        "--data runs/g6/train --val runs/g6/val --model runs/g6/model --rounds 2 --scenes 64 "
        "--grasps-per-scene 200 --seed-offset 60000 --out runs/snre6",
    )
    p.add_argument("--config", required=True, help="round-0 generation configuration (e.g. grasp6_packed)")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="round-0 training data folder(s)")
    p.add_argument("--val", type=Path, nargs="+", default=None, help="held-out folder(s) for best-state selection")
    p.add_argument("--model", type=Path, required=True, help="round-0 GraspModel checkpoint stem")
    p.add_argument("--rounds", type=int, default=2, help="rounds after round 0 (default 2)")
    p.add_argument("--scenes", type=int, required=True, help="new scenes per round")
    p.add_argument("--grasps-per-scene", type=int, required=True)
    p.add_argument("--seed-offset", type=int, required=True,
                   help="first scene seed of round 1; round t uses seed-offset + (t - 1) * scenes")
    p.add_argument("--out", type=Path, required=True, help="folder: OUT/round<t>/data, OUT/round<t>/model")
    p.add_argument("--steps", type=int, default=1000, help="training steps per member per round (default 1000)")
    p.add_argument("--members", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="training seed (round t trains with seed + t)")
    p.add_argument("--workers", type=int, default=1, help="generation worker processes (default 1)")
    p.add_argument("--n-candidates", type=int, default=8192, help="SIR pool of the posterior proposal")
    p.add_argument("--turns", type=int, choices=(1, 2, 4), default=4, help="turned training copies (train-grasp's)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _table(rows: list[dict], uniform: float | None) -> str:
    lines = ["| sampling from | this run: positive rate | grasps | the seed (Table II) |", "|---|---|---|---|"]
    if uniform is not None:
        lines.append(f"| uniform prior | {100 * uniform:.2f} % | (docs/BENCHMARKS.md, section 3) | 0.05 % |")
    for r in rows:
        seed = SEED_TABLE_II.get(r["name"])
        lines.append(f"| {r['name']} | {100 * r['rate']:.2f} % | {r['grasps']} | "
                     + (f"{100 * seed:.2f} %" if seed is not None else "-") + " |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from bayesgrasp.data.generation import load_config
    from bayesgrasp.data.parallel import run_generation
    from bayesgrasp.models import checkpoint
    from bayesgrasp.planning.proposals import PROPOSAL_BUILDERS, build_proposal
    from bayesgrasp.planning.sequential import component_rates, round_config
    from bayesgrasp.planning.training import (
        GraspTrainingConfig,
        prepare_scenes,
        train_grasp_model,
    )

    from bayesgrasp.cli._common import output_dir

    output_dir(args.out)
    if args.rounds < 1:
        raise ValueError(f"--rounds must be >= 1, got {args.rounds}")
    torch.set_num_threads(args.threads)
    base = load_config(args.config, builders=PROPOSAL_BUILDERS)
    dof = int(base["dof"])
    model_stem = args.model
    if not Path(str(model_stem) + ".pt").is_file():
        raise FileNotFoundError(f"no round-0 model {model_stem}.pt")
    args.out.mkdir(parents=True, exist_ok=True)
    folders = list(args.data)
    rows: list[dict] = []
    p0 = {"grasps": 0, "positives": 0}
    for t in range(1, args.rounds + 1):
        rdir = args.out / f"round{t}"
        data_dir, stem = rdir / "data", rdir / "model"
        cfg = round_config(base, model_stem, dof, n_candidates=args.n_candidates)
        bar = tqdm(total=args.scenes, unit="scene", disable=args.no_progress, file=sys.stderr,
                   desc=f"round {t}: generate", dynamic_ncols=True)
        t0 = time.perf_counter()
        summary = run_generation(cfg, data_dir, n_scenes=args.scenes, grasps_per_scene=args.grasps_per_scene,
                                 workers=args.workers, seed_offset=args.seed_offset + (t - 1) * args.scenes,
                                 progress=lambda r, bar=bar: bar.update(r.counts["scenes"]),
                                 proposal=build_proposal(cfg["proposal"]))
        bar.close()
        gen_s = time.perf_counter() - t0
        rates = component_rates(data_dir)
        post = rates.get("posterior", {"grasps": 0, "positives": 0, "rate": float("nan")})
        prior = rates.get("occupancy_prior", {"grasps": 0, "positives": 0})
        p0["grasps"] += prior["grasps"]
        p0["positives"] += prior["positives"]
        print(f"round {t}: {summary.grasps} grasps on {summary.scenes} scenes in {gen_s:.0f} s; positive rate "
              f"p_{t} {100 * post['rate']:.2f} %, p_0 {100 * prior['positives'] / max(prior['grasps'], 1):.2f} %")
        # The seed's notation: p_0 = prior, p_t = posterior of the model trained after round t - 1.
        rows.append({"round": t, "name": f"p_{t}",
                     "proposal_model": str(model_stem), **post, "generation_s": gen_s})
        folders.append(data_dir)
        if not Path(str(stem) + ".pt").is_file():
            occ = checkpoint.load(model_stem).occupancy
            train = prepare_scenes(folders, occ, turns=args.turns)
            val = prepare_scenes(args.val, occ) if args.val else None
            cfg_t = GraspTrainingConfig(n_members=args.members, steps=args.steps, seed=args.seed + t)
            bar = tqdm(total=cfg_t.steps * cfg_t.n_members, unit="step", disable=args.no_progress, file=sys.stderr,
                       desc=f"round {t}: train", dynamic_ncols=True)
            model, history = train_grasp_model(train, occ, cfg_t, val=val, progress=lambda *a, bar=bar: bar.update(1))
            bar.close()
            checkpoint.save(model, stem)
            history["sha256"] = checkpoint.read_metadata(stem)["sha256"]
            Path(str(stem) + ".train.json").write_text(json.dumps(history, indent=2))
        model_stem = stem
    p0_rate = p0["positives"] / p0["grasps"] if p0["grasps"] else float("nan")
    table_rows = [{"name": "p_0", "grasps": p0["grasps"], "rate": p0_rate}] + rows
    result = {"config": args.config, "dof": dof, "rounds": rows, "p_0": {**p0, "rate": p0_rate},
              "seed_table_ii": SEED_TABLE_II, "final_model": str(model_stem),
              "command": " ".join(sys.argv)}
    (args.out / "snre.json").write_text(json.dumps(result, indent=2))
    md = _table(table_rows, None)
    (args.out / "snre.md").write_text(md + "\n")
    print(md)
    return 0
