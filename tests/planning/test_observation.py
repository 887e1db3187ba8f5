"""Observation: validation, point clouds in the workspace frame, simulator construction."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.perception.depth import Box, Plane, look_at, raycast_depth
from bayesgrasp.planning import EmptyObservationError, Observation

K = np.array([[270.0, 0.0, 160.0], [0.0, 270.0, 120.0], [0.0, 0.0, 1.0]])
BOX = Box((0.15, 0.15, 0.08), (0.05, 0.04, 0.06))


def view(eye) -> tuple[np.ndarray, np.ndarray]:
    T = look_at(eye, (0.15, 0.15, 0.05))
    depth, _ = raycast_depth([Plane(), BOX], K, T, 320, 240)
    return depth, T


def rigid(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_point_cloud_lies_on_the_box_in_the_crop():
    d, T = view((0.15, -0.3, 0.45))
    obs = Observation.from_depth(d, K, T)
    assert obs.depth.shape == (1, 240, 320) and obs.K.shape == (1, 3, 3) and obs.n_views == 1
    P = obs.point_cloud(2048, rng=0)
    assert P.shape == (2048, 3) and P.dtype == np.float32
    lo = np.array(BOX.center) - np.array(BOX.extent) / 2 - 1e-3
    hi = np.array(BOX.center) + np.array(BOX.extent) / 2 + 1e-3
    assert np.all((P >= lo) & (P <= hi))  # table removed, only the box is left
    assert P[:, 2].max() > 0.105  # the top face is seen
    assert np.array_equal(P, obs.point_cloud(2048, rng=0))


def test_two_views_merge_and_see_more():
    d1, T1 = view((0.15, -0.3, 0.45))
    d2, T2 = view((0.15, 0.6, 0.45))
    obs = Observation.from_depth([d1, d2], K, [T1, T2])
    P = obs.point_cloud(4096, rng=1)
    # The far side (y > 0.17) is visible only from the second camera.
    assert (P[:, 1] > 0.165).mean() > 0.1
    one = Observation.from_depth(d1, K, T1).point_cloud(4096, rng=1)
    assert (one[:, 1] > 0.175).mean() < 0.01


def test_workspace_frame_is_respected():
    """Moving the whole setup (cameras and workspace) leaves the workspace-frame cloud unchanged."""
    d, T = view((0.15, -0.3, 0.45))
    T_world_workspace = rigid(0.7, (0.5, -0.2, 0.8))
    moved = Observation.from_depth(d, K, T_world_workspace @ T, T_world_workspace=T_world_workspace)
    base = Observation.from_depth(d, K, T)
    assert np.allclose(moved.T_workspace_camera, base.T_workspace_camera, atol=1e-9)
    assert np.allclose(moved.point_cloud(512, rng=2), base.point_cloud(512, rng=2), atol=1e-5)


def test_bad_inputs_are_refused_with_names():
    d, T = view((0.15, -0.3, 0.45))
    with pytest.raises(ValueError, match="millimetres"):
        Observation.from_depth(d * 1000.0, K, T)
    mm = np.nan_to_num(d * 1000.0).astype(np.uint16)
    assert Observation.from_depth(mm, K, T, units="mm").depth.dtype == np.float32
    with pytest.raises(ValueError, match="T_world_camera"):
        Observation.from_depth(d, K, np.stack([T, T]))
    with pytest.raises(ValueError, match="K"):
        Observation.from_depth(d, K[:2], T)
    bad = T.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="T_world_camera"):
        Observation.from_depth(d, K, bad)
    with pytest.raises(ValueError, match="T_world_workspace"):
        Observation.from_depth(d, K, T, T_world_workspace=np.eye(3))


def test_empty_scene_raises_a_clear_error():
    T = look_at((0.15, -0.3, 0.45), (0.15, 0.15, 0.05))
    depth, _ = raycast_depth([Plane()], K, T, 320, 240)
    with pytest.raises(EmptyObservationError, match="workspace crop"):
        Observation.from_depth(depth, K, T).point_cloud(rng=0)


def test_from_world_renders_the_simulator():
    pytest.importorskip("pybullet")
    from bayesgrasp.sim.camera import CameraIntrinsics
    from bayesgrasp.sim.world import World

    with World() as world:
        world.add_box((0.02, 0.03, 0.025), (0.15, 0.15, 0.075), role="object")
        obs = Observation.from_world(world, intrinsics=CameraIntrinsics.benchmark().scaled(0.5))
    P = obs.point_cloud(1024, rng=0)
    assert np.all(np.abs(P[:, 0] - 0.15) <= 0.021) and np.all(np.abs(P[:, 1] - 0.15) <= 0.031)
    assert np.all(P[:, 2] <= 0.101)


def test_each_planner_representation_is_computed_once_and_empty_views_are_skipped():
    d, T = view((0.15, -0.3, 0.45))
    obs = Observation(np.stack([d, np.full_like(d, np.nan)]), K, np.stack([T, T]))  # one view saw nothing
    assert obs.views_with_depth().tolist() == [True, False]
    assert not obs.is_empty() and len(obs.metadata["table_scale"]) == 1
    pts, nrm = obs.points_with_normals()
    assert pts.shape == nrm.shape and pts.shape[0] > 100 and pts.dtype == np.float64
    assert obs.points_with_normals()[0] is pts and obs.tsdf() is obs.tsdf()  # cached
    assert obs.table_views()[0][0] is obs.table_views()[0][0]
    one = Observation(d, K, T)
    assert np.array_equal(obs.point_cloud(512, rng=3), one.point_cloud(512, rng=3))
    assert np.array_equal(obs.tsdf().tsdf.numpy(), one.tsdf().tsdf.numpy())
    only = obs.depth_views_only()
    assert only.n_views == 1 and one.depth_views_only() is one
    with pytest.raises(ValueError, match="no valid pixel"):
        Observation(np.full_like(d, np.nan), K, T)
