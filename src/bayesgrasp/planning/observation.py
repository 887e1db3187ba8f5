"""What a planner sees: depth image(s), intrinsics and camera poses.

:class:`Observation` is a plain, real-robot-friendly container: V depth images
(float32 metres; missing pixels NaN after validation by
:func:`bayesgrasp.perception.depth.validate_depth`), their OpenCV intrinsics K
and camera poses ``T_world_camera``, plus ``T_world_workspace``: where the
0.3 m workspace cube (the frame the networks were trained in; its origin a
corner of the cube, table top at z = 0.05) sits in the robot's world frame.
In simulation the world frame *is* the workspace frame (the default,
identity).  Grasps are planned in the workspace frame and reported in the
world frame.

:meth:`Observation.point_cloud` turns it into the network input P with the
pipeline of the dataset engine (``bayesgrasp.data.generation``):
back-project each view, crop to the protocol's volume, drop the table,
voxel-downsample, merge the views, resample to ``n_points``. By default the
table is taken from the observation (:mod:`bayesgrasp.perception.table`): each
view's table plane is fitted, the view's depth-scale error ``k`` (dex noise
multiplies a whole image by one factor) is read off it and divided out, and
the table is removed relative to the fitted plane; the factors are recorded in
``metadata["table_scale"]`` (per view) and ``metadata["table"]``.
``estimate_table=False`` restores the known-height pipeline. With noise-free
depth both give the same cloud up to points within a hair of the 5 mm cut.

Nothing to grasp is explicit: when no cluster of points stands clearly above
the table (:func:`~bayesgrasp.perception.table.detect_objects`: a stray pixel or
noise speckle is not an object, a 2 cm box is) :meth:`Observation.point_cloud`
raises :class:`EmptyObservationError` with ``reason="nothing_to_grasp"``.

Build one from arrays (:meth:`Observation.from_depth`), from a live simulator
world (:meth:`Observation.from_world`) or from a stored scene
(:meth:`Observation.from_scene`, which rebuilds it in a private world).

It is the one observation type: the clutter benchmark renders its views into it
and every planner takes it, each using the representation it needs, computed once
and cached: :meth:`point_cloud` (the grasp model's input), :meth:`tsdf` (VGN),
:meth:`points_with_normals` (the antipodal heuristic); :meth:`is_empty` is the
round's "anything to grasp?". Privileged simulator state is never part of it
(the benchmark hands it to oracle planners explicitly,
:class:`bayesgrasp.benchmark.planner.SimulatorState`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bayesgrasp.geometry.transforms import invert_transform
from bayesgrasp.perception.depth import (
    check_intrinsics,
    check_transform,
    validate_depth,
)
from bayesgrasp.perception.pointcloud import (
    CROP_HIGH,
    CROP_LOW,
    N_POINTS,
    TABLE_HEIGHT,
    estimate_normals,
    resample_points,
    voxel_downsample,
)
from bayesgrasp.perception.table import (
    DETECTION_VOXEL,
    ObjectDetection,
    TableEstimate,
    _detect_in_voxel_views,
    _voxel_views,
    detect_in_views,
    table_points,
)
from bayesgrasp.perception.tsdf import TSDFVolume
from bayesgrasp.rng import NumpySeedLike, numpy_rng

__all__ = ["EmptyObservationError", "Observation"]


class EmptyObservationError(ValueError):
    """Nothing to grasp: no object stands above the table in the observation.

    Attributes:
        reason: ``"nothing_to_grasp"`` (points remain, but no cluster is an object),
            ``"no_points"`` (nothing left after crop and table removal),
            ``"no_depth"`` (no valid pixel at all) or ``"no_occupancy"`` (the
            occupancy network sees no matter: the grasp prior cannot be sampled).
        detection: the :class:`~bayesgrasp.perception.table.ObjectDetection`, when one was made.
    """

    def __init__(self, message: str, *, reason: str = "nothing_to_grasp",
                 detection: ObjectDetection | None = None) -> None:
        super().__init__(message)
        self.reason = reason
        self.detection = detection


def _as_array(x: Any) -> np.ndarray:
    """numpy view of an array-like; a torch tensor is detached and moved to the CPU first."""
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


@dataclass(frozen=True, eq=False)
class Observation:
    """V depth views of one scene.

    Attributes:
        depth: (V, H, W) float32 metres, NaN = missing (validated copy).
        K: (V, 3, 3) float64 intrinsics (one K is broadcast to every view).
        T_world_camera: (V, 4, 4) float64 camera poses (OpenCV: x right, y down, z forward).
        T_world_workspace: (4, 4) float64 pose of the workspace frame in the world.
        metadata: free-form provenance (scene seed, renderer, ...); :meth:`point_cloud`
            adds ``"table_scale"`` (the V depth-scale factors) and ``"table"``.
        estimate_table: default of :meth:`point_cloud`'s ``estimate_table`` (fit each
            view's table and correct its depth scale); False = the known table height.

    At least one pixel of one view must be valid (:func:`~bayesgrasp.perception.depth.validate_depth`);
    a single view may be all missing (it carries nothing and is skipped where it matters).
    """

    depth: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    T_world_workspace: np.ndarray = field(default_factory=lambda: np.eye(4))
    metadata: dict[str, Any] = field(default_factory=dict)
    estimate_table: bool = True
    _cache: dict[Any, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        depth = _as_array(self.depth) if not isinstance(self.depth, np.ndarray) else self.depth
        if depth.ndim == 2:
            depth = depth[None]
        depth = validate_depth(depth, name="depth")
        v = depth.shape[0]
        K = check_intrinsics(self.K, "K").numpy()
        if K.ndim == 2:
            K = np.broadcast_to(K, (v, 3, 3)).copy()
        T = check_transform(self.T_world_camera, "T_world_camera").numpy()
        if T.ndim == 2:
            T = T[None]
        if K.shape[0] != v:
            raise ValueError(f"K must be (3, 3) or ({v}, 3, 3) for {v} depth view(s), got {K.shape}")
        if T.shape[0] != v:
            raise ValueError(f"T_world_camera must be (4, 4) or ({v}, 4, 4) for {v} depth view(s), got {T.shape}")
        T_ww = check_transform(self.T_world_workspace, "T_world_workspace").numpy()
        if T_ww.ndim != 2:
            raise ValueError(f"T_world_workspace must be one (4, 4) transform, got {T_ww.shape}")
        if not isinstance(self.metadata, dict):
            raise TypeError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        if not isinstance(self.estimate_table, (bool, np.bool_)):
            raise TypeError(f"estimate_table must be a bool, got {self.estimate_table!r}")
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_world_camera", T)
        object.__setattr__(self, "T_world_workspace", T_ww)

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_depth(
        cls,
        depth: np.ndarray | Sequence[np.ndarray],
        K: np.ndarray,
        T_world_camera: np.ndarray | Sequence[np.ndarray],
        *,
        units: str = "m",
        T_world_workspace: np.ndarray | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> Observation:
        """From raw camera output: (H, W) or (V, H, W) depth (metres, or ``units="mm"`` uint16)."""
        d = np.stack([_as_array(x) for x in depth]) if isinstance(depth, (list, tuple)) else _as_array(depth)
        d = validate_depth(d, units=units, name="depth")  # type: ignore[arg-type]
        T = np.stack([_as_array(t) for t in T_world_camera]) if isinstance(T_world_camera, (list, tuple)) else T_world_camera
        return cls(d, K, T, np.eye(4) if T_world_workspace is None else T_world_workspace, dict(metadata or {}))

    @classmethod
    def from_world(
        cls,
        world: Any,
        T_world_camera: np.ndarray | Sequence[np.ndarray] | None = None,
        *,
        intrinsics: Any | None = None,
        noise: Callable[[np.ndarray, np.random.Generator], np.ndarray] | None = None,
        rng: NumpySeedLike | None = None,
    ) -> Observation:
        """Render a live :class:`~bayesgrasp.sim.world.World` (world = workspace frame).

        Args:
            world: the simulator world, objects settled.
            T_world_camera: one (4, 4) pose or a list; default GIGA's single
                side view (:func:`bayesgrasp.sim.camera.side_view`).
            intrinsics: a :class:`~bayesgrasp.sim.camera.CameraIntrinsics`
                (default the benchmark camera).
            noise: e.g. :func:`bayesgrasp.sim.noise.dex`, called as
                ``noise(depth, rng)`` per view; needs ``rng``.
        """
        from bayesgrasp.sim.camera import CameraIntrinsics, render, side_view

        K = CameraIntrinsics.benchmark() if intrinsics is None else intrinsics
        if T_world_camera is None:
            poses = [side_view()]
        elif isinstance(T_world_camera, np.ndarray) and T_world_camera.ndim == 2:
            poses = [T_world_camera]
        else:
            poses = list(T_world_camera)
        if noise is not None and rng is None:
            raise TypeError("noise needs rng (a numpy Generator or int seed)")
        gen = numpy_rng(rng) if rng is not None else None
        depths = []
        for T in poses:
            d = render(world, K, T).depth
            if noise is not None:
                d = noise(d, gen)
            depths.append(np.asarray(d, dtype=np.float32))
        return cls(np.stack(depths), K.K, np.stack(poses), np.eye(4), {"source": "simulation"})

    @classmethod
    def from_scene(
        cls,
        record: Any,
        T_world_camera: np.ndarray | Sequence[np.ndarray] | None = None,
        *,
        intrinsics: Any | None = None,
        renderer: str = "tiny",
        noise: Callable[[np.ndarray, np.random.Generator], np.ndarray] | None = None,
        rng: NumpySeedLike | None = None,
    ) -> Observation:
        """Rebuild a :class:`~bayesgrasp.sim.scenes.SceneRecord` in a private world and render it."""
        from bayesgrasp.sim.world import World

        with World(renderer=renderer) as world:
            record.build(world)
            obs = cls.from_world(world, T_world_camera, intrinsics=intrinsics, noise=noise, rng=rng)
        obs.metadata.update({"source": "scene", "scene_seed": getattr(record, "seed", None)})
        return obs

    # ----------------------------------------------------------------- frames
    @property
    def n_views(self) -> int:
        return int(self.depth.shape[0])

    @property
    def T_workspace_world(self) -> np.ndarray:
        """(4, 4) inverse of ``T_world_workspace``."""
        return invert_transform(self.T_world_workspace)

    @property
    def T_workspace_camera(self) -> np.ndarray:
        """(V, 4, 4) camera poses in the workspace frame."""
        return self.T_workspace_world[None] @ self.T_world_camera

    # ------------------------------------------------------------- perception
    def table_views(
        self,
        *,
        low: Sequence[float] = CROP_LOW,
        high: Sequence[float] = CROP_HIGH,
        table_height: float = TABLE_HEIGHT,
        estimate_table: bool | None = None,
        table_seed: int | None = None,
    ) -> tuple[list[np.ndarray], list[TableEstimate]]:
        """Per view with depth: ``(N_i, 3)`` float32 points above the table (cropped, workspace frame) and its table.

        Records ``metadata["table_scale"]`` (the depth-scale factors of the views with
        depth) and ``metadata["table"]`` (per-view summaries, fallbacks included).

        Args:
            low, high: crop volume (workspace frame).
            table_height: the known table height (workspace frame).
            estimate_table: fit each view's table and correct its depth scale;
                False uses the known table as is; None (default) = :attr:`estimate_table`.
            table_seed: RANSAC seed (None: a fixed seed, so the call is deterministic
                and leaves the caller's random stream alone).

        Each view's table is fitted on every pixel, as the data generation configs fit it
        (:data:`~bayesgrasp.perception.table.FAST_TABLE_FIT`, a third of the cost, is not the
        default: docs/BENCHMARKS.md section 12.8).
        The result of each setting is computed once and cached (the arrays are shared: do
        not modify them in place).
        """
        if estimate_table is None:
            estimate_table = bool(self.estimate_table)
        key = ("table_views", tuple(map(float, low)), tuple(map(float, high)), float(table_height),
               bool(estimate_table), table_seed)
        if table_seed is not None and not isinstance(table_seed, int):
            key = None  # a Generator: its stream moves on, nothing to cache
        if key is not None and key in self._cache:
            parts, tables = self._cache[key]
        else:
            parts, tables = [], []
            seen = self.views_with_depth()  # an all-missing view carries nothing
            for d, K, T in zip(self.depth[seen], self.K[seen], self.T_workspace_camera[seen]):
                p, table = table_points(d, K, T, rng=table_seed, low=low, high=high, table_height=table_height,
                                        estimate=estimate_table)
                parts.append(p)
                tables.append(table)
            if key is not None:
                self._cache[key] = (parts, tables)
        self.metadata["table_scale"] = [t.scale for t in tables]
        self.metadata["table"] = [t.summary() for t in tables]
        return list(parts), list(tables)

    def detect_objects(self, **options: Any) -> ObjectDetection:
        """Is there anything to grasp? :func:`~bayesgrasp.perception.table.detect_in_views` on :meth:`table_views`.

        Args:
            **options: :meth:`table_views` options (``low``, ``high``, ``table_height``,
                ``estimate_table``, ``table_seed``) and detection options
                (``min_points``, ``min_height``, ``min_size``, ``cluster_radius``).
        """
        view_keys = {"low", "high", "table_height", "estimate_table", "table_seed"}
        parts, tables = self.table_views(**{k: v for k, v in options.items() if k in view_keys})
        return detect_in_views(parts, tables, **{k: v for k, v in options.items() if k not in view_keys})

    def is_empty(self, min_points: int | None = None) -> bool:
        """True when nothing is to grasp: no cluster above the table is an object (:meth:`detect_objects`).

        The same decision as :meth:`point_cloud`'s (``EmptyObservationError``), so a
        benchmark round never ends ``empty_observation`` while an object is in view.

        Args:
            min_points: points an object needs above 1 cm (default the detector's, 10).
        """
        return not self.detect_objects(**({} if min_points is None else {"min_points": int(min_points)})).found

    def views_with_depth(self) -> np.ndarray:
        """``(V,)`` bool: the views with at least one valid depth pixel."""
        return np.isfinite(self.depth).reshape(self.n_views, -1).any(axis=1)

    def depth_views_only(self) -> Observation:
        """This observation without its all-missing views (``self`` when every view has depth)."""
        seen = self.views_with_depth()
        if seen.all():
            return self
        return Observation(self.depth[seen], self.K[seen], self.T_world_camera[seen], self.T_world_workspace,
                           dict(self.metadata), self.estimate_table)

    def tsdf(self) -> TSDFVolume:
        """The 40^3 TSDF of the 0.3 m workspace cube fused from every view with depth (cached; VGN's input)."""
        if "tsdf" not in self._cache:
            vol = TSDFVolume()
            seen = self.views_with_depth()
            vol.integrate(self.depth[seen], self.K[seen], self.T_workspace_camera[seen])
            self._cache["tsdf"] = vol
        return self._cache["tsdf"]

    def points_with_normals(self) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(N, 3)`` and unit normals ``(N, 3)`` float64, workspace frame, cropped, table removed (cached).

        The points of :meth:`table_views` (default crop, each view's table fitted unless
        :attr:`estimate_table` is False); normals are estimated per view and oriented
        towards that view's camera, so they point out of the objects; views with fewer
        than 3 points are skipped. The antipodal heuristic's input.
        """
        if "points_with_normals" not in self._cache:
            pts, nrm = [], []
            for p, table in zip(*self.table_views()):
                if p.shape[0] < 3:
                    continue
                p = np.asarray(p, dtype=np.float64)
                pts.append(p)
                nrm.append(estimate_normals(p, camera_position=table.camera))
            self._cache["points_with_normals"] = (np.concatenate(pts), np.concatenate(nrm)) if pts \
                else (np.zeros((0, 3)), np.zeros((0, 3)))
        return self._cache["points_with_normals"]

    def point_cloud(
        self,
        n_points: int = N_POINTS,
        *,
        rng: NumpySeedLike,
        voxel_size: float = 0.003,
        low: Sequence[float] = CROP_LOW,
        high: Sequence[float] = CROP_HIGH,
        table_height: float = TABLE_HEIGHT,
        estimate_table: bool | None = None,
        table_seed: int | None = None,
        require_object: bool = True,
    ) -> np.ndarray:
        """The network input P: (n_points, 3) float32 in the workspace frame.

        Args:
            n_points: output size.
            rng: the resampling seed (the table fit has its own ``table_seed``).
            voxel_size: per-view voxel downsampling (m).
            low, high, table_height, estimate_table, table_seed: see :meth:`table_views`.
            require_object: raise :class:`EmptyObservationError` when
                :func:`~bayesgrasp.perception.table.detect_objects` finds no object
                (default); False only refuses an empty cloud.

        Raises:
            EmptyObservationError: nothing to grasp (``reason`` says which case).
        """
        if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size must be finite and > 0, got {voxel_size!r}")
        views, tables = self.table_views(low=low, high=high, table_height=table_height,
                                         estimate_table=estimate_table, table_seed=table_seed)
        where = f"(low={tuple(low)}, high={tuple(high)}, table z={table_height}, table scale per view " \
                f"{[round(t.scale, 4) for t in tables]})"
        if not any(p.shape[0] for p in views):
            raise EmptyObservationError(
                f"nothing to grasp: no observed point lies inside the workspace crop above the table {where}",
                reason="no_points",
            )
        detection_voxels = None
        if require_object:
            detection_voxels = _voxel_views(views, DETECTION_VOXEL)
            found = _detect_in_voxel_views(detection_voxels, tables)
            if not found.found:
                raise EmptyObservationError(
                    f"nothing to grasp: no object stands above the table {where}: {found.describe()}",
                    reason="nothing_to_grasp", detection=found,
                )
        # The detection's voxels are the cloud's when the voxel sizes agree (the default): made once.
        reuse = detection_voxels is not None and voxel_size is not None and float(voxel_size) == DETECTION_VOXEL
        parts = []
        for i, p in enumerate(views):
            if p.shape[0] == 0:
                continue
            if reuse:
                p = detection_voxels[i]
            elif voxel_size is not None:
                p = voxel_downsample(p, float(voxel_size))
            parts.append(np.asarray(p, dtype=np.float64))
        points = np.concatenate(parts)
        return resample_points(points, n_points, rng=numpy_rng(rng)).astype(np.float32)
