"""The Ch. 7 study's settings and its three budgets (``tiny``, ``reduced``, ``full``).

Everything the study does is a function of one :class:`Ch7Config` (and its
seed); its :meth:`~Ch7Config.fingerprint` names the outputs a stage kept, so a
resumed run reuses a stage only when the settings that made it are the same.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = ["Ch7Config", "BUDGETS", "budget_config"]

#: Budget names accepted by :func:`budget_config`.
BUDGETS = ("tiny", "reduced", "full")


@dataclass(frozen=True)
class Ch7Config:
    """Settings of the multi-fingered study (metres, radians).

    Attributes:
        budget: the budget's name (recorded).
        seed: master seed; scene seeds are ``seed * 10**7 + offset + i``.
        train_scenes: training scenes (seen objects), each with ``grasps_per_scene`` prior grasps.
        grasps_per_scene: hand configurations drawn from the prior and lift-tested per scene.
        val_fraction: fraction of training scenes held out for early stopping.
        eval_scenes_seen / eval_scenes_unseen: evaluation scenes; every strategy makes one
            attempt per scene (paired comparison), so these are the attempts per row.
        objects_seen / objects_unseen: object sets (training objects / objects never trained on).
        box_low / box_high: the position prior's box (grasp frame = palm face centre).
        kappa: concentration of the 4-mode orientation prior.
        camera_scale: the benchmark camera (640x480) scaled by this (0.125: 80x60).
        n_prior: prior samples per grasp type whose best starts the optimiser (the seed: 1000).
        cg_steps: Riemannian conjugate-gradient steps per grasp type (the seed: 20).
        success_steps / success_batch: optimiser steps and batch of the success classifier.
        factor_epochs / factor_batch: epochs and batch of the image and state factors.
        shard_scenes: scenes per data shard (the unit of resumption).
    """

    budget: str = "reduced"
    seed: int = 0
    train_scenes: int = 400
    grasps_per_scene: int = 100
    val_fraction: float = 0.1
    eval_scenes_seen: int = 300
    eval_scenes_unseen: int = 300
    objects_seen: str = "vgn_packed_train"
    objects_unseen: str = "vgn_packed_test"
    box_low: tuple[float, float, float] = (0.10, 0.10, 0.10)
    box_high: tuple[float, float, float] = (0.20, 0.20, 0.22)
    kappa: float = 30.0
    camera_scale: float = 0.125
    n_prior: int = 1000
    cg_steps: int = 20
    success_steps: int = 3000
    success_batch: int = 256
    factor_epochs: int = 60
    factor_batch: int = 64
    shard_scenes: int = 10

    def __post_init__(self) -> None:
        if self.budget not in BUDGETS:
            raise ValueError(f"budget must be one of {BUDGETS}, got {self.budget!r}")
        for name in ("train_scenes", "grasps_per_scene", "eval_scenes_seen", "eval_scenes_unseen", "n_prior",
                     "success_steps", "success_batch", "factor_epochs", "factor_batch", "shard_scenes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if isinstance(self.cg_steps, bool) or not isinstance(self.cg_steps, int) or self.cg_steps < 0:
            raise ValueError(f"cg_steps must be an int >= 0, got {self.cg_steps!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        if self.train_scenes < 2:
            raise ValueError(f"train_scenes must be >= 2 (one held out for validation), got {self.train_scenes}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction!r}")
        if not (len(self.box_low) == 3 and len(self.box_high) == 3
                and all(a < b for a, b in zip(self.box_low, self.box_high))):
            raise ValueError(f"box_low < box_high needed (3 numbers each), got {self.box_low}, {self.box_high}")
        if not self.kappa > 0 or not self.camera_scale > 0:
            raise ValueError("kappa and camera_scale must be > 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["box_low"], d["box_high"] = list(self.box_low), list(self.box_high)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Ch7Config:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown Ch7Config fields {unknown}")
        d = dict(d)
        for k in ("box_low", "box_high"):
            if k in d:
                d[k] = tuple(float(v) for v in d[k])
        return cls(**d)

    def fingerprint(self, *names: str) -> str:
        """sha256 (16 hex) of the named fields (all fields when none are named)."""
        d = self.to_dict()
        keys = names or tuple(sorted(d))
        text = json.dumps({k: d[k] for k in keys}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def data_fields(self) -> tuple[str, ...]:
        """Fields that decide the training data (a changed one regenerates it)."""
        return ("seed", "train_scenes", "grasps_per_scene", "objects_seen", "box_low", "box_high", "kappa",
                "camera_scale", "shard_scenes")

    @property
    def model_fields(self) -> tuple[str, ...]:
        """Fields that decide the trained networks."""
        return (*self.data_fields, "val_fraction", "success_steps", "success_batch", "factor_epochs",
                "factor_batch")

    @property
    def eval_fields(self) -> tuple[str, ...]:
        """Fields that decide one evaluation attempt (the scene counts only say how many)."""
        return (*self.model_fields, "objects_unseen", "n_prior", "cg_steps")


def budget_config(budget: str, **overrides: Any) -> Ch7Config:
    """The named budget's settings, with ``overrides`` (field=value) applied.

    - ``tiny``: seconds to a minute; a smoke test of the whole pipeline whose numbers mean nothing.
    - ``reduced``: under an hour on one core of this machine (see docs/BENCHMARKS.md section 10).
    - ``full``: the seed's 1,000 attempts per row and a training set 25x larger: about 8 CPU-hours
      (the reduced run's measured 2.5 CPU s per training scene and 1.4 per evaluation scene times the
      counts, plus ~0.3 h of training; an estimate, not run; see docs/BENCHMARKS.md section 10).
    """
    if budget not in BUDGETS:
        raise ValueError(f"budget must be one of {BUDGETS}, got {budget!r}")
    base = {
        "tiny": dict(train_scenes=4, grasps_per_scene=60, eval_scenes_seen=2, eval_scenes_unseen=2, n_prior=200,
                     cg_steps=5, success_steps=60, factor_epochs=3, shard_scenes=2),
        "reduced": dict(),
        "full": dict(train_scenes=10000, grasps_per_scene=100, eval_scenes_seen=1000, eval_scenes_unseen=1000,
                     success_steps=40000, factor_epochs=40, shard_scenes=50),
    }[budget]
    base.update(overrides)
    return replace(Ch7Config(budget=budget), **base)
