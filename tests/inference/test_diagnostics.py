"""MMD, expected coverage and effective sample size on cases with known answers."""

import math

import numpy as np
import pytest
import scipy.signal
import torch

from bayesgrasp.distributions import UniformSphere, VonMisesFisher
from bayesgrasp.inference.diagnostics import (
    coverage_curve,
    effective_sample_size,
    expected_coverage,
    hpd_ranks,
    mmd,
)


def _randn(*shape, seed):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


# --------------------------------------------------------------------------- MMD


def _brute_mmd(x, y, k, unbiased):
    kxx, kyy, kxy = k(x, x), k(y, y), k(x, y)
    n, m = len(x), len(y)
    if unbiased:
        return ((kxx.sum() - kxx.diag().sum()) / (n * (n - 1))
                + (kyy.sum() - kyy.diag().sum()) / (m * (m - 1)) - 2 * kxy.mean())
    return kxx.mean() + kyy.mean() - 2 * kxy.mean()


@pytest.mark.parametrize("unbiased", [True, False])
def test_mmd_matches_brute_force(unbiased):
    x, y = _randn(40, 3, seed=0), _randn(30, 3, seed=1) + 0.3
    lin = lambda a, b: a @ b.T
    torch.testing.assert_close(mmd(x, y, "linear", unbiased=unbiased), _brute_mmd(x, y, lin, unbiased))
    h = 0.7
    gauss = lambda a, b: torch.exp(-((a[:, None] - b[None]) ** 2).sum(-1) / (2 * h * h))
    torch.testing.assert_close(
        mmd(x, y, "gaussian", bandwidth=h, unbiased=unbiased), _brute_mmd(x, y, gauss, unbiased)
    )
    # the median heuristic: h = median pairwise distance of the pooled sample
    z = torch.cat([x, y])
    d = torch.cdist(z, z)[~torch.eye(70, dtype=torch.bool)]
    torch.testing.assert_close(mmd(x, y), mmd(x, y, bandwidth=float(d.median())))


def test_linear_biased_mmd_is_squared_distance_of_means():
    x, y = _randn(100, 4, seed=2), _randn(50, 4, seed=3)
    torch.testing.assert_close(mmd(x, y, "linear", unbiased=False), (x.mean(0) - y.mean(0)).pow(2).sum())
    assert float(mmd(x, x, "linear", unbiased=False)) == 0.0


def test_unbiased_mmd_averages_to_zero_and_biased_is_positive():
    u, b = [], []
    for s in range(100):
        x, y = _randn(20, 2, seed=2 * s), _randn(20, 2, seed=2 * s + 1)
        u.append(float(mmd(x, y, bandwidth=1.0)))
        b.append(float(mmd(x, y, bandwidth=1.0, unbiased=False)))
    u, b = np.array(u), np.array(b)
    assert abs(u.mean()) < 4 * u.std() / math.sqrt(len(u))
    assert (b > 0).all() and b.mean() > 10 * u.std() / math.sqrt(len(u))


def test_mmd_detects_a_rotated_von_mises_fisher_on_s3():
    mu = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    mu2 = torch.tensor([0.0, 0.0, math.sin(0.3), math.cos(0.3)], dtype=torch.float64)
    p = VonMisesFisher(mu, 20.0)
    x, y = p.sample((500,), generator=0), p.sample((500,), generator=1)
    z = VonMisesFisher(mu2, 20.0).sample((500,), generator=2)
    same, diff = float(mmd(x, y)), float(mmd(x, z))
    assert abs(same) < 0.01 and diff > 10 * abs(same) and diff > 0.05
    assert float(mmd(x, z, "linear")) > 10 * abs(float(mmd(x, y, "linear")))
    torch.testing.assert_close(mmd(x, z), mmd(z, x))


def test_mmd_bad_input():
    x = _randn(10, 3, seed=0)
    with pytest.raises(ValueError, match="same dimension"):
        mmd(x, _randn(10, 2, seed=1))
    with pytest.raises(ValueError, match="x must have shape"):
        mmd(x[0], x)
    with pytest.raises(ValueError, match="kernel"):
        mmd(x, x, kernel="laplace")
    with pytest.raises(ValueError, match="bandwidth"):
        mmd(x, x, bandwidth=0.0)
    with pytest.raises(ValueError, match="N, M >= 2"):
        mmd(x[:1], x)
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="y holds"):
        mmd(x, bad)


# --------------------------------------------------------------------------- coverage


def _gaussian_case(width_factor, n=2000, s=300, d=2, seed=0):
    """theta ~ N(m_i, 1) per pair; the approximate posterior is N(m_i, width_factor^2)."""
    m = _randn(n, d, seed=seed) * 3
    theta = m + _randn(n, d, seed=seed + 1)
    samples = m[:, None] + width_factor * _randn(n, s, d, seed=seed + 2)
    log_prob = lambda th: -0.5 * ((th - m[:, None]) / width_factor).pow(2).sum(-1)
    return log_prob, theta, samples


LEVELS = (0.2, 0.5, 0.68, 0.9, 0.95)


def test_exact_posterior_is_calibrated():
    log_prob, theta, samples = _gaussian_case(1.0)
    cov = expected_coverage(log_prob, theta, samples, LEVELS)
    lv = torch.tensor(LEVELS, dtype=torch.float64)
    err = 4 * torch.sqrt(lv * (1 - lv) / 2000) + 1 / 300
    assert ((cov - lv).abs() < err).all(), (cov, lv)


def test_overconfident_posterior_is_below_and_conservative_above():
    lv = torch.tensor(LEVELS, dtype=torch.float64)
    narrow = expected_coverage(*_gaussian_case(0.6), LEVELS)
    wide = expected_coverage(*_gaussian_case(1.6), LEVELS)
    assert (narrow < lv - 0.05).all(), narrow
    assert (wide > lv + 0.03).all(), wide


def test_coverage_on_the_sphere_toy_problem():
    # Seed Ch. 9 App. B on S^2: theta uniform, x ~ vMF(theta, 20); the exact
    # posterior is vMF(x, 20), and vMF(x, 80) is overconfident.
    n, s = 1000, 200
    theta = UniformSphere(2, dtype=torch.float64).sample((n,), generator=0)
    x = VonMisesFisher(theta, 20.0).sample(generator=1)
    for kappa, calibrated in ((20.0, True), (80.0, False)):
        post = VonMisesFisher(x, kappa)
        samples = post.sample((s,), generator=2).transpose(0, 1)  # (n, s, 3)
        log_prob = lambda th: post.log_prob(th.transpose(0, 1)).transpose(0, 1)
        cov = expected_coverage(log_prob, theta, samples, (0.5, 0.9))
        lv = torch.tensor([0.5, 0.9], dtype=torch.float64)
        if calibrated:
            assert ((cov - lv).abs() < 4 * torch.sqrt(lv * (1 - lv) / n) + 1 / s).all(), cov
        else:
            assert (cov < lv - 0.1).all(), cov


def test_coverage_curve_and_ranks():
    log_prob, theta, samples = _gaussian_case(1.0, n=500, s=100)
    lv, cov = coverage_curve(log_prob, theta, samples, n_levels=11)
    assert lv.shape == cov.shape == (11,)
    assert float(cov[0]) == 0.0 and float(cov[-1]) == 1.0
    assert (cov[1:] >= cov[:-1]).all()
    r = hpd_ranks(log_prob, theta, samples)
    assert r.shape == (500,) and ((r >= 0) & (r <= 1)).all()
    # a true value at the mode of the density has rank 0
    top = lambda th: -(th - theta[:, None]).pow(2).sum(-1)
    assert (hpd_ranks(top, theta, samples) == 0).all()


def test_coverage_bad_input():
    log_prob, theta, samples = _gaussian_case(1.0, n=20, s=10)
    with pytest.raises(ValueError, match="samples must have shape"):
        expected_coverage(log_prob, theta, samples[:, :, :1])
    with pytest.raises(ValueError, match="theta_true"):
        expected_coverage(log_prob, theta[0], samples)
    with pytest.raises(ValueError, match="log_prob_fn must return"):
        expected_coverage(lambda th: th.sum(), theta, samples)
    with pytest.raises(ValueError, match="levels"):
        expected_coverage(log_prob, theta, samples, levels=(0.5, 1.5))
    with pytest.raises(ValueError, match="n_levels"):
        coverage_curve(log_prob, theta, samples, n_levels=1)


# --------------------------------------------------------------------------- ESS


def _ar1(phi, n, c, d, seed):
    """Stationary AR(1) chains x_t = phi x_{t-1} + sqrt(1 - phi^2) e_t: (n, c, d)."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal((n, c, d)) * math.sqrt(1 - phi * phi)
    x0 = rng.standard_normal((c, d))
    x = scipy.signal.lfilter([1.0], [1.0, -phi], e, axis=0, zi=(phi * x0)[None])[0]
    return torch.from_numpy(x)


@pytest.mark.parametrize("phi, rel", [(0.0, 0.1), (0.5, 0.15), (0.9, 0.25), (-0.3, 0.15)])
def test_ess_of_ar1_chains_matches_known_value(phi, rel):
    n, c, d = 4000, 4, 3
    ess = effective_sample_size(_ar1(phi, n, c, d, seed=int(10 * abs(phi)) + (phi < 0)))
    expected = n * c * (1 - phi) / (1 + phi)
    assert ess.shape == (d,) and ess.dtype == torch.float64
    np.testing.assert_allclose(ess.numpy(), expected, rtol=rel)


def test_ess_sees_unmixed_chains():
    x = _ar1(0.0, 1000, 4, 1, seed=5)
    x = x + torch.tensor([0.0, 3.0, -3.0, 6.0], dtype=torch.float64)[None, :, None]
    assert float(effective_sample_size(x)[0]) < 100  # far below n C = 4000


def test_ess_bad_input():
    with pytest.raises(ValueError, match="chains must have shape"):
        effective_sample_size(torch.zeros(100, 3))
    with pytest.raises(ValueError, match="n >= 4"):
        effective_sample_size(torch.zeros(3, 2, 1))
    x = _ar1(0.5, 100, 2, 2, seed=0)
    x[5, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="chains"):
        effective_sample_size(x)
    assert torch.isnan(effective_sample_size(torch.ones(50, 2, 1, dtype=torch.float64))).all()
