"""``bayesgrasp train-grasp``: train the grasp ratio ensemble of a GraspModel on generated data.

Reads dataset-engine folders made with ``grasp4_packed``/``grasp6_packed`` (or
any point-cloud configuration of one DoF), encodes each scene once with the
occupancy network (default: the shipped one), trains the ensemble
(:func:`bayesgrasp.planning.training.train_grasp_model`) and writes
``<out>.pt``/``<out>.json`` (a :class:`~bayesgrasp.planning.posterior.GraspModel`
checkpoint with its sha256) and ``<out>.train.json`` (data, budget, seeds,
validation curves).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-grasp",
        help="train a grasp ratio ensemble (4- or 6-DoF) on generated grasps",
        description="Train the ratio ensemble r(S | h, o, P) on dataset-engine grasps and checkpoint the "
        "GraspModel. Example: bayesgrasp train-grasp --data runs/g4/train --val runs/g4/val "
        "--out runs/g4/model --steps 2000 --members 5 --seed 0",
    )
    p.add_argument("--data", type=Path, nargs="+", required=True, help="training dataset folder(s), one DoF")
    p.add_argument("--val", type=Path, nargs="+", default=None,
                   help="held-out folder(s), scene seeds disjoint from --data (best-state selection)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint stem: writes OUT.pt, OUT.json, OUT.train.json")
    p.add_argument("--steps", type=int, default=2000, help="optimiser steps per member (default 2000)")
    p.add_argument("--members", type=int, default=5, help="ensemble size (default 5, as the seed's Ch. 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights and batches (default 0)")
    p.add_argument("--weighting", choices=("prior", "none"), default="prior",
                   help="importance weights to the occupancy prior (default) or none")
    p.add_argument("--scenes-per-batch", type=int, default=16)
    p.add_argument("--grasps-per-scene", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128], help="MLP widths (default 128 128)")
    p.add_argument("--formulation", choices=("positive", "labelled", "classifier"), default="positive",
                   help="positive: weighted NRE on successes (default); labelled: weighted labelled NRE; "
                        "classifier: unweighted success classifier, every row counts (docs/BENCHMARKS.md 11.11)")
    p.add_argument("--max-scenes", type=int, default=None, help="use only the first N scenes of each folder")
    p.add_argument("--turns", type=int, choices=(1, 2, 4), default=4,
                   help="training copies of each scene turned by 360/turns degrees about the vertical (default 4)")
    p.add_argument("--eval-every", type=int, default=50, help="steps between validation losses (default 50)")
    p.add_argument("--occupancy", type=Path, default=None,
                   help="occupancy checkpoint stem (default: the shipped network)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from bayesgrasp.models import checkpoint
    from bayesgrasp.planning.training import (
        GraspTrainingConfig,
        prepare_scenes,
        train_grasp_model,
    )

    from bayesgrasp.cli._common import output_stem

    output_stem(args.out)
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    if args.occupancy is None:
        from bayesgrasp.models import load_default_occupancy

        occ = load_default_occupancy()
    else:
        occ = checkpoint.load(args.occupancy).eval()
    cfg = GraspTrainingConfig(n_members=args.members, steps=args.steps, scenes_per_batch=args.scenes_per_batch,
                              grasps_per_scene=args.grasps_per_scene, lr=args.lr, hidden=tuple(args.hidden),
                              eval_every=args.eval_every, seed=args.seed, formulation=args.formulation)
    t0, c0 = time.perf_counter(), time.process_time()
    sets = {}
    for name, folders in (("train", args.data), ("val", args.val)):
        if not folders:
            continue
        bar = tqdm(desc=f"encode {name}", unit="scene", disable=args.no_progress, file=sys.stderr, dynamic_ncols=True)

        def prog(done: int, total: int, bar=bar) -> None:
            bar.total = total
            bar.update(done - bar.n)

        # Validation scenes are never turned: they measure the untouched observation distribution.
        sets[name] = prepare_scenes(folders, occ, weighting=args.weighting, max_scenes=args.max_scenes,
                                    turns=args.turns if name == "train" else 1, progress=prog)
        bar.close()
        s = sets[name].summary()
        print(f"{name}: {s['scenes']} scenes (seeds {s['seed_range'][0]}..{s['seed_range'][1]}), {s['grasps']} grasps, "
              f"positive rate {s['positive_rate']:.4f} (under the prior: {s['prior_positive_rate']:.4f}), "
              f"weight ESS {s['ess']:.0f}")
    bar = tqdm(total=cfg.steps * cfg.n_members, unit="step", disable=args.no_progress, file=sys.stderr,
               dynamic_ncols=True)

    def progress(member: int, step: int, steps: int, loss: float) -> None:
        bar.set_postfix(member=member, loss=f"{loss:.4f}")
        bar.update(1)

    model, history = train_grasp_model(sets["train"], occ, cfg, val=sets.get("val"), progress=progress)
    bar.close()
    pt, _ = checkpoint.save(model, args.out)
    meta = checkpoint.read_metadata(args.out)
    history["turns"] = args.turns
    history.update({"command": "bayesgrasp " + " ".join(sys.argv[1:]) if sys.argv and "bayesgrasp" in sys.argv[0] else None,
                    "sha256": meta["sha256"], "wall_s": time.perf_counter() - t0,
                    "process_cpu_s": time.process_time() - c0})
    out_json = Path(str(args.out) + ".train.json")
    out_json.write_text(json.dumps(history, indent=2))
    print(f"trained {cfg.n_members} x {cfg.steps} steps in {history['wall_s']:.1f} s wall, "
          f"{history['process_cpu_s']:.1f} s CPU ({args.threads} thread(s))")
    for m in history["members"]:
        print(f"  member {m['member']}: best validation loss {m['best_val']}")
    print(f"checkpoint {pt} sha256 {meta['sha256']}; history {out_json}")
    return 0
