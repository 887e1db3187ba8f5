"""The Ch. 8 study's settings and its budgets (``tiny``, ``reduced``, ``full``).

Everything the study does is a function of one :class:`Ch8Config`; its
:meth:`~Ch8Config.fingerprint` of the fields that decide a stage's output
names what a resumed run may reuse (as in :mod:`bayesgrasp.experiments.ch7.config`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = ["Ch8Config", "BUDGETS", "budget_config"]

#: Budget names accepted by :func:`budget_config`.
BUDGETS = ("tiny", "reduced", "full")


@dataclass(frozen=True)
class Ch8Config:
    """Settings of the scene-conditioned 6-DoF study (metres, radians).

    Attributes:
        budget: the budget's name (recorded).
        seed: master seed; scene seeds are ``seed * 10**7 + offset + i``.
        train_scenes: training scenes (seen objects), each with ``grasps_per_scene`` prior grasps.
        grasps_per_scene: hand configurations drawn from the scene's prior and lift-tested.
        val_fraction: fraction of training scenes held out to select each member's weights.
        eval_scenes_seen / eval_scenes_unseen: evaluation scenes; MAP and MLE make one attempt
            each per scene (paired), so these are the attempts per row.
        objects_seen / objects_unseen: object sets (training objects / never trained on).
        n_views: depth views of the short trajectory fused into the TSDF.
        camera_scale: the benchmark camera (640x480) scaled by this (0.25: 160x120).
        kappa: concentration of the 20-mode orientation prior (the seed: 8).
        n_prior: prior samples whose best start the optimiser (the seed: 1000).
        map_steps: gradient-ascent steps (the seed: 300); step sizes 0.008 m and 0.005 rad.
        normalize: step along the unit gradient per factor (False: the seed's raw gradient).
        max_replans: further attempts (the next-best starts) after a ``collision_at_spawn`` (the seed: 3).
        ensemble: members of the ratio ensemble (the seed: 4).
        train_steps / batch_scenes / grasps_per_batch_scene: each member's optimiser steps; a batch
            holds ``batch_scenes`` scenes with successes x that many successes, and as many scenes
            x that many failures (balanced).
        shard_scenes: scenes per data shard (the unit of resumption).
    """

    budget: str = "reduced"
    seed: int = 0
    train_scenes: int = 600
    grasps_per_scene: int = 100
    val_fraction: float = 0.1
    eval_scenes_seen: int = 1000
    eval_scenes_unseen: int = 1000
    objects_seen: str = "vgn_packed_train"
    objects_unseen: str = "vgn_packed_test"
    n_views: int = 4
    camera_scale: float = 0.25
    kappa: float = 8.0
    n_prior: int = 1000
    map_steps: int = 300
    normalize: bool = False
    max_replans: int = 3
    ensemble: int = 4
    train_steps: int = 1500
    batch_scenes: int = 16
    grasps_per_batch_scene: int = 8
    shard_scenes: int = 20

    def __post_init__(self) -> None:
        if self.budget not in BUDGETS:
            raise ValueError(f"budget must be one of {BUDGETS}, got {self.budget!r}")
        for name in ("train_scenes", "grasps_per_scene", "eval_scenes_seen", "eval_scenes_unseen", "n_views",
                     "n_prior", "ensemble", "train_steps", "batch_scenes", "grasps_per_batch_scene", "shard_scenes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        for name in ("map_steps", "max_replans", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an int >= 0, got {v!r}")
        if self.train_scenes < 2:
            raise ValueError(f"train_scenes must be >= 2 (one held out for validation), got {self.train_scenes}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must lie in (0, 1), got {self.val_fraction!r}")
        if not self.kappa > 0 or not self.camera_scale > 0:
            raise ValueError("kappa and camera_scale must be > 0")
        if self.max_replans + 1 > self.n_prior:
            raise ValueError("max_replans + 1 starts must not exceed n_prior")
        if not isinstance(self.normalize, bool):
            raise ValueError(f"normalize must be a bool, got {self.normalize!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Ch8Config:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown Ch8Config fields {unknown}")
        return cls(**d)

    def fingerprint(self, *names: str) -> str:
        """sha256 (16 hex) of the named fields (all fields when none are named)."""
        d = self.to_dict()
        keys = names or tuple(sorted(d))
        text = json.dumps({k: d[k] for k in keys}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def data_fields(self) -> tuple[str, ...]:
        """Fields that decide the training data."""
        return ("seed", "train_scenes", "grasps_per_scene", "objects_seen", "n_views", "camera_scale", "kappa",
                "shard_scenes")

    @property
    def model_fields(self) -> tuple[str, ...]:
        """Fields that decide the trained ensemble."""
        return (*self.data_fields, "val_fraction", "ensemble", "train_steps", "batch_scenes", "grasps_per_batch_scene")

    @property
    def eval_fields(self) -> tuple[str, ...]:
        """Fields that decide one evaluation attempt (the scene counts only say how many)."""
        return (*self.model_fields, "objects_unseen", "n_prior", "map_steps", "normalize", "max_replans")


def budget_config(budget: str, **overrides: Any) -> Ch8Config:
    """The named budget's settings, with ``overrides`` (field=value) applied.

    - ``tiny``: about a minute; a smoke test of the whole pipeline whose numbers mean nothing.
    - ``reduced``: 600 training scenes, 1,000 evaluation scenes per set: 34 CPU-minutes on one core
      of this machine (measured; docs/BENCHMARKS.md, Ch. 8).
    - ``full``: 5,000 training scenes and 4x the training steps of twice the batch: about 2.7
      CPU-hours (an estimate from the reduced run's measured costs, not run).
    """
    if budget not in BUDGETS:
        raise ValueError(f"budget must be one of {BUDGETS}, got {budget!r}")
    base = {
        "tiny": dict(train_scenes=6, grasps_per_scene=40, eval_scenes_seen=2, eval_scenes_unseen=1, n_prior=64,
                     map_steps=5, ensemble=2, train_steps=6, batch_scenes=2, grasps_per_batch_scene=4,
                     shard_scenes=3),
        "reduced": dict(),
        "full": dict(train_scenes=5000, train_steps=6000,
                     batch_scenes=32, shard_scenes=50),
    }[budget]
    base.update(overrides)
    return replace(Ch8Config(budget=budget), **base)
