"""VonMisesFisher: normaliser against closed forms, Wood's sampler against exact laws."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.special
import scipy.stats
import torch

from bayesgrasp.distributions import UniformSphere, VonMisesFisher, log_sphere_area
from bayesgrasp.distributions.von_mises_fisher import log_bessel_iv


def _unit(shape, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g, dtype=dtype)
    return x / x.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("kappa", [0.01, 1.0, 20.0, 700.0])
def test_normaliser_matches_closed_forms(kappa):
    k = torch.tensor(kappa, dtype=torch.float64)
    # d = 3: C = kappa / (4 pi sinh kappa), written stably for large kappa
    log_c3 = math.log(kappa) - math.log(2 * math.pi) - kappa - math.log1p(-math.exp(-2 * kappa))
    assert float(VonMisesFisher(_unit((3,), 0), k).log_normalizer()) == pytest.approx(log_c3, rel=1e-9, abs=1e-9)
    # d = 2: C = 1 / (2 pi I0(kappa))
    log_c2 = -math.log(2 * math.pi) - (math.log(scipy.special.i0e(kappa)) + kappa)
    assert float(VonMisesFisher(_unit((2,), 0), k).log_normalizer()) == pytest.approx(log_c2, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("d", [2, 3, 4, 5])
def test_density_integrates_to_one_by_quadrature(d):
    kappa = 20.0
    vmf = VonMisesFisher(_unit((d,), d), kappa)
    log_c = float(vmf.log_normalizer())
    area = math.exp(log_sphere_area(d - 2)) if d > 2 else 2.0
    f = lambda t: math.exp(log_c + kappa * t) * (1 - t * t) ** ((d - 3) / 2)
    total, _ = scipy.integrate.quad(f, -1, 1, limit=200)
    assert total * area == pytest.approx(1.0, rel=1e-6)


def test_density_integrates_to_one_monte_carlo_s3():
    vmf = VonMisesFisher(_unit((4,), 1), 2.0)
    u = UniformSphere(3, dtype=torch.float64).sample((200_000,), generator=0)
    est = vmf.log_prob(u).exp().mean() * math.exp(log_sphere_area(3))
    assert float(est) == pytest.approx(1.0, rel=0.03)


def test_log_bessel_gradient():
    k = torch.tensor([0.05, 1.0, 7.0, 80.0], dtype=torch.float64, requires_grad=True)
    for v in (0.0, 0.5, 1.0):
        assert torch.autograd.gradcheck(lambda kk: log_bessel_iv(v, kk), (k,))


def test_sampled_angle_on_circle_follows_von_mises():
    mu = _unit((2,), 3)
    x = VonMisesFisher(mu, 4.0).sample((4000,), generator=0)
    ang = torch.atan2(x[:, 1], x[:, 0]) - torch.atan2(mu[1], mu[0])
    ang = torch.remainder(ang + math.pi, 2 * math.pi) - math.pi
    assert scipy.stats.kstest(ang.numpy(), scipy.stats.vonmises(4.0).cdf).pvalue > 1e-3


@pytest.mark.parametrize("kappa", [0.5, 20.0, 300.0])
def test_sampled_cosine_on_s2_follows_exact_marginal(kappa):
    # On S^2, t = mu^T x has density kappa e^{kappa t} / (2 sinh kappa).
    mu = _unit((3,), 4)
    t = (VonMisesFisher(mu, kappa).sample((4000,), generator=1) @ mu).numpy()
    # F(s) = (e^{kappa (s - 1)} - e^{-2 kappa}) / (1 - e^{-2 kappa}), stable for large kappa
    cdf = lambda s: (np.exp(kappa * (s - 1)) - math.exp(-2 * kappa)) / -math.expm1(-2 * kappa)
    assert scipy.stats.kstest(t, cdf).pvalue > 1e-3


def test_mean_and_entropy_match_monte_carlo_s3():
    vmf = VonMisesFisher(_unit((2, 4), 5), torch.tensor([20.0, 2.0], dtype=torch.float64))
    x = vmf.sample((50_000,), generator=2)
    torch.testing.assert_close(x.mean(0), vmf.mean, atol=0.01, rtol=0)
    torch.testing.assert_close(-vmf.log_prob(x).mean(0), vmf.entropy(), atol=0.02, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_dtype_sphere_reproducible(dtype):
    vmf = VonMisesFisher(_unit((3, 4), 6, dtype), torch.tensor([1.0, 20.0, 1e4], dtype=dtype))
    assert vmf.batch_shape == (3,) and vmf.event_shape == (4,)
    x = vmf.sample((6, 5), generator=0)
    assert x.shape == (6, 5, 3, 4) and x.dtype == dtype
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert (x.norm(dim=-1) - 1).abs().max() < tol
    assert torch.equal(x, vmf.sample((6, 5), generator=0))
    assert vmf.log_prob(x).shape == (6, 5, 3)
    assert torch.isfinite(vmf.log_prob(x)).all()


def test_toy_posterior_symmetry():
    # Seed Ch. 9 App. B: x ~ vMF(theta, 20) and a uniform prior give the
    # posterior vMF(x, 20): the density is symmetric in (theta, x).
    theta, x = _unit((100, 4), 7), _unit((100, 4), 8)
    torch.testing.assert_close(
        VonMisesFisher(theta, 20.0).log_prob(x), VonMisesFisher(x, 20.0).log_prob(theta)
    )


def test_gradient_reaches_loc_and_concentration():
    loc = _unit((3,), 9).requires_grad_(True)
    k = torch.tensor(5.0, dtype=torch.float64, requires_grad=True)
    VonMisesFisher(loc, k).log_prob(_unit((10, 3), 10)).sum().backward()
    assert loc.grad.abs().sum() > 0 and k.grad.abs() > 0


def test_bad_input():
    for bad in (0.0, -2.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="concentration"):
            VonMisesFisher(_unit((3,), 0), bad)
    with pytest.raises(ValueError, match="loc"):
        VonMisesFisher(torch.tensor([0.5, 0.5, 0.0]), 1.0)
    vmf = VonMisesFisher(_unit((3,), 0), 1.0)
    with pytest.raises(TypeError, match="generator"):
        vmf.sample((2,))
    with pytest.raises(ValueError, match="value"):
        vmf.log_prob(torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="unit sphere"):
        vmf.log_prob(torch.ones(3, dtype=torch.float64))


def test_expand():
    vmf = VonMisesFisher(_unit((4,), 11), 3.0)
    big = vmf.expand((5,))
    x = _unit((7, 4), 12)
    assert big.batch_shape == (5,)
    torch.testing.assert_close(big.log_prob(x[:, None]), vmf.log_prob(x)[:, None].expand(7, 5))
