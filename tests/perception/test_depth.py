"""Depth validation, back-projection and projection against exact ray-cast images."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.perception.depth import (
    Box,
    Plane,
    Sphere,
    check_intrinsics,
    check_transform,
    depth_to_point_map,
    depth_to_points,
    look_at,
    points_to_pixels,
    raycast_depth,
    valid_depth_mask,
    validate_depth,
)

# The protocol's camera (640 x 480, f = 540) and GIGA's side view.
K = np.array([[540.0, 0.0, 320.0], [0.0, 540.0, 240.0], [0.0, 0.0, 1.0]])
T_SIDE = look_at((0.15, -0.37, 0.40), (0.15, 0.15, 0.10))
BOX = Box(center=(0.15, 0.14, 0.08), extent=(0.06, 0.04, 0.06), yaw=0.5)


@pytest.fixture(scope="module")
def side_view() -> tuple[np.ndarray, np.ndarray]:
    return raycast_depth([Plane((0, 0, 1), 0.05), BOX], K, T_SIDE, 640, 480)


# ----------------------------------------------------------------- validate_depth


def test_validate_metres_passes_and_marks_missing() -> None:
    d = np.full((4, 5), 0.6, dtype=np.float32)
    d[0, 0], d[1, 1], d[2, 2] = 0.0, np.nan, np.inf
    out = validate_depth(d)
    assert out.dtype == np.float32 and out.shape == (4, 5)
    assert np.isnan(out[0, 0]) and np.isnan(out[1, 1]) and np.isnan(out[2, 2])
    assert np.all(out[valid_depth_mask(out)] == np.float32(0.6))
    assert d[0, 0] == 0.0  # the caller's array is not modified


def test_millimetres_passed_as_metres_is_rejected_with_a_message() -> None:
    d = np.full((48, 64), 600.0, dtype=np.float32)
    with pytest.raises(ValueError, match="millimetres"):
        validate_depth(d)
    with pytest.raises(ValueError, match="units='mm'"):
        depth_to_points(d, K)


def test_uint16_needs_explicit_mm_and_is_converted() -> None:
    d = np.full((3, 3), 1500, dtype=np.uint16)
    d[0, 0] = 0
    with pytest.raises(TypeError, match="units='mm'"):
        validate_depth(d)
    out = validate_depth(d, units="mm")
    assert out.dtype == np.float32
    assert np.isnan(out[0, 0]) and np.allclose(out[1:, :], 1.5)


def test_metres_passed_as_mm_is_rejected() -> None:
    with pytest.raises(ValueError, match="looks like metres"):
        validate_depth(np.full((3, 3), 0.6, dtype=np.float32), units="mm")


@pytest.mark.parametrize(
    "depth",
    [np.zeros((0, 0), np.float32), np.zeros((10, 0), np.float32)],
)
def test_empty_image_is_rejected(depth: np.ndarray) -> None:
    with pytest.raises(ValueError, match="empty"):
        validate_depth(depth)


@pytest.mark.parametrize("fill", [np.nan, 0.0])
def test_all_missing_image_is_rejected(fill: float) -> None:
    with pytest.raises(ValueError, match="no valid pixel"):
        validate_depth(np.full((8, 8), fill, dtype=np.float32))


def test_bad_depth_inputs() -> None:
    with pytest.raises(ValueError, match="negative"):
        validate_depth(np.full((2, 2), -0.5, dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        validate_depth(np.ones(5, dtype=np.float32))
    with pytest.raises(TypeError, match="depth"):
        validate_depth([[0.5, 0.5]])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="units"):
        validate_depth(np.ones((2, 2), np.float32), units="cm")  # type: ignore[arg-type]


def test_validate_torch_returns_torch() -> None:
    out = validate_depth(torch.full((2, 3, 4), 0.5, dtype=torch.float64))
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.shape == (2, 3, 4)


# -------------------------------------------------------------- camera checks


def test_intrinsics_and_transform_checks() -> None:
    bad = K.copy()
    bad[0, 0] = -1.0
    with pytest.raises(ValueError, match="focal"):
        check_intrinsics(bad)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        check_intrinsics(np.eye(4))
    T = T_SIDE.copy()
    T[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="rotation"):
        check_transform(T)
    T = T_SIDE.copy()
    T[:3, 0] *= -1.0  # a reflection is orthonormal but not a rotation
    with pytest.raises(ValueError, match="rotation"):
        check_transform(T)
    with pytest.raises(ValueError, match="non-finite"):
        check_transform(np.full((4, 4), np.nan))


def test_look_at_points_the_optical_axis_at_the_target() -> None:
    T = look_at((0.4, 0.1, 0.5), (0.15, 0.15, 0.05))
    check_transform(T)
    z = T[:3, 2]
    want = np.array([0.15, 0.15, 0.05]) - np.array([0.4, 0.1, 0.5])
    assert np.allclose(z, want / np.linalg.norm(want))
    assert T[2, 1] < 0  # image "down" (camera +y) points down in the world
    top = look_at((0, 0, 1), (0, 0, 0))  # parallel to "up": world +y steers the image instead
    check_transform(top)
    np.testing.assert_allclose(top[:3, 2], [0, 0, -1])
    with pytest.raises(ValueError, match="coincide"):
        look_at((0, 0, 1), (0, 0, 1))


def test_one_look_at_and_one_transform_check():
    from bayesgrasp.geometry import transforms
    from bayesgrasp.sim import camera, gripper

    assert look_at is camera.look_at is transforms.look_at
    assert camera.check_transform is gripper.check_transform is transforms.check_transform
    T = T_SIDE.copy()
    T[:3, :3] *= 1 + 0.25 * transforms.TRANSFORM_ATOL  # R^T R - I = 0.5 atol: every check accepts it
    check_transform(T)
    transforms.check_transform(T)
    T[:3, :3] = T_SIDE[:3, :3] * (1 + transforms.TRANSFORM_ATOL)  # 2 atol: every check refuses it
    with pytest.raises(ValueError, match="rotation"):
        check_transform(T)
    with pytest.raises(ValueError, match="rotation"):
        transforms.check_transform(T, "T")


# ------------------------------------------------------------- back-projection


def test_rendered_box_back_projects_onto_its_faces(side_view: tuple[np.ndarray, np.ndarray]) -> None:
    depth, ids = side_view
    pts = depth_to_points(depth, K, T_SIDE, mask=ids == 1)
    assert pts.shape[0] > 2000 and pts.dtype == np.float32
    assert BOX.surface_distance(pts).max() < 1e-3
    table = depth_to_points(depth, K, T_SIDE, mask=ids == 0)
    assert np.abs(table[:, 2] - 0.05).max() < 1e-3


def test_a_wrong_extrinsic_misses_the_box(side_view: tuple[np.ndarray, np.ndarray]) -> None:
    # The face test is sharp: the inverse transform (a common mix-up) lands far off.
    depth, ids = side_view
    pts = depth_to_points(depth, K, np.linalg.inv(T_SIDE), mask=ids == 1)
    assert np.median(BOX.surface_distance(pts)) > 0.05


def test_sphere_depth_on_the_optical_axis() -> None:
    T = look_at((0.15, 0.15, 0.70), (0.15, 0.15, 0.0), up=(0.0, 1.0, 0.0))
    K1 = np.array([[100.0, 0.0, 20.0], [0.0, 100.0, 15.0], [0.0, 0.0, 1.0]])
    depth, _ = raycast_depth([Sphere((0.15, 0.15, 0.10), 0.05)], K1, T, 41, 31)
    assert depth[15, 20] == pytest.approx(0.70 - 0.10 - 0.05, abs=1e-6)
    assert np.isnan(depth[0, 0])


def test_point_map_projects_back_to_its_pixels(side_view: tuple[np.ndarray, np.ndarray]) -> None:
    depth = side_view[0][::4, ::4].copy()
    K4 = K.copy()
    K4[:2] /= 4.0
    pmap = depth_to_point_map(depth, K4, T_SIDE)
    ok = np.isfinite(pmap[..., 2])
    uv, z = points_to_pixels(pmap[ok].astype(np.float64), K4, T_SIDE)
    rows, cols = np.nonzero(ok)
    assert np.abs(uv[:, 0] - cols).max() < 1e-3 and np.abs(uv[:, 1] - rows).max() < 1e-3
    assert np.allclose(z, depth[ok], atol=1e-5)


def test_point_maps_of_two_cameras_do_not_share_cached_rays(side_view: tuple[np.ndarray, np.ndarray]) -> None:
    # The rays are cached per (K, H, W): another K (or size) must give its own rays, and a
    # repeated call the same points.
    depth = side_view[0][::4, ::4].copy()
    K4 = K.copy()
    K4[:2] /= 4.0
    K4b = K4.copy()
    K4b[0, 0] *= 1.1
    a1 = depth_to_point_map(depth, K4, T_SIDE)
    b = depth_to_point_map(depth, K4b, T_SIDE)
    a2 = depth_to_point_map(depth, K4, T_SIDE)
    ok = np.isfinite(a1[..., 2])
    assert np.array_equal(a1[ok], a2[ok]) and not np.allclose(a1[ok], b[ok])
    small = depth_to_point_map(depth[:-1, :-1].copy(), K4, T_SIDE)
    assert small.shape == (depth.shape[0] - 1, depth.shape[1] - 1, 3)
    assert np.array_equal(small[ok[:-1, :-1]], a1[:-1, :-1][ok[:-1, :-1]])


def test_torch_and_batched_match_numpy(side_view: tuple[np.ndarray, np.ndarray]) -> None:
    depth = side_view[0][::8, ::8].copy()
    K8 = K.copy()
    K8[:2] /= 8.0
    ref = depth_to_points(depth, K8, T_SIDE)
    out_t = depth_to_points(torch.from_numpy(depth), torch.from_numpy(K8), torch.from_numpy(T_SIDE))
    assert isinstance(out_t, torch.Tensor)
    assert np.allclose(out_t.numpy(), ref, atol=1e-6)
    T2 = look_at((0.5, 0.15, 0.5), (0.15, 0.15, 0.05))
    batch = depth_to_points(np.stack([depth, depth]), K8, np.stack([T_SIDE, T2]))
    assert isinstance(batch, list) and len(batch) == 2
    assert np.allclose(batch[0], ref, atol=1e-6)
    assert np.allclose(batch[1], depth_to_points(depth, K8, T2), atol=1e-6)


def test_camera_frame_points_have_z_equal_to_depth() -> None:
    depth = np.full((6, 8), 0.5, dtype=np.float32)
    pts = depth_to_points(depth, K)
    assert pts.shape == (48, 3) and np.allclose(pts[:, 2], 0.5)
    # Pixel (u, v) = (0, 0) is at x = (0 - cx) z / fx.
    assert pts[0, 0] == pytest.approx(-320 * 0.5 / 540, rel=1e-6)


def test_mask_shape_and_dtype_are_checked() -> None:
    depth = np.full((4, 4), 0.5, dtype=np.float32)
    with pytest.raises(ValueError, match="mask"):
        depth_to_points(depth, K, mask=np.ones((3, 3), bool))
    with pytest.raises(TypeError, match="mask"):
        depth_to_points(depth, K, mask=np.ones((4, 4), np.int32))


def test_points_behind_the_camera_have_no_pixel() -> None:
    uv, z = points_to_pixels(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 1.0]]), K)
    assert np.isnan(uv[0]).all() and z[0] == -1.0
    assert np.allclose(uv[1], [320 + 54.0, 240.0])
    with pytest.raises(ValueError, match="non-finite"):
        points_to_pixels(np.array([[np.nan, 0.0, 1.0]]), K)
