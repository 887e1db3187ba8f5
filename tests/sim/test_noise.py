"""Depth noise models change images as specified."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.sim import noise


def _plane(depth=0.6, shape=(120, 160)):
    return np.full(shape, depth, dtype=np.float32)


def test_gaussian_residual_has_the_requested_sd_and_keeps_holes():
    d = _plane()
    d[:10] = 0.0
    out = noise.gaussian(d, 0, sigma=0.002)
    assert out.dtype == np.float32 and out.shape == d.shape
    assert (out[:10] == 0).all()
    assert np.std(out[10:] - 0.6) == pytest.approx(0.002, rel=0.05)
    np.testing.assert_array_equal(out, noise.gaussian(d, np.random.default_rng(0), sigma=0.002))
    assert not np.array_equal(out, noise.gaussian(d, 1, sigma=0.002))


def test_dex_multiplicative_factor_is_one_gamma_draw_near_one():
    ramp = np.linspace(0.4, 1.2, 120 * 160, dtype=np.float32).reshape(120, 160)
    factors = []
    for seed in range(300):
        out = noise.dex(ramp, seed, gp_prob=0.0)
        ratio = out / ramp
        assert np.ptp(ratio) < 1e-5  # one factor for the whole image
        factors.append(float(ratio.mean()))
    f = np.array(factors)
    # Gamma(1000, 0.001): mean 1, sd 1/sqrt(1000) = 0.0316.
    assert abs(f.mean() - 1.0) < 4 * 0.0316 / np.sqrt(300)
    assert f.std() == pytest.approx(0.0316, rel=0.15)


def test_dex_additive_part_is_smooth_and_applied_half_the_time():
    d = _plane()
    applied = 0
    for seed in range(200):
        out = noise.dex(d, seed)
        ratio = out / d
        applied += np.ptp(ratio) > 1e-4
    assert 70 <= applied <= 130  # Binomial(200, 0.5): mean 100, sd 7
    # Isolate the correlated field: make the gamma factor exactly 1.
    out = noise.dex(d, 3, gamma_shape=1e12, gamma_scale=1e-12, gp_prob=1.0)
    field = out.astype(np.float64) - 0.6
    assert 0.002 < field.std() < 0.006  # bilinear smoothing of sd-5 mm grid values
    step = np.abs(np.diff(field, axis=1)).mean()
    # White noise of this sd would give mean |step| = 2 sd / sqrt(pi); a field
    # interpolated over 4-pixel cells steps about 4x less.
    assert step < 0.5 * 2 * field.std() / np.sqrt(np.pi)


def test_bilinear_upsampling_preserves_constants_and_ramps():
    np.testing.assert_allclose(noise.upsample_bilinear(np.full((3, 4), 2.5), (12, 16)), 2.5)
    grid = np.tile(np.arange(5.0), (3, 1))
    up = noise.upsample_bilinear(grid, (6, 20))
    interior = up[:, 2:-2]
    np.testing.assert_allclose(np.diff(interior, axis=1), 0.25)


def test_kinect_quantises_disparity_to_eighth_pixels():
    fx, b = 525.0, 0.075
    # A plane receding to the right (about 60 deg from the rays: not grazing).
    d = np.tile(np.linspace(0.6, 0.9, 160), (120, 1)).astype(np.float32)
    out = noise.kinect(d, 0, fx=fx, edge_jump=0.05)
    valid = out > 0
    assert valid.mean() > 0.99
    disparity = fx * b / out[valid].astype(np.float64)
    np.testing.assert_allclose(disparity * 8, np.round(disparity * 8), atol=2e-3)
    assert len(np.unique(np.round(disparity * 8))) < 0.05 * valid.sum()
    # Quantisation error and noise grow with depth squared (~ z^2 / (8 f b)).
    err = np.abs(out - d)[valid]
    assert err.mean() < 0.01
    far_err = np.abs(out - d)[:, -20:][valid[:, -20:]].mean()
    near_err = np.abs(out - d)[:, :20][valid[:, :20]].mean()
    assert far_err > 1.5 * near_err


def test_kinect_loses_edges_grazing_surfaces_and_out_of_range_pixels():
    d = _plane(0.8)
    d[40:80, 60:100] = 0.7  # a box top 10 cm above the table
    d[:, :10] = 5.0  # beyond the working range
    d[:, 10:20] = 0.3  # closer than the minimum range
    out = noise.kinect(d, 1, sigma_disparity=0.0)
    assert (out[:, :20] == 0).all()
    assert (out[39:41, 60:100] == 0).all() and (out[40:80, 59:61] == 0).all()  # shadowed edges
    assert (out[50:70, 70:90] > 0).all() and (out[100:, 40:] > 0).all()
    # A plane seen almost edge-on (85 deg) is lost.
    v = np.arange(120, dtype=np.float64)[:, None]
    tilted = (0.8 + np.tan(np.radians(85)) * (v - 60) / 525.0 * 0.8).clip(0.6, 3.0)
    graze = noise.kinect(np.repeat(tilted, 160, axis=1).astype(np.float32), 0, edge_jump=1.0)
    assert (graze[55:65] == 0).mean() > 0.9
    nan = noise.kinect(d, 1, missing=np.nan)
    assert np.isnan(nan[:, :20]).all()


def test_inputs_are_validated():
    with pytest.raises(ValueError, match="depth"):
        noise.dex(np.zeros((2, 3, 4)), 0)
    with pytest.raises(ValueError, match="non-finite"):
        noise.gaussian(np.full((4, 4), np.nan), 0)
    with pytest.raises(ValueError, match="millimetres"):
        noise.kinect(np.full((4, 4), 600.0), 0)
    with pytest.raises(TypeError, match="float"):
        noise.gaussian(np.full((4, 4), 600, dtype=np.uint16), 0)
    with pytest.raises(ValueError, match="negative"):
        noise.dex(np.full((4, 4), -0.1), 0)
    with pytest.raises(ValueError, match="gp_prob"):
        noise.dex(_plane(), 0, gp_prob=2.0)
    with pytest.raises(TypeError, match="seed"):
        noise.dex(_plane(), None)
