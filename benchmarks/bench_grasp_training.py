"""Which loss and which augmentation the grasp models train with: one member per variant: not a test.

For one DoF's generated data (``--data``, ``--val``: folders of ``bayesgrasp
generate --config grasp{4,6}_packed``), trains ONE ensemble member per variant
with the same optimiser settings as ``bayesgrasp train-grasp`` and prints, per
variant, the training loss at the end, the validation loss curve's best value
(and its step) and its last value, and the AUC of the trained log r for
success on the validation rows (how well it ranks successes above failures on
scenes it never saw):

  labelled   theta = [h, S], LabelledNRELoss's rule (``formulation="labelled"``)
  positive   theta = h, successes against any grasp of the scene (the shipped form)
  turned     positive + 4 turned copies of every training scene (the shipped models)

Usage:
    OMP_NUM_THREADS=1 python benchmarks/bench_grasp_training.py --data runs/g6/train --val runs/g6/val \
        [--steps-labelled 600] [--steps 2000] [--steps-turned 1000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    """P(score of a random success > score of a random failure), ties counted half."""
    pos, neg = scores[labels > 0], scores[labels == 0]
    if len(pos) == 0 or len(neg) == 0:
        return math.nan
    order = torch.argsort(torch.cat([pos, neg]))
    ranks = torch.empty(len(order), dtype=torch.float64)
    ranks[order] = torch.arange(1, len(order) + 1, dtype=torch.float64)
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def val_auc(model, val) -> float:
    """AUC of the ensemble's first member's log r(S = 1 | h, obs) over every validation row."""
    from bayesgrasp.nre.losses import LabelledNRELoss

    est = model.ratio.members[0]
    scores = []
    with torch.no_grad():
        for s in range(val.n_scenes):
            lo, hi = int(val.starts[s]), int(val.starts[s + 1])
            h = val.h[lo:hi]
            theta = LabelledNRELoss.join(h, 1.0) if est.labelled else h
            scores.append(est.forward_embedded(theta, est.embed_x(val.planes[s : s + 1])))
    return auc(torch.cat(scores).flatten(), val.success)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--val", type=Path, required=True)
    parser.add_argument("--steps-labelled", type=int, default=600)
    parser.add_argument("--steps", type=int, default=2000, help="steps of the positive variant without turns")
    parser.add_argument("--steps-turned", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from bayesgrasp.models import load_default_occupancy
    from bayesgrasp.planning.training import GraspTrainingConfig, prepare_scenes, train_grasp_model

    occ = load_default_occupancy()
    t0 = time.process_time()
    plain = prepare_scenes(args.data, occ)
    val = prepare_scenes(args.val, occ)
    turned = prepare_scenes(args.data, occ, turns=4)
    prep_s = time.process_time() - t0
    rows = []
    for name, data, steps, formulation in (("labelled", plain, args.steps_labelled, "labelled"),
                                           ("positive", plain, args.steps, "positive"),
                                           ("turned", turned, args.steps_turned, "positive")):
        cfg = GraspTrainingConfig(n_members=1, steps=steps, formulation=formulation, seed=args.seed)
        c0 = time.process_time()
        model, hist = train_grasp_model(data, occ, cfg, val=val)
        curve = hist["members"][0]["curve"]
        best = min(curve, key=lambda c: c["val"])
        rows.append({"variant": name, "steps": steps, "train_scenes": data.n_scenes,
                     "final_train_loss": curve[-1]["train"], "best_val_loss": best["val"], "best_step": best["step"],
                     "final_val_loss": curve[-1]["val"], "val_auc_best_state": val_auc(model, val),
                     "cpu_s": time.process_time() - c0})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    out = {"command": "python benchmarks/bench_grasp_training.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "cpu": cpu_name(), "torch": torch.__version__, "dof": plain.dof, "prepare_cpu_s": prep_s,
           "train": plain.summary(), "val": val.summary(), "rows": rows}
    print(f"{plain.dof}-DoF, {plain.n_scenes} training scenes, {val.n_scenes} validation scenes; {cpu_name()}")
    print("| variant | steps | final training loss | best validation loss (step) | last validation loss | validation AUC | CPU s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['steps']} | {r['final_train_loss']:.4f} | {r['best_val_loss']:.4f} ({r['best_step']}) | "
              f"{r['final_val_loss']:.4f} | {r['val_auc_best_state']:.3f} | {r['cpu_s']:.0f} |")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
