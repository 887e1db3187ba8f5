"""Scene figures: grasp projection onto pixels, gripper geometry, image and workspace figures."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from matplotlib.collections import LineCollection

from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix, top_down_angle_to_quat_xyzw
from bayesgrasp.perception.depth import Box, Plane, raycast_depth
from bayesgrasp.viz import (
    gripper_segments,
    project_grasp_origins,
    project_gripper_segments,
    project_points,
    scene_figure,
    workspace_figure,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def _top_down_camera(height: float = 0.6) -> np.ndarray:
    """Camera above the workspace centre looking down: camera x = world x, y = -world y, z = -world z."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.15, 0.15, height]
    return T


def _top_down_grasp(x: float, y: float, z: float, angle: float) -> np.ndarray:
    """T_world_grasp of a top-down grasp, built with the project's rotation conventions."""
    q = top_down_angle_to_quat_xyzw(torch.tensor(angle, dtype=torch.float64))
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(q).numpy()
    T[:3, 3] = [x, y, z]
    return T


def _random_poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = quat_xyzw_to_matrix(torch.from_numpy(q)).numpy()
    T[:, :3, 3] = rng.uniform(0.0, 0.3, size=(n, 3))
    return T


def test_grasp_at_known_pose_lands_on_expected_pixel():
    T_cam = _top_down_camera()
    grasps = np.stack([_top_down_grasp(0.15, 0.15, 0.1, 0.0), _top_down_grasp(0.25, 0.10, 0.1, 0.7)])
    uv, z = project_grasp_origins(grasps, K, T_cam)
    # Camera coordinates of (0.25, 0.10, 0.1): X = 0.1, Y = 0.05, Z = 0.5.
    assert np.allclose(uv, [[320.0, 240.0], [420.0, 290.0]], atol=1e-9)
    assert np.allclose(z, [0.5, 0.5])


def test_projected_fingertips_of_a_top_down_grasp():
    T_cam = _top_down_camera()
    G = _top_down_grasp(0.15, 0.15, 0.2, 0.0)  # closing axis grasp y = world -y
    seg = project_gripper_segments(G, K, T_cam, widths=0.04)
    assert seg.shape == (1, 4, 2, 2)
    tip_minus_y, tip_plus_y = seg[0, 1, 1], seg[0, 2, 1]
    # grasp (0, -0.02, 0.05) -> world (0.15, 0.17, 0.15) -> camera (0, -0.02, 0.45)
    assert np.allclose(tip_minus_y, [320.0, 240.0 - 500.0 * 0.02 / 0.45], atol=1e-9)
    assert np.allclose(tip_plus_y, [320.0, 240.0 + 500.0 * 0.02 / 0.45], atol=1e-9)
    # the approach line goes back up towards the camera, so it projects onto the centre pixel
    assert np.allclose(seg[0, 3], [[320.0, 240.0], [320.0, 240.0]], atol=1e-9)


def test_points_behind_the_camera_have_no_pixel():
    uv, z = project_points(np.array([[0.15, 0.15, 1.0], [0.15, 0.15, 0.0]]), K, _top_down_camera())
    assert np.isnan(uv[0]).all() and z[0] < 0
    assert np.allclose(uv[1], [320.0, 240.0])


def test_gripper_segments_geometry_on_random_poses():
    T = _random_poses(20, seed=0)
    w = np.linspace(0.01, 0.08, 20)
    seg = gripper_segments(T, w, finger_depth=0.05)
    origin, approach, closing = T[:, :3, 3], T[:, :3, 2], T[:, :3, 1]
    palm, f_minus, f_plus, line = seg[:, 0], seg[:, 1], seg[:, 2], seg[:, 3]
    assert np.allclose(palm.mean(axis=1), origin)
    assert np.allclose(np.linalg.norm(f_plus[:, 1] - f_minus[:, 1], axis=1), w)  # tips are w apart
    assert np.allclose(np.einsum("ni,ni->n", f_plus[:, 1] - f_minus[:, 1], closing), w)  # along +y
    assert np.allclose(np.einsum("ni,ni->n", f_plus[:, 1] - origin, approach), 0.05)  # tips at z = +0.05
    assert np.allclose(line[:, 1], origin - 0.05 * approach)  # the hand comes from -z
    default = gripper_segments(T[0])
    assert np.linalg.norm(default[0, 2, 1] - default[0, 1, 1]) == pytest.approx(0.08)


def test_gripper_segments_reject_bad_input():
    T = _random_poses(3, seed=1)
    with pytest.raises(ValueError, match="widths"):
        gripper_segments(T, [0.01, 0.02, 0.09])
    with pytest.raises(ValueError, match="widths"):
        gripper_segments(T, [0.01, 0.02])
    with pytest.raises(ValueError, match="finger_depth"):
        gripper_segments(T, finger_depth=-0.05)
    bad = T.copy()
    bad[0, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="T_world_grasp"):
        gripper_segments(bad)
    with pytest.raises(ValueError, match="T_world_grasp"):
        gripper_segments(T[:, :3])


def _scene(width: int = 96, height: int = 72):
    K_small = np.array([[110.0, 0.0, width / 2 - 0.5], [0.0, 110.0, height / 2 - 0.5], [0.0, 0.0, 1.0]])
    T_cam = _top_down_camera(0.5)
    shapes = [Plane(), Box((0.15, 0.15, 0.09), (0.05, 0.04, 0.08), 0.3)]
    depth, ids = raycast_depth(shapes, K_small, T_cam, width, height)
    palette = np.array([[200, 180, 150], [200, 60, 60]], dtype=np.uint8)
    rgb = palette[np.clip(ids, 0, None)]
    depth[:4, :4] = 0.0  # a patch of missing depth
    return depth, rgb, K_small, T_cam


def test_scene_figure_draws_grasps_where_they_project(tmp_path):
    depth, rgb, K_small, T_cam = _scene()
    grasps = np.stack([_top_down_grasp(0.15, 0.15, 0.18, 0.3 + math.pi / 2), _top_down_grasp(0.1, 0.2, 0.1, 0.0)])
    samples = np.random.default_rng(2).normal([0.15, 0.15, 0.13], 0.01, size=(50, 3))
    fig = scene_figure(depth, rgb, K=K_small, T_world_camera=T_cam, grasps=grasps, scores=[0.2, 0.9],
                       widths=[0.04, 0.06], sample_positions=samples, path=tmp_path / "scene.png")
    assert (tmp_path / "scene.png").read_bytes()[:8] == PNG_MAGIC
    ax_depth, ax_rgb = fig.axes[0], fig.axes[1]
    shown = ax_depth.images[0].get_array()
    assert np.ma.is_masked(shown) and shown.mask[:4, :4].all() and not shown.mask[10:, 10:].any()
    want = project_gripper_segments(grasps, K_small, T_cam, [0.04, 0.06])
    for ax in (ax_depth, ax_rgb):
        drawn = [c for c in ax.collections if isinstance(c, LineCollection)]
        assert len(drawn) == 2
        # lowest score first, the best (index 1) last and twice as thick
        assert np.allclose(np.array(drawn[0].get_segments()), want[0])
        assert np.allclose(np.array(drawn[1].get_segments()), want[1])
        assert drawn[1].get_linewidths()[0] == pytest.approx(2 * drawn[0].get_linewidths()[0])
    labels = [c.get_label() for c in fig.axes if c.get_label() == "<colorbar>"]
    assert len(labels) == 2  # depth and score colour bars


def test_scene_figure_rejects_bad_input():
    depth, rgb, K_small, T_cam = _scene(32, 24)
    G = _top_down_grasp(0.15, 0.15, 0.18, 0.0)
    with pytest.raises(ValueError, match="depth"):
        scene_figure(depth[..., None], K=K_small, T_world_camera=T_cam)
    with pytest.raises(ValueError, match="same size"):
        scene_figure(depth, rgb[:-1], K=K_small, T_world_camera=T_cam)
    with pytest.raises(ValueError, match="rgb"):
        scene_figure(None, rgb[..., :2], K=K_small, T_world_camera=T_cam)
    with pytest.raises(ValueError, match="depth, rgb"):
        scene_figure(K=K_small, T_world_camera=T_cam)
    with pytest.raises(ValueError, match="scores"):
        scene_figure(depth, K=K_small, T_world_camera=T_cam, grasps=G, scores=[0.1, 0.2])
    with pytest.raises(ValueError, match="T_world_camera"):
        scene_figure(depth, K=K_small, T_world_camera=np.eye(3))
    with pytest.raises(ValueError, match="depth"):
        scene_figure(-depth, K=K_small, T_world_camera=T_cam)


def test_workspace_figure_top_down_view(tmp_path):
    depth, _, K_small, T_cam = _scene()
    from bayesgrasp.perception.depth import depth_to_points

    points = depth_to_points(np.where(depth > 0, depth, np.nan).astype(np.float32), K_small, T_cam)
    grasps = np.stack([_top_down_grasp(0.15, 0.15, 0.18, 0.0), _top_down_grasp(0.1, 0.2, 0.1, 1.0)])
    fig = workspace_figure(points, grasps=grasps, scores=[0.5, 0.7], widths=0.05,
                           sample_positions=np.array([[0.15, 0.15, 0.13]]), path=tmp_path / "ws.png")
    assert (tmp_path / "ws.png").read_bytes()[:8] == PNG_MAGIC
    ax = fig.axes[0]
    square = ax.patches[0]
    assert square.get_width() == pytest.approx(0.3) and square.get_xy() == (0, 0)
    drawn = [c for c in ax.collections if isinstance(c, LineCollection)]
    want = gripper_segments(grasps, 0.05)[..., :2]
    assert np.allclose(np.array(drawn[0].get_segments()), want[0])
    # a top-down grasp seen from above: its palm spans the opening along the closing axis (world -y at angle 0)
    assert np.allclose(np.array(drawn[0].get_segments())[0], [[0.15, 0.175], [0.15, 0.125]])
    with pytest.raises(ValueError, match="points"):
        workspace_figure(points[:, :2])
    with pytest.raises(ValueError, match="workspace_size"):
        workspace_figure(points, workspace_size=0.0)
