"""Evaluation of MAP against MLE (and a prior sample): one attempt per strategy per scene, lift-tested.

Scene ``i`` of set ``"seen"`` (training objects) or ``"unseen"`` (never trained on)
has seed ``cfg.seed * 10**7 + EVAL_OFFSETS[set] + i`` (disjoint from the training
seeds).  The ensemble embeds the scene's TSDF once; MAP and MLE are optimised
in one batch (:func:`~bayesgrasp.planning.scene6.optimise_scene6`, generators
``derive_seed(scene_seed, 100 + row)``), each from its ``max_replans + 1`` best
prior samples.  An attempt executes the best start with the full lift test; when
the lift test reports ``collision_at_spawn`` (our stand-in for the seed's
path-planner failure: the hand cannot be placed at its pre-grasp pose) the next
start is tried, at most ``max_replans`` times.  The prior row draws one h ~ p(h | V)
and makes one attempt.

Each attempt is one JSON line of ``<folder>/<set>.jsonl``: ``set``, ``scene_seed``,
``object``, ``strategy``, ``attempt_seed``, ``h`` (the grasp executed last),
``value`` (its objective), ``label``, ``reason``, ``replans``, ``tried`` (each
executed start's reason), ``in_box`` (the grasp centre inside the prior's box),
``box_low`` / ``box_high`` (the prior's box), ``plan_s``
(the scene's planning time shared by its strategies) and ``scene_cpu_s`` (the
scene's CPU seconds, the same on each of its lines); a resumed run skips the
scenes whose lines are all there.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bayesgrasp.data.generation import derive_seed
from bayesgrasp.experiments.ch7.evaluate import read_attempts
from bayesgrasp.experiments.ch8.config import Ch8Config
from bayesgrasp.experiments.ch8.data import EVAL_OFFSETS, scene_seed
from bayesgrasp.experiments.ch8.scene import lift_grasp, open_scene
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.planning.scene6 import optimise_scene6, scene_prior

__all__ = ["Strategy", "STRATEGIES", "STRATEGY_KEYS", "evaluate_scene", "evaluate_set", "read_attempts"]


@dataclass(frozen=True)
class Strategy:
    """One row: ``key``, its ``label``, whether it optimises and with the prior, the seed's rate (%)."""

    key: str
    label: str
    optimise: bool
    use_prior: bool
    thesis: float | None


STRATEGIES: tuple[Strategy, ...] = (
    Strategy("prior_sample", "h ~ p(h | V)", False, True, None),
    Strategy("mle", "argmax r(S=1 | h, V)", True, False, 87.3),
    Strategy("map", "argmax p(h | S=1, V)", True, True, 91.0),
)
STRATEGY_KEYS = tuple(s.key for s in STRATEGIES)


def evaluate_scene(cfg: Ch8Config, ensemble: RatioEnsemble, set_name: str, index: int, objects: Any,
                   strategies: Sequence[Strategy] = STRATEGIES) -> list[dict[str, Any]]:
    """Every strategy's attempt on scene ``index`` of ``set_name`` (a skip record when the scene is empty)."""
    from bayesgrasp.planning.observation import EmptyObservationError
    from bayesgrasp.sim.scenes import EmptySceneError

    seed = scene_seed(cfg, EVAL_OFFSETS[set_name], index)
    out: list[dict[str, Any]] = []
    t_cpu = time.process_time()
    rows = {s.key: STRATEGY_KEYS.index(s.key) for s in strategies}
    try:
        with open_scene(seed, objects, cfg.n_views, cfg.camera_scale) as scene:
            t0 = time.perf_counter()
            prior = scene_prior(scene.box_low, scene.box_high, cfg.kappa)
            with torch.no_grad():
                f = ensemble.embedded_evaluator(ensemble.embed_x(scene.x))
            opt_rows = [s for s in strategies if s.optimise]
            n_starts = cfg.max_replans + 1
            optima = optimise_scene6(f, prior, [s.use_prior for s in opt_rows], n_prior=cfg.n_prior,
                                     n_starts=n_starts, steps=cfg.map_steps, normalize=cfg.normalize,
                                     generators=[derive_seed(seed, 100 + rows[s.key]) for s in opt_rows])
            candidates: dict[str, tuple[torch.Tensor, torch.Tensor]] = {
                s.key: (o.h, o.values) for s, o in zip(opt_rows, optima)}
            for s in strategies:
                if not s.optimise:
                    g = torch.Generator().manual_seed(derive_seed(seed, 100 + rows[s.key]))
                    h = prior.sample((1,), generator=g)
                    with torch.no_grad():
                        candidates[s.key] = (h, f(h) + prior.log_prob(h))
            plan_s = (time.perf_counter() - t0) / max(1, len(strategies))
            for s in strategies:
                hs, values = candidates[s.key]
                tried: list[str] = []
                budget = cfg.max_replans + 1 if s.optimise else 1
                for k in range(min(budget, len(hs))):
                    label, reason = lift_grasp(scene, hs[k].detach().double().numpy(), fast=False)
                    tried.append(reason)
                    if reason != "collision_at_spawn":
                        break
                h = hs[k].detach().double().numpy()
                in_box = bool(np.all(h[:3] >= scene.box_low - 1e-6) and np.all(h[:3] <= scene.box_high + 1e-6))
                out.append({"set": set_name, "scene_seed": seed, "object": scene.object_name, "strategy": s.key,
                            "attempt_seed": derive_seed(seed, 100 + rows[s.key]), "h": [float(v) for v in h],
                            "value": float(values[k]), "label": bool(label), "reason": reason,
                            "replans": len(tried) - 1, "tried": tried, "in_box": in_box,
                            "box_low": [float(v) for v in scene.box_low], "box_high": [float(v) for v in scene.box_high],
                            "plan_s": round(plan_s, 4)})
    except (EmptySceneError, EmptyObservationError) as err:
        return [{"set": set_name, "scene_seed": seed, "strategy": None, "skipped": type(err).__name__}]
    cpu = round(time.process_time() - t_cpu, 3)
    for r in out:
        r["scene_cpu_s"] = cpu
    return out


def evaluate_set(cfg: Ch8Config, ensemble: RatioEnsemble, set_name: str, n_scenes: int,
                 folder: str | os.PathLike[str], strategies: Sequence[Strategy] = STRATEGIES,
                 progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Evaluate scenes ``0 .. n_scenes - 1`` of ``set_name``, resuming ``<folder>/<set>.jsonl``.

    Returns:
        The attempt records of those scenes (this run's and kept ones).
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
    complete = {sd for sd, ks in done.items() if "*" in ks or keys <= ks}
    kept = [r for r in kept if r["scene_seed"] in complete]
    with open(path, "w") as f:  # drop torn lines and partial scenes, then append
        f.writelines(json.dumps(r) + "\n" for r in kept)
    objects = get_object_set(cfg.objects_seen if set_name == "seen" else cfg.objects_unseen)
    with open(path, "a") as f:
        for i in range(n_scenes):
            if scene_seed(cfg, EVAL_OFFSETS[set_name], i) in complete:
                if progress is not None:
                    progress(1)
                continue
            recs = evaluate_scene(cfg, ensemble, set_name, i, objects, strategies)
            f.writelines(json.dumps(r) + "\n" for r in recs)
            f.flush()
            os.fsync(f.fileno())
            kept.extend(recs)
            if progress is not None:
                progress(1)
    wanted = {scene_seed(cfg, EVAL_OFFSETS[set_name], i) for i in range(n_scenes)}
    return [r for r in kept if r["scene_seed"] in wanted]
