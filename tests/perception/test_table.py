"""The table from the observation: plane fit, depth-scale factor k, object detection."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bayesgrasp.perception.depth import Box, Plane, depth_to_points, look_at, raycast_depth
from bayesgrasp.perception.pointcloud import validate_cloud, voxel_downsample
from bayesgrasp.perception.table import (
    FAST_TABLE_FIT,
    correct_depth,
    detect_in_views,
    detect_objects,
    estimate_table,
    table_points,
)
from bayesgrasp.sim.noise import dex

K = np.array([[270.0, 0.0, 160.0], [0.0, 270.0, 120.0], [0.0, 0.0, 1.0]])
T_SIDE = look_at((0.15, -0.37, 0.40), (0.15, 0.15, 0.10))  # GIGA's side view, half resolution
CLEAN = raycast_depth([Plane()], K, T_SIDE, 320, 240)[0]
BOX2 = Box((0.15, 0.15, 0.06), (0.04, 0.04, 0.02), 0.3)  # a lone 2 cm high box
CLEAN_BOX = raycast_depth([Plane(), BOX2], K, T_SIDE, 320, 240)[0]


def _smooth_only(depth: np.ndarray, seed: int) -> np.ndarray:
    """dex's additive smooth part alone (the multiplicative draw pinned to 1 within 1e-6)."""
    return dex(depth, seed, gamma_shape=1e12, gamma_scale=1e-12, gp_prob=1.0)


@pytest.mark.parametrize("seed", range(6))
def test_scale_is_recovered_within_half_a_percent_of_the_drawn_factor(seed):
    rng = np.random.default_rng(100 + seed)
    k = float(rng.gamma(1000.0, 0.001))
    noisy = _smooth_only(CLEAN_BOX * k, seed)
    est = estimate_table(noisy, K, T_SIDE, rng=seed)
    assert not est.fallback, est.reason
    assert abs(est.scale / k - 1.0) < 0.005
    # Corrected depth puts the table back at z = 0.05 and the fitted plane there.
    pts = depth_to_points(correct_depth(noisy, est), K, T_SIDE)
    far = pts[(np.abs(pts[:, 0] - 0.15) > 0.06) | (np.abs(pts[:, 1] - 0.15) > 0.06)]
    far = far[np.all((far[:, :2] > -0.05) & (far[:, :2] < 0.35), axis=1)]
    assert abs(np.median(far[:, 2]) - 0.05) < 1e-3
    assert abs(est.offset + 0.05) < 1e-3 and est.normal[2] > math.cos(math.radians(2))


def test_scale_is_exact_for_a_pure_scale_and_any_table_normal():
    n = np.array([math.sin(math.radians(6)), 0.0, math.cos(math.radians(6))])
    plane = Plane(tuple(n), float(n @ [0.15, 0.15, 0.05]))
    depth = raycast_depth([plane], K, T_SIDE, 320, 240)[0]
    est = estimate_table(depth * 0.97, K, T_SIDE, table_normal=n, table_height=plane.offset)
    assert not est.fallback and abs(est.scale - 0.97) < 1e-4
    assert np.degrees(np.arccos(est.normal @ n)) < 0.2


def test_noise_free_depth_gives_k_one_and_the_known_table():
    est = estimate_table(CLEAN_BOX, K, T_SIDE)
    assert not est.fallback and abs(est.scale - 1.0) < 1e-4
    p, _ = table_points(CLEAN_BOX, K, T_SIDE)
    old = depth_to_points(CLEAN_BOX, K, T_SIDE)
    old = old[np.all((old >= (0.02, 0.02, 0.055)) & (old <= (0.28, 0.28, 0.30)), axis=1)]
    assert abs(p.shape[0] - old.shape[0]) <= 0.01 * old.shape[0]


def test_fallbacks_to_the_known_table_are_flagged():
    too_far = estimate_table(CLEAN * 1.2, K, T_SIDE)  # |k - 1| > 0.1: not believed
    assert too_far.fallback and too_far.scale == 1.0 and too_far.offset == -0.05
    tilted_n = (math.sin(math.radians(20)), 0.0, math.cos(math.radians(20)))
    tilted = raycast_depth([Plane(tilted_n, float(np.dot(tilted_n, (0.15, 0.15, 0.05))))], K, T_SIDE, 320, 240)[0]
    est = estimate_table(tilted, K, T_SIDE)
    assert est.fallback and est.scale == 1.0 and est.reason
    # A view that sees no table at all (looking at the top of a big box only).
    T_down = look_at((0.15, 0.10, 0.45), (0.15, 0.15, 0.05))
    big = raycast_depth([Plane(), Box((0.15, 0.15, 0.15), (0.6, 0.6, 0.2))], K, T_down, 320, 240)[0]
    none = estimate_table(big, K, T_down)
    assert none.fallback and none.scale == 1.0
    assert none.summary()["fallback"] is True


def test_estimate_table_is_deterministic_and_validates():
    a = estimate_table(_smooth_only(CLEAN, 1), K, T_SIDE)
    b = estimate_table(_smooth_only(CLEAN, 1), K, T_SIDE)
    assert a.scale == b.scale
    with pytest.raises(ValueError, match="max_scale_error"):
        estimate_table(CLEAN, K, T_SIDE, max_scale_error=1.5)
    with pytest.raises(ValueError, match="table_normal"):
        estimate_table(CLEAN, K, T_SIDE, table_normal=(0, 0, 0))
    with pytest.raises(ValueError, match="scale"):
        correct_depth(CLEAN, 0.0)


@pytest.mark.parametrize("seed", range(4))
def test_the_fast_fit_agrees_with_the_full_fit(seed):
    # Half resolution here, so the stride-2 fit sees ~1/4 of an already small table: a harder case
    # than the benchmark's 640 x 480 view.
    rng = np.random.default_rng(200 + seed)
    k = float(rng.gamma(1000.0, 0.001))
    noisy = _smooth_only(CLEAN_BOX * k, seed)
    full = estimate_table(noisy, K, T_SIDE, rng=seed)
    fast = estimate_table(noisy, K, T_SIDE, rng=seed, **FAST_TABLE_FIT)
    assert not full.fallback and not fast.fallback
    assert abs(fast.scale - full.scale) < 2e-4
    assert abs(fast.offset - full.offset) < 2e-4 and fast.normal @ full.normal > math.cos(math.radians(0.2))
    # Noise-free depth still snaps to the known table exactly.
    clean = estimate_table(CLEAN_BOX, K, T_SIDE, **FAST_TABLE_FIT)
    assert clean.scale == 1.0 and clean.offset == -0.05
    with pytest.raises(ValueError, match="fit_stride"):
        estimate_table(CLEAN, K, T_SIDE, fit_stride=0)


def _detect(depth: np.ndarray):
    p, table = table_points(depth, K, T_SIDE)
    return detect_in_views([p], [table])


@pytest.mark.parametrize("seed", range(20))
def test_noisy_empty_table_holds_nothing_and_a_2cm_box_is_found(seed):
    empty = _detect(dex(CLEAN, seed))
    assert not empty.found, empty.describe()
    boxed = _detect(dex(CLEAN_BOX, seed))
    assert boxed.found, boxed.describe()


def test_a_flat_object_lying_on_the_table_is_found_and_noise_is_not():
    # 6 mm high, 8 x 8 cm, seen at the benchmark's full 640 x 480: under the 1 cm height rule, but
    # hundreds of points standing above the table-removal threshold; an empty table's noise bumps
    # are a few points each.
    K2 = K.copy()
    K2[:2] *= 2.0
    flat = Box((0.15, 0.15, 0.053), (0.04, 0.04, 0.003), 0.3)
    depth = raycast_depth([Plane(), flat], K2, T_SIDE, 640, 480)[0]
    empty = raycast_depth([Plane()], K2, T_SIDE, 640, 480)[0]
    for seed in range(3):
        noisy = _smooth_only(depth, seed)
        p, table = table_points(noisy, K2, T_SIDE)
        assert not detect_in_views([p], [table], min_flat_points=10**6).found  # the height rule alone misses it
        found = detect_in_views([p], [table])
        assert found.found, found.describe()
        p, table = table_points(_smooth_only(empty, seed), K2, T_SIDE)
        assert not detect_in_views([p], [table]).found
    with pytest.raises(ValueError, match="min_flat_points"):
        detect_objects(np.zeros((3, 3)), min_flat_points=0)


def test_a_stray_pixel_is_not_an_object():
    depth = CLEAN.copy()
    p = depth_to_points(depth, K, T_SIDE)
    # Pull the pixel that sees (0.15, 0.15, 0.05) 8 cm towards the camera: one point in mid-air.
    v, u = np.unravel_index(np.argmin(np.linalg.norm(p - [0.15, 0.15, 0.05], axis=1)), depth.shape)
    depth[v, u] *= 0.8
    pts, table = table_points(depth, K, T_SIDE)
    assert pts.shape[0] == 1
    assert not detect_in_views([pts], [table]).found


def test_detect_objects_counts_points_standing_above_the_table():
    g = np.random.default_rng(0)
    speck = np.c_[g.uniform(0.1, 0.11, (30, 2)), g.uniform(0.056, 0.062, 30)]  # 3-6 mm bumps
    assert not detect_objects(speck).found
    top = np.c_[g.uniform(0.14, 0.18, (200, 2)), np.full(200, 0.07)]  # a 2 cm high top face
    det = detect_objects(np.r_[speck, top])
    assert det.found and det.n_objects == 1
    needle = np.c_[np.full((12, 2), 0.15), np.linspace(0.06, 0.062, 12)]
    assert not detect_objects(needle).found
    assert detect_objects(np.zeros((0, 3))).reason == "no_points"
    with pytest.raises(ValueError, match="height"):
        detect_objects(top, height=np.zeros(3))


def test_validate_cloud_refuses_millimetres_and_far_clouds():
    g = np.random.default_rng(0)
    cloud = np.c_[g.uniform(0.1, 0.2, (500, 2)), g.uniform(0.05, 0.1, 500)]
    assert validate_cloud(cloud) is cloud
    with pytest.raises(ValueError, match="millimetres"):
        validate_cloud(cloud * 1000.0)
    with pytest.raises(ValueError, match=r"outside the workspace.*low=\(-0.1, -0.1, -0.1\), high=\(0.4, 0.4, 0.4\)"):
        validate_cloud(cloud + [5.0, 0.0, 0.0])
    with pytest.raises(TypeError, match="floating"):
        validate_cloud(np.ones((5, 3), dtype=np.int64))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        validate_cloud(np.ones((5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        validate_cloud(np.r_[cloud, [[np.nan, 0.1, 0.1]]])
    assert voxel_downsample(cloud, 0.003).shape[0] > 0
