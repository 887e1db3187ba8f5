"""Sampling-importance-resampling against closed-form targets and its edge cases."""

from __future__ import annotations

import math

import pytest
import torch
from scipy import stats

from bayesgrasp.distributions.uniform import UniformBox, UniformSphere
from bayesgrasp.geometry.manifolds import Euclidean, Sphere
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.inference.sir import (
    SIRResult,
    _multinomial_indices,
    effective_sample_size_from_log_weights,
    sampling_importance_resampling,
)

F64 = torch.float64


def _vmf_s2(kappa: float, mu: torch.Tensor) -> Posterior:
    return Posterior(UniformSphere(2, dtype=F64), lambda t: kappa * (t @ mu.to(t.dtype)), Sphere(2))


def test_vmf_on_s2_from_uniform_proposal() -> None:
    kappa = 5.0
    mu = torch.tensor([0.6, 0.0, 0.8], dtype=F64)
    post = _vmf_s2(kappa, mu)
    res = sampling_importance_resampling(post, UniformSphere(2, dtype=F64), 40_000, 4_000, generator=0)
    assert isinstance(res, SIRResult)
    assert res.samples.shape == (4_000, 3) and res.log_weights.shape == (40_000,)
    Sphere(2).check_point(res.samples)
    exact = 1.0 / math.tanh(kappa) - 1.0 / kappa  # E[mu^T x] for vMF on S^2
    c = res.samples @ mu
    # Resampled points: standard error from the (approximately) iid draws.
    se = float(c.std()) / math.sqrt(min(res.ess, 4_000))
    assert abs(float(c.mean()) - exact) < 4 * se + 1e-3
    # Self-normalised estimate straight from the weights (no resampling noise).
    w = torch.softmax(res.log_weights, 0)
    assert float((w * (res.proposals @ mu)).sum()) == pytest.approx(exact, abs=0.01)
    # E_uniform[exp(k mu^T x)] = sinh(k) / k: the evidence of prior x ratio.
    assert res.log_evidence == pytest.approx(math.log(math.sinh(kappa) / kappa), abs=0.03)
    # Kish ESS tends to N E_q[w]^2 / E_q[w^2], with E_q[exp(c mu^T x)] = sinh(c) / c.
    assert 1.0 <= res.ess <= 40_000
    expected_ess = 40_000 * (math.sinh(kappa) / kappa) ** 2 / (math.sinh(2 * kappa) / (2 * kappa))
    assert res.ess == pytest.approx(expected_ess, rel=0.1)


def test_zero_density_outside_support_is_never_resampled() -> None:
    # Posterior prior lives on [0, 1]^2 but the proposal covers [-1, 1]^2: three
    # quarters of the weights are -inf.
    box = UniformBox(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    post = Posterior(box, lambda t: -2.0 * t[..., 0], Euclidean(2), validate=False)
    proposal = UniformBox(-torch.ones(2, dtype=F64), torch.ones(2, dtype=F64))
    res = sampling_importance_resampling(post, proposal, 20_000, 5_000, generator=3, chunk_size=3_000)
    assert bool(torch.isneginf(res.log_weights).any())
    assert bool(((res.samples >= 0) & (res.samples <= 1)).all())
    # Truncated exponential on [0, 1] with rate 2: mean = 1/2 - 1/(e^2 - 1).
    exact = 0.5 - 1.0 / (math.exp(2.0) - 1.0)
    assert float(res.samples[:, 0].mean()) == pytest.approx(exact, abs=0.02)
    assert float(res.samples[:, 1].mean()) == pytest.approx(0.5, abs=0.02)


def test_all_zero_weights_raise() -> None:
    box = UniformBox(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    post = Posterior(box, lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), Euclidean(2))
    far = UniformBox(torch.full((2,), 5.0, dtype=F64), torch.full((2,), 6.0, dtype=F64))
    with pytest.raises(ValueError, match="weights are zero"):
        sampling_importance_resampling(post, far, 100, 10, generator=0)


def test_nan_density_raises() -> None:
    post = Posterior(UniformSphere(2, dtype=F64), lambda t: torch.log(t[..., 0]), Sphere(2))
    with pytest.raises(ValueError, match="NaN"):
        sampling_importance_resampling(post, UniformSphere(2, dtype=F64), 1000, 10, generator=0)


def test_chunking_and_seeds() -> None:
    post = _vmf_s2(3.0, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    prop = UniformSphere(2, dtype=F64)
    a = sampling_importance_resampling(post, prop, 5_000, 500, generator=7)
    b = sampling_importance_resampling(post, prop, 5_000, 500, generator=torch.Generator().manual_seed(7), chunk_size=777)
    c = sampling_importance_resampling(post, prop, 5_000, 500, generator=8)
    torch.testing.assert_close(a.log_weights, b.log_weights)
    assert torch.equal(a.indices, b.indices) and torch.equal(a.samples, b.samples)
    assert not torch.equal(a.samples, c.samples)
    torch.testing.assert_close(a.samples, a.proposals[a.indices])
    calls: list[tuple[int, int]] = []
    sampling_importance_resampling(post, prop, 5_000, 5, generator=0, chunk_size=2_000, progress=lambda i, n: calls.append((i, n)))
    assert calls == [(2_000, 5_000), (4_000, 5_000), (5_000, 5_000)]


def test_multinomial_resampling_frequencies() -> None:
    # Chi-square goodness of fit of the resampled counts to the normalised weights,
    # with a zero-weight category (never drawn) and extreme log weights (LSE-safe).
    w = torch.tensor([0.1, 0.0, 0.3, 0.05, 0.55], dtype=F64)
    log_w = torch.log(w) + 800.0  # exp() alone would overflow
    idx = _multinomial_indices(log_w, 50_000, torch.Generator().manual_seed(0))
    counts = torch.bincount(idx, minlength=5).double()
    assert counts[1] == 0
    nz = w > 0
    chi2 = float((((counts[nz] - 50_000 * w[nz]) ** 2) / (50_000 * w[nz])).sum())
    assert stats.chi2.sf(chi2, df=int(nz.sum()) - 1) > 1e-3


def test_effective_sample_size() -> None:
    assert effective_sample_size_from_log_weights(torch.zeros(10)) == pytest.approx(10.0)
    one = torch.full((10,), -math.inf)
    one[3] = 0.0
    assert effective_sample_size_from_log_weights(one) == pytest.approx(1.0)
    assert effective_sample_size_from_log_weights(torch.full((4,), -math.inf)) == 0.0
    # two equal weights and two at half: (3)^2 / (2 + 0.5) = 3.6
    lw = torch.log(torch.tensor([1.0, 1.0, 0.5, 0.5]))
    assert effective_sample_size_from_log_weights(lw) == pytest.approx(3.6)


def test_bad_arguments() -> None:
    post = _vmf_s2(1.0, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    prop = UniformSphere(2, dtype=F64)
    with pytest.raises(ValueError, match="n_proposals"):
        sampling_importance_resampling(post, prop, 0, 10, generator=0)
    with pytest.raises(ValueError, match="n_samples"):
        sampling_importance_resampling(post, prop, 10, -1, generator=0)
    with pytest.raises(ValueError, match="chunk_size"):
        sampling_importance_resampling(post, prop, 10, 1, generator=0, chunk_size=0)
    with pytest.raises(TypeError):
        sampling_importance_resampling(post, prop, 10, 1, generator=None)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="n_samples"):
        sampling_importance_resampling(post, prop, 10, 1.5, generator=0)  # type: ignore[arg-type]


def test_zero_samples_draws_and_weighs_the_proposals_only() -> None:
    """n_samples = 0: the same proposals, weights and evidence as any M, no resampling draws."""
    post = _vmf_s2(2.0, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    prop = UniformSphere(2, dtype=F64)
    g0, g1 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    none = sampling_importance_resampling(post, prop, 2_000, 0, generator=g0)
    some = sampling_importance_resampling(post, prop, 2_000, 300, generator=g1)
    assert none.samples.shape == (0, 3) and none.indices.shape == (0,)
    assert torch.equal(none.proposals, some.proposals) and torch.equal(none.log_weights, some.log_weights)
    assert none.log_evidence == some.log_evidence and none.ess == some.ess
    # The generator moved by the proposals alone: its next draws are the resampling's.
    assert torch.equal(_multinomial_indices(none.log_weights, 300, g0), some.indices)


def test_resampling_consumes_the_generator_like_torch_multinomial() -> None:
    """The inverse-CDF draws equal torch.multinomial(softmax(log w), M, replacement=True) on the same
    generator, index for index, and leave it in the same state (so either can replace the other)."""
    for seed, (n, scale) in enumerate([(2, 1.0), (17, 3.0), (4096, 10.0), (8192, 0.1)]):
        lw = torch.randn(n, generator=torch.Generator().manual_seed(100 + seed), dtype=F64) * scale
        g0, g1 = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
        ref = torch.multinomial(torch.softmax(lw, 0), 2_000, replacement=True, generator=g0)
        assert torch.equal(_multinomial_indices(lw, 2_000, g1), ref)
        assert torch.equal(g0.get_state(), g1.get_state())
