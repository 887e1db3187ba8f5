"""A collision world built from what the cameras saw, for planning arm motions on a real robot.

A real robot has no simulated scene to check its motions against.  :class:`CollisionMap` turns
an observation into static collision geometry:

- the observed points above the table (:meth:`~bayesgrasp.planning.observation.Observation.table_views`:
  per view the table is fitted, the depth scale corrected, the crop applied and the table's points
  removed) are quantised onto a grid of ``voxel_size`` in the workspace frame (axis-aligned with
  the table), each occupied voxel grown by ``padding`` on every side (a box around a voxel grown
  by ``padding`` holds every point within ``padding`` of the voxel), and runs of voxels along x
  merged into one box, so a 1000-voxel cloud is a few hundred boxes;
- the table is the plane ``z = table_height`` of the workspace frame (the observation's
  convention: the table top at 0.05 m).

Unobserved space (``unknown=``): a depth camera sees surfaces, not volumes.  With
``unknown="free"`` (the default) only the seen surface's voxels are obstacles: an arm link cannot
cross a seen surface, but it may reach into an object's shadow (behind it as the cameras saw
it), which is right for grasping (the hand's pre-grasp is often there, and a single side view
shadows half of every object) and wrong where something unseen stands.  With
``unknown="occupied"`` the views are fused into a TSDF (:class:`~bayesgrasp.perception.tsdf.TSDFVolume`,
voxel ``voxel_size``, spanning the crop) and every voxel behind a surface or never seen
(``UNKNOWN`` or ``OCCUPIED``) above the table is an obstacle as well: conservative, the choice for
cluttered or partly seen scenes; grasps whose hand must enter an object's shadow then fail as
``"unreachable"``.  The TSDF grid is a cube of side ``max(high - low)``: keep the crop small.

The robot itself must not be an obstacle: the default crop is the 0.3 m workspace (the arms'
home configurations are outside it and out of the benchmark's views).  Where the cameras see the
arm (a wider crop), pass ``robot=`` an :class:`~bayesgrasp.sim.arm.Arm` set to the configuration
it had when the views were taken: every voxel within ``robot_clearance`` of its links or its
hand there is dropped (a self-filter; what stood that close to the robot is dropped with it).

:meth:`CollisionMap.add_to` puts the boxes into a :class:`~bayesgrasp.sim.world.World` as static
multi-box bodies (:meth:`~bayesgrasp.sim.world.World.add_boxes`: within PyBullet's limits of 16
shapes a compound and 128 links a body) and sets the world's table to the map's plane; the motion planner's
:meth:`~bayesgrasp.planning.motion.MotionPlanner.from_observation` does so in a fresh world that
holds only the arm, its hand and this geometry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pybullet

from bayesgrasp.geometry.transforms import check_transform
from bayesgrasp.perception.pointcloud import TABLE_HEIGHT, WORKSPACE_SIZE, as_points
from bayesgrasp.perception.table import correct_depth
from bayesgrasp.perception.tsdf import FREE, TSDFVolume
from bayesgrasp.planning.observation import Observation
from bayesgrasp.sim.arm import Arm
from bayesgrasp.sim.gripper import matrix_to_pose
from bayesgrasp.sim.world import World

__all__ = ["CollisionMap", "DEFAULT_HIGH", "DEFAULT_LOW", "drop_near_robot", "voxel_boxes"]

#: Default crop (workspace frame): the workspace cube from 5 mm above the table up to 0.30 m.
DEFAULT_LOW: tuple[float, float, float] = (0.0, 0.0, TABLE_HEIGHT + 0.005)
DEFAULT_HIGH: tuple[float, float, float] = (WORKSPACE_SIZE, WORKSPACE_SIZE, WORKSPACE_SIZE)
#: The largest TSDF grid ``unknown="occupied"`` builds (voxels per side).
MAX_TSDF_RESOLUTION = 160


def _positive(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return float(value)


def voxel_boxes(points: np.ndarray, voxel_size: float, padding: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes covering the voxels that hold ``points``, grown by ``padding``, runs along x merged.

    Args:
        points: (N, 3) points in the map frame (metres); N may be 0.
        voxel_size: grid spacing (> 0); voxel ``i`` spans ``[i, i + 1) * voxel_size`` on each axis.
        padding: growth on every side (>= 0).

    Returns:
        ``(centres (M, 3), half_extents (M, 3))`` float64, M <= the number of occupied voxels.
    """
    p = as_points(points, "points", allow_empty=True).astype(np.float64)
    v = _positive(voxel_size, "voxel_size")
    if isinstance(padding, bool) or not isinstance(padding, (int, float, np.floating, np.integer)) \
            or not (math.isfinite(padding) and padding >= 0):
        raise ValueError(f"padding must be finite and >= 0, got {padding!r}")
    if p.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    idx = np.unique(np.floor(p / v).astype(np.int64), axis=0)
    idx = idx[np.lexsort((idx[:, 0], idx[:, 1], idx[:, 2]))]  # by z, then y, then x
    new = np.ones(len(idx), dtype=bool)
    new[1:] = (idx[1:, 1] != idx[:-1, 1]) | (idx[1:, 2] != idx[:-1, 2]) | (idx[1:, 0] != idx[:-1, 0] + 1)
    starts = np.flatnonzero(new)
    x0 = idx[starts, 0]
    x1 = np.maximum.reduceat(idx[:, 0], starts)
    yz = idx[starts, 1:]
    centres = np.column_stack([(x0 + x1 + 1) * 0.5, yz + 0.5]) * v
    half = np.column_stack([(x1 - x0 + 1) * 0.5 * v, np.full((len(starts), 2), 0.5 * v)]) + padding
    return centres, half


def drop_near_robot(points: np.ndarray, T_world_map: np.ndarray, voxel_size: float, robot: Arm,
                    clearance: float) -> np.ndarray:
    """The (N, 3) map-frame ``points`` without those whose ``voxel_size`` voxel lies within ``clearance``
    (m) of the arm's links or its hand, where ``robot`` stands now.  Returns (M, 3), M <= N."""
    if not isinstance(robot, Arm):
        raise TypeError(f"robot must be a bayesgrasp.sim.arm.Arm, got {type(robot).__name__}")
    if not (isinstance(clearance, (int, float)) and math.isfinite(clearance) and clearance >= 0):
        raise ValueError(f"robot_clearance must be finite and >= 0, got {clearance!r}")
    p = as_points(points, "points", allow_empty=True).astype(np.float64)
    v = _positive(voxel_size, "voxel_size")
    if p.shape[0] == 0:
        return p
    idx, inverse = np.unique(np.floor(p / v).astype(np.int64), axis=0, return_inverse=True)
    centres = (idx + 0.5) * v @ T_world_map[:3, :3].T + T_world_map[:3, 3]
    _, quat = matrix_to_pose(T_world_map)
    c = robot.client
    # The probe shape stays in the robot's world: PyBullet's removeCollisionShape prints a warning.
    cube = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.5 * v] * 3, physicsClientId=c)
    near = np.array([any(pybullet.getClosestPoints(bodyA=b, bodyB=-1, distance=float(clearance),
                                                   collisionShapeB=cube, collisionShapePositionB=list(x),
                                                   collisionShapeOrientationB=list(quat), physicsClientId=c)
                         for b in (robot.body, robot.hand.body)) for x in centres])
    return p[~near[inverse.reshape(-1)]]


@dataclass(frozen=True, eq=False)
class CollisionMap:
    """Static collision boxes and a table plane, built from an observation (see the module docstring).

    Attributes:
        centres: (M, 3) box centres in the map frame (metres).
        half_extents: (M, 3) box half sides (voxel runs grown by ``padding``).
        T_world_map: (4, 4) the map frame (the observation's workspace frame) in the world.
        table_height: the table plane's height in the map frame (z up).
        voxel_size: grid spacing (m).
        padding: growth of every box (m).
        unknown: ``"free"`` or ``"occupied"``: what unobserved space counted as.
        n_points: observed points the boxes were built from (plus TSDF voxels with ``"occupied"``).
    """

    centres: np.ndarray
    half_extents: np.ndarray
    T_world_map: np.ndarray
    table_height: float
    voxel_size: float
    padding: float
    unknown: str
    n_points: int

    def __post_init__(self) -> None:
        c = np.asarray(self.centres, dtype=np.float64).reshape(-1, 3)
        h = np.asarray(self.half_extents, dtype=np.float64).reshape(-1, 3)
        if c.shape != h.shape or not (np.isfinite(c).all() and np.isfinite(h).all()) or (h <= 0).any():
            raise ValueError(f"centres and half_extents must be finite (M, 3) arrays with half_extents > 0, "
                             f"got {c.shape} and {h.shape}")
        object.__setattr__(self, "centres", c)
        object.__setattr__(self, "half_extents", h)
        object.__setattr__(self, "T_world_map", check_transform(self.T_world_map, "T_world_map").copy())
        if self.unknown not in ("free", "occupied"):
            raise ValueError(f"unknown must be 'free' or 'occupied', got {self.unknown!r}")
        if not math.isfinite(self.table_height):
            raise ValueError(f"table_height must be finite, got {self.table_height!r}")

    # ------------------------------------------------------------ builders
    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        *,
        voxel_size: float = 0.01,
        padding: float = 0.005,
        T_world_map: np.ndarray | None = None,
        table_height: float = TABLE_HEIGHT,
        unknown: str = "free",
        n_points: int | None = None,
    ) -> CollisionMap:
        """From an (N, 3) obstacle point cloud in the map frame (N may be 0: only the table)."""
        T = np.eye(4) if T_world_map is None else T_world_map
        p = as_points(points, "points", allow_empty=True)
        c, h = voxel_boxes(p, voxel_size, padding)
        return cls(c, h, T, float(table_height), float(voxel_size), float(padding), unknown,
                   int(p.shape[0]) if n_points is None else n_points)

    @classmethod
    def from_observation(
        cls,
        observation: Observation,
        *,
        voxel_size: float = 0.01,
        padding: float = 0.005,
        low: Sequence[float] = DEFAULT_LOW,
        high: Sequence[float] = DEFAULT_HIGH,
        table_height: float = TABLE_HEIGHT,
        unknown: Literal["free", "occupied"] = "free",
        table_seed: int | None = None,
        robot: Arm | None = None,
        robot_clearance: float = 0.02,
    ) -> CollisionMap:
        """The observation's points above the table (or also its unseen space), as boxes.

        Args:
            observation: the depth views (their points are in its workspace frame, which becomes
                the map frame; ``T_world_map = observation.T_world_workspace``).
            voxel_size: grid spacing, m (> 0).
            padding: safety margin every box is grown by, m (>= 0); the motion checks add their
                own ``collision_margin`` on the transit.
            low, high: (3,) crop in the workspace frame; nothing outside is an obstacle.
            table_height: the table plane (workspace z).
            unknown: ``"free"`` or ``"occupied"`` (fuse a TSDF; unseen and behind-surface space
                inside the crop is an obstacle).
            table_seed: the table fit's RANSAC seed (None: the fixed default).
            robot: the arm (in any world) at the configuration the views were taken in: voxels
                within ``robot_clearance`` (m) of it are dropped (:func:`drop_near_robot`); None:
                nothing is dropped.

        Raises:
            TypeError: ``observation`` is not an Observation.
            ValueError: a bad size, crop or ``unknown``; a TSDF grid above 160 voxels a side.
        """
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be a bayesgrasp.planning.Observation, got {type(observation).__name__}")
        v = _positive(voxel_size, "voxel_size")
        lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()) \
                or (hi <= lo).any():
            raise ValueError(f"low and high must be 3 finite numbers with high > low, got {low!r}, {high!r}")
        if unknown not in ("free", "occupied"):
            raise ValueError(f"unknown must be 'free' or 'occupied', got {unknown!r}")
        if not (isinstance(padding, (int, float)) and math.isfinite(padding) and padding >= 0):
            raise ValueError(f"padding must be finite and >= 0, got {padding!r}")
        views, tables = observation.table_views(low=tuple(lo), high=tuple(hi), table_height=table_height,
                                                table_seed=table_seed)
        parts = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in views]
        if unknown == "occupied":
            size = float((hi - lo).max())
            res = max(2, int(math.ceil(size / v)))
            if res > MAX_TSDF_RESOLUTION:
                raise ValueError(f"unknown='occupied' would fuse a {res}^3 TSDF (crop side {size:.3f} m / voxel "
                                 f"{v} m); keep it <= {MAX_TSDF_RESOLUTION}: shrink the crop or grow voxel_size")
            tsdf = TSDFVolume(res * v, res, origin=tuple(lo), behind_weight="linear")
            depth = np.stack([correct_depth(d, t) for d, t in zip(observation.depth, tables)])
            tsdf.integrate(depth, observation.K, observation.T_workspace_camera)
            centres = tsdf.voxel_centers().numpy().astype(np.float64)
            blocked = (tsdf.voxel_states().numpy() != FREE)
            c = centres[blocked]
            inside = ((c >= lo) & (c <= hi)).all(1) & (c[:, 2] - 0.5 * tsdf.voxel_size > table_height)
            parts.append(c[inside])
        points = np.concatenate(parts) if parts else np.zeros((0, 3))
        if robot is not None:
            points = drop_near_robot(points, observation.T_world_workspace, v, robot, robot_clearance)
        return cls.from_points(points, voxel_size=v, padding=padding, T_world_map=observation.T_world_workspace,
                               table_height=table_height, unknown=unknown)

    # ------------------------------------------------------------- queries
    @property
    def n_boxes(self) -> int:
        return int(self.centres.shape[0])

    def contains(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: which (N, 3) world points lie in a box (the table excluded)."""
        p = as_points(points_world, "points_world", allow_empty=True).astype(np.float64)
        T = np.linalg.inv(self.T_world_map)
        q = p @ T[:3, :3].T + T[:3, 3]
        if self.n_boxes == 0 or q.shape[0] == 0:
            return np.zeros(q.shape[0], dtype=bool)
        d = np.abs(q[:, None, :] - self.centres[None]) <= self.half_extents[None]
        return d.all(-1).any(-1)

    def add_to(self, world: World) -> list[int]:
        """Add the boxes to ``world`` as static bodies (role ``"fixture"``, up to 2048 boxes each,
        :meth:`~bayesgrasp.sim.world.World.add_boxes`) and move its table to the map's plane.

        Returns:
            the body ids ([] when there are no boxes: the table alone).
        """
        if not isinstance(world, World):
            raise TypeError(f"world must be a bayesgrasp.sim.world.World, got {type(world).__name__}")
        c = world.client
        T_table = self.T_world_map @ np.array([[1, 0, 0, WORKSPACE_SIZE / 2], [0, 1, 0, WORKSPACE_SIZE / 2],
                                               [0, 0, 1, self.table_height], [0, 0, 0, 1.0]])
        pos, quat = matrix_to_pose(T_table)
        pybullet.resetBasePositionAndOrientation(world.table_id, list(pos), list(quat), physicsClientId=c)
        if self.n_boxes == 0:
            return []
        pos, quat = matrix_to_pose(self.T_world_map)
        return world.add_boxes(self.half_extents, self.centres, pos, quat, role="fixture")
