"""The one grasp type: a parallel-jaw grasp pose ``T_world_grasp`` with what its planner knows of it.

:func:`bayesgrasp.planning.plan` returns :class:`Grasp` objects and every planner of the
benchmark (:mod:`bayesgrasp.benchmark`) returns them too; the benchmark executes
``T_world_grasp`` as it is and logs ``position`` / ``quat_xyzw`` / ``width`` / ``score`` /
``success_probability``.

Grasp frame (the gripper spec, :mod:`bayesgrasp.geometry.hand`; Franka Panda hand): origin at
the palm centre between the fingers (the TCP), +z the approach axis, +y the closing axis,
fingertips at z = +:data:`~bayesgrasp.geometry.hand.PANDA_FINGER_DEPTH`. ``T_world_grasp``
maps grasp-frame points to the world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bayesgrasp.geometry.transforms import check_transform, matrix_to_quat_xyzw_np, quat_xyzw_to_matrix_np

__all__ = ["Grasp"]


def _vector(value: object, size: int, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be {size} numbers, got {type(value).__name__}") from exc
    if a.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds non-finite values: {a}")
    return a


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)


@dataclass(frozen=True, eq=False)
class Grasp:
    """One parallel-jaw grasp in the world frame.

    Attributes:
        T_world_grasp: ``(4, 4)`` float64 rigid grasp (TCP) pose, the pose of record.
        width: opening to use (m), >= 0 (the lift test always spawns the hand fully open;
            the width is logged and used for filtering).
        score: planner confidence in [0, 1] (the ranking key; for :func:`~bayesgrasp.planning.plan`
            the posterior density relative to the best grasp's, ``exp(log_posterior - max)``).
        planner: name of the planner that proposed it ("" when none was given).
        success_probability: the planner's estimate of p(S = 1 | h, obs) (the calibrated one
            for models that carry a calibrator; an uncalibrated ratio may exceed 1), or NaN
            when it has none (VGN's quality, heuristics); logged as ``p_success``.
        success_probability_spread: standard deviation of that probability over a model
            ensemble's members; NaN otherwise.
        h: ``(D,)`` the grasp on R^3 x S^1 (D = 5) or R^3 x S^3 (D = 7) in the workspace
            frame, for grasps of :func:`~bayesgrasp.planning.plan`; else None.
        log_posterior: unnormalised log p(h | S = 1, obs) (NaN when not planned by inference).
        log_ratio: log r(S = 1 | h, obs) (NaN when not planned by inference).
        log_prior: log p(h | o = 1, P) (NaN when not planned by inference).
    """

    T_world_grasp: np.ndarray
    width: float
    score: float = 1.0
    planner: str = ""
    success_probability: float = float("nan")
    success_probability_spread: float = float("nan")
    h: torch.Tensor | None = None
    log_posterior: float = float("nan")
    log_ratio: float = float("nan")
    log_prior: float = float("nan")

    def __post_init__(self) -> None:
        T = check_transform(self.T_world_grasp, "T_world_grasp").copy()
        T.setflags(write=False)
        if not (_is_number(self.width) and math.isfinite(self.width)):
            raise ValueError(f"width must be a finite number (m), got {self.width!r}")
        if self.width < 0:
            raise ValueError(f"width must be >= 0 (m), got {self.width}")
        if not (_is_number(self.score) and 0.0 <= self.score <= 1.0):
            raise ValueError(f"score must be a number in [0, 1], got {self.score!r}")
        if not isinstance(self.planner, str):
            raise TypeError(f"planner must be a str, got {type(self.planner).__name__}")
        for name in ("success_probability", "success_probability_spread"):
            v = getattr(self, name)
            if not (_is_number(v) and (math.isnan(v) or 0.0 <= v < math.inf)):
                raise ValueError(f"{name} must be a number >= 0 or NaN, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("log_posterior", "log_ratio", "log_prior"):
            v = getattr(self, name)
            if not _is_number(v):
                raise TypeError(f"{name} must be a number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.h is not None and not isinstance(self.h, torch.Tensor):
            raise TypeError(f"h must be a torch.Tensor or None, got {type(self.h).__name__}")
        object.__setattr__(self, "T_world_grasp", T)
        object.__setattr__(self, "width", float(self.width))
        object.__setattr__(self, "score", float(self.score))

    @classmethod
    def from_pose(
        cls,
        position: object,
        quat_xyzw: object,
        width: float,
        score: float = 1.0,
        planner: str = "",
        success_probability: float = float("nan"),
        **details: Any,
    ) -> Grasp:
        """A grasp from a position ``(3,)`` (m) and a quaternion ``quat_xyzw`` ``(4,)`` (normalised here).

        The pose is ``T_world_grasp`` with the rotation
        :func:`~bayesgrasp.geometry.transforms.quat_xyzw_to_matrix_np` of the normalised
        quaternion, which :attr:`quat_xyzw` then returns as given (its sign included;
        ``dataclasses.replace`` keeps the pose but not that quaternion: the copy's is
        recomputed from the pose, ``w >= 0``).

        Raises:
            ValueError: a position that is not 3 finite numbers, a quaternion that is not
                4 finite numbers of norm 1 (within 1e-3), or a bad width / score / probability.
        """
        p = _vector(position, 3, "position")
        q = _vector(quat_xyzw, 4, "quat_xyzw")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"quat_xyzw must be a unit quaternion (x, y, z, w), got norm {n:.6f}")
        q = q / n
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_matrix_np(q)
        T[:3, 3] = p
        g = cls(T, width, score, planner, success_probability, **details)
        object.__setattr__(g, "_quat_xyzw", q)
        return g

    @property
    def position(self) -> np.ndarray:
        """``(3,)`` grasp-frame origin (palm centre) in the world, metres."""
        return self.T_world_grasp[:3, 3].copy()

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)`` ``R_world_grasp``; columns are the grasp x, y (closing) and z (approach) axes."""
        return self.T_world_grasp[:3, :3].copy()

    @property
    def quat_xyzw(self) -> np.ndarray:
        """``(4,)`` unit quaternion of ``R_world_grasp``: the one :meth:`from_pose` was given, else
        :func:`~bayesgrasp.geometry.transforms.matrix_to_quat_xyzw_np` of the pose (``w >= 0``)."""
        q = self.__dict__.get("_quat_xyzw")
        if q is None:
            q = matrix_to_quat_xyzw_np(self.T_world_grasp[:3, :3])
            object.__setattr__(self, "_quat_xyzw", q)
        return q.copy()

    @property
    def approach(self) -> np.ndarray:
        """``(3,)`` unit approach axis (grasp +z) in the world frame."""
        return self.T_world_grasp[:3, 2].copy()

    @property
    def closing_axis(self) -> np.ndarray:
        """``(3,)`` unit closing axis (grasp +y) in the world frame (sign arbitrary: the hand is symmetric)."""
        return self.T_world_grasp[:3, 1].copy()
