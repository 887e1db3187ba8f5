"""The antipodal search: poses across opposite faces, inside the friction cone, clear of the table."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.benchmark.heuristic import antipodal_grasps
from bayesgrasp.geometry.transforms import quat_xyzw_to_matrix_np
from bayesgrasp.perception.antipodal import AntipodalPoses, antipodal_poses
from bayesgrasp.perception.pointcloud import TABLE_HEIGHT


def _slab_pair(gap: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two faces ``gap`` apart along x (normals out), 6 cm wide and 7 cm tall, on the table."""
    rng = np.random.default_rng(seed)
    pts, nrm = [], []
    for s in (-1.0, 1.0):
        p = rng.uniform([0.0, 0.12, TABLE_HEIGHT], [0.0, 0.18, TABLE_HEIGHT + 0.07], (800, 3))
        p[:, 0] = 0.15 + s * gap / 2
        pts.append(p)
        nrm.append(np.tile([s, 0.0, 0.0], (800, 1)))
    return np.concatenate(pts), np.concatenate(nrm)


def test_poses_close_across_the_faces_above_the_table() -> None:
    P, N = _slab_pair(0.04)
    poses = antipodal_poses(P, N, rng=0, n_samples=100)
    assert isinstance(poses, AntipodalPoses) and len(poses) > 20
    R = np.stack([quat_xyzw_to_matrix_np(q) for q in poses.quat_xyzw])
    assert np.all(np.abs(R[:, 0, 1]) > 0.99)  # closing axis (+y) along the faces' normal (x), within line_radius
    assert np.all(poses.score >= 0) and np.all(poses.score <= 1) and np.all(np.diff(poses.score) <= 0)
    assert np.all(poses.width >= 0.04) and np.all(poses.width <= 0.08)
    tips = poses.position + 0.05 * R[:, :, 2]  # fingertips at z = +0.05 in the grasp frame
    assert np.all(tips[:, 2] > TABLE_HEIGHT)


def test_too_wide_or_empty_clouds_give_no_pose_and_the_planner_wraps_the_same_search() -> None:
    P, N = _slab_pair(0.12)  # wider than the 8 cm opening
    assert len(antipodal_poses(P, N, rng=0, n_samples=100)) == 0
    assert len(antipodal_poses(np.zeros((0, 3)), np.zeros((0, 3)), rng=0)) == 0
    P, N = _slab_pair(0.05)
    poses = antipodal_poses(P, N, rng=3, n_samples=50)
    grasps = antipodal_grasps(P, N, rng=3, n_samples=50)
    assert len(grasps) == len(poses)
    np.testing.assert_array_equal(np.stack([g.T_world_grasp[:3, 3] for g in grasps]), poses.position)
    np.testing.assert_array_equal(np.array([g.score for g in grasps]), poses.score)
    with pytest.raises(ValueError, match="friction_angle"):
        antipodal_poses(P, N, rng=0, friction_angle=2.0)
