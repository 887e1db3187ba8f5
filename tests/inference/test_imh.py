"""Independence Metropolis-Hastings: proposal normalisation, exactness on targets with known moments, contracts.

Moment checks compare the pooled estimate against the closed form within a few standard
errors estimated from independent chain means, and require the error to be small, so a
biased sampler cannot pass by being noisy (as in test_hmc.py).
"""

from __future__ import annotations

import math

import pytest
import torch
from scipy import integrate

from bayesgrasp.geometry.manifolds import R3S1, R3S3
from bayesgrasp.distributions.mode_mixture import ModeMixtureProposal
from bayesgrasp.inference.imh import IMHResult, independence_mh
from bayesgrasp.inference.posterior import Posterior

F64 = torch.float64


class _Flat:
    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        return torch.zeros(theta.shape[:-1], dtype=theta.dtype)


def _unit(v: list[float]) -> torch.Tensor:
    t = torch.tensor(v, dtype=F64)
    return t / t.norm()


def _check_mean(samples: torch.Tensor, exact: float, max_se: float, n_se: float = 4.5) -> None:
    """samples (n, C): chain means are independent; compare the pooled mean to ``exact``."""
    chain_means = samples.mean(0)
    est = float(chain_means.mean())
    se = float(chain_means.std() / math.sqrt(chain_means.numel()))
    assert se < max_se, f"Monte Carlo error {se:.4g} too large for a meaningful check"
    assert abs(est - exact) < n_se * se + 1e-4, f"estimate {est:.5f} vs exact {exact:.5f} (se {se:.2g})"


def test_gaussian_times_antipodal_sphere_target_is_sampled_exactly() -> None:
    # pi(x, q) ~ N(x; m, s^2 I) exp(k (mu . q)^2) on R^3 x S^3, modes given off the truth.
    m = torch.tensor([0.05, -0.02, 0.3], dtype=F64)
    s, kappa = 0.01, 30.0
    mu = _unit([0.1, 0.7, -0.2, 0.6])

    def log_ratio(t: torch.Tensor) -> torch.Tensor:
        return -0.5 * ((t[..., :3] - m) ** 2).sum(-1) / s**2 + kappa * (t[..., 3:] @ mu) ** 2

    post = Posterior(_Flat(), log_ratio, R3S3())
    off = _unit([0.15, 0.65, -0.25, 0.6])
    modes = torch.stack([torch.cat([m + 0.01, off]), torch.cat([m - 0.005, -off])])
    res = independence_mh(post, ModeMixtureProposal(post.manifold, modes), 150, generator=4, n_chains=16, thin=2,
                          burn_in=20, n_pilot=1024, n_adapt=1)
    assert isinstance(res, IMHResult)
    assert res.samples.shape == (150, 16, 7)
    for i in range(3):
        _check_mean(res.samples[..., i], float(m[i]), max_se=0.002)
        _check_mean((res.samples[..., i] - m[i]) ** 2, s**2, max_se=2e-5)
    c = res.samples[..., 3:] @ mu
    num = integrate.quad(lambda t: t * t * math.exp(kappa * t * t) * math.sqrt(1 - t * t), -1, 1)[0]
    den = integrate.quad(lambda t: math.exp(kappa * t * t) * math.sqrt(1 - t * t), -1, 1)[0]
    _check_mean(c**2, num / den, max_se=0.005)
    # Both antipodal representatives are visited.
    assert 0.3 < float((c < 0).double().mean()) < 0.7
    assert 0.2 < res.overall_acceptance <= 1.0
    assert res.min_ess > 300
    assert res.n_evaluations == 1024 + 16 * (20 + 150 * 2)


def test_product_target_on_r3s1_without_adaptation() -> None:
    # Exact even with a poor, unadapted proposal (only slower): E[cos a] of vM(kappa) is I1/I0.
    from scipy import special

    kappa = 4.0
    post = Posterior(_Flat(), lambda t: -0.5 * (t[..., :3] ** 2).sum(-1) / 0.02**2 + kappa * t[..., 3], R3S1())
    modes = torch.tensor([[0.01, 0.0, -0.01, math.cos(0.3), math.sin(0.3)]], dtype=F64)
    q = ModeMixtureProposal(post.manifold, modes, position_scale=0.03, rotation_concentration=2.0)
    res = independence_mh(post, q, 200, generator=5, n_chains=16, thin=3, burn_in=20, n_pilot=0)
    _check_mean(res.samples[..., 3], float(special.i1(kappa) / special.i0(kappa)), max_se=0.01)
    _check_mean(res.samples[..., 0], 0.0, max_se=0.003)


def test_adaptation_raises_acceptance() -> None:
    m = torch.tensor([0.0, 0.0, 0.0], dtype=F64)
    post = Posterior(_Flat(), lambda t: -0.5 * ((t[..., :3] - m) ** 2).sum(-1) / 0.003**2
                     + 50.0 * (t[..., 3:] @ _unit([0, 0, 0, 1.0])) ** 2, R3S3())
    modes = torch.tensor([[0.002, 0.0, 0.0, 0.0, 0.0, 0.1, 0.995]], dtype=F64)
    modes[:, 3:] /= modes[:, 3:].norm()
    kw = dict(n_chains=4, thin=1, burn_in=5)

    def q() -> ModeMixtureProposal:
        return ModeMixtureProposal(post.manifold, modes, position_scale=0.03, rotation_concentration=5.0)

    plain = independence_mh(post, q(), 100, generator=6, n_pilot=0, **kw)
    adapted = independence_mh(post, q(), 100, generator=6, n_pilot=512, n_adapt=4, **kw)
    assert adapted.overall_acceptance > 2 * plain.overall_acceptance
    assert adapted.overall_acceptance > 0.3


def test_seeded_runs_repeat_and_differ() -> None:
    post = Posterior(_Flat(), lambda t: -0.5 * (t[..., :3] ** 2).sum(-1) / 0.01**2, R3S1())
    modes = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0]], dtype=F64)
    def run(seed: int) -> IMHResult:
        return independence_mh(post, ModeMixtureProposal(post.manifold, modes), 20, generator=seed)

    a, b, c = run(0), run(0), run(1)
    torch.testing.assert_close(a.samples, b.samples)
    assert not torch.equal(a.samples, c.samples)


def test_support_outside_the_target_is_never_returned() -> None:
    class Box:
        def log_prob(self, t: torch.Tensor) -> torch.Tensor:
            inside = (t[..., :3].abs() <= 0.01).all(-1)
            return torch.where(inside, torch.zeros_like(t[..., 0]), torch.full_like(t[..., 0], -math.inf))

    post = Posterior(Box(), lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), R3S1())
    modes = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0]], dtype=F64)
    res = independence_mh(post, ModeMixtureProposal(post.manifold, modes, position_scale=0.02), 50, generator=2)
    assert bool((res.samples[..., :3].abs() <= 0.01).all())
    assert bool(torch.isfinite(res.log_prob).all())


def test_bad_input_is_refused() -> None:
    post = Posterior(_Flat(), lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), R3S1())
    good = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0]], dtype=F64)
    with pytest.raises(ValueError, match="manifold|unit|norm"):
        ModeMixtureProposal(post.manifold, torch.tensor([[0.0, 0.0, 0.0, 2.0, 0.0]], dtype=F64))
    with pytest.raises(ValueError, match="defensive"):
        ModeMixtureProposal(post.manifold, good, defensive=1.0)
    with pytest.raises(ValueError, match="log_weights"):
        ModeMixtureProposal(post.manifold, good, log_weights=torch.tensor([float("nan")], dtype=F64))
    q = ModeMixtureProposal(post.manifold, good)
    with pytest.raises(ValueError, match="n_per_chain"):
        independence_mh(post, q, 0, generator=0)
    with pytest.raises(TypeError, match="Posterior"):
        independence_mh(object(), q, 10, generator=0)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="proposal needs"):
        independence_mh(post, object(), 10, generator=0)  # type: ignore[arg-type]
    never = Posterior(_Flat(), lambda t: torch.full(t.shape[:-1], -math.inf, dtype=t.dtype), R3S1())
    with pytest.raises(ValueError, match="finite posterior density"):
        independence_mh(never, q, 10, generator=0, n_pilot=0)
