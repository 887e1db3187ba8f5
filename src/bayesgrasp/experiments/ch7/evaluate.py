"""Evaluation of the Table-1 strategies: one attempt per strategy per scene, lift-tested.

Scene ``i`` of set ``"seen"`` (training objects) or ``"unseen"`` (never trained on)
has seed ``cfg.seed * 10**7 + EVAL_OFFSETS[set] + i``; every strategy plans on
the same scene and observation (a paired comparison) with the generator
``derive_seed(scene_seed, 100 + row)``, and its hand is executed with the lift
test (the world restored between attempts).  Each attempt is one JSON line of
``<folder>/<set>.jsonl`` (``set``, ``scene_seed``, ``object``, ``strategy``,
``attempt_seed``, ``h``, ``grasp_type``, ``value``, ``label``, ``reason``,
``plan_s``: the scene's planning time shared equally by its strategies, which are optimised in one batch;
``scene_cpu_s``: the CPU seconds of the whole scene, the same on each of its lines), written as soon as a scene is done; a resumed run skips the scenes
whose lines are all there.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from bayesgrasp.data.generation import derive_seed
from bayesgrasp.experiments.ch7.config import Ch7Config
from bayesgrasp.experiments.ch7.data import EVAL_OFFSETS, scene_seed
from bayesgrasp.experiments.ch7.prior import pose_prior
from bayesgrasp.experiments.ch7.scene import lift_hand, open_scene
from bayesgrasp.experiments.ch7.strategies import STRATEGIES, Ch7Models, Strategy, plan_hands
from bayesgrasp.nre.multifinger import GRASP_TYPES, preprocess_depth

__all__ = ["evaluate_scene", "evaluate_set", "read_attempts"]


def evaluate_scene(cfg: Ch7Config, models: Ch7Models, set_name: str, index: int, objects: Any,
                   strategies: Sequence[Strategy] = STRATEGIES) -> list[dict[str, Any]]:
    """Every strategy's attempt on scene ``index`` of ``set_name``: a list of attempt records
    (empty when the scene placed nothing)."""
    from bayesgrasp.sim.scenes import EmptySceneError

    seed = scene_seed(cfg, EVAL_OFFSETS[set_name], index)
    prior = pose_prior(cfg.box_low, cfg.box_high, cfg.kappa)
    out: list[dict[str, Any]] = []
    t_cpu = time.process_time()
    try:
        with open_scene(seed, objects, cfg.camera_scale) as scene:
            image = preprocess_depth(torch.as_tensor(scene.depth))
            state = torch.as_tensor(scene.state)
            rows = [[x.key for x in STRATEGIES].index(s.key) for s in strategies]
            seeds = [derive_seed(seed, 100 + row) for row in rows]
            t0 = time.perf_counter()
            plans = plan_hands(list(strategies), prior, models, image=image, state=state, n_prior=cfg.n_prior,
                               cg_steps=cfg.cg_steps, generators=seeds)
            plan_s = (time.perf_counter() - t0) / max(1, len(plans))
            for s, attempt_seed, plan in zip(strategies, seeds, plans):
                h = plan.h.detach().to(torch.float64).numpy()
                label, reason = lift_hand(scene, h)
                out.append({"set": set_name, "scene_seed": seed, "object": scene.object_name, "strategy": s.key,
                            "attempt_seed": attempt_seed, "h": [float(v) for v in h],
                            "grasp_type": GRASP_TYPES[int(round(h[7]))], "value": plan.value,
                            "label": bool(label), "reason": reason, "plan_s": round(plan_s, 4)})
    except EmptySceneError:
        return [{"set": set_name, "scene_seed": seed, "strategy": None, "skipped": "nothing_placed"}]
    cpu = round(time.process_time() - t_cpu, 3)
    for r in out:
        r["scene_cpu_s"] = cpu
    return out


def read_attempts(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The attempt records of a ``<set>.jsonl`` file (a torn last line is dropped)."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def evaluate_set(cfg: Ch7Config, models: Ch7Models, set_name: str, n_scenes: int, folder: str | os.PathLike[str],
                 strategies: Sequence[Strategy] = STRATEGIES,
                 progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Evaluate scenes ``0 .. n_scenes - 1`` of ``set_name``, resuming ``<folder>/<set>.jsonl``.

    Returns:
        All attempt records of the file (this run's and kept ones), scenes in order.
    """
    from bayesgrasp.sim import get_object_set

    if set_name not in EVAL_OFFSETS:
        raise ValueError(f"set_name must be one of {tuple(EVAL_OFFSETS)}, got {set_name!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{set_name}.jsonl"
    kept = read_attempts(path)
    keys = {s.key for s in strategies}
    done: dict[int, set] = {}
    for r in kept:
        done.setdefault(r["scene_seed"], set()).add(r["strategy"] if r.get("strategy") else "*")
    # Rewrite the file without torn lines or partial scenes, then append.
    complete = {sd for sd, ks in done.items() if "*" in ks or keys <= ks}
    kept = [r for r in kept if r["scene_seed"] in complete]
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in kept)
    objects = get_object_set(cfg.objects_seen if set_name == "seen" else cfg.objects_unseen)
    with open(path, "a") as f:
        for i in range(n_scenes):
            if scene_seed(cfg, EVAL_OFFSETS[set_name], i) in complete:
                if progress is not None:
                    progress(1)
                continue
            recs = evaluate_scene(cfg, models, set_name, i, objects, strategies)
            f.writelines(json.dumps(r) + "\n" for r in recs)
            f.flush()
            os.fsync(f.fileno())
            kept.extend(recs)
            if progress is not None:
                progress(1)
    wanted = {scene_seed(cfg, EVAL_OFFSETS[set_name], i) for i in range(n_scenes)}
    return [r for r in kept if r["scene_seed"] in wanted]
