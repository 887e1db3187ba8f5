"""The antipodal heuristic (no learning) as a benchmark planner.

The search itself (contact pairs in the friction cone, frames, the deepest collision-free
placement, the antipodality score) is :func:`bayesgrasp.perception.antipodal.antipodal_poses`;
this module wraps its poses as :class:`~bayesgrasp.benchmark.planner.Grasp` objects and the
planner the benchmark runs.
"""

from __future__ import annotations

import time

import numpy as np

from bayesgrasp.benchmark.planner import Grasp, Observation, PlannerOutput
from bayesgrasp.perception.antipodal import HandGeometry, antipodal_poses
from bayesgrasp.perception.pointcloud import TABLE_HEIGHT
from bayesgrasp.rng import NumpySeedLike, numpy_rng

__all__ = ["AntipodalHeuristicPlanner", "HandGeometry", "antipodal_grasps"]


def antipodal_grasps(points: np.ndarray, normals: np.ndarray, *, rng: NumpySeedLike, planner: str = "antipodal",
                     **kwargs: object) -> list[Grasp]:
    """Collision-free antipodal grasps on a point cloud, best first (:func:`antipodal_poses` as grasps).

    Args:
        points: ``(N, 3)`` world points (table removed).
        normals: ``(N, 3)`` unit normals pointing out of the objects.
        rng: numpy Generator or int seed (contact sampling, cloud subsampling).
        planner: the name the grasps carry.
        **kwargs: the search's options (:func:`~bayesgrasp.perception.antipodal.antipodal_poses`).

    Returns:
        Grasps with ``score`` = antipodality in [0, 1], sorted best first; at most one per sampled contact.
    """
    poses = antipodal_poses(points, normals, rng=rng, **kwargs)  # type: ignore[arg-type]
    return [Grasp.from_pose(poses.position[k], poses.quat_xyzw[k], float(poses.width[k]), float(poses.score[k]),
                            planner) for k in range(len(poses))]


class AntipodalHeuristicPlanner:
    """The antipodal heuristic as a benchmark planner (see :func:`antipodal_grasps`).

    Args:
        seed: int or numpy Generator; the planner keeps one generator, so a new
            planner with the same seed replays the same grasps on the same
            observations.
        max_grasps: keep at most this many grasps (best first).
        **kwargs: passed to :func:`antipodal_grasps`.
    """

    name = "antipodal"

    def __init__(self, seed: NumpySeedLike, *, max_grasps: int | None = 50, **kwargs: object) -> None:
        self.rng = numpy_rng(seed)
        self.max_grasps = max_grasps
        self.kwargs = kwargs

    def plan_points(self, points: np.ndarray, normals: np.ndarray, table_height: float = TABLE_HEIGHT) -> PlannerOutput:
        """Ranked grasps for ``(N, 3)`` points with ``(N, 3)`` outward normals."""
        t0 = time.perf_counter()
        grasps = antipodal_grasps(points, normals, rng=self.rng, table_height=table_height,
                                  planner=self.name, **self.kwargs)
        if self.max_grasps is not None:
            grasps = grasps[: self.max_grasps]
        return PlannerOutput(tuple(grasps), np.array([g.score for g in grasps]), time.perf_counter() - t0)

    def __call__(self, observation: Observation) -> PlannerOutput:
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be an Observation, got {type(observation).__name__}")
        t0 = time.perf_counter()
        points, normals = observation.points_with_normals()
        out = self.plan_points(points, normals, TABLE_HEIGHT)
        return PlannerOutput(out.grasps, out.scores, time.perf_counter() - t0)
