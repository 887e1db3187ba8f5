"""Independence Metropolis-Hastings from the MAP's neighbourhood on R^n x S^d products.

Why not only HMC: on a grasp posterior each HMC transition costs ``L`` gradient
evaluations in tiny batches (the chains), so 200 samples took seconds.  An
independence sampler proposes every state from one fixed density q that does
not depend on the chain, so *all* proposals can be drawn and their posterior
values computed in a few large, gradient-free batches; the Metropolis chain
over them is then arithmetic on precomputed numbers.  It is exact (the chain's
stationary law is the posterior) whenever q > 0 wherever the posterior is, and
efficient when q is close to the posterior (Tierney 1994; Robert and Casella,
Monte Carlo Statistical Methods, 7.4).

The proposal the planner uses (:class:`~bayesgrasp.distributions.mode_mixture.ModeMixtureProposal`)
is a defensive mixture built around given modes m_1..m_K
(the planner's optimised starts):

    q(h) = (1 - eps) sum_k w_k prod_f q_{k,f}(h_f) + eps prod_f b_f(h_f)

with, per factor f of the product manifold, q_{k,f} = N(m_{k,f}, s_{k,f}^2 I)
on a Euclidean factor and a power spherical PS(m_{k,f}, kappa_{k,f}) on a
sphere (on S^3 the symmetric 1/2 PS(m) + 1/2 PS(-m), since q and -q are one
rotation and the grasp posterior gives them equal density), and the broad
component b: a normal with ``broad_scale`` around the modes' centre on
Euclidean factors and the uniform law on spheres.  Every component has
positive density everywhere, so q does too (exactness never depends on the
modes being right, only efficiency does).  The scales are adapted once on a
pilot batch by weighted moments (population Monte Carlo, Cappe et al. 2004):
each pilot draw's importance weight pi / q, shared out over the local
components by responsibility, gives each component a weight, a mean, a
position variance and a mean |cos| to the rotation mean, from which kappa
follows by E[mu . x] = kappa / (kappa + d - 1) for PS on S^{d-1}.  The pilot's
draws are then discarded and q is frozen, so the chains' law is the posterior
exactly (adaptation that continues while sampling would need more care).

``n_chains`` chains run over ``burn_in + n_per_chain * thin`` proposals each,
started at their first proposal of finite density.  The result reports the
acceptance rate and the effective sample size of the kept states (the
multi-chain estimator of :func:`~bayesgrasp.inference.diagnostics.effective_sample_size`),
so samples per second and *effective* samples per second can be compared with
HMC (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import torch

from bayesgrasp.inference.diagnostics import effective_sample_size
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["IMHResult", "Proposal", "independence_mh"]


@dataclass(frozen=True)
class IMHResult:
    """Output of :func:`independence_mh`.

    Attributes:
        samples: (n_per_chain, C, D) kept states of the C chains.
        log_prob: (n_per_chain, C) unnormalised log posterior of each kept state.
        acceptance_rate: (C,) accepted / proposed per chain after burn-in.
        overall_acceptance: mean of ``acceptance_rate``.
        ess: (D,) effective sample size of ``samples`` per ambient coordinate.
        min_ess: the smallest of them (the conservative summary).
        n_evaluations: posterior evaluations made (pilot included).
        pilot_ess: importance-sampling ESS of the pilot batch under the final
            proposal's predecessor (how well the initial q matched).
        proposal: the frozen proposal the chains used.
        time_s: wall-clock seconds of the whole call.
    """

    samples: torch.Tensor
    log_prob: torch.Tensor
    acceptance_rate: torch.Tensor
    overall_acceptance: float
    ess: torch.Tensor
    min_ess: float
    n_evaluations: int
    pilot_ess: float
    proposal: Proposal
    time_s: float

    @property
    def effective_samples_per_second(self) -> float:
        return self.min_ess / self.time_s if self.time_s > 0 else float("inf")


def _check_int(value: object, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return value


class Proposal(Protocol):
    """What :func:`independence_mh` needs of its proposal q (e.g.
    :class:`~bayesgrasp.distributions.mode_mixture.ModeMixtureProposal`)."""

    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor: ...  # (n, D)

    def log_prob(self, h: torch.Tensor) -> torch.Tensor: ...  # (N, D) -> (N,), normalised

    def adapt(self, h: torch.Tensor, log_target: torch.Tensor) -> float: ...  # refit on pilot draws


def independence_mh(
    posterior: Posterior,
    proposal: Proposal,
    n_per_chain: int,
    *,
    generator: SeedLike,
    n_chains: int = 8,
    thin: int = 4,
    burn_in: int = 10,
    n_pilot: int = 512,
    n_adapt: int = 2,
    chunk_size: int = 4096,
) -> IMHResult:
    """Sample ``posterior`` by independence Metropolis-Hastings from ``proposal``.

    Args:
        posterior: unnormalised target on the proposal's manifold.
        proposal: q, positive wherever the posterior is (then the chains are exact);
            adapted in place on the pilot batches, then frozen.
        n_per_chain: states kept per chain.
        generator: the only randomness (pilot, proposals, uniforms).
        n_chains: independent chains C, each over its own proposals.
        thin, burn_in: keep every ``thin``-th state after ``burn_in`` transitions.
        n_pilot: pilot draws per adaptation round (0: no adaptation).
        n_adapt: adaptation rounds on fresh pilot batches (their draws are discarded).
        chunk_size: posterior evaluations per batch.

    Returns:
        :class:`IMHResult` with samples (n_per_chain, C, D).
    """
    t0 = time.perf_counter()
    if not isinstance(posterior, Posterior):
        raise TypeError(f"posterior must be a Posterior, got {type(posterior).__name__}")
    for name in ("sample", "log_prob", "adapt"):
        if not callable(getattr(proposal, name, None)):
            raise TypeError(f"proposal needs sample, log_prob and adapt; {type(proposal).__name__} has no {name}")
    _check_int(n_per_chain, "n_per_chain", 1)
    _check_int(n_chains, "n_chains", 1)
    _check_int(thin, "thin", 1)
    _check_int(burn_in, "burn_in", 0)
    _check_int(n_pilot, "n_pilot", 0)
    _check_int(n_adapt, "n_adapt", 0)
    _check_int(chunk_size, "chunk_size", 1)
    g = torch_generator(generator)
    q = proposal
    n_eval = 0

    def target(h: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return posterior.log_prob(h, chunk_size=chunk_size)

    pilot_ess = float("nan")
    if n_pilot > 0:
        for _ in range(n_adapt):
            hp = q.sample(n_pilot, generator=g)
            pilot_ess = q.adapt(hp, target(hp))
            n_eval += n_pilot
    steps = burn_in + n_per_chain * thin
    h = q.sample(steps * n_chains, generator=g)
    lp = target(h)
    n_eval += h.shape[0]
    with torch.no_grad():
        log_w = (lp - q.log_prob(h)).reshape(steps, n_chains)
    h = h.reshape(steps, n_chains, -1)
    lp = lp.reshape(steps, n_chains)
    log_u = torch.log(torch.rand(steps, n_chains, generator=g, dtype=lp.dtype))
    # Each chain starts at its first proposal of finite density (state 0 below).
    finite = torch.isfinite(log_w)
    if not bool(finite.any(0).all()):
        raise ValueError("independence_mh: a chain found no proposal of finite posterior density; "
                         "check the modes and the proposal scales")
    first = finite.to(torch.int64).argmax(0)  # (C,)
    cols = torch.arange(n_chains)
    cur = first.clone()
    cur_lw = log_w[first, cols]
    kept_idx = torch.empty(n_per_chain, n_chains, dtype=torch.int64)
    n_acc = torch.zeros(n_chains, dtype=torch.int64)
    n_prop = torch.zeros(n_chains, dtype=torch.int64)
    k = 0
    for t in range(steps):
        active = t > first
        accept = active & (log_u[t] < log_w[t] - cur_lw)
        cur = torch.where(accept, torch.full_like(cur, t), cur)
        cur_lw = torch.where(accept, log_w[t], cur_lw)
        if t >= burn_in:
            n_acc += accept.to(torch.int64)
            n_prop += active.to(torch.int64)
            if (t - burn_in) % thin == thin - 1:
                kept_idx[k] = cur
                k += 1
    samples = h[kept_idx, cols[None, :]]
    kept_lp = lp[kept_idx, cols[None, :]]
    acc = n_acc.to(lp.dtype) / n_prop.clamp_min(1).to(lp.dtype)
    ess = effective_sample_size(samples) if n_per_chain >= 4 else torch.full((samples.shape[-1],), float("nan"))
    finite_ess = ess[torch.isfinite(ess)]
    min_ess = float(finite_ess.min()) if finite_ess.numel() else float("nan")
    return IMHResult(
        samples=samples, log_prob=kept_lp, acceptance_rate=acc, overall_acceptance=float(acc.mean()),
        ess=ess, min_ess=min_ess, n_evaluations=n_eval, pilot_ess=pilot_ess, proposal=q,
        time_s=time.perf_counter() - t0,
    )
