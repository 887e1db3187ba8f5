"""Cameras: intrinsics, extrinsics, view sets, and rendered depth that matches geometry."""

from __future__ import annotations

import math

import numpy as np
import pybullet
import pytest

from bayesgrasp.sim.camera import (
    CameraIntrinsics,
    benchmark_views,
    linearize_depth,
    look_at,
    random_view_trajectory,
    random_views,
    render,
    side_view,
)
from bayesgrasp.sim.world import TABLE_HEIGHT, World


def _egl_available() -> bool:
    try:
        with World(renderer="egl"):
            return True
    except ValueError:
        return False


RENDERERS = ["tiny", pytest.param("egl", marks=pytest.mark.skipif(
    not _egl_available(), reason="EGL plugin does not load here"))]
SMALL = CameraIntrinsics(320, 240, 270.0, 270.0, 159.5, 119.5, 0.1, 2.0)
# An off-centre principal point and unequal focal lengths test the projection.
SKEWED = CameraIntrinsics(300, 200, 250.0, 280.0, 170.0, 90.0, 0.1, 2.0)


def test_intrinsics_and_presets():
    b = CameraIntrinsics.benchmark()
    assert (b.width, b.height, b.fx, b.fy, b.cx, b.cy, b.near, b.far) == (640, 480, 540, 540, 320, 240, 0.1, 2.0)
    np.testing.assert_array_equal(b.K, [[540, 0, 320], [0, 540, 240], [0, 0, 1]])
    assert CameraIntrinsics.kinect().fx == 525 and CameraIntrinsics.kinect().shape == (480, 640)
    d435 = CameraIntrinsics.realsense_d435()
    assert d435.shape == (480, 848) and d435.fx == 615
    half = b.scaled(0.5)
    assert (half.width, half.height, half.fx) == (320, 240, 270)
    with pytest.raises(ValueError, match="fx"):
        CameraIntrinsics(640, 480, -1.0, 540, 320, 240, 0.1, 2.0)
    with pytest.raises(ValueError, match="far"):
        CameraIntrinsics(640, 480, 540, 540, 320, 240, 2.0, 1.0)
    with pytest.raises(ValueError, match="width"):
        CameraIntrinsics(0, 480, 540, 540, 320, 240, 0.1, 2.0)


def test_projection_matches_pybullet_fov_matrix_for_a_centred_camera():
    fov = math.degrees(2 * math.atan(SMALL.height / 2 / SMALL.fy))
    ref = np.array(pybullet.computeProjectionMatrixFOV(fov, SMALL.width / SMALL.height,
                                                       SMALL.near, SMALL.far)).reshape(4, 4).T
    np.testing.assert_allclose(SMALL.projection_matrix(), ref, atol=1e-6)
    # Moving the principal point shears the image, nothing else.
    diff = SKEWED.projection_matrix((0.5, 0.5)) - SKEWED.projection_matrix((0.0, 0.0))
    np.testing.assert_allclose(diff[0, 2], -1 / SKEWED.width)
    np.testing.assert_allclose(diff[1, 2], 1 / SKEWED.height)
    assert np.count_nonzero(diff) == 2


def test_look_at_is_an_opencv_frame():
    eye, target = np.array([0.4, -0.2, 0.5]), np.array([0.15, 0.15, 0.05])
    T = look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 3], eye)
    np.testing.assert_allclose(R[:, 2], (target - eye) / np.linalg.norm(target - eye))
    assert abs(R[2, 0]) < 1e-12  # x (image right) stays horizontal
    assert R[2, 1] < 0  # y (image down) points downwards in the world
    top = look_at((0.15, 0.15, 1.0), (0.15, 0.15, 0.0))  # parallel to "up": still defined
    np.testing.assert_allclose(top[:3, 2], [0, 0, -1])
    with pytest.raises(ValueError, match="coincide"):
        look_at(eye, eye)


def test_view_sets():
    views = benchmark_views()
    assert len(views) == 6
    for k, T in enumerate(views):
        offset = T[:3, 3] - np.array([0.15, 0.15, 0.0])
        assert np.linalg.norm(offset) == pytest.approx(0.6)
        assert math.degrees(math.acos(offset[2] / 0.6)) == pytest.approx(30.0)
        assert math.atan2(offset[1], offset[0]) % (2 * math.pi) == pytest.approx(2 * math.pi * k / 6, abs=1e-9)
    np.testing.assert_allclose(side_view()[:3, 3], [0.15, 0.15 - 0.6 * math.sin(math.pi / 3), 0.40], atol=1e-12)
    a, b = random_views(7, 5), random_views(np.random.default_rng(7), 5)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    traj = random_view_trajectory(1, 4)
    radii = [np.linalg.norm(T[:3, 3] - [0.15, 0.15, 0.0]) for T in traj]
    np.testing.assert_allclose(radii, radii[0])  # one radius along the arc
    for T in a + traj:  # every view looks at the target
        to_target = np.array([0.15, 0.15, 0.0]) - T[:3, 3]
        np.testing.assert_allclose(T[:3, 2], to_target / np.linalg.norm(to_target), atol=1e-9)


def test_linearize_depth_inverts_the_zbuffer():
    near, far = 0.1, 2.0
    d = np.array([0.1, 0.5, 1.3, 1.99])
    z = (far - far * near / d) / (far - near)
    np.testing.assert_allclose(linearize_depth(z, near, far), d, rtol=1e-6)
    assert linearize_depth(np.array([1.0]), near, far)[0] == 0.0


@pytest.mark.parametrize("renderer", RENDERERS)
def test_table_at_known_distance_renders_to_that_depth(renderer):
    with World(renderer=renderer) as w:
        frame = render(w, SMALL, look_at((0.15, 0.15, TABLE_HEIGHT + 0.5), (0.15, 0.15, 0.0)))
        assert frame.renderer == renderer
        assert frame.depth.dtype == np.float32 and frame.depth.shape == (240, 320)
        assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (240, 320, 3)
        assert frame.segmentation.dtype == np.int32
        np.testing.assert_allclose(frame.depth, 0.5, atol=1e-3)
        assert (frame.segmentation == w.table_id).all()


@pytest.mark.parametrize("renderer", RENDERERS)
def test_oblique_table_depth_matches_ray_plane_intersection(renderer):
    eye = np.array([0.15, -0.5, 0.2])
    roll = np.eye(4)  # a rolled camera: both image axes cross depth contours
    roll[:2, :2] = [[math.cos(0.6), -math.sin(0.6)], [math.sin(0.6), math.cos(0.6)]]
    T = look_at(eye, (0.15, 0.15, TABLE_HEIGHT)) @ roll
    with World(renderer=renderer) as w:
        frame = render(w, SKEWED, T)
    v, u = np.mgrid[0:SKEWED.height, 0:SKEWED.width]
    rays_cam = np.stack([(u - SKEWED.cx) / SKEWED.fx, (v - SKEWED.cy) / SKEWED.fy, np.ones_like(u, float)], -1)
    rays_w = rays_cam @ T[:3, :3].T
    # z-depth t along a ray with unit camera-z: eye_z + t * ray_z = table height.
    t = (TABLE_HEIGHT - eye[2]) / rays_w[..., 2]
    hit = (t > SKEWED.near) & (t < SKEWED.far)
    assert hit.mean() > 0.5 and (~hit).any()  # the horizon is in the picture
    np.testing.assert_allclose(frame.depth[hit & (t < 1.5)], t[hit & (t < 1.5)], atol=1e-3)
    none = (t < 0) | (t > 1.1 * SKEWED.far)  # sky, or table beyond the far plane
    assert none.any()
    assert (frame.depth[none] == 0).all() and (frame.segmentation[none] == -1).all()


@pytest.mark.parametrize("renderer", RENDERERS)
def test_back_projected_box_lies_on_its_faces(renderer):
    half = np.array([0.03, 0.02, 0.025])
    centre = np.array([0.16, 0.14, TABLE_HEIGHT + 0.025])
    yaw = 0.4
    quat = pybullet.getQuaternionFromEuler((0, 0, yaw))
    T = look_at((0.45, -0.1, 0.45), centre)
    with World(renderer=renderer) as w:
        box = w.add_box(half, centre, quat, role="object")
        frame = render(w, SKEWED, T)
    mask = frame.segmentation == box
    assert mask.sum() > 500
    v, u = np.nonzero(mask)
    z = frame.depth[mask].astype(np.float64)
    pts_cam = np.linalg.inv(SKEWED.K) @ np.stack([u, v, np.ones_like(u)]) * z
    pts_w = (T[:3, :3] @ pts_cam).T + T[:3, 3]
    R = np.array(pybullet.getMatrixFromQuaternion(quat)).reshape(3, 3)
    local = (pts_w - centre) @ R
    # Distance to the box surface: points on a face have one |coord| = half.
    outside = np.maximum(np.abs(local) - half, 0)
    dist = np.where((outside > 0).any(1), np.linalg.norm(outside, axis=1),
                    np.min(half - np.abs(local), axis=1))
    assert np.percentile(dist, 99) < 2e-3 and dist.max() < 4e-3


@pytest.mark.skipif(not _egl_available(), reason="EGL plugin does not load here")
def test_egl_and_tiny_renderer_agree_on_a_packed_scene():
    from bayesgrasp.sim.objects import random_urdfs_test
    from bayesgrasp.sim.scenes import generate_scene

    rec = generate_scene("packed", 0, random_urdfs_test(), mode="eval")
    frames = {}
    for renderer in ("tiny", "egl"):
        with World(renderer=renderer) as w:
            ids = rec.build(w)
            frames[renderer] = render(w, SMALL, side_view())
    a, b = frames["tiny"], frames["egl"]
    both = (a.depth > 0) & (b.depth > 0)
    assert both.mean() > 0.5 and ((a.depth > 0) != (b.depth > 0)).mean() < 1e-3
    assert (np.abs(a.depth - b.depth)[both] < 1e-3).mean() > 0.99
    assert (a.segmentation == b.segmentation).mean() > 0.99
    assert set(np.unique(a.segmentation)) >= set(ids)  # every object is in view


def test_render_rejects_bad_extrinsics():
    with World() as w:
        bad = np.eye(4)
        bad[0, 0] = 2.0
        with pytest.raises(ValueError, match="T_world_camera"):
            render(w, SMALL, bad)
        with pytest.raises(ValueError, match="T_world_camera"):
            render(w, SMALL, np.eye(3))
        with pytest.raises(TypeError, match="intrinsics"):
            render(w, SMALL.K, np.eye(4))
