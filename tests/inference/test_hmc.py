"""Geodesic HMC: integrator identities, invariance on targets with known moments, API contracts.

Monte Carlo checks compare against closed forms within a few standard errors
estimated from independent chain means, and also require the standard error
to be small, so a biased sampler cannot pass by being noisy.
"""

from __future__ import annotations

import math

import pytest
import torch
from scipy import integrate, special

from bayesgrasp.distributions.uniform import UniformBox, UniformSphere
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, R3S1, R3S3, Sphere
from bayesgrasp.inference.hmc import GeodesicHMC, HMCResult
from bayesgrasp.inference.posterior import Posterior

F64 = torch.float64


class _Flat:
    """Improper flat prior: log p = 0 (the target is carried by log_ratio)."""

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        return torch.zeros(theta.shape[:-1], dtype=theta.dtype, device=theta.device)


def _unit(v: list[float]) -> torch.Tensor:
    t = torch.tensor(v, dtype=F64)
    return t / t.norm()


def _check_mean(samples: torch.Tensor, exact: float, max_se: float, n_se: float = 4.5) -> None:
    """samples (n, C): chain means are independent; compare the pooled mean to ``exact``."""
    chain_means = samples.mean(0)
    est = float(chain_means.mean())
    se = float(chain_means.std() / math.sqrt(chain_means.numel()))
    assert se < max_se, f"Monte Carlo error {se:.4g} too large for a meaningful check"
    assert abs(est - exact) < n_se * se + 1e-3, f"estimate {est:.5f} vs exact {exact:.5f} (se {se:.2g})"


def _r3s3_target() -> Posterior:
    """A smooth, coupled log density on R3 x S3 (for integrator checks)."""
    m = torch.tensor([0.2, -0.1, 0.3], dtype=F64)
    mu = _unit([0.3, -0.5, 0.2, 0.8])
    a = torch.tensor([[0.5, 0.0, -0.3, 0.1], [0.0, 0.4, 0.2, 0.0], [0.1, 0.1, 0.0, 0.6]], dtype=F64)

    def log_ratio(t: torch.Tensor) -> torch.Tensor:
        x, q = t[..., :3], t[..., 3:]
        mm, mumu, aa = m.to(t.dtype), mu.to(t.dtype), a.to(t.dtype)
        return -0.5 * ((x - mm) ** 2).sum(-1) + 4.0 * (q @ mumu) ** 2 + (x * (q @ aa.T)).sum(-1)

    return Posterior(_Flat(), log_ratio, R3S3(antipodal=True))


# ---------------------------------------------------------------------------- integrator
def test_leapfrog_is_reversible_on_r3s3() -> None:
    post = _r3s3_target()
    hmc = GeodesicHMC(post, (0.05, 0.04), 25, jitter=False)
    m = post.manifold
    theta0 = m.random(16, generator=1, dtype=F64)
    v0 = m.proju(theta0, torch.randn(16, 7, generator=torch.Generator().manual_seed(2), dtype=F64))
    theta1, v1 = hmc.integrate(theta0, v0, 25)
    assert float(m.dist(theta0, theta1).min()) > 0.05  # it really moved
    theta2, v2 = hmc.integrate(theta1, -v1, 25)
    torch.testing.assert_close(theta2, theta0, atol=1e-10, rtol=0)
    torch.testing.assert_close(-v2, v0, atol=1e-10, rtol=0)
    # points stay on the manifold and velocities tangent
    m.check_point(theta1)
    m.check_vector(theta1, v1)


def test_energy_error_shrinks_like_step_squared() -> None:
    post = _r3s3_target()
    m = post.manifold
    theta0 = m.random(64, generator=3, dtype=F64)
    v0 = m.proju(theta0, torch.randn(64, 7, generator=torch.Generator().manual_seed(4), dtype=F64))
    errs = []
    for eps, n in ((0.08, 10), (0.04, 20), (0.02, 40)):  # same trajectory length 0.8
        hmc = GeodesicHMC(post, eps, n, jitter=False)
        theta1, v1 = hmc.integrate(theta0, v0, n)
        dh = hmc.hamiltonian(theta1, v1) - hmc.hamiltonian(theta0, m.proju(theta0, v0))
        errs.append(float(dh.abs().mean()))
    for big, small in zip(errs, errs[1:]):
        assert 3.0 < big / small < 5.5, errs  # second-order integrator: ratio ~ 4
    assert errs[-1] < 1e-3


def test_sphere_flow_is_the_great_circle() -> None:
    # With zero gradient the integrator must follow expmap exactly and keep |v|.
    post = Posterior(_Flat(), lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), Sphere(3))
    hmc = GeodesicHMC(post, 0.3, 7, jitter=False)
    x = Sphere(3).random(8, generator=5, dtype=F64)
    v = Sphere(3).proju(x, torch.randn(8, 4, generator=torch.Generator().manual_seed(6), dtype=F64))
    x1, v1 = hmc.integrate(x, v, 7)
    torch.testing.assert_close(x1, Sphere(3).expmap(x, 2.1 * v), atol=1e-12, rtol=0)
    torch.testing.assert_close(v1.norm(dim=-1), v.norm(dim=-1), atol=1e-12, rtol=0)


class _GenericSphere(Manifold):
    """S^2 seen only through the generic Manifold API (not a Sphere subclass)."""

    def __init__(self) -> None:
        self._s = Sphere(2)
        self.dim, self.ambient_dim, self.name = 2, 3, "S2-generic"

    def _check_on_manifold(self, x: torch.Tensor, name: str) -> None:
        self._s._check_on_manifold(x, name)

    def projx(self, x):  # type: ignore[no-untyped-def]
        return self._s.projx(x)

    def proju(self, x, u):  # type: ignore[no-untyped-def]
        return self._s.proju(x, u)

    def expmap(self, x, u):  # type: ignore[no-untyped-def]
        return self._s.expmap(x, u)

    def logmap(self, x, y):  # type: ignore[no-untyped-def]
        return self._s.logmap(x, y)

    def retr(self, x, u):  # type: ignore[no-untyped-def]
        return self._s.retr(x, u)

    def dist(self, x, y):  # type: ignore[no-untyped-def]
        return self._s.dist(x, y)

    def transp(self, x, y, v):  # type: ignore[no-untyped-def]
        return self._s.transp(x, y, v)

    def random(self, *shape, generator, dtype=torch.float32, device=None):  # type: ignore[no-untyped-def]
        return self._s.random(*shape, generator=generator, dtype=dtype, device=device)


def test_generic_manifold_path_matches_closed_form_sphere_flow() -> None:
    # expmap + parallel transport of the velocity is the geodesic flow too.
    mu = _unit([0.2, -0.3, 0.9])
    closed = Posterior(UniformSphere(2, dtype=F64), lambda t: 4.0 * (t @ mu), Sphere(2))
    generic = Posterior(UniformSphere(2, dtype=F64), lambda t: 4.0 * (t @ mu), _GenericSphere())
    x = Sphere(2).random(8, generator=0, dtype=F64)
    v = Sphere(2).proju(x, torch.randn(8, 3, generator=torch.Generator().manual_seed(1), dtype=F64))
    xa, va = GeodesicHMC(closed, 0.1, 15, jitter=False).integrate(x, v, 15)
    xb, vb = GeodesicHMC(generic, 0.1, 15, jitter=False).integrate(x, v, 15)
    torch.testing.assert_close(xa, xb, atol=1e-10, rtol=0)
    torch.testing.assert_close(va, vb, atol=1e-10, rtol=0)


# ---------------------------------------------------------------------------- invariance
def test_gaussian_on_r3_mean_and_covariance() -> None:
    # prior N(0, I) times ratio exp(-(t - m)^T A (t - m) / 2): posterior precision I + A.
    a = torch.tensor([[2.0, 0.5, 0.0], [0.5, 1.0, 0.3], [0.0, 0.3, 0.5]], dtype=F64)
    m = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    prior = torch.distributions.MultivariateNormal(torch.zeros(3, dtype=F64), torch.eye(3, dtype=F64))
    post = Posterior(prior, lambda t: -0.5 * (((t - m) @ a) * (t - m)).sum(-1), Euclidean(3))
    cov = torch.linalg.inv(torch.eye(3, dtype=F64) + a)
    mean = cov @ a @ m
    init = torch.randn(48, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    res = GeodesicHMC(post, 0.3, 8).sample(init, 250, burn_in=100, generator=0)
    for i in range(3):
        _check_mean(res.samples[..., i], float(mean[i]), max_se=0.02)
    x = res.samples.reshape(-1, 3)
    emp_cov = torch.cov(x.T)
    torch.testing.assert_close(emp_cov, cov, atol=0.05, rtol=0.1)
    assert 0.6 < res.overall_acceptance <= 1.0


@pytest.mark.parametrize("n", [2, 3])
def test_von_mises_fisher_mean_resultant(n: int) -> None:
    kappa = 6.0
    mu = _unit([0.3, -0.4, 0.8, 0.1][: n + 1])
    post = Posterior(UniformSphere(n, dtype=F64), lambda t: kappa * (t @ mu), Sphere(n))
    init = Sphere(n).random(48, generator=10 + n, dtype=F64)
    res = GeodesicHMC(post, 0.15, 10).sample(init, 200, burn_in=60, generator=n)
    d = n + 1
    # E[mu^T x] = I_{d/2}(k) / I_{d/2 - 1}(k); on S^2 this is coth(k) - 1/k.
    exact = float(special.iv(d / 2, kappa) / special.iv(d / 2 - 1, kappa))
    if n == 2:
        assert exact == pytest.approx(1 / math.tanh(kappa) - 1 / kappa, rel=1e-12)
    _check_mean(res.samples @ mu, exact, max_se=0.01)


def test_von_mises_fisher_exact_at_moderate_acceptance() -> None:
    # At acceptance ~0.7 the Metropolis correction carries real weight: a wrong
    # energy (e.g. kinetic energy of an unprojected momentum) biases the moments.
    kappa, d = 20.0, 4
    mu = _unit([0.5, -0.5, 0.5, 0.5])
    post = Posterior(UniformSphere(3, dtype=F64), lambda t: kappa * (t @ mu), Sphere(3), validate=False)
    init = Sphere(3).random(64, generator=21, dtype=F64)
    res = GeodesicHMC(post, 0.35, 4).sample(init, 250, burn_in=50, generator=21)
    assert 0.5 < res.overall_acceptance < 0.9
    c = res.samples @ mu
    a = float(special.iv(d / 2, kappa) / special.iv(d / 2 - 1, kappa))
    _check_mean(c, a, max_se=0.002, n_se=4.0)
    # vMF: E[(mu^T x)^2] = 1 - (d - 1) A_d(kappa) / kappa
    _check_mean(c**2, 1 - (d - 1) * a / kappa, max_se=0.004, n_se=4.0)


def test_antipodal_target_visits_both_modes() -> None:
    kappa = 4.0
    mu = _unit([0.1, 0.7, -0.2, 0.6])
    post = Posterior(UniformSphere(3, dtype=F64), lambda t: kappa * (t @ mu) ** 2, Sphere(3, antipodal=True))
    # Every chain starts in the +mu mode.
    init = (mu + 0.05 * torch.randn(32, 4, generator=torch.Generator().manual_seed(1), dtype=F64))
    init = init / init.norm(dim=-1, keepdim=True)
    res = GeodesicHMC(post, 0.2, 12).sample(init, 250, burn_in=50, generator=7)
    c = res.samples @ mu
    # The marginal of t = mu^T q on S^3 has density ~ exp(k t^2) sqrt(1 - t^2).
    num = integrate.quad(lambda t: t * t * math.exp(kappa * t * t) * math.sqrt(1 - t * t), -1, 1)[0]
    den = integrate.quad(lambda t: math.exp(kappa * t * t) * math.sqrt(1 - t * t), -1, 1)[0]
    _check_mean(c**2, num / den, max_se=0.01)
    frac_neg = float((c < 0).double().mean())
    assert 0.35 < frac_neg < 0.65, frac_neg
    # Most chains cross to the -mu mode at least once.
    assert float((c < 0).any(0).double().mean()) > 0.8


def test_product_target_on_r3s1_with_per_factor_steps() -> None:
    kappa = 3.0
    sd = torch.tensor([0.02, 0.05, 0.03], dtype=F64)  # centimetre-scale positions
    m = torch.tensor([0.4, -0.1, 0.05], dtype=F64)
    mu = _unit([0.6, -0.8])

    def log_ratio(t: torch.Tensor) -> torch.Tensor:
        x, q = t[..., :3], t[..., 3:]
        return -0.5 * (((x - m) / sd) ** 2).sum(-1) + kappa * (q @ mu)

    manifold = R3S1()
    post = Posterior(_Flat(), log_ratio, manifold)
    gen = torch.Generator().manual_seed(3)
    init = torch.cat([m + 0.01 * torch.randn(48, 3, generator=gen, dtype=F64), Sphere(1).random(48, generator=gen, dtype=F64)], -1)
    res = GeodesicHMC(post, (0.01, 0.3), 10).sample(init, 200, burn_in=60, generator=11)
    x, q = res.samples[..., :3], res.samples[..., 3:]
    for i in range(3):
        _check_mean(x[..., i], float(m[i]), max_se=0.005)
        _check_mean((x[..., i] - m[i]) ** 2, float(sd[i] ** 2), max_se=float(sd[i] ** 2) / 10)
    _check_mean(q @ mu, float(special.iv(1, kappa) / special.iv(0, kappa)), max_se=0.01)
    assert res.step_size == (0.01, 0.3)


def test_jitter_breaks_half_period_trajectories() -> None:
    # Standard normal on R^1 x ... with eps * L = pi: the exact flow maps x to -x,
    # so without jitter every chain keeps |x| near its start.
    prior = torch.distributions.Normal(torch.zeros(3, dtype=F64), 1.0)

    class _Indep:
        def log_prob(self, t: torch.Tensor) -> torch.Tensor:
            return prior.log_prob(t).sum(-1)

    post = Posterior(_Indep(), lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), Euclidean(3))
    init = torch.full((32, 3), 0.2, dtype=F64)
    kw = dict(burn_in=0, generator=0)
    stuck = GeodesicHMC(post, math.pi / 20, 20, jitter=False).sample(init, 100, **kw)
    mixed = GeodesicHMC(post, math.pi / 20, 20, jitter=0.3).sample(init, 100, **kw)
    assert float((stuck.samples**2).mean()) < 0.2  # far from the true variance 1
    _check_mean(mixed.samples**2, 1.0, max_se=0.05, n_se=5.0)


def test_box_support_rejects_outside_and_never_returns_nan() -> None:
    # Uniform prior on a box: a proposal leaving the box has log p = -inf and is a
    # rejected divergence; samples stay inside and are uniform.
    box = UniformBox(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    post = Posterior(box, lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), Euclidean(3))
    init = torch.full((32, 3), 0.5, dtype=F64)
    res = GeodesicHMC(post, 0.1, 5).sample(init, 200, burn_in=20, generator=5)
    assert bool(torch.isfinite(res.samples).all()) and bool(torch.isfinite(res.log_prob).all())
    assert bool(((res.samples >= 0) & (res.samples <= 1)).all())
    assert res.n_divergent > 0
    _check_mean(res.samples[..., 0], 0.5, max_se=0.02)


# ---------------------------------------------------------------------------- API contracts
def test_result_shapes_thinning_and_acceptance() -> None:
    post = _r3s3_target()
    init = post.manifold.random(6, generator=0, dtype=torch.float32)
    calls: list[tuple[int, int]] = []
    res = GeodesicHMC(post, 0.05, 4).sample(init, 5, burn_in=3, thin=2, generator=0, progress=lambda i, n: calls.append((i, n)))
    assert isinstance(res, HMCResult)
    assert res.samples.shape == (5, 6, 7) and res.samples.dtype == torch.float32
    assert res.log_prob.shape == (5, 6)
    assert res.acceptance_rate.shape == (6,)
    assert bool(((res.acceptance_rate > 0) & (res.acceptance_rate <= 1)).all())
    assert res.overall_acceptance == pytest.approx(float(res.acceptance_rate.mean()))
    assert calls[-1] == (13, 13) and len(calls) == 13
    post.manifold.check_point(res.samples)
    torch.testing.assert_close(res.log_prob, post.log_prob(res.samples))
    assert res.time_s > 0


def test_seeded_runs_are_identical_and_seeds_differ() -> None:
    post = _r3s3_target()
    init = post.manifold.random(8, generator=0, dtype=F64)
    hmc = GeodesicHMC(post, 0.05, 5)
    a = hmc.sample(init, 10, burn_in=2, generator=0)
    b = hmc.sample(init, 10, burn_in=2, generator=torch.Generator().manual_seed(0))
    c = hmc.sample(init, 10, burn_in=2, generator=1)
    assert torch.equal(a.samples, b.samples)
    assert not torch.equal(a.samples, c.samples)


def test_step_size_adaptation_reaches_target_acceptance() -> None:
    kappa = 6.0
    mu = _unit([0.0, 0.0, 1.0])
    post = Posterior(UniformSphere(2, dtype=F64), lambda t: kappa * (t @ mu), Sphere(2))
    init = Sphere(2).random(32, generator=0, dtype=F64)
    # 3.0 rad is far too large (acceptance near 0); adaptation must shrink it.
    res = GeodesicHMC(post, 3.0, 5, adapt_step_size=True, target_accept=0.7).sample(init, 100, burn_in=200, generator=0)
    assert res.step_size[0] < 2.0
    assert 0.55 < res.mean_accept_prob < 0.85
    fixed = GeodesicHMC(post, 3.0, 5).sample(init, 20, burn_in=0, generator=0)
    assert fixed.step_size == (3.0,)


def test_bad_input_is_refused() -> None:
    post = _r3s3_target()
    good = post.manifold.random(4, generator=0, dtype=F64)
    with pytest.raises(ValueError, match="step_size"):
        GeodesicHMC(post, 0.0, 5)
    with pytest.raises(ValueError, match="step_size"):
        GeodesicHMC(post, (0.01, -0.1), 5)
    with pytest.raises(ValueError, match="step_size"):
        GeodesicHMC(post, (0.01, 0.01, 0.01), 5)
    with pytest.raises(ValueError, match="n_leapfrog"):
        GeodesicHMC(post, 0.01, 0)
    with pytest.raises(ValueError, match="jitter"):
        GeodesicHMC(post, 0.01, 5, jitter=1.5)
    with pytest.raises(TypeError, match="manifold"):
        GeodesicHMC(object(), 0.01, 5)  # type: ignore[arg-type]
    hmc = GeodesicHMC(post, 0.01, 5)
    off = good.clone()
    off[0, 3:] *= 1.1  # quaternion not unit
    with pytest.raises(ValueError, match="init"):
        hmc.sample(off, 5, generator=0)
    with pytest.raises(ValueError, match="init"):
        hmc.sample(good[0], 5, generator=0)  # not (C, D)
    nan = good.clone()
    nan[1, 0] = float("nan")
    with pytest.raises(ValueError, match="init"):
        hmc.sample(nan, 5, generator=0)
    with pytest.raises(ValueError, match="n_samples"):
        hmc.sample(good, 0, generator=0)
    with pytest.raises(ValueError, match="thin"):
        hmc.sample(good, 3, thin=0, generator=0)
    with pytest.raises(TypeError):
        hmc.sample(good, 3, generator=None)  # type: ignore[arg-type]
    box = UniformBox(torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64))
    boxed = Posterior(box, lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), Euclidean(3))
    with pytest.raises(ValueError, match="not finite"):
        GeodesicHMC(boxed, 0.1, 3).sample(torch.full((2, 3), 2.0, dtype=F64), 3, generator=0)


def test_autograd_fallback_for_targets_without_rgrad() -> None:
    # A bare target (manifold + log_prob) gets its gradient from autograd.
    class _Bare:
        manifold = Sphere(2)

        def log_prob(self, t: torch.Tensor) -> torch.Tensor:
            return 5.0 * t[..., 2]

    post = Posterior(UniformSphere(2, dtype=F64), lambda t: 5.0 * t[..., 2], Sphere(2))
    x = Sphere(2).random(5, generator=0, dtype=F64)
    lp_a, g_a = GeodesicHMC(_Bare(), 0.1, 3).log_prob_and_rgrad(x)
    lp_b, g_b = GeodesicHMC(post, 0.1, 3).log_prob_and_rgrad(x)
    torch.testing.assert_close(g_a, g_b)
    torch.testing.assert_close(lp_a - lp_b, torch.full_like(lp_a, math.log(4 * math.pi)))


@pytest.mark.slow
def test_seed_settings_on_r3s3_antipodal_product() -> None:
    # The seed's settings (eps 0.01, L 20) on a product target; more chains and
    # transitions for a tighter check of both factors.
    kappa = 10.0
    mu = _unit([0.0, 0.0, 0.0, 1.0])
    m = torch.tensor([0.1, 0.2, 0.3], dtype=F64)

    def log_ratio(t: torch.Tensor) -> torch.Tensor:
        return -0.5 * (((t[..., :3] - m) / 0.05) ** 2).sum(-1) + kappa * (t[..., 3:] @ mu) ** 2

    post = Posterior(_Flat(), log_ratio, R3S3(antipodal=True))
    gen = torch.Generator().manual_seed(0)
    init = torch.cat([m + 0.05 * torch.randn(128, 3, generator=gen, dtype=F64), Sphere(3).random(128, generator=gen, dtype=F64)], -1)
    res = GeodesicHMC(post, (0.01, 0.03), 20).sample(init, 400, burn_in=200, generator=1)
    c = res.samples[..., 3:] @ mu
    num = integrate.quad(lambda t: t * t * math.exp(kappa * t * t) * math.sqrt(1 - t * t), -1, 1)[0]
    den = integrate.quad(lambda t: math.exp(kappa * t * t) * math.sqrt(1 - t * t), -1, 1)[0]
    _check_mean(c**2, num / den, max_se=0.005)
    for i in range(3):
        _check_mean((res.samples[..., i] - m[i]) ** 2, 0.0025, max_se=0.0002)
    assert 0.3 < float((c < 0).double().mean()) < 0.7
