"""PowerSpherical: normaliser, sampler law, reparameterised gradients, validation."""

import math

import pytest
import scipy.integrate
import scipy.stats
import torch

from bayesgrasp.distributions import PowerSpherical, UniformSphere, log_sphere_area


def _unit(shape, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g, dtype=dtype)
    return x / x.norm(dim=-1, keepdim=True)


def test_shapes_and_broadcasting():
    ps = PowerSpherical(_unit((3, 4), 0), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert ps.batch_shape == (3,) and ps.event_shape == (4,)
    assert ps.sample((5,), generator=0).shape == (5, 3, 4)
    assert ps.rsample(generator=1).shape == (3, 4)
    assert ps.log_prob(ps.sample((7,), generator=2)).shape == (7, 3)
    # one direction, a (2, 3) grid of concentrations
    ps2 = PowerSpherical(_unit((4,), 1), torch.ones(2, 3, dtype=torch.float64))
    assert ps2.batch_shape == (2, 3)
    assert ps2.sample((5,), generator=0).shape == (5, 2, 3, 4)
    # a Python float scale
    ps3 = PowerSpherical(_unit((2, 3), 2), 4.0)
    assert ps3.batch_shape == (2,) and ps3.scale.dtype == torch.float64
    # one point evaluated under every batch member
    assert ps.log_prob(_unit((4,), 3)).shape == (3,)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_samples_stay_on_sphere_and_are_reproducible(dtype):
    ps = PowerSpherical(_unit((3, 4), 0, dtype), torch.tensor([0.5, 10.0, 500.0], dtype=dtype))
    x = ps.sample((2000,), generator=0)
    assert x.dtype == dtype
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert (x.norm(dim=-1) - 1).abs().max() < tol
    assert torch.equal(x, ps.sample((2000,), generator=0))
    assert not torch.equal(x, ps.sample((2000,), generator=1))
    assert torch.isfinite(ps.log_prob(x)).all()


@pytest.mark.parametrize("d", [2, 3, 4, 5])
@pytest.mark.parametrize("kappa", [0.3, 4.0, 50.0])
def test_density_integrates_to_one_by_quadrature(d, kappa):
    # On S^{d-1}, the integral of f(mu^T x) is area(S^{d-2}) int f(t) (1 - t^2)^{(d-3)/2} dt.
    mu = _unit((d,), d)
    ps = PowerSpherical(mu, kappa)
    log_c = float(-ps.log_normalizer())
    area = math.exp(log_sphere_area(d - 2)) if d > 2 else 2.0
    integrand = lambda t: math.exp(log_c + kappa * math.log1p(t)) * (1 - t * t) ** ((d - 3) / 2)
    total, _ = scipy.integrate.quad(integrand, -1, 1, limit=200)
    assert total * area == pytest.approx(1.0, rel=1e-6)


def test_density_integrates_to_one_monte_carlo_s2():
    ps = PowerSpherical(_unit((2, 3), 5), torch.tensor([1.0, 3.0], dtype=torch.float64))
    u = UniformSphere(2, dtype=torch.float64).sample((200_000,), generator=0)
    est = ps.log_prob(u.unsqueeze(1)).exp().mean(0) * math.exp(log_sphere_area(2))
    torch.testing.assert_close(est, torch.ones(2, dtype=torch.float64), rtol=0.03, atol=0)


def test_log_prob_matches_oracle_package():
    oracle = pytest.importorskip("power_spherical")
    mu = _unit((4,), 7)
    x = _unit((50, 4), 8)
    for kappa in (0.5, 8.0, 30.0):
        ours = PowerSpherical(mu, kappa).log_prob(x)
        ref = oracle.PowerSpherical(mu, torch.tensor(kappa, dtype=torch.float64)).log_prob(x)
        torch.testing.assert_close(ours, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("d", [2, 3, 4])
def test_sampled_cosine_follows_exact_marginal(d):
    # The density in log_prob makes (1 + mu^T x) / 2 ~ Beta(kappa + (d-1)/2, (d-1)/2).
    kappa = 6.0
    mu = _unit((d,), 11 + d)
    x = PowerSpherical(mu, kappa).sample((4000,), generator=d)
    t = (x @ mu).numpy()
    beta = 0.5 * (d - 1)
    p = scipy.stats.kstest((1 + t) / 2, scipy.stats.beta(kappa + beta, beta).cdf).pvalue
    assert p > 1e-3


def test_tangent_direction_is_uniform_s2():
    mu = _unit((3,), 3)
    x = PowerSpherical(mu, 5.0).sample((4000,), generator=3)
    # an orthonormal frame (e1, e2) of the tangent plane at mu
    e1 = torch.linalg.svd((torch.eye(3, dtype=torch.float64) - torch.outer(mu, mu)))[0][:, 0]
    e2 = torch.linalg.cross(mu, e1)
    phi = torch.atan2(x @ e2, x @ e1).numpy()
    assert scipy.stats.kstest(phi, scipy.stats.uniform(-math.pi, 2 * math.pi).cdf).pvalue > 1e-3


def test_mean_and_entropy_match_monte_carlo():
    mu = _unit((4,), 4)
    ps = PowerSpherical(mu, 3.0)
    x = ps.sample((100_000,), generator=4)
    torch.testing.assert_close(x.mean(0), ps.mean, atol=0.01, rtol=0)
    assert float(-ps.log_prob(x).mean()) == pytest.approx(float(ps.entropy()), abs=0.01)


def test_log_prob_at_antipode_is_minus_inf_without_nan():
    mu = _unit((3, 4), 9)
    ps = PowerSpherical(mu, torch.tensor([0.5, 1.0, 20.0], dtype=torch.float64))
    lp = ps.log_prob(-mu)
    assert torch.isneginf(lp).all()
    # float32 rounding can push mu^T x just below -1
    ps32 = PowerSpherical(mu.float(), 2.0)
    assert torch.isneginf(ps32.log_prob(-mu.float())).all()


def test_rsample_gradients_match_analytic_derivatives():
    # E[x] = m(kappa) mu with m = kappa / (kappa + d - 1). For the loss
    # E[(mu0 + c)^T x] at loc = mu0: d/dkappa = m'(kappa) (1 + c^T mu0) with
    # m' = (d - 1) / (kappa + d - 1)^2, and d/dloc = m (I - mu0 mu0^T) c
    # (loc is normalised, so only the tangent part of the gradient survives).
    d, k0 = 4, 3.0
    mu0 = _unit((d,), 12)
    loc = mu0.clone().requires_grad_(True)
    kappa = torch.tensor(k0, dtype=torch.float64, requires_grad=True)
    c = _unit((d,), 13)
    x = PowerSpherical(loc, kappa).rsample((200_000,), generator=5)
    (x @ (mu0 + c)).mean().backward()
    m = k0 / (k0 + d - 1)
    dm = (d - 1) / (k0 + d - 1) ** 2
    assert float(kappa.grad) == pytest.approx(dm * (1 + float(c @ mu0)), abs=4e-3)
    tangent = torch.eye(d, dtype=torch.float64) - torch.outer(mu0, mu0)
    torch.testing.assert_close(loc.grad, m * tangent @ c, atol=0.01, rtol=0)


def test_log_prob_gradient_in_value_is_finite():
    mu = _unit((4,), 14)
    x = _unit((10, 4), 15).requires_grad_(True)
    PowerSpherical(mu, 30.0).log_prob(x).sum().backward()
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_scale_raises(bad):
    with pytest.raises(ValueError, match="scale"):
        PowerSpherical(_unit((3,), 0), bad)
    with pytest.raises(ValueError, match="scale"):
        PowerSpherical(_unit((2, 3), 0), torch.tensor([1.0, bad], dtype=torch.float64))


def test_bad_loc_and_value_raise():
    with pytest.raises(ValueError, match="loc"):
        PowerSpherical(torch.tensor([1.0, 1.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="loc"):
        PowerSpherical(torch.tensor([1.0]), 1.0)
    with pytest.raises(ValueError, match="loc"):
        PowerSpherical(torch.tensor([float("nan"), 0.0, 0.0]), 1.0)
    with pytest.raises(TypeError, match="loc"):
        PowerSpherical(torch.tensor([1, 0, 0]), 1.0)
    with pytest.raises(ValueError, match="broadcast"):
        PowerSpherical(_unit((3, 4), 0), torch.ones(2, dtype=torch.float64))
    ps = PowerSpherical(_unit((4,), 0), 1.0)
    with pytest.raises(ValueError, match="value"):
        ps.log_prob(_unit((5, 3), 1))
    with pytest.raises(ValueError, match="unit sphere"):
        ps.log_prob(2 * _unit((5, 4), 1))


def test_generator_required_and_validation_independent_of_torch_flag():
    ps = PowerSpherical(_unit((4,), 0), 1.0)
    with pytest.raises(TypeError, match="generator"):
        ps.sample((3,))
    with pytest.raises(TypeError, match="generator"):
        ps.rsample((3,), generator=None)
    assert ps.sample((3,), generator=0).shape == (3, 4)  # seed 0 is a seed
    old = torch.distributions.Distribution._validate_args
    torch.distributions.Distribution.set_default_validate_args(False)
    try:
        with pytest.raises(ValueError):
            PowerSpherical(_unit((4,), 0), -1.0)
        with pytest.raises(ValueError):
            ps.log_prob(torch.ones(4, dtype=torch.float64))
    finally:
        torch.distributions.Distribution.set_default_validate_args(old)


def test_expand_and_mixture_same_family():
    # batch_shape is real (unlike the PyPI package), so torch's mixture works.
    locs = _unit((3, 4), 20)
    ps = PowerSpherical(locs, torch.tensor([1.0, 5.0, 9.0], dtype=torch.float64))
    x = _unit((10, 4), 21)
    big = ps.expand((2, 3))
    assert big.batch_shape == (2, 3)
    torch.testing.assert_close(big.log_prob(x[:, None, None]), ps.log_prob(x[:, None]).unsqueeze(1).expand(10, 2, 3))
    w = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64)
    mix = torch.distributions.MixtureSameFamily(torch.distributions.Categorical(w), ps)
    ref = torch.logsumexp(w.log() + ps.log_prob(x[:, None]), -1)
    torch.testing.assert_close(mix.log_prob(x), ref)
