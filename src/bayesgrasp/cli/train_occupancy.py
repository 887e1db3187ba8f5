"""``bayesgrasp train-occupancy``: train the occupancy network on generated scenes.

Reads dataset-engine folders (``bayesgrasp generate --config occupancy``),
trains :class:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork`, writes
``<out>.pt``/``<out>.json`` (a checkpoint with its sha256) and
``<out>.train.json`` (budget, seeds, validation scores), and prints the IoU
at 0.5 on the held-out scenes next to the trivial baselines.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-occupancy",
        help="train the convolutional occupancy network on generated scenes",
        description="Train the occupancy network on dataset-engine scenes and checkpoint it. Example: "
        "bayesgrasp train-occupancy --data runs/occ/train --val runs/occ/heldout --out runs/occ/net "
        "--steps 1000 --seed 0",
    )
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="training dataset folder(s) (generated with point_cloud and occupancy set)")
    p.add_argument("--val", type=Path, nargs="+", default=None,
                   help="held-out folder(s), scene seeds disjoint from --data (monitoring and final score)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint stem: writes OUT.pt, OUT.json, OUT.train.json")
    p.add_argument("--steps", type=int, required=True, help="Adam steps")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and minibatches (default 0)")
    p.add_argument("--batch-size", type=int, default=8, help="scenes per step (default 8)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p.add_argument("--eval-every", type=int, default=100, help="validate every N steps (default 100)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1; the weights are bitwise repeatable at 1 thread)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from bayesgrasp.cli._common import output_stem
    from bayesgrasp.planning.occupancy_training import EngineOccupancyData, train_occupancy_on_engine

    output_stem(args.out)
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    torch.set_num_threads(args.threads)
    train = EngineOccupancyData(args.data)
    val = EngineOccupancyData(args.val) if args.val else None
    print(f"train: {len(train)} scenes (seeds {train.scene_seeds.min()}..{train.scene_seeds.max()}), "
          f"occupied fraction {train.occupied_fraction:.4f}"
          + (f"; held-out: {len(val)} scenes (seeds {val.scene_seeds.min()}..{val.scene_seeds.max()})" if val else ""))
    bar = tqdm(total=args.steps, unit="step", disable=args.no_progress, file=sys.stderr, dynamic_ncols=True)

    def progress(step: int, loss: float) -> None:
        bar.set_postfix(loss=f"{loss:.4f}")
        bar.update(1)

    result = train_occupancy_on_engine(train, steps=args.steps, seed=args.seed, validation=val, out=args.out,
                                       batch_size=args.batch_size, lr=args.lr, eval_every=args.eval_every,
                                       progress=progress)
    bar.close()
    pt, meta = result.checkpoint
    print(f"trained {args.steps} steps in {result.seconds:.1f} s wall, {result.cpu_seconds:.1f} s CPU "
          f"({args.threads} thread(s)); final train loss {result.report['final_train_loss_mean_last_50']:.4f}")
    print(f"checkpoint {pt} sha256 {result.report['sha256']}")
    for step, ev in result.validation:
        print(f"  step {step}: held-out IoU {ev.iou:.4f}, accuracy {ev.accuracy:.4f}, BCE {ev.bce:.4f}")
    if result.validation:
        ev = result.validation[-1][1]
        print(json.dumps({"heldout_iou": ev.iou, "accuracy": ev.accuracy,
                          "iou_all_occupied": ev.iou_all_occupied, "accuracy_all_occupied": ev.accuracy_all_occupied,
                          "iou_all_free": ev.iou_all_free, "accuracy_all_free": ev.accuracy_all_free}))
    return 0
