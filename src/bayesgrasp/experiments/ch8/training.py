"""Training of the Ch. 8 ratio ensemble on the study's data.

Each member (:class:`~bayesgrasp.nre.scene6.TSDFRatio`, its own seed) is a
*balanced* classifier of S given (h, V): a batch holds ``batch_scenes`` training
scenes that have successes, ``grasps_per_batch_scene`` of each one's successes
(with replacement), and ``batch_scenes`` training scenes that have failures
with as many of their failures, so every grid is embedded once per batch and
the head sees ``2 * batch_scenes * grasps_per_batch_scene`` grasps.  Within a
scene, positives are drawn from p(h | V, S=1) and negatives from p(h | V, S=0),
so the logit estimates log p(h | V, S=1) / p(h | V, S=0) up to a per-scene
constant; the base rate of the training grasps converts it to log r(S=1 | h, V)
(:meth:`~bayesgrasp.nre.scene6.TSDFRatio.set_base_rate`).  Every 100 steps the
balanced cross-entropy on the held-out scenes (split by scene,
:func:`~bayesgrasp.experiments.ch7.training.split_scenes`) is measured and the
best weights are kept.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from bayesgrasp.experiments.ch7.training import split_scenes
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.scene6 import TSDFRatio, pack_observation, tsdf_ensemble
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["split_scenes", "observations", "train_member", "train_ensemble", "EVAL_EVERY"]

#: Steps between two validation passes.
EVAL_EVERY = 100


def observations(data: dict[str, np.ndarray], rows: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Observation vectors of scene rows ``rows``: ``(k, 40^3 + 4)`` float32."""
    rows = np.asarray(rows, dtype=np.int64)
    return pack_observation(torch.from_numpy(data["grid"][rows].astype(np.float32)), torch.from_numpy(data["pose"][rows]))


class _SceneGrasps:
    """Per scene row, the indices of its successful and failed grasps (CSR), for fast sampling."""

    def __init__(self, data: dict[str, np.ndarray], scenes: np.ndarray) -> None:
        self.scenes = np.asarray(scenes, dtype=np.int64)
        self.h = torch.as_tensor(data["h"])
        self.pos: dict[int, np.ndarray] = {}
        self.neg: dict[int, np.ndarray] = {}
        order = np.argsort(data["grasp_scene"], kind="stable")
        gs = data["grasp_scene"][order]
        lab = data["label"][order]
        bounds = np.searchsorted(gs, np.arange(len(data["scene_seed"]) + 1))
        for s in self.scenes:
            idx = order[bounds[s]:bounds[s + 1]]
            lb = lab[bounds[s]:bounds[s + 1]]
            self.pos[int(s)], self.neg[int(s)] = idx[lb], idx[~lb]
        self.pos_scenes = np.asarray([s for s in self.scenes if len(self.pos[int(s)])], dtype=np.int64)
        self.neg_scenes = np.asarray([s for s in self.scenes if len(self.neg[int(s)])], dtype=np.int64)

    def draw(self, scenes: np.ndarray, which: str, k: int, g: torch.Generator) -> torch.Tensor:
        """``k`` grasp indices per scene (with replacement): ``(len(scenes), k)``."""
        table = self.pos if which == "pos" else self.neg
        out = []
        for s in scenes:
            idx = table[int(s)]
            out.append(torch.as_tensor(idx)[torch.randint(len(idx), (k,), generator=g)])
        return torch.stack(out)


def _balanced_loss(logit: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    bce = F.binary_cross_entropy_with_logits(logit, label.to(logit.dtype), reduction="none")
    pos = label.bool()
    return 0.5 * (bce[pos].mean() + bce[~pos].mean())


def _val_loss(model: TSDFRatio, data: dict[str, np.ndarray], val: _SceneGrasps) -> float | None:
    """Balanced BCE on every grasp of the validation scenes (None without both classes)."""
    logits, labels = [], []
    with torch.no_grad():
        for a in range(0, len(val.scenes), 32):
            rows = val.scenes[a:a + 32]
            emb = model.embed_x(observations(data, rows))
            for r, e in zip(rows, emb):
                idx = np.concatenate([val.pos[int(r)], val.neg[int(r)]])
                logits.append(model.logit_embedded(val.h[idx], e))
                labels.append(torch.as_tensor(data["label"][idx]))
    if not logits:
        return None
    lab = torch.cat(labels)
    if bool(lab.all()) or not bool(lab.any()):
        return None
    return float(_balanced_loss(torch.cat(logits), lab))


def train_member(data: dict[str, np.ndarray], train: np.ndarray, val: np.ndarray, *, steps: int, batch_scenes: int,
                 grasps_per_scene: int, seed: SeedLike,
                 progress: Callable[[int, float, float | None], None] | None = None) -> tuple[TSDFRatio, dict[str, Any]]:
    """One member on the ``train`` scene rows, its weights selected on the ``val`` rows.

    Returns:
        (model in eval mode, info: ``history`` of (step, train loss, val loss), ``best_step``, ``base_rate``).

    Raises:
        ValueError: the training scenes hold no success or no failure.
    """
    g = torch_generator(seed)
    tr = _SceneGrasps(data, train)
    va = _SceneGrasps(data, val)
    if len(tr.pos_scenes) == 0 or len(tr.neg_scenes) == 0:
        raise ValueError("the training scenes hold no success or no failure: raise train_scenes or grasps_per_scene")
    model = TSDFRatio(seed=int(torch.randint(0, 2**31, (1,), generator=g)))
    rows = np.isin(data["grasp_scene"], train)
    base_rate = float(data["label"][rows].mean())
    model.set_base_rate(min(max(base_rate, 1e-6), 1 - 1e-6))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    best = (float("inf"), copy.deepcopy(model.state_dict()), 0)
    history: list[list[float | None]] = []
    running = 0.0
    label = torch.cat([torch.ones(batch_scenes, grasps_per_scene), torch.zeros(batch_scenes, grasps_per_scene)])
    model.train()
    for step in range(1, steps + 1):
        ps = tr.pos_scenes[torch.randint(len(tr.pos_scenes), (batch_scenes,), generator=g).numpy()]
        ns = tr.neg_scenes[torch.randint(len(tr.neg_scenes), (batch_scenes,), generator=g).numpy()]
        idx = torch.cat([tr.draw(ps, "pos", grasps_per_scene, g), tr.draw(ns, "neg", grasps_per_scene, g)])
        emb = model.embed_x(observations(data, np.concatenate([ps, ns])))
        logit = model.logit_embedded(tr.h[idx], emb[:, None, :])
        loss = F.binary_cross_entropy_with_logits(logit, label)
        opt.zero_grad()
        loss.backward()
        opt.step()
        running += float(loss.detach())
        if step % EVAL_EVERY == 0 or step == steps:
            model.eval()
            v = _val_loss(model, data, va)
            model.train()
            n = EVAL_EVERY if step % EVAL_EVERY == 0 else step % EVAL_EVERY
            history.append([step, round(running / n, 5), None if v is None else round(v, 5)])
            running = 0.0
            score = v if v is not None else history[-1][1]
            if score < best[0]:
                best = (score, copy.deepcopy(model.state_dict()), step)
            if progress is not None:
                progress(step, history[-1][1], v)
    model.load_state_dict(best[1])
    model.eval()
    return model, {"history": history, "best_step": best[2], "best_val": best[0], "base_rate": base_rate}


def train_ensemble(data: dict[str, np.ndarray], *, n_members: int, val_fraction: float, steps: int,
                   batch_scenes: int, grasps_per_scene: int, seed: int,
                   progress: Callable[[int, int], None] | None = None) -> tuple[RatioEnsemble, dict[str, Any]]:
    """The seed's ensemble: ``n_members`` members, each from its own seed, combined as log mean exp.

    ``progress(member, step)`` after each validation pass.
    """
    n_scenes = len(data["scene_seed"])
    train, val = split_scenes(n_scenes, val_fraction, seed)
    members, infos = [], []
    for k in range(n_members):
        cb = (lambda s, tl, vl, k=k: progress(k, s)) if progress is not None else None
        m, info = train_member(data, train, val, steps=steps, batch_scenes=batch_scenes,
                               grasps_per_scene=grasps_per_scene, seed=seed * 1000 + 10 + k, progress=cb)
        members.append(m)
        infos.append(info)
    return tsdf_ensemble(members), {"n_scenes": int(n_scenes), "n_train_scenes": int(len(train)),
                                    "n_val_scenes": int(len(val)), "n_grasps": int(len(data["label"])),
                                    "n_successes": int(data["label"].sum()), "members": infos}
