"""Calibration on problems whose answer is known: a synthetic classifier with a known miscalibration.

The true success probability is p* = sigmoid(z), z ~ N(0, 1.5^2); the classifier
reports p = sigmoid(3 z) (over-confident: its logit is 3 times too large).  The
population ECE of p (10 equal-width bins) is an integral over z, computed
here by quadrature; temperature scaling should find T = 3, b = 0.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy import integrate, stats

from bayesgrasp.inference.calibration import (
    MIN_SAMPLES,
    Calibrator,
    IsotonicCalibrator,
    TemperatureCalibrator,
    calibrator_from_dict,
    expected_calibration_error,
    pool_adjacent_violators,
    split_groups,
)

SCALE, SIGMA, N = 3.0, 1.5, 20000


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def synthetic(n: int, seed: int, scale: float = SCALE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(reported p, true p*, labels y ~ Bernoulli(p*)), each (n,)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, SIGMA, n)
    p_true = sigmoid(z)
    y = (rng.random(n) < p_true).astype(np.int64)
    return sigmoid(scale * z), p_true, y


def analytic_ece(scale: float, n_bins: int = 10) -> float:
    """Population ECE of p = sigmoid(scale z) for outcomes with P(y = 1 | z) = sigmoid(z), z ~ N(0, SIGMA^2)."""
    total = 0.0
    for k in range(n_bins):
        a, b = k / n_bins, (k + 1) / n_bins
        lo = -np.inf if a == 0 else math.log(a / (1 - a)) / scale
        hi = np.inf if b == 1 else math.log(b / (1 - b)) / scale
        gap, _ = integrate.quad(lambda z: (sigmoid(z) - sigmoid(scale * z)) * stats.norm.pdf(z, scale=SIGMA), lo, hi)
        total += abs(gap)
    return total


def mc_sigma(p_true: np.ndarray) -> float:
    """Standard error scale of a binned ECE over n outcomes of probabilities p_true."""
    return math.sqrt(float(np.mean(p_true * (1 - p_true))) / p_true.shape[0])


def noise_floor(counts: np.ndarray, mean_p: np.ndarray, n: int) -> float:
    """Expected ECE of a perfectly calibrated predictor with these bins: sum_k E|Binomial - mean| / n."""
    ok = counts > 0
    return float(np.sum(math.sqrt(2 / math.pi) * np.sqrt(counts[ok] * mean_p[ok] * (1 - mean_p[ok]))) / n)


# ------------------------------------------------------------------------ ECE
def test_ece_of_a_small_hand_computed_case():
    p = np.array([0.05, 0.15, 0.95, 1.0, 0.55, 0.55])
    y = np.array([0, 1, 1, 0, 1, 1])
    r = expected_calibration_error(p, y, n_bins=10)
    assert r.counts.tolist() == [1, 1, 0, 0, 0, 2, 0, 0, 0, 2]
    # bins: |0 - .05| + |1 - .15| + |2 - 1.1| + |1 - 1.95| over 6
    assert r.ece == pytest.approx((0.05 + 0.85 + 0.9 + 0.95) / 6, abs=1e-12)
    assert r.mean_predicted[9] == pytest.approx(0.975) and r.observed_rate[9] == 0.5
    assert np.isnan(r.observed_rate[2]) and np.isnan(r.mean_predicted[2])
    assert r.edges.tolist() == pytest.approx(np.linspace(0, 1, 11).tolist())
    assert float(r) == r.ece and r.n == 6 and r.n_bins == 10
    d = json.loads(json.dumps(r.to_dict()))
    assert d["counts"] == r.counts.tolist() and d["observed_rate"][2] is None


def test_ece_of_the_overconfident_classifier_matches_the_analytic_value():
    expected = analytic_ece(SCALE)
    assert 0.14 < expected < 0.16  # the problem is far from calibrated
    p, p_true, y = synthetic(N, seed=1)
    r = expected_calibration_error(p, y)
    assert abs(r.ece - expected) < 5 * mc_sigma(p_true), (r.ece, expected)
    # over-confident: above 0.5 the observed rate is below the prediction, below 0.5 above it
    assert (r.observed_rate[6:] < r.mean_predicted[6:]).all() and (r.observed_rate[:4] > r.mean_predicted[:4]).all()


def test_a_perfectly_calibrated_classifier_has_ece_at_the_noise_floor():
    p, p_true, y = synthetic(N, seed=2, scale=1.0)
    assert np.array_equal(p, p_true)
    r = expected_calibration_error(p, y)
    floor = noise_floor(r.counts, r.mean_predicted, r.n)
    assert r.ece < 3 * floor and r.ece < 0.01, (r.ece, floor)
    # and the miscalibrated predictor of the same outcomes is far above it
    assert expected_calibration_error(sigmoid(SCALE * np.log(p / (1 - p))), y).ece > 10 * floor


@pytest.mark.parametrize("bad, match", [
    (dict(p=np.array([[0.1, 0.2]]), y=np.array([0, 1])), r"p must have shape \(n,\)"),
    (dict(p=np.array([0.1, np.nan]), y=np.array([0, 1])), "non-finite"),
    (dict(p=np.array([0.1, 1.2]), y=np.array([0, 1])), r"lie in \[0, 1\]"),
    (dict(p=np.array([-0.1, 0.2]), y=np.array([0, 1])), r"lie in \[0, 1\]"),
    (dict(p=np.array([0.1, 0.2]), y=np.array([0, 2])), "labels 0 or 1"),
    (dict(p=np.array([0.1, 0.2]), y=np.array([0.0, 0.5])), "labels 0 or 1"),
    (dict(p=np.array([0.1, 0.2]), y=np.array([0, 1, 1])), "3 labels for 2"),
    (dict(p=np.array([0.1, 0.2]), y=np.array([[0, 1]])), r"y must have shape \(n,\)"),
    (dict(p=np.array([]), y=np.array([])), "at least one"),
    (dict(p=np.array([True, False]), y=np.array([0, 1])), "real numbers"),
    (dict(p=np.array([0.1, 0.2]), y=np.array([0, 1]), n_bins=0), "n_bins"),
])
def test_ece_refuses_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        expected_calibration_error(**bad)


def test_ece_accepts_tensors_and_bool_labels():
    p, _, y = synthetic(500, seed=3)
    a = expected_calibration_error(p, y)
    b = expected_calibration_error(torch.from_numpy(p).float(), torch.from_numpy(y.astype(bool)))
    assert b.counts.tolist() == a.counts.tolist() and b.ece == pytest.approx(a.ece, abs=1e-6)


# ----------------------------------------------------------- temperature scaling
def test_temperature_scaling_recovers_T_and_calibrates_held_out_data():
    p_train, _, y_train = synthetic(N, seed=10)
    p_test, p_true, y_test = synthetic(N, seed=11)
    cal = TemperatureCalibrator().fit(p_train, y_train)
    # Fisher information of the 2-parameter logistic fit gives sd(T) ~ 0.04 here.
    assert cal.temperature == pytest.approx(SCALE, abs=0.2)
    assert abs(cal.bias) < 0.1
    before = expected_calibration_error(p_test, y_test).ece
    after = expected_calibration_error(cal(p_test), y_test).ece
    assert before > 0.13 and after <= 0.02, (before, after)
    # the map is what it says: sigmoid(logit(p) / T + b)
    z = np.log(p_test[:5] / (1 - p_test[:5]))
    assert np.allclose(cal(p_test[:5]), sigmoid(z / cal.temperature + cal.bias), atol=1e-12)
    # strictly increasing: the ranking of the predictions is kept (except where p is clipped to [eps, 1 - eps])
    inner = p_test[(p_test > cal.eps) & (p_test < 1 - cal.eps)]
    assert inner.shape[0] > 0.9 * N
    assert np.array_equal(np.argsort(cal(inner), kind="stable"), np.argsort(inner, kind="stable"))
    assert (cal(np.array([0.0, cal.eps / 2, cal.eps])) == cal(cal.eps)).all()


def test_pure_temperature_scaling_keeps_b_zero_and_also_recovers_T():
    p, _, y = synthetic(N, seed=12)
    cal = TemperatureCalibrator(fit_bias=False).fit(p, y)
    assert cal.bias == 0.0 and cal.temperature == pytest.approx(SCALE, abs=0.2)
    assert cal(0.5) == pytest.approx(0.5, abs=1e-12)


def test_temperature_scaling_undoes_under_confidence_and_a_shift():
    rng = np.random.default_rng(13)
    z = rng.normal(0.0, SIGMA, N)
    y = (rng.random(N) < sigmoid(z)).astype(np.int64)
    p = sigmoid(0.5 * (z - 1.0))  # logit(p) = (z - 1) / 2: T = 0.5, b = 2
    cal = TemperatureCalibrator().fit(p, y)
    assert cal.temperature == pytest.approx(0.5, abs=0.05) and cal.bias == pytest.approx(1.0, abs=0.1)


def test_temperature_handles_p_exactly_0_and_1():
    p, _, y = synthetic(2000, seed=14)
    p = p.copy()
    p[:50], p[50:100] = 1.0, 0.0
    cal = TemperatureCalibrator().fit(p, y)
    out = cal(np.array([0.0, 1.0]))
    assert np.isfinite(out).all() and 0.0 < out[0] < out[1] < 1.0


# ------------------------------------------------------------------- isotonic
def test_isotonic_calibrates_held_out_data_and_is_monotone():
    p_train, _, y_train = synthetic(N, seed=20)
    p_test, _, y_test = synthetic(N, seed=21)
    cal = IsotonicCalibrator().fit(p_train, y_train)
    before = expected_calibration_error(p_test, y_test).ece
    after = expected_calibration_error(cal(p_test), y_test).ece
    assert before > 0.13 and after <= 0.02, (before, after)
    grid = np.linspace(0.0, 1.0, 10001)
    out = cal(grid)
    assert (np.diff(out) >= 0).all() and out.min() >= 0 and out.max() <= 1
    # it follows the true map p -> p*: sigmoid(logit(p) / 3), within a few points in the bulk
    mid = np.linspace(0.2, 0.8, 13)
    assert np.abs(cal(mid) - sigmoid(np.log(mid / (1 - mid)) / SCALE)).max() < 0.06


def test_isotonic_in_sample_fit_is_the_block_means():
    """Each constant block of the fit holds the mean label of its training points (PAV's optimality)."""
    p, _, y = synthetic(3000, seed=22)
    p = np.round(p, 3)  # ties: equal p share one fitted value
    cal = IsotonicCalibrator().fit(p, y)
    fitted = cal(p)
    for v in np.unique(fitted):
        sel = fitted == v
        assert v == pytest.approx(y[sel].mean(), abs=1e-9)
    ux = np.unique(p)
    assert len(np.unique(cal(ux))) == len(np.unique(fitted))


def test_pav_agrees_with_scipy_and_with_brute_force():
    rng = np.random.default_rng(23)
    y = rng.random(200)
    w = rng.uniform(0.5, 2.0, 200)
    values, starts, stops = pool_adjacent_violators(y, w)
    fit = np.repeat(values, stops - starts)
    assert (np.diff(fit) >= -1e-15).all() and (np.diff(values) > 0).all()
    iso = getattr(__import__("scipy.optimize", fromlist=["x"]), "isotonic_regression", None)
    if iso is not None:  # SciPy >= 1.12
        assert np.allclose(fit, iso(y, weights=w).x, atol=1e-12)
    # brute force: among all splits of a short sequence into contiguous blocks whose means do not
    # decrease, the least-squares one (the isotonic fit is such a split)
    for trial in range(20):
        yb, wb = rng.random(7), rng.uniform(0.5, 2.0, 7)
        best, best_fit = math.inf, None
        for cuts in range(2 ** 6):
            bounds = [0] + [i + 1 for i in range(6) if cuts >> i & 1] + [7]
            means = [np.average(yb[a:b], weights=wb[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
            if any(m2 < m1 - 1e-15 for m1, m2 in zip(means[:-1], means[1:])):
                continue
            cand = np.repeat(means, np.diff(bounds))
            sse = float(np.sum(wb * (yb - cand) ** 2))
            if sse < best:
                best, best_fit = sse, cand
        vb, sb, eb = pool_adjacent_violators(yb, wb)
        assert np.allclose(np.repeat(vb, eb - sb), best_fit, atol=1e-12), trial
    # the hand trace: [0.9, 0.1] pool to 0.5; 0.3 pools with 0.5 to 0.4; 0.5 > 0.4 pools all: 0.45
    v4, s4, e4 = pool_adjacent_violators(np.array([0.9, 0.1, 0.5, 0.3]), np.ones(4))
    assert np.allclose(np.repeat(v4, e4 - s4), [0.45] * 4)


# --------------------------------------------------------------- storage, input
@pytest.mark.parametrize("make", [lambda: TemperatureCalibrator(), lambda: TemperatureCalibrator(fit_bias=False),
                                  lambda: IsotonicCalibrator()])
def test_round_trip_through_json_is_exact(make):
    p, _, y = synthetic(4000, seed=30)
    cal = make().fit(p, y)
    data = json.loads(json.dumps(cal.to_dict()))
    again = calibrator_from_dict(data)
    assert type(again) is type(cal) and again.n_fit == 4000
    grid = np.linspace(0, 1, 257)
    assert np.array_equal(again(grid), cal(grid))
    assert type(cal).from_dict(data).to_dict() == cal.to_dict()
    other = IsotonicCalibrator if isinstance(cal, TemperatureCalibrator) else TemperatureCalibrator
    with pytest.raises(ValueError, match="from_dict got"):
        other.from_dict(data)


def test_call_returns_the_kind_it_is_given():
    p, _, y = synthetic(1000, seed=31)
    cal = TemperatureCalibrator().fit(p, y)
    t = torch.tensor([[0.2, 0.9]], dtype=torch.float32)
    out = cal(t)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.shape == (1, 2)
    assert isinstance(cal(0.3), float)
    a = cal(np.array([0.2, 0.9]))
    assert isinstance(a, np.ndarray) and np.allclose(out.numpy()[0], a, atol=1e-6)


@pytest.mark.parametrize("kind", [TemperatureCalibrator, IsotonicCalibrator])
def test_fit_and_call_refuse_bad_input(kind):
    p, _, y = synthetic(200, seed=32)
    with pytest.raises(RuntimeError, match="not fitted"):
        kind()(0.5)
    with pytest.raises(RuntimeError, match="not fitted"):
        kind().to_dict()
    for bad_p, bad_y, match in [
        (p[:MIN_SAMPLES - 1], y[:MIN_SAMPLES - 1], f"at least {MIN_SAMPLES} samples"),
        (p, np.zeros_like(y), "both outcomes"),
        (np.where(np.arange(200) == 3, np.nan, p), y, "non-finite"),
        (p * 1.5, y, r"\[0, 1\]"),
        (p, y[:-1], "199 labels for 200"),
        (p, y * 2, "labels 0 or 1"),
        (p[None], y, r"shape \(n,\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            kind().fit(bad_p, bad_y)
    cal = kind().fit(p, y)
    with pytest.raises(ValueError, match="non-finite"):
        cal(np.array([0.5, np.inf]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        cal(torch.tensor([1.01]))


@pytest.mark.parametrize("data, match", [
    ({"kind": "platt"}, "unknown calibrator kind"),
    ([1, 2], "mapping"),
    ({"kind": "temperature", "format_version": 2, "n_fit": 5}, "format_version"),
    ({"kind": "temperature", "format_version": 1, "n_fit": 0}, "n_fit"),
    ({"kind": "temperature", "format_version": 1, "n_fit": 5, "temperature": -1.0, "bias": 0.0, "fit_bias": True,
      "eps": 1e-6}, "temperature' must be > 0"),
    ({"kind": "temperature", "format_version": 1, "n_fit": 5, "temperature": 2.0, "bias": float("nan"),
      "fit_bias": True, "eps": 1e-6}, "finite number"),
    ({"kind": "isotonic", "format_version": 1, "n_fit": 5, "x": [0.1, 0.5], "y": [0.6, 0.2]}, "non-decreasing"),
    ({"kind": "isotonic", "format_version": 1, "n_fit": 5, "x": [0.1, 0.5], "y": [0.2]}, "one length"),
    ({"kind": "isotonic", "format_version": 1, "n_fit": 5, "x": [0.1, 1.5], "y": [0.2, 0.3]}, r"\[0, 1\]"),
])
def test_from_dict_refuses_bad_dictionaries(data, match):
    with pytest.raises(ValueError, match=match):
        calibrator_from_dict(data)


def test_calibrators_are_calibrators():
    assert issubclass(TemperatureCalibrator, Calibrator) and issubclass(IsotonicCalibrator, Calibrator)


# -------------------------------------------------------------------- splits
def test_split_groups_is_seeded_disjoint_and_complete():
    groups = np.repeat(np.arange(10) * 7 + 3, 5)
    fit, held = split_groups(groups, 0.5, rng=0)
    assert (fit ^ held).all()
    assert set(groups[fit]).isdisjoint(groups[held]) and len(set(groups[fit])) == 5
    again, _ = split_groups(groups, 0.5, rng=0)
    assert np.array_equal(fit, again)
    assert any(not np.array_equal(split_groups(groups, 0.5, rng=s)[0], fit) for s in range(1, 6))
    with pytest.raises(ValueError, match="2 distinct"):
        split_groups(np.zeros(4), rng=0)
    with pytest.raises(ValueError, match="fraction"):
        split_groups(groups, 1.0, rng=0)
