"""``bayesgrasp train-amortised``: distil an amortised MAP head from a grasp model's own plans.

Two stages, both over the scenes of dataset-engine folders (their stored point clouds: no
re-rendering):

1. teacher (resumable: one file per scene in ``--teacher``, skipped when present): the model's
   :class:`~bayesgrasp.planning.posterior.GraspPosterior` of the scene, ``--n-prior`` prior draws
   scored by the log posterior and the full MAP plan
   (:func:`bayesgrasp.planning.amortised_training.teacher_scene`), seeded by
   ``--seed`` + the scene seed;
2. training (skipped with ``--teacher-only``): the frozen encoder's planes of every scene,
   per-cell targets, ``--steps`` Adam steps (:func:`~bayesgrasp.planning.amortised_training.train_head`),
   then ``OUT.pt`` / ``OUT.json`` (an :class:`~bayesgrasp.planning.amortised.AmortisedHead`
   checkpoint recording the teacher's fingerprint) and ``OUT.train.json`` (data, budget, seeds,
   the held-out gap of the head's proposals to the teacher's MAP).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-amortised",
        help="distil an amortised MAP head (one forward pass to ranked grasps) from a grasp model",
        description="Teacher: the grasp model's MAP plans and scored prior draws on the scenes of dataset "
        "folders (resumable); student: a per-cell head on the occupancy planes. Example: bayesgrasp "
        "train-amortised --dof 6 --model grasp6_r1 --data runs/g6/train --val runs/g6/val "
        "--teacher runs/amort/t6 --out runs/amort/amortised6_r1 --steps 1500 --seed 0",
    )
    p.add_argument("--dof", type=int, choices=(4, 6), required=True)
    p.add_argument("--model", default=None, metavar="STEM",
                   help="teacher grasp model: a checkpoint stem or a shipped name (default the shipped one of --dof)")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folder(s) whose scenes train the head")
    p.add_argument("--val", type=Path, nargs="+", default=None, help="held-out folder(s) (scored only)")
    p.add_argument("--teacher", type=Path, required=True, help="folder of the teacher's per-scene files (resumable)")
    p.add_argument("--out", type=Path, default=None, help="checkpoint stem: OUT.pt, OUT.json, OUT.train.json")
    p.add_argument("--teacher-only", action="store_true", help="stop after the teacher stage")
    p.add_argument("--max-scenes", type=int, default=None, help="use only the first N scenes of each folder")
    p.add_argument("--n-prior", type=int, default=2048, help="prior draws scored per scene (default 2048)")
    p.add_argument("--steps", type=int, default=1500, help="Adam steps (default 1500)")
    p.add_argument("--batch-size", type=int, default=16, help="scenes per step (default 16)")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--hidden", type=int, default=64, help="head width (default 64)")
    p.add_argument("--grid", type=int, nargs=3, default=[13, 13, 10], help="cells per axis (default 13 13 10)")
    p.add_argument("--temperature", type=float, default=2.0, help="quality target temperature (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the teacher (plus the scene seed), weights and batches")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _scenes(folders: list[Path], max_scenes: int | None) -> list[tuple[int, object]]:
    """(scene seed, point cloud (N, 3)) of every scene of the folders' shards, in seed order per folder."""
    from bayesgrasp.data.storage import read_shard

    out: list[tuple[int, object]] = []
    for folder in folders:
        shards = sorted(folder.glob("shard-*.h5"))
        if not shards:
            raise FileNotFoundError(f"{folder}: no shard-*.h5 files")
        found = []
        for path in shards:
            shard = read_shard(path, names=("points", "scene_seed"))
            for seed, pts in zip(shard.arrays["scene_seed"], shard.arrays["points"]):
                found.append((int(seed), pts))
        found.sort(key=lambda t: t[0])
        out.extend(found[:max_scenes] if max_scenes is not None else found)
    seeds = [s for s, _ in out]
    if len(set(seeds)) != len(seeds):
        raise ValueError("scene seeds repeat across the folders")
    return out


def _teacher(model, scenes, folder: Path, args: argparse.Namespace, label: str) -> dict[int, object]:
    import torch

    from bayesgrasp.models.checkpoint import atomic_write
    from bayesgrasp.planning.amortised import model_fingerprint
    from bayesgrasp.planning.amortised_training import TeacherScene, teacher_scene
    from bayesgrasp.planning.observation import EmptyObservationError
    from bayesgrasp.planning.planner import prior_exhausted
    from bayesgrasp.planning.posterior import GraspPosterior

    folder.mkdir(parents=True, exist_ok=True)
    out: dict[int, object] = {}
    fingerprint = model_fingerprint(model)
    t0 = time.perf_counter()
    for i, (seed, pts) in enumerate(scenes):
        path = folder / f"scene_{seed:010d}.pt"
        if path.is_file():
            d = torch.load(path, weights_only=True)
            # A file planned by another model would silently teach its plans (files written before
            # the fingerprint was recorded carry none and are taken as they are).
            if d.get("teacher_fingerprint", fingerprint) != fingerprint:
                raise ValueError(f"{path} was planned by another grasp model (fingerprint "
                                 f"{str(d['teacher_fingerprint'])[:12]}..., --model's is {fingerprint[:12]}...): "
                                 "give --teacher a folder of its own")
            if d.get("skipped"):
                continue
            out[seed] = TeacherScene.from_dict(d)
            continue
        posterior = GraspPosterior.from_model(model, pts, rng=seed)
        try:
            scene = teacher_scene(posterior, generator=args.seed + seed, n_prior=args.n_prior)
            payload = {**scene.to_dict(), "scene_seed": seed, "n_prior": args.n_prior, "seed": args.seed,
                       "teacher_fingerprint": fingerprint}
        except (EmptyObservationError, ValueError, RuntimeError) as err:
            if prior_exhausted(err) is None and not isinstance(err, EmptyObservationError):
                raise
            scene, payload = None, {"skipped": True, "scene_seed": seed, "teacher_fingerprint": fingerprint}
        atomic_write(path, lambda f, p=payload: torch.save(p, f))
        if scene is not None:
            out[seed] = scene
        if not args.no_progress:
            print(f"teacher {label} {i + 1}/{len(scenes)} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return out


def run(args: argparse.Namespace) -> int:
    import torch

    from bayesgrasp.cli._common import output_stem
    from bayesgrasp.models import load_grasp_model
    from bayesgrasp.models import checkpoint
    from bayesgrasp.planning.amortised import AmortisedHead, model_fingerprint
    from bayesgrasp.planning.amortised_training import (
        cell_targets,
        encode_planes,
        stack_targets,
        train_head,
    )

    if args.out is None and not args.teacher_only:
        raise ValueError("--out is required unless --teacher-only")
    if args.out is not None:
        output_stem(args.out)
    torch.set_num_threads(args.threads)
    model = load_grasp_model(args.dof, args.model, dof_option="--dof")
    cpu0 = time.process_time()
    train_scenes = _scenes(list(args.data), args.max_scenes)
    val_scenes = _scenes(list(args.val), args.max_scenes) if args.val else []
    if {s for s, _ in train_scenes} & {s for s, _ in val_scenes}:
        raise ValueError("--val scenes overlap --data scenes")
    teach = _teacher(model, train_scenes, args.teacher, args, "train")
    teach_val = _teacher(model, val_scenes, args.teacher, args, "val")
    teacher_cpu = sum(t.plan_time_s for t in teach.values())
    if args.teacher_only:
        print(f"teacher: {len(teach)} train + {len(teach_val)} val scenes in {args.teacher}")
        return 0

    from bayesgrasp.models import DEFAULT_GRASP_NAME

    name = Path(str(args.model)).name if args.model is not None else DEFAULT_GRASP_NAME[args.dof]
    t_train = time.perf_counter()
    points = dict(train_scenes)
    seeds = sorted(teach)
    planes = torch.cat([encode_planes(model, points[s]) for s in seeds])
    head = AmortisedHead(args.dof, channels=int(planes.shape[2]), prior_low=model.prior_low,
                         prior_high=model.prior_high, grid=args.grid, fingertip_offset=model.fingertip_offset,
                         hidden=args.hidden, teacher_fingerprint=model_fingerprint(model), teacher_name=name,
                         init_seed=args.seed)
    targets = stack_targets([cell_targets(head, teach[s]) for s in seeds])

    def progress(step: int, parts: dict[str, float]) -> None:
        if not args.no_progress and (step % 100 == 0 or step == 1):
            print(f"step {step}/{args.steps} " + " ".join(f"{k} {v:.4f}" for k, v in parts.items()), file=sys.stderr)

    history = train_head(head, planes, targets, steps=args.steps, generator=args.seed, batch_size=args.batch_size,
                         lr=args.lr, temperature=args.temperature, progress=progress)
    train_s = time.perf_counter() - t_train
    checkpoint.save(head, args.out)
    val = _score(model, head, dict(val_scenes), teach_val)
    report = {
        "teacher_model": name, "teacher_fingerprint": head.teacher_fingerprint,
        "data": [str(d) for d in args.data], "val_data": [str(d) for d in args.val or []],
        "train_scenes": len(seeds), "val_scenes": len(teach_val),
        "teacher_seconds_total": teacher_cpu, "train_seconds": train_s,
        "process_cpu_seconds": time.process_time() - cpu0,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                     if k not in ("func",) and not isinstance(v, list)} | {"grid": args.grid},
        "final_loss": history[-1], "val": val,  # held-out gaps to the teacher (see _score)
    }
    path = Path(f"{args.out}.train.json")
    path.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(json.dumps(val, indent=2))
    return 0


def _score(model, head, points: dict, teach: dict) -> dict[str, float]:
    """Held-out: the log-posterior gap of the head's best proposal to the teacher's MAP (median over scenes)."""
    import numpy as np
    import torch

    from bayesgrasp.planning.amortised_training import encode_planes
    from bayesgrasp.planning.posterior import GraspPosterior

    gaps_top, gaps_best = [], []
    for seed, scene in teach.items():
        posterior = GraspPosterior.from_model(model, points[seed], rng=seed)
        h, _ = head.propose(encode_planes(model, points[seed]), 32)
        with torch.no_grad():
            v = posterior.log_prob(h)
        teacher_map = float(scene.values[scene.is_map].max())
        gaps_top.append(teacher_map - float(v[:2].max()))
        gaps_best.append(teacher_map - float(v.max()))
    if not gaps_top:
        return {}
    return {"median_gap_top_cell": float(np.median(gaps_top)), "median_gap_best_of_32_cells": float(np.median(gaps_best)),
            "n": len(gaps_top)}
