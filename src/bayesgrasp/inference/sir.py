"""Sampling-importance-resampling (SIR) from a posterior with a tractable proposal.

Draw ``N`` proposals ``theta_i ~ q``, weight them by the unnormalised posterior
``w_i = p(theta_i) / q(theta_i)`` (computed in log space), then draw ``M``
samples from the proposals with replacement, with probabilities proportional to
``w_i`` (multinomial resampling).  As ``N`` grows the resampled points follow
the posterior; the effective sample size ``(sum w)^2 / sum w^2`` says how many
independent posterior draws the weighted set is worth.

SIR needs no gradients and no Markov chain, so it is the natural cross-check
for geodesic HMC and the cheap sampler when the posterior is close to the
prior (use the prior as the proposal).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch

from bayesgrasp._checks import check_tensor
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["SIRResult", "sampling_importance_resampling", "effective_sample_size_from_log_weights"]


class _LogDensity(Protocol):
    def log_prob(self, theta: torch.Tensor) -> torch.Tensor: ...


class _Proposal(Protocol):
    def sample(self, sample_shape: torch.Size | tuple[int, ...], generator: torch.Generator) -> torch.Tensor: ...

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class SIRResult:
    """Output of :func:`sampling_importance_resampling`.

    Attributes:
        samples: (n_samples, D) resampled points, approximately from the posterior.
        log_weights: (n_proposals,) unnormalised log importance weights
            ``log p(theta_i) - log q(theta_i)``; ``-inf`` where the posterior
            density is zero.
        proposals: (n_proposals, D) the proposal draws the weights belong to.
        indices: (n_samples,) int64 index into ``proposals`` of each sample.
        ess: effective sample size of the weighted proposals,
            ``(sum w)^2 / sum w^2`` in [1, n_proposals].
        log_evidence: ``log mean_i w_i``, an unbiased-in-``Z`` estimate of the
            log normalising constant of the posterior's unnormalised density.
        time_s: wall-clock seconds.
    """

    samples: torch.Tensor
    log_weights: torch.Tensor
    proposals: torch.Tensor
    indices: torch.Tensor
    ess: float
    log_evidence: float
    time_s: float


def effective_sample_size_from_log_weights(log_weights: torch.Tensor) -> float:
    """Kish's effective sample size ``(sum w)^2 / sum w^2`` from log weights.

    Args:
        log_weights: (N,) log weights; ``-inf`` entries count as zero weight.

    Returns:
        ESS in [1, N] (0.0 if every weight is zero).
    """
    lw = check_tensor(log_weights, "log_weights").to(torch.float64)
    if bool(torch.isneginf(lw).all()):
        return 0.0
    return float(torch.exp(2.0 * torch.logsumexp(lw, 0) - torch.logsumexp(2.0 * lw, 0)))


def _log_weights_in_chunks(
    posterior: _LogDensity,
    proposal: _Proposal,
    theta: torch.Tensor,
    chunk_size: int,
    progress: Callable[[int, int], None] | None,
) -> torch.Tensor:
    n = theta.shape[0]
    parts = []
    # Weights need no gradient; no_grad keeps a network's activations from
    # piling up across chunks.
    with torch.no_grad():
        for start in range(0, n, chunk_size):
            chunk = theta[start : start + chunk_size]
            lp = posterior.log_prob(chunk)
            lq = proposal.log_prob(chunk)
            if lp.shape != (chunk.shape[0],) or lq.shape != (chunk.shape[0],):
                raise ValueError(
                    "posterior.log_prob and proposal.log_prob must return shape "
                    f"({chunk.shape[0]},) for a chunk of shape {tuple(chunk.shape)}, got "
                    f"{tuple(lp.shape)} and {tuple(lq.shape)}"
                )
            parts.append((lp.to(theta.dtype), lq.to(theta.dtype)))
            if progress is not None:
                progress(min(start + chunk_size, n), n)
    lp = torch.cat([p for p, _ in parts])
    lq = torch.cat([q for _, q in parts])
    if bool(torch.isnan(lp).any()):
        raise ValueError(f"posterior.log_prob returned NaN for {int(torch.isnan(lp).sum())} proposal(s)")
    if bool(torch.isposinf(lp).any()):
        raise ValueError("posterior.log_prob returned +inf for some proposal(s)")
    if not bool(torch.isfinite(lq).all()):
        # A point the proposal drew must have finite proposal density; anything
        # else means proposal.sample and proposal.log_prob disagree.
        raise ValueError(
            f"proposal.log_prob is not finite at {int((~torch.isfinite(lq)).sum())} of its own samples"
        )
    return lp - lq


def _multinomial_indices(
    log_weights: torch.Tensor, n_samples: int, generator: torch.Generator
) -> torch.Tensor:
    # Inverse-CDF draws in float64: exact multinomial resampling with no cap
    # on the number of categories (torch.multinomial stops at 2**24).  One
    # uniform double per draw, like torch.multinomial(w, n, replacement=True):
    # the same generator gives the same indices and end state (tests/inference/test_sir.py).
    lw = log_weights.to(torch.float64)
    w = torch.exp(lw - torch.logsumexp(lw, 0))
    cdf = torch.cumsum(w, 0)
    u = torch.rand(n_samples, generator=generator, dtype=torch.float64, device=generator.device)
    u = u.to(cdf.device) * cdf[-1]
    idx = torch.searchsorted(cdf, u, right=True)
    # Guard the top end against cumulative round-off, and never land on a
    # zero-weight proposal at the boundary.
    idx = idx.clamp_(max=lw.shape[0] - 1)
    zero = w[idx] == 0
    if bool(zero.any()):
        last_pos = int(torch.nonzero(w > 0).max())
        idx[zero] = last_pos
    return idx


def sampling_importance_resampling(
    posterior: _LogDensity,
    proposal: _Proposal,
    n_proposals: int,
    n_samples: int,
    *,
    generator: SeedLike,
    chunk_size: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SIRResult:
    """Sample a posterior by importance-weighting and resampling proposal draws.

    Args:
        posterior: object with ``log_prob(theta (B, D)) -> (B,)``, the
            (unnormalised) log posterior, e.g. ``inference.posterior.Posterior``.
        proposal: object with ``sample(sample_shape, generator) -> (*sample_shape, D)``
            and ``log_prob(theta (B, D)) -> (B,)`` (normalised or not; a
            constant offset only shifts ``log_evidence``).  Its support must
            cover the posterior's.
        n_proposals: N, the number of proposal draws (> 0).
        n_samples: M, the number of resampled points (>= 0; with 0 the proposals are
            still drawn and weighted, e.g. for ``log_evidence`` alone).
        generator: torch.Generator or int seed; all randomness (proposals and
            resampling) comes from it.
        chunk_size: evaluate the densities on at most this many points at once
            (bounds memory for network ratios); None evaluates all together.
        progress: optional ``progress(done, total)`` called after each chunk.

    Returns:
        :class:`SIRResult`; ``samples`` has shape (n_samples, D).

    Raises:
        ValueError: no proposals or negative ``n_samples``, a density returning NaN or +inf, a
            proposal density that is not finite at its own samples, or every
            weight being zero (no proposal lands where the posterior has mass).
    """
    for name, value, least in (("n_proposals", n_proposals, 1), ("n_samples", n_samples, 0)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
        if value < least:
            raise ValueError(f"{name} must be >= {least}, got {value}")
    if chunk_size is None:
        chunk_size = n_proposals
    elif isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
        raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
    gen = torch_generator(generator)
    t0 = time.perf_counter()

    with torch.no_grad():
        theta = proposal.sample((n_proposals,), generator=gen)
    theta = check_tensor(theta, "proposal.sample(...)").detach()
    if theta.dim() != 2 or theta.shape[0] != n_proposals:
        raise ValueError(
            f"proposal.sample(({n_proposals},)) must return shape ({n_proposals}, D), "
            f"got {tuple(theta.shape)}"
        )

    log_w = _log_weights_in_chunks(posterior, proposal, theta, chunk_size, progress)
    if bool(torch.isneginf(log_w).all()):
        raise ValueError(
            f"all {n_proposals} importance weights are zero: the posterior has no mass "
            "where the proposal sampled; use more proposals or a wider proposal"
        )
    idx = _multinomial_indices(log_w, n_samples, gen).to(theta.device)
    log_evidence = float(torch.logsumexp(log_w.to(torch.float64), 0)) - math.log(n_proposals)
    return SIRResult(
        samples=theta[idx],
        log_weights=log_w,
        proposals=theta,
        indices=idx,
        ess=effective_sample_size_from_log_weights(log_w),
        log_evidence=log_evidence,
        time_s=time.perf_counter() - t0,
    )
