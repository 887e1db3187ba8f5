"""TSDF fusion against analytic scenes: zero level, encodings, voxel states, object boxes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.perception.depth import Box, Plane, Sphere, raycast_depth
from bayesgrasp.perception.tsdf import FREE, OCCUPIED, UNKNOWN, TSDFVolume, fuse_views, object_box_from_tsdf

# A 320 x 240 camera with the protocol's field of view; pixels (2.2 mm at 0.6 m)
# stay finer than the 7.5 mm voxels.
K = np.array([[270.0, 0.0, 159.5], [0.0, 270.0, 119.5], [0.0, 0.0, 1.0]])
TABLE = Plane((0.0, 0.0, 1.0), 0.05)
SPHERE = Sphere((0.15, 0.15, 0.11), 0.045)


def render(shapes: list, views: np.ndarray) -> np.ndarray:
    return np.stack([raycast_depth(shapes, K, T, 320, 240)[0] for T in views])


@pytest.fixture(scope="module")
def sphere_scene(vgn_views) -> tuple[np.ndarray, np.ndarray]:
    views = vgn_views()
    return render([TABLE, SPHERE], views), views


@pytest.fixture(scope="module")
def sphere_volume(sphere_scene: tuple[np.ndarray, np.ndarray]) -> TSDFVolume:
    depths, views = sphere_scene
    return fuse_views(depths, K, views)


def test_sphere_zero_level_is_at_the_radius(sphere_volume: TSDFVolume) -> None:
    vol = sphere_volume
    assert vol.voxel_size == pytest.approx(0.0075) and vol.truncation == pytest.approx(0.03)
    pts = vol.surface_points().numpy()
    on_sphere = pts[pts[:, 2] > 0.05 + vol.voxel_size]
    assert on_sphere.shape[0] > 200
    r = np.linalg.norm(on_sphere - np.array(SPHERE.center), axis=1)
    assert np.abs(r - SPHERE.radius).max() < vol.voxel_size
    assert abs(r.mean() - SPHERE.radius) < 0.2 * vol.voxel_size
    table = pts[pts[:, 2] < 0.05 + 0.5 * vol.voxel_size]
    assert table.shape[0] > 500 and np.abs(table[:, 2] - 0.05).max() < 1e-3


def test_sphere_zero_level_on_the_fine_grid(sphere_scene: tuple[np.ndarray, np.ndarray]) -> None:
    depths, views = sphere_scene
    vol = TSDFVolume(resolution=120)
    vol.integrate(depths[:3], K, views[:3])
    vol.integrate(depths[3:], K, views[3:])
    assert vol.voxel_size == pytest.approx(0.0025) and vol.truncation == pytest.approx(0.01)
    pts = vol.surface_points().numpy()
    r = np.linalg.norm(pts[pts[:, 2] > 0.055] - np.array(SPHERE.center), axis=1)
    assert r.size > 2000 and np.abs(r - SPHERE.radius).max() < vol.voxel_size


def test_batched_integration_equals_one_view_at_a_time(sphere_scene: tuple[np.ndarray, np.ndarray]) -> None:
    depths, views = sphere_scene
    batched = fuse_views(depths, K, views)
    looped = TSDFVolume()
    for d, T in zip(depths, views):
        looped.integrate(d, K, T)
    assert torch.equal(batched.weight, looped.weight)
    assert torch.allclose(batched.tsdf, looped.tsdf, atol=1e-5)
    small_chunks = TSDFVolume(max_chunk=5000).integrate(depths, np.stack([K] * 6), views)
    assert torch.allclose(batched.tsdf, small_chunks.tsdf, atol=1e-5)


def test_values_and_vgn_encoding(sphere_volume: TSDFVolume) -> None:
    vol = sphere_volume
    raw = vol.signed_distance()
    obs = vol.observed
    assert torch.isnan(raw[~obs]).all() and (raw[obs].abs() <= 1.0).all()
    assert (raw[obs] < -0.5).any() and (raw[obs] == 1.0).any()
    grid = vol.vgn_grid()
    assert grid.shape == (1, 40, 40, 40)
    assert ((grid >= 0) & (grid <= 1)).all()
    near = obs & (vol.tsdf.abs() < 0.98)
    assert torch.allclose(grid[0][near], (vol.tsdf[near] + 1) / 2)
    assert (grid[0][~obs] == 0).all() and (grid[0][obs & (vol.tsdf >= 0.98)] == 0).all()


def test_voxel_states_of_the_sphere(sphere_volume: TSDFVolume) -> None:
    vol = sphere_volume
    states = vol.voxel_states()
    c = vol.voxel_centers().numpy()
    d = np.linalg.norm(c - np.array(SPHERE.center), axis=-1) - SPHERE.radius
    s = states.numpy()
    # The centre is deeper than the truncation: never observed.
    centre_idx = tuple(int(v) for v in np.floor(np.array(SPHERE.center) / vol.voxel_size))
    assert s[centre_idx] == UNKNOWN
    shell = (d < -0.5 * vol.voxel_size) & (d > -vol.truncation + vol.voxel_size) & (c[..., 2] > 0.12)
    assert (s[shell] == OCCUPIED).all()
    above = (d > 2 * vol.voxel_size) & (c[..., 2] > 0.06) & (c[..., 2] < 0.25)
    assert np.mean(s[above] == FREE) > 0.99
    assert (s[c[..., 2] < 0.05 - vol.truncation - vol.voxel_size] == UNKNOWN).all()  # under the table
    occ = vol.voxel_points(OCCUPIED).numpy()
    assert occ.shape[0] == int((s == OCCUPIED).sum())


@pytest.mark.parametrize("yaw", [0.15, 0.7, 1.2])
def test_object_box_from_a_40_grid(yaw: float, vgn_views) -> None:
    box = Box(center=(0.15, 0.14, 0.075), extent=(0.08, 0.04, 0.05), yaw=yaw)
    views = vgn_views()
    vol = fuse_views(render([TABLE, box], views), K, views, behind_weight="linear")
    ob = object_box_from_tsdf(vol)
    assert np.linalg.norm(ob.center - np.array(box.center)) < 5e-3
    err = (ob.yaw - yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4
    assert abs(np.degrees(err)) < 3.0
    assert np.allclose(sorted(ob.extent[:2]), sorted(box.extent[:2]), atol=7.5e-3)


def test_shadow_weighting_matters_on_a_thin_box(vgn_views) -> None:
    # Views from the other side mark voxels next to a 3 cm box as occupied
    # (they lie in its shadow); the constant (Open3D) weighting grows the box,
    # the linear ramp keeps it within a few millimetres.
    box = Box(center=(0.15, 0.14, 0.08), extent=(0.05, 0.03, 0.06), yaw=0.4)
    views = vgn_views()
    depths = render([TABLE, box], views)
    sizes = {}
    for mode in ("constant", "linear"):
        ob = object_box_from_tsdf(fuse_views(depths, K, views, behind_weight=mode))
        sizes[mode] = float(np.prod(ob.extent[:2]))
    true = 0.05 * 0.03
    assert sizes["constant"] > 1.3 * true
    assert sizes["linear"] < sizes["constant"] and sizes["linear"] < 1.3 * true


def test_integrate_checks_its_inputs(sphere_scene: tuple[np.ndarray, np.ndarray]) -> None:
    depths, views = sphere_scene
    vol = TSDFVolume()
    with pytest.raises(ValueError, match="millimetres"):
        vol.integrate(depths[0] * 1000.0, K, views[0])
    with pytest.raises(ValueError, match="batch"):
        vol.integrate(depths[:2], K, views[:3])
    with pytest.raises(ValueError, match="no valid pixel"):
        vol.integrate(np.full((240, 320), np.nan, np.float32), K, views[0])
    with pytest.raises(ValueError, match="resolution"):
        TSDFVolume(resolution=1)
    with pytest.raises(ValueError, match="behind_weight"):
        TSDFVolume(behind_weight="none")  # type: ignore[arg-type]
    assert not vol.observed.any()  # a refused view changes nothing


def test_an_empty_view_observes_nothing_and_mm_is_converted(sphere_scene: tuple[np.ndarray, np.ndarray]) -> None:
    depths, views = sphere_scene
    far = np.full((240, 320), 1.5, dtype=np.float32)
    vol = TSDFVolume().integrate(far, K, views[0], max_depth=1.0)
    assert not vol.observed.any()
    mm = np.round(depths[0] * 1000.0).astype(np.uint16)
    a = TSDFVolume().integrate(mm, K, views[0], units="mm")
    b = TSDFVolume().integrate(mm.astype(np.float32) / 1000.0, K, views[0])
    assert torch.allclose(a.tsdf, b.tsdf, atol=1e-6)
    obs = a.observed
    assert obs.any()
    assert torch.isfinite(a.tsdf).all()
    a.reset()
    assert not a.observed.any()


def test_vgn_grid_matches_open3d(sphere_scene: tuple[np.ndarray, np.ndarray]) -> None:
    # Oracle: VGN's trained weights expect Open3D's grid; check the encoding against it.
    o3d = pytest.importorskip("open3d")
    depths, views = sphere_scene
    integ = o3d.pipelines.integration
    ref = integ.UniformTSDFVolume(
        length=0.3, resolution=40, sdf_trunc=0.03, color_type=integ.TSDFVolumeColorType.NoColor
    )
    intr = o3d.camera.PinholeCameraIntrinsic(320, 240, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for d, T in zip(depths, views):
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.zeros((240, 320, 3), np.uint8)),
            o3d.geometry.Image(np.nan_to_num(d, nan=0.0).astype(np.float32)),
            depth_scale=1.0, depth_trunc=3.0, convert_rgb_to_intensity=False,
        )
        ref.integrate(rgbd, intr, np.linalg.inv(T))
    cloud = ref.extract_voxel_point_cloud()
    idx = np.floor(np.asarray(cloud.points) / 0.0075).astype(int)
    want = np.zeros((40, 40, 40))
    want[idx[:, 0], idx[:, 1], idx[:, 2]] = np.asarray(cloud.colors)[:, 0]
    got = fuse_views(depths, K, views).vgn_grid()[0].numpy()
    assert np.mean((want > 0) != (got > 0)) < 1e-3
    both = (want > 0) & (got > 0)
    assert both.sum() > 1000 and np.percentile(np.abs(want - got)[both], 99) < 1e-3
