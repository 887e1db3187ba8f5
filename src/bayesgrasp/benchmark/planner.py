"""The planner interface of the clutter benchmark: observation -> ranked grasps.

A planner is any callable ``planner(observation) -> PlannerOutput`` (or a
sequence of :class:`Grasp`, which :func:`run_planner` ranks and times). The
benchmark loop only talks to planners through :func:`run_planner`, so this
project's MAP and prior-sampling planners and the baselines (the antipodal
heuristic, VGN) all run on exactly the same observations.

Grasp frame (the clutter protocol, Franka Panda hand): origin at the palm
centre between the fingers, +z the approach axis, +y the closing axis,
fingertips at z = +0.05 m. ``T_world_grasp`` maps grasp-frame points to the
world (workspace) frame.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from bayesgrasp.geometry.transforms import check_transform, matrix_to_quat_xyzw_np, quat_xyzw_to_matrix_np
from bayesgrasp.perception.depth import depth_to_points
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW, TABLE_HEIGHT, estimate_normals
from bayesgrasp.perception.table import ObjectDetection, TableEstimate, detect_in_views, table_points
from bayesgrasp.perception.tsdf import TSDFVolume

__all__ = [
    "Grasp",
    "Observation",
    "Planner",
    "PlannerOutput",
    "as_planner_output",
    "planner_name",
    "run_planner",
    "time_planner",
]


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


@dataclass(frozen=True)
class Grasp:
    """One parallel-jaw grasp in the world (workspace) frame.

    Attributes:
        position: ``(3,)`` grasp-frame origin (palm centre), metres.
        quat_xyzw: ``(4,)`` unit quaternion of ``R_world_grasp`` (x, y, z, w).
        width: opening the planner asks for (m), >= 0 (the lift test always
            spawns the hand fully open; the width is logged and used for filtering).
        score: planner confidence in [0, 1] (ranking key).
        planner: name of the planner that proposed it.
        success_probability: the planner's estimate of p(S = 1 | h, obs) in [0, 1] (the
            calibrated one for models that carry a calibrator), or NaN when it has none
            (VGN's quality, heuristics); logged as ``p_success``.
    """

    position: np.ndarray
    quat_xyzw: np.ndarray
    width: float
    score: float
    planner: str = ""
    success_probability: float = float("nan")

    def __post_init__(self) -> None:
        p = _vector(self.position, 3, "position")
        q = _vector(self.quat_xyzw, 4, "quat_xyzw")
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"quat_xyzw must be a unit quaternion (x, y, z, w), got norm {n:.6f}")
        if not (isinstance(self.width, (int, float, np.floating, np.integer)) and math.isfinite(self.width)):
            raise ValueError(f"width must be a finite number (m), got {self.width!r}")
        if self.width < 0:
            raise ValueError(f"width must be >= 0 (m), got {self.width}")
        if not (isinstance(self.score, (int, float, np.floating, np.integer)) and 0.0 <= self.score <= 1.0):
            raise ValueError(f"score must be a number in [0, 1], got {self.score!r}")
        if not isinstance(self.planner, str):
            raise TypeError(f"planner must be a str, got {type(self.planner).__name__}")
        sp = self.success_probability
        if not (isinstance(sp, (int, float, np.floating, np.integer)) and not isinstance(sp, bool)
                and (math.isnan(sp) or 0.0 <= sp <= 1.0)):
            raise ValueError(f"success_probability must be in [0, 1] or NaN, got {sp!r}")
        object.__setattr__(self, "success_probability", float(sp))
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "quat_xyzw", q / n)
        object.__setattr__(self, "width", float(self.width))
        object.__setattr__(self, "score", float(self.score))

    @classmethod
    def from_matrix(cls, T_world_grasp: object, width: float, score: float, planner: str = "") -> Grasp:
        """Build from a ``(4, 4)`` rigid transform ``T_world_grasp``.

        Raises:
            ValueError: not a rigid 4x4 transform (:func:`bayesgrasp.geometry.transforms.check_transform`).
        """
        T = check_transform(T_world_grasp, "T_world_grasp")
        return cls(T[:3, 3].copy(), matrix_to_quat_xyzw_np(T[:3, :3]), width, score, planner)

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)`` ``R_world_grasp``; columns are the grasp x, y (closing) and z (approach) axes."""
        return quat_xyzw_to_matrix_np(self.quat_xyzw)  # stored as a unit quaternion

    @property
    def T_world_grasp(self) -> np.ndarray:
        """``(4, 4)`` float64 grasp pose."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.position
        return T

    @property
    def approach(self) -> np.ndarray:
        """``(3,)`` unit approach axis (grasp +z) in the world frame."""
        return self.rotation[:, 2]

    @property
    def closing_axis(self) -> np.ndarray:
        """``(3,)`` unit closing axis (grasp +y) in the world frame (sign arbitrary: the hand is symmetric)."""
        return self.rotation[:, 1]


@dataclass(frozen=True)
class PlannerOutput:
    """Ranked grasps (best first) with their scores and the wall-clock planning time.

    Attributes:
        grasps: grasps sorted by non-increasing score.
        scores: ``(N,)`` float64, equal to ``[g.score for g in grasps]``.
        planning_time_s: time spent planning (s), >= 0.
    """

    grasps: tuple[Grasp, ...]
    scores: np.ndarray
    planning_time_s: float

    def __post_init__(self) -> None:
        grasps = tuple(self.grasps)
        for i, g in enumerate(grasps):
            if not isinstance(g, Grasp):
                raise TypeError(f"grasps[{i}] must be a Grasp, got {type(g).__name__}")
        s = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if s.shape[0] != len(grasps):
            raise ValueError(f"scores has {s.shape[0]} entries for {len(grasps)} grasps")
        if len(grasps) and not np.allclose(s, [g.score for g in grasps]):
            raise ValueError("scores must equal the grasps' scores")
        if np.any(np.diff(s) > 0):
            raise ValueError("grasps must be ranked by non-increasing score")
        t = self.planning_time_s
        if not (isinstance(t, (int, float, np.floating)) and math.isfinite(t) and t >= 0):
            raise ValueError(f"planning_time_s must be a finite number >= 0, got {t!r}")
        object.__setattr__(self, "grasps", grasps)
        object.__setattr__(self, "scores", s)
        object.__setattr__(self, "planning_time_s", float(t))

    def __len__(self) -> int:
        return len(self.grasps)

    @property
    def best(self) -> Grasp | None:
        """The top-ranked grasp, or None when the planner found none."""
        return self.grasps[0] if self.grasps else None


@dataclass
class Observation:
    """What a planner sees: fused depth views of the scene (world = workspace frame).

    Planners take the representation they need; each is computed once and cached
    (the TSDF for VGN, from the raw depth; the cropped point cloud with normals for
    the heuristic). The point cloud takes the table from the observation
    (:func:`bayesgrasp.perception.table.table_points`: per view a fitted table
    plane and the depth-scale factor ``k`` of dex noise, divided out; the factors
    land in ``metadata["table_scale"]``), and :meth:`is_empty` is the planning
    observation's decision (:func:`bayesgrasp.perception.table.detect_in_views`).

    Attributes:
        depths: ``(V, H, W)`` float32 z-depth in metres, NaN where missing.
        K: ``(3, 3)`` OpenCV intrinsics shared by the views.
        T_world_cameras: ``(V, 4, 4)`` camera-to-world transforms.
        table_height: table top z (m).
        truth: privileged simulator state (e.g. ``{"world": World, "gripper": Gripper}``)
            for scripted oracle planners in tests; real planners must ignore it.
        estimate_table: fit each view's table and correct its depth scale (default);
            False uses the known ``table_height`` as is.
        metadata: provenance; the point cloud adds ``"table_scale"`` (V factors) and
            ``"table"`` (per-view fit summaries).
    """

    depths: np.ndarray
    K: np.ndarray
    T_world_cameras: np.ndarray
    table_height: float = TABLE_HEIGHT
    truth: dict = field(default_factory=dict, repr=False)
    estimate_table: bool = True
    metadata: dict = field(default_factory=dict)
    _tsdf: TSDFVolume | None = field(default=None, init=False, repr=False)
    _cloud: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False)
    _views: tuple[list[np.ndarray], list[TableEstimate]] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        d = np.asarray(self.depths, dtype=np.float32)
        if d.ndim == 2:
            d = d[None]
        if d.ndim != 3:
            raise ValueError(f"depths must have shape (V, H, W) or (H, W), got {d.shape}")
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
        T = np.asarray(self.T_world_cameras, dtype=np.float64)
        if T.ndim == 2:
            T = T[None]
        if T.shape != (d.shape[0], 4, 4) or not np.isfinite(T).all():
            raise ValueError(
                f"T_world_cameras must be finite with shape ({d.shape[0]}, 4, 4) (one per view), got {T.shape}"
            )
        self.depths, self.K, self.T_world_cameras = d, K, T

    @property
    def n_views(self) -> int:
        return int(self.depths.shape[0])

    def tsdf(self) -> TSDFVolume:
        """The 40^3 TSDF of the 0.3 m workspace fused from every view (cached)."""
        if self._tsdf is None:
            vol = TSDFVolume()
            seen = self._views_with_depth()
            if seen.any():
                vol.integrate(self.depths[seen], self.K, self.T_world_cameras[seen])
            self._tsdf = vol
        return self._tsdf

    def _views_with_depth(self) -> np.ndarray:
        """``(V,)`` bool: views with at least one valid depth pixel (all-missing views carry nothing)."""
        d = self.depths.reshape(self.n_views, -1)
        return (np.isfinite(d) & (d > 0)).any(axis=1)

    def table_views(self) -> tuple[list[np.ndarray], list[TableEstimate]]:
        """Per view with depth: ``(N_i, 3)`` points above the table (cropped) and the view's table (cached).

        Records ``metadata["table_scale"]`` and ``metadata["table"]`` (views without depth are skipped).
        """
        if self._views is None:
            seen = self._views_with_depth()
            parts, tables = [], []
            for d, T in zip(self.depths[seen], self.T_world_cameras[seen]):
                p, table = table_points(d, self.K, T, table_height=self.table_height, estimate=self.estimate_table)
                parts.append(np.asarray(p, dtype=np.float64))
                tables.append(table)
            self.metadata["table_scale"] = [t.scale for t in tables]
            self.metadata["table"] = [t.summary() for t in tables]
            self._views = (parts, tables)
        return self._views

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(N, 3)`` and unit normals ``(N, 3)`` (facing their camera), cropped, table removed.

        Normals are estimated per view and oriented towards that view's camera,
        so they point out of the objects; each view's table is fitted, its depth
        scale corrected and the points within 5 mm of its plane dropped
        (:meth:`table_views`); the crop volume starts at z = 0.055.
        """
        if self._cloud is None:
            pts, nrm = [], []
            for p, table in zip(*self.table_views()):
                if p.shape[0] < 3:
                    continue
                pts.append(p)
                nrm.append(estimate_normals(p, camera_position=table.camera))
            if pts:
                self._cloud = (np.concatenate(pts), np.concatenate(nrm))
            else:
                self._cloud = (np.zeros((0, 3)), np.zeros((0, 3)))
        return self._cloud

    def detect_objects(self, min_points: int | None = None) -> ObjectDetection:
        """The "anything to grasp?" decision of :func:`~bayesgrasp.perception.table.detect_in_views`.

        Args:
            min_points: points an object needs above 1 cm (default the detector's, 10).
        """
        parts, tables = self.table_views()
        return detect_in_views(parts, tables, **({} if min_points is None else {"min_points": int(min_points)}))

    def is_empty(self, min_points: int | None = None) -> bool:
        """True when nothing is to grasp: no cluster above the table is an object (see :meth:`detect_objects`).

        The same decision as the planning observation's (``EmptyObservationError``),
        so a round never ends ``empty_observation`` while an object is in view.
        """
        return not self.detect_objects(min_points).found


@runtime_checkable
class Planner(Protocol):
    """Anything callable on an observation that returns ranked grasps.

    Implementations should set ``name`` (used in logs); plain functions work too.
    """

    def __call__(self, observation: Observation) -> PlannerOutput | Sequence[Grasp]: ...


def as_planner_output(result: PlannerOutput | Sequence[Grasp], planning_time_s: float) -> PlannerOutput:
    """Normalise a planner's return value: rank a bare sequence of grasps by score."""
    if isinstance(result, PlannerOutput):
        return result
    if result is None:
        raise TypeError("a planner must return a PlannerOutput or a sequence of Grasp, got None")
    grasps = sorted(result, key=lambda g: -g.score) if len(result) else []
    return PlannerOutput(tuple(grasps), np.array([g.score for g in grasps]), planning_time_s)


def run_planner(
    planner: Callable[[Observation], PlannerOutput | Sequence[Grasp]], observation: Observation
) -> PlannerOutput:
    """Call ``planner`` on ``observation``, timing it; always returns a ranked :class:`PlannerOutput`.

    A planner that reports its own ``planning_time_s`` keeps it (it may exclude
    work such as TSDF fusion shared by all planners); otherwise the wall clock
    of the call is used.
    """
    if not callable(planner):
        raise TypeError(f"planner must be callable, got {type(planner).__name__}")
    t0 = time.perf_counter()
    result = planner(observation)
    elapsed = time.perf_counter() - t0
    return as_planner_output(result, elapsed)


def time_planner(
    planner: Callable[[Observation], PlannerOutput | Sequence[Grasp]],
    observation: object,
    *,
    repeats: int = 20,
    warmup: int = 3,
) -> np.ndarray:
    """``(repeats,)`` planning times (s) of ``planner`` on one observation, after ``warmup`` calls.

    Each time is the planner's own ``planning_time_s`` (see :func:`run_planner`).
    Report the median and name the hardware: the numbers depend on the machine.
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got {repeats}, {warmup}")
    for _ in range(warmup):
        run_planner(planner, observation)  # type: ignore[arg-type]
    return np.array([run_planner(planner, observation).planning_time_s for _ in range(repeats)])  # type: ignore[arg-type]


def planner_name(planner: object) -> str:
    """A planner's ``name`` attribute, else its function / class name."""
    name = getattr(planner, "name", None)
    if isinstance(name, str) and name:
        return name
    return getattr(planner, "__name__", type(planner).__name__)
