"""Crop, table removal, resampling, voxels, normals and object boxes on exact scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.perception.depth import Box, Plane, depth_to_points, look_at, raycast_depth
from bayesgrasp.perception.pointcloud import (
    CROP_HIGH,
    CROP_LOW,
    axis_aligned_box,
    crop_box,
    estimate_normals,
    fit_plane_ransac,
    min_area_rectangle,
    object_box,
    remove_plane,
    remove_table,
    resample_points,
    voxel_downsample,
)

# A 320 x 240 camera with the protocol's field of view (f = 540 / 2).
K = np.array([[270.0, 0.0, 159.5], [0.0, 270.0, 119.5], [0.0, 0.0, 1.0]])


def scene_points(shapes: list, views: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of all views and the index of the shape each one lies on."""
    pts, ids = [], []
    for T in views:
        depth, idimg = raycast_depth(shapes, K, T, 320, 240)
        ok = np.isfinite(depth)
        pts.append(depth_to_points(depth, K, T))
        ids.append(idimg[ok])
    return np.concatenate(pts), np.concatenate(ids)


BOX = Box(center=(0.16, 0.13, 0.085), extent=(0.07, 0.04, 0.07), yaw=0.3)


@pytest.fixture(scope="module")
def scene(vgn_views) -> tuple[np.ndarray, np.ndarray]:
    return scene_points([Plane((0, 0, 1), 0.05), BOX], vgn_views(3))


def yaw_error(a: float, b: float, period: float) -> float:
    return abs((a - b + period / 2) % period - period / 2)


# ---------------------------------------------------------------- crop, table


def test_crop_keeps_exactly_the_points_inside() -> None:
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.1, 0.4, size=(5000, 3))
    kept, mask = crop_box(p)
    inside = np.all((p >= CROP_LOW) & (p <= CROP_HIGH), axis=1)
    assert np.array_equal(mask, inside) and kept.shape == (inside.sum(), 3)
    with pytest.raises(ValueError, match="low < high"):
        crop_box(p, (0.1, 0.0, 0.0), (0.0, 1.0, 1.0))


def test_crop_of_float32_points_on_the_bounds_compares_in_float64() -> None:
    # float32 coordinates next to the bounds: the axis-by-axis test must decide as the (N, 3)
    # float64 comparison does (a bound rounded to float32 would keep or drop some of them).
    lo, hi = np.array([0.02, 0.02, 0.055]), np.array([0.28, 0.28, 0.30])
    near = np.concatenate([lo, hi]).astype(np.float32)
    vals = np.stack([np.nextafter(near, np.float32(-1)), near, np.nextafter(near, np.float32(1))]).reshape(-1)
    rng = np.random.default_rng(1)
    p = rng.choice(vals, size=(4000, 3)).astype(np.float32)
    kept, mask = crop_box(p, lo, hi)
    inside = np.all((p.astype(np.float64) >= lo) & (p.astype(np.float64) <= hi), axis=1)
    assert np.array_equal(mask, inside) and 0 < inside.sum() < len(p) and kept.dtype == np.float32


def test_crop_and_known_table_leave_only_object_points(scene: tuple[np.ndarray, np.ndarray]) -> None:
    pts, ids = scene
    kept, mask = crop_box(pts)
    kept, mask2 = remove_table(kept, 0.05, eps=0.002)
    assert kept.shape[0] > 0.9 * (ids == 1).sum()  # nearly all box points stay
    assert BOX.surface_distance(kept).max() < 1e-3  # and nothing else
    assert np.all(ids[mask][mask2] == 1)


def test_ransac_finds_the_table_and_leaves_only_object_points(scene: tuple[np.ndarray, np.ndarray]) -> None:
    pts, ids = scene
    # Keep the table in the box, the RANSAC route must find it itself.
    cropped, m = crop_box(pts, (0.0, 0.0, 0.0), (0.3, 0.3, 0.3))
    plane = fit_plane_ransac(cropped, rng=0, threshold=0.003, n_iterations=64)
    assert np.allclose(plane.normal, [0, 0, 1], atol=1e-4)
    assert plane.offset == pytest.approx(-0.05, abs=1e-4)
    on_table = ids[m] == 0
    assert plane.inliers[on_table].all()
    # The only other inliers are the box's sides within the threshold of the table.
    assert np.all(cropped[plane.inliers & ~on_table, 2] <= 0.05 + 0.003 + 1e-6)
    objects, plane2 = remove_plane(cropped, rng=0, threshold=0.003, n_iterations=64)
    assert BOX.surface_distance(objects).max() < 1e-3
    assert objects.shape[0] > 0.95 * (ids[m] == 1).sum()
    again = fit_plane_ransac(cropped, rng=0, threshold=0.003, n_iterations=64)
    assert np.array_equal(again.normal, plane.normal)


def test_ransac_recovers_a_tilted_plane() -> None:
    rng = np.random.default_rng(1)
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ab = rng.uniform(-0.1, 0.1, size=(800, 2))
    plane_pts = 0.07 * n + ab[:, :1] * u + ab[:, 1:] * v + rng.normal(0, 5e-4, size=(800, 1)) * n
    clutter = rng.uniform(0.0, 0.3, size=(300, 3))
    fit = fit_plane_ransac(np.vstack([plane_pts, clutter]), rng=rng, threshold=0.002)
    assert np.degrees(np.arccos(min(1.0, fit.normal @ n))) < 0.5
    assert fit.offset == pytest.approx(-0.07, abs=5e-4)
    with pytest.raises(TypeError, match="seed"):
        fit_plane_ransac(plane_pts, rng=None)  # type: ignore[arg-type]


# ------------------------------------------------------------------ resampling


@pytest.mark.parametrize("n_in", [5000, 2048, 700])
def test_resample_returns_exactly_2048_points(n_in: int) -> None:
    p = np.random.default_rng(2).normal(size=(n_in, 3)).astype(np.float32)
    out, idx = resample_points(p, rng=0, return_indices=True)
    assert out.shape == (2048, 3) and out.dtype == np.float32
    assert np.array_equal(out, p[idx])
    if n_in >= 2048:
        assert np.unique(idx).size == 2048  # no duplicates when there are enough points
    else:
        assert np.unique(idx).size == n_in  # every point is kept


def test_resample_is_seeded() -> None:
    p = np.random.default_rng(3).normal(size=(3000, 3))
    a = resample_points(p, rng=0)
    assert np.array_equal(a, resample_points(p, rng=0))
    assert not np.array_equal(a, resample_points(p, rng=1))
    assert resample_points(torch.from_numpy(p), 10, rng=np.random.default_rng(5)).shape == (10, 3)
    with pytest.raises(TypeError, match="seed"):
        resample_points(p, rng=None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="empty"):
        resample_points(np.zeros((0, 3)), rng=0)
    with pytest.raises(ValueError, match="n_points"):
        resample_points(p, 0, rng=0)


# ------------------------------------------------------------- voxels, normals


def test_voxel_downsample_gives_one_centroid_per_voxel() -> None:
    p = np.array([[0.001, 0.001, 0.001], [0.003, 0.004, 0.002], [0.012, 0.0, 0.0], [0.013, 0.002, 0.0]])
    out = voxel_downsample(p, 0.005)
    assert np.allclose(out, [[0.002, 0.0025, 0.0015], [0.0125, 0.001, 0.0]])
    big = np.random.default_rng(4).uniform(0, 0.1, size=(20000, 3))
    cents = voxel_downsample(big, 0.01)
    keys = np.floor(cents / 0.01)
    assert np.unique(keys, axis=0).shape[0] == cents.shape[0] <= 1000
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_downsample(p, 0.0)


def test_normals_of_a_rendered_box_face_the_camera(vgn_views) -> None:
    T = vgn_views(1)[0]
    K2 = np.array([[135.0, 0.0, 79.5], [0.0, 135.0, 59.5], [0.0, 0.0, 1.0]])
    depth, ids = raycast_depth([Plane((0, 0, 1), 0.05), BOX], K2, T, 160, 120)
    pts = depth_to_points(depth, K2, T)
    n = estimate_normals(pts, camera_position=T[:3, 3], k=12)
    on_table = ids[np.isfinite(depth)] == 0
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    # Table normals point up (towards the camera above); nearly all are exact.
    assert np.median(n[on_table, 2]) > 0.9999
    local = (pts - np.array(BOX.center)) @ BOX.rotation()
    inner = np.all(np.abs(local[:, :2]) < 0.5 * np.array(BOX.extent[:2]) - 0.01, axis=1)
    top = (ids[np.isfinite(depth)] == 1) & (np.abs(pts[:, 2] - 0.12) < 1e-4) & inner
    assert top.sum() > 20
    assert n[top, 2].min() > 0.9999  # away from the edges the top face's normal is +z
    flipped = estimate_normals(pts, camera_position=T[:3, 3] * np.array([1, 1, -1]), k=12)
    assert np.median(flipped[on_table, 2]) < -0.9999


# -------------------------------------------------------------------- boxes


def test_min_area_rectangle_of_a_rotated_rectangle() -> None:
    rng = np.random.default_rng(5)
    yaw, ext, c = 0.9, np.array([0.06, 0.03]), np.array([0.1, 0.2])
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    local = rng.uniform(-0.5, 0.5, size=(500, 2)) * ext
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * ext
    xy = np.vstack([local, corners]) @ R.T + c
    center, extent, got = min_area_rectangle(xy)
    assert np.allclose(center, c, atol=1e-9)
    assert 0.0 <= got < np.pi / 2
    assert yaw_error(got, yaw, np.pi / 2) < 1e-9
    # yaw = 0.9 > pi/4: modulo pi/2 the first axis is the rectangle's short side.
    assert np.allclose(sorted(extent), sorted(ext), atol=1e-9)


@pytest.mark.parametrize("yaw", [0.0, 0.35, 0.8, 1.3, 2.6])
def test_object_box_of_a_placed_box(yaw: float, vgn_views) -> None:
    box = Box(center=(0.14, 0.16, 0.05 + 0.025), extent=(0.08, 0.045, 0.05), yaw=yaw)
    pts, ids = scene_points([Plane((0, 0, 1), 0.05), box], vgn_views(3))
    obj, _ = remove_table(crop_box(pts)[0])
    ob = object_box(obj)
    assert np.linalg.norm(ob.center - np.array(box.center)) < 5e-3
    assert np.degrees(yaw_error(ob.yaw, yaw, np.pi / 2)) < 3.0
    assert np.allclose(sorted(ob.extent[:2]), sorted(box.extent[:2]), atol=5e-3)
    assert ob.extent[2] == pytest.approx(0.05, abs=1e-3)
    pca = object_box(obj, method="pca")
    assert np.degrees(yaw_error(pca.yaw, yaw, np.pi)) < 3.0  # major axis: yaw modulo pi
    assert pca.pose_4d.shape == (4,)


def test_object_box_from_a_single_view_uses_the_table() -> None:
    # Straight above the box's centre a pinhole sees its top face and none of its sides.
    T = look_at((0.16, 0.13, 0.65), (0.16, 0.13, 0.05), up=(0.0, 1.0, 0.0))
    depth, ids = raycast_depth([Plane((0, 0, 1), 0.05), BOX], K, T, 320, 240)
    obj = depth_to_points(depth, K, T, mask=ids == 1)
    ob = object_box(obj)
    assert np.linalg.norm(ob.center - np.array(BOX.center)) < 5e-3
    assert np.degrees(yaw_error(ob.yaw, BOX.yaw, np.pi / 2)) < 3.0
    low, high = axis_aligned_box(obj)
    assert low[2] > 0.1  # only the top face is seen from above...
    assert ob.aabb_low[2] == 0.05  # ...but the box reaches down to the table
    assert ob.extent[2] == pytest.approx(0.07, abs=1e-3)
    with pytest.raises(ValueError, match="below table_height"):
        object_box(obj, table_height=0.5)
