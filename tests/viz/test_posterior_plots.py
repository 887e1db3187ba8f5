"""Posterior pictures: sphere coordinates, densities, figure structure, PNG output."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix, top_down_angle_to_quat_xyzw
from bayesgrasp.viz import (
    angle_plot,
    antipodal_mean_axis,
    approach_directions,
    canonicalize_quat_xyzw,
    corner_plot,
    credible_thresholds,
    direction_to_lonlat,
    orientation_plot,
    posterior_figure,
    spherical_kde,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _random_quats(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _fibonacci_sphere(m: int) -> np.ndarray:
    i = np.arange(m) + 0.5
    z = 1 - 2 * i / m
    phi = math.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


# ------------------------------------------------------------------ coordinates


@pytest.mark.parametrize(
    ("direction", "lon_deg", "lat_deg"),
    [
        ((0.0, 0.0, -1.0), None, -90.0),  # top-down approach
        ((0.0, 0.0, 1.0), None, 90.0),
        ((1.0, 0.0, 0.0), 0.0, 0.0),
        ((0.0, 1.0, 0.0), 90.0, 0.0),
        ((0.0, -1.0, 0.0), -90.0, 0.0),
        ((2.0, 0.0, 0.0), 0.0, 0.0),  # not unit: same direction as +x
        ((1.0, 1.0, math.sqrt(2.0)), 45.0, 45.0),
    ],
)
def test_lonlat_of_known_directions(direction, lon_deg, lat_deg):
    lon, lat = direction_to_lonlat(np.array([direction]))
    assert math.degrees(lat[0]) == pytest.approx(lat_deg, abs=1e-9)
    if lon_deg is not None:
        assert math.degrees(lon[0]) == pytest.approx(lon_deg, abs=1e-9)


def test_lonlat_minus_x_is_the_map_edge():
    lon, lat = direction_to_lonlat(np.array([[-1.0, 1e-12, 0.0], [-1.0, -1e-12, 0.0]]))
    assert np.allclose(np.abs(lon), math.pi) and np.allclose(lat, 0.0)


def test_lonlat_rejects_bad_input():
    with pytest.raises(ValueError, match="directions"):
        direction_to_lonlat(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="zero"):
        direction_to_lonlat(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        direction_to_lonlat(np.array([[np.nan, 0.0, 1.0]]))


def test_approach_directions_match_rotation_matrices_and_ignore_sign():
    q = _random_quats(50, seed=0)
    R = quat_xyzw_to_matrix(torch.from_numpy(q)).numpy()
    for k, axis in enumerate("xyz"):
        assert np.allclose(approach_directions(q, axis), R[:, :, k], atol=1e-12)
    assert np.allclose(approach_directions(-q), approach_directions(q))
    assert np.allclose(approach_directions(torch.from_numpy(q)), R[:, :, 2], atol=1e-12)


def test_top_down_grasps_sit_at_the_south_pole():
    a = torch.linspace(-3.0, 3.0, 7, dtype=torch.float64)
    q = top_down_angle_to_quat_xyzw(a).numpy()
    _, lat = direction_to_lonlat(approach_directions(q))
    assert np.allclose(np.degrees(lat), -90.0, atol=1e-6)
    _, lat_id = direction_to_lonlat(approach_directions(np.array([[0.0, 0.0, 0.0, 1.0]])))
    assert math.degrees(lat_id[0]) == pytest.approx(90.0)


def test_approach_directions_reject_off_manifold_and_bad_axis():
    with pytest.raises(ValueError, match="unit"):
        approach_directions(np.array([[0.0, 0.0, 0.0, 2.0]]))
    with pytest.raises(ValueError, match="quat_xyzw"):
        approach_directions(np.ones((3, 3)) / math.sqrt(3))
    with pytest.raises(ValueError, match="approach_axis"):
        approach_directions(np.array([[0.0, 0.0, 0.0, 1.0]]), "w")


def test_canonicalize_keeps_the_rotation_and_makes_w_non_negative():
    q = _random_quats(200, seed=1)
    c = canonicalize_quat_xyzw(q)
    assert (c[:, 3] >= 0).all()
    assert np.allclose(np.abs(np.sum(c * q, axis=1)), 1.0)  # c = +-q
    assert np.allclose(canonicalize_quat_xyzw(-q), c)
    assert np.allclose(canonicalize_quat_xyzw(c), c)
    # w == 0 exactly (a top-down grasp): the first non-zero entry decides.
    assert np.allclose(canonicalize_quat_xyzw(np.array([[-1.0, 0.0, 0.0, 0.0]])), [[1.0, 0.0, 0.0, 0.0]])


def test_antipodal_mean_axis_ignores_sign_flips():
    rng = np.random.default_rng(2)
    m = np.array([0.6, 0.8, 0.0, 0.0])
    q = m + 0.05 * rng.normal(size=(300, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    flipped = q * np.where(rng.random(300) < 0.5, -1.0, 1.0)[:, None]
    assert np.allclose(antipodal_mean_axis(flipped), antipodal_mean_axis(q))
    assert abs(antipodal_mean_axis(q) @ m) > 0.99


# ------------------------------------------------------------------ densities


def test_spherical_kde_integrates_to_one():
    rng = np.random.default_rng(3)
    d = np.array([0.0, 0.0, -1.0]) + 0.2 * rng.normal(size=(200, 3))
    grid = _fibonacci_sphere(20000)
    for bw in (math.radians(5.0), math.radians(20.0)):
        p = spherical_kde(d, grid, bandwidth=bw)
        assert 4 * math.pi * p.mean() == pytest.approx(1.0, rel=0.01)


def test_spherical_kde_single_kernel_peak_and_concentration():
    bw = math.radians(8.0)
    k = 1.0 / bw**2
    peak = spherical_kde(np.array([[0.0, 0.0, -1.0]]), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]), bandwidth=bw)
    c = k / (2 * math.pi * (1 - math.exp(-2 * k)))
    assert peak[0] == pytest.approx(c, rel=1e-12)
    assert peak[1] == pytest.approx(c * math.exp(-2 * k), rel=1e-9)  # antipode: cos = -1
    with pytest.raises(ValueError, match="bandwidth"):
        spherical_kde(np.array([[0.0, 0.0, 1.0]]), bandwidth=0.0)


def test_credible_thresholds_known_answer():
    h = np.array([[4.0, 3.0], [2.0, 1.0]])
    assert list(credible_thresholds(h, [0.4, 0.5, 0.7, 0.95])) == [4.0, 3.0, 3.0, 1.0]
    rng = np.random.default_rng(4)
    H, _, _ = np.histogram2d(*rng.normal(size=(2, 20000)), bins=40)
    t = credible_thresholds(H, [0.393, 0.865])
    for level, thr in zip((0.393, 0.865), t):
        assert H[H >= thr].sum() / H.sum() >= level
        assert H[H > thr].sum() / H.sum() < level
    with pytest.raises(ValueError, match="levels"):
        credible_thresholds(h, [1.0])


# ------------------------------------------------------------------ figures


def _x_samples(n: int = 400, seed: int = 5) -> np.ndarray:
    return np.random.default_rng(seed).normal([0.15, 0.12, 0.08], [0.01, 0.02, 0.005], size=(n, 3))


def test_corner_plot_grid_with_hidden_upper_triangle():
    x = _x_samples()
    fig = corner_plot(x, truths=x.mean(0), bins=20)
    axes = np.array(fig.axes[:9]).reshape(3, 3)
    assert len(fig.axes) == 9
    for i in range(3):
        for j in range(3):
            assert axes[i, j].get_visible() == (j <= i)
    assert [axes[2, j].get_xlabel() for j in range(3)] == ["x [m]", "y [m]", "z [m]"]
    assert [axes[i, 0].get_ylabel() for i in (1, 2)] == ["y [m]", "z [m]"]
    for k in range(3):  # diagonal histograms span the samples, columns share x limits
        patch = axes[k, k].patches[0]
        xs = patch.get_path().vertices[:, 0]
        assert axes[k, k].get_xlim() == axes[2, k].get_xlim()
        assert xs.min() <= x[:, k].min() and xs.max() >= x[:, k].max()
    # contours were drawn below the diagonal
    assert any(len(ax.collections) >= 2 for ax in (axes[1, 0], axes[2, 0], axes[2, 1]))


def test_corner_plot_diagonal_density_integrates_to_one():
    """The area under each drawn diagonal histogram is 1, and its steps are the data's density."""
    x = _x_samples(1000)
    ranges = [(0.1, 0.2), (0.04, 0.2), (0.06, 0.1)]
    fig = corner_plot(x, bins=25, ranges=ranges)
    for i, (lo, hi) in enumerate(ranges):
        ax = fig.axes[i * 3 + i]
        assert ax.get_xlim() == (lo, hi)
        (patch,) = [p for p in ax.patches if len(p.get_path().vertices) > 4]  # the filled step outline
        v = patch.get_path().vertices
        area = 0.5 * abs(np.dot(v[:, 0], np.roll(v[:, 1], 1)) - np.dot(v[:, 1], np.roll(v[:, 0], 1)))
        assert area == pytest.approx(1.0, rel=1e-6), i
        heights, _ = np.histogram(x[:, i], bins=np.linspace(lo, hi, 26), density=True)
        drawn = np.unique(np.round(v[:, 1], 9))
        assert set(np.round(heights[heights > 0], 9)) <= set(drawn), i


def test_corner_plot_rejects_bad_input():
    x = _x_samples(50)
    with pytest.raises(ValueError, match="x_samples"):
        corner_plot(x[:, :, None])
    with pytest.raises(ValueError, match="x_samples"):
        corner_plot(x[:, 0])
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        corner_plot(bad)
    with pytest.raises(ValueError, match="labels"):
        corner_plot(x, labels=("a", "b"))
    with pytest.raises(ValueError, match="truths"):
        corner_plot(x, truths=[0.1, 0.2])
    with pytest.raises(ValueError, match="ranges"):
        corner_plot(x, ranges=[(0, 1), (1, 0), (0, 1)])
    with pytest.raises(ValueError, match="bins"):
        corner_plot(x, bins=1)


def test_orientation_plot_map_and_canonical_histograms():
    q = _random_quats(300, seed=6)
    fig = orientation_plot(torch.from_numpy(q), truths=q[0], bins=16)
    ax_map = fig.axes[0]
    assert ax_map.name == "mollweide"
    lon, lat = direction_to_lonlat(approach_directions(q))
    offsets = np.asarray(ax_map.collections[0].get_offsets())
    # every sample is drawn at its (lon, lat), in some order
    got = np.sort(offsets[:, 0] * 10 + offsets[:, 1])
    want = np.sort(lon * 10 + lat)
    assert np.allclose(got, want)
    assert fig.axes[4].get_xlabel() == "q_w" and fig.axes[4].get_xlim() == (0.0, 1.0)
    assert "w >= 0" in fig.axes[1].get_ylabel()
    fig_m = orientation_plot(q, canonical="mean", bins=16)
    assert fig_m.axes[4].get_xlim() == (-1.0, 1.0)


def test_orientation_plot_rejects_bad_input():
    q = _random_quats(20, seed=7)
    with pytest.raises(ValueError, match="unit"):
        orientation_plot(2 * q)
    with pytest.raises(ValueError, match="quat_xyzw"):
        orientation_plot(q[:, :3])
    with pytest.raises(ValueError, match="canonical"):
        orientation_plot(q, canonical="x")
    with pytest.raises(ValueError, match="truths"):
        orientation_plot(q, truths=[0.0, 0.0, 0.0, 3.0])


def test_angle_plot_density_and_pi_symmetry():
    rng = np.random.default_rng(8)
    a = 0.4 + 0.1 * rng.normal(size=500)
    z = np.stack([np.cos(a), np.sin(a)], axis=1)
    fig = angle_plot(z, truths=z[0], bins=24)
    ax = fig.axes[0]
    assert ax.name == "polar"
    heights = np.array([p.get_height() for p in ax.patches])
    assert np.sum(heights * 2 * math.pi / 24) == pytest.approx(1.0)
    sym = ax.lines[0].get_ydata()[:-1]
    assert np.allclose(sym, np.roll(sym, 12))  # p_sym(a) == p_sym(a + pi)
    assert np.sum(sym * 2 * math.pi / 24) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="even"):
        angle_plot(z, bins=25)
    with pytest.raises(ValueError, match="unit"):
        angle_plot(3 * z)
    with pytest.raises(ValueError, match="s1_samples"):
        angle_plot(np.ones((4, 3)))


def test_posterior_figures_save_png(tmp_path):
    x = _x_samples(300)
    q = _random_quats(300, seed=9)
    a = np.random.default_rng(10).uniform(-math.pi, math.pi, 300)
    s1 = np.stack([np.cos(a), np.sin(a)], axis=1)
    p6 = posterior_figure(np.concatenate([x, q], 1), "r3s3", truths=np.concatenate([x[0], q[0]]),
                          path=tmp_path / "six.png")
    p4 = posterior_figure(np.concatenate([x, s1], 1), "r3s1", path=tmp_path / "four.png")
    assert len(p6.subfigs) == 2 and len(p4.subfigs) == 2
    for name in ("six.png", "four.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000
    with pytest.raises(ValueError, match="manifold_kind"):
        posterior_figure(np.concatenate([x, q], 1), "se3")
    with pytest.raises(ValueError, match="samples"):
        posterior_figure(np.concatenate([x, s1], 1), "r3s3")
    with pytest.raises(ValueError, match="unit"):
        posterior_figure(np.concatenate([x, 2 * s1], 1), "r3s1")
