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

The proposal here is a defensive mixture built around given modes m_1..m_K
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

import math
import time
from dataclasses import dataclass

import torch

from bayesgrasp._checks import check_finite, check_tensor
from bayesgrasp.distributions.power_spherical import PowerSpherical
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, Product, Sphere
from bayesgrasp.inference.diagnostics import effective_sample_size
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["IMHResult", "ModeMixtureProposal", "independence_mh"]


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
    proposal: ModeMixtureProposal
    time_s: float

    @property
    def effective_samples_per_second(self) -> float:
        return self.min_ess / self.time_s if self.time_s > 0 else float("inf")


def _factors(manifold: Manifold) -> list[tuple[Manifold, slice]]:
    parts = manifold.factors if isinstance(manifold, Product) else [manifold]
    out, start = [], 0
    for f in parts:
        if not isinstance(f, (Euclidean, Sphere)):
            raise TypeError(f"independence_mh supports Euclidean and Sphere factors, got {type(f).__name__}")
        out.append((f, slice(start, start + f.ambient_dim)))
        start += f.ambient_dim
    return out


def _log_sphere_area(n: int) -> float:
    """log of the surface area of S^n (in R^{n+1})."""
    return math.log(2.0) + 0.5 * (n + 1) * math.log(math.pi) - math.lgamma(0.5 * (n + 1))


class ModeMixtureProposal:
    """The defensive mode mixture q of the module docstring.

    Args:
        manifold: a product of Euclidean and Sphere factors (or one of them).
        modes: (K, D) component centres on the manifold.
        position_scale: initial s of every Euclidean factor (per component), units of h.
        rotation_concentration: initial kappa of every sphere factor.
        broad_scale: standard deviation of the broad component's Euclidean factors
            around the modes' mean.
        defensive: eps, the broad component's weight, in (0, 1).
        log_weights: (K,) initial log weights of the local components (normalised here);
            default equal.
        symmetric: per sphere factor whether to symmetrise (default: True on S^3, the
            quaternions' double cover, False on other spheres).
    """

    def __init__(
        self,
        manifold: Manifold,
        modes: torch.Tensor,
        *,
        position_scale: float = 0.01,
        rotation_concentration: float = 200.0,
        broad_scale: float = 0.1,
        defensive: float = 0.1,
        log_weights: torch.Tensor | None = None,
        symmetric: bool | None = None,
    ) -> None:
        modes = check_tensor(modes, "modes")
        if modes.dim() != 2 or modes.shape[0] < 1:
            raise ValueError(f"modes must have shape (K >= 1, D), got {tuple(modes.shape)}")
        manifold.check_point(modes, "modes")
        check_finite(modes, "modes")
        for name, value in (("position_scale", position_scale), ("rotation_concentration", rotation_concentration),
                            ("broad_scale", broad_scale)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(defensive, (int, float)) and 0.0 < defensive < 1.0):
            raise ValueError(f"defensive must be in (0, 1), got {defensive!r}")
        self.manifold = manifold
        self.factors = _factors(manifold)
        self.dtype = modes.dtype
        k = modes.shape[0]
        self.means = modes.detach().clone()
        if log_weights is None:
            self.log_weights = torch.full((k,), -math.log(k), dtype=self.dtype)
        else:
            lw = check_tensor(log_weights, "log_weights").detach().to(self.dtype)
            if lw.shape != (k,) or bool(torch.isnan(lw).any()) or not bool(torch.isfinite(lw).any()):
                raise ValueError(f"log_weights must be ({k},) with no NaN and one finite value at least")
            self.log_weights = lw - torch.logsumexp(lw, 0)
        self.defensive = float(defensive)
        self.broad_scale = float(broad_scale)
        self.symmetric = [
            (f.n == 3 if symmetric is None else bool(symmetric)) if isinstance(f, Sphere) else False
            for f, _ in self.factors
        ]
        # Per component and factor: a std (Euclidean) or a concentration (sphere).
        self.scales = torch.tensor(
            [[position_scale if isinstance(f, Euclidean) else rotation_concentration for f, _ in self.factors]] * k,
            dtype=self.dtype,
        )
        self.broad_centres = [self.means[:, sl].mean(0) if isinstance(f, Euclidean) else None for f, sl in self.factors]

    @property
    def n_components(self) -> int:
        return self.means.shape[0]

    # --------------------------------------------------------------- density
    def _local_log_probs(self, h: torch.Tensor) -> torch.Tensor:
        """log q_k(h) of every local component: (N, D) -> (N, K)."""
        total = h.new_zeros(h.shape[0], self.n_components)
        for j, (f, sl) in enumerate(self.factors):
            x = h[:, sl]
            m = self.means[:, sl]
            s = self.scales[:, j]
            if isinstance(f, Euclidean):
                d2 = ((x[:, None, :] - m[None]) ** 2).sum(-1)
                n = f.ambient_dim
                total = total - 0.5 * d2 / s**2 - n * torch.log(s) - 0.5 * n * math.log(2 * math.pi)
            else:
                ps = PowerSpherical(m, s, validate_args=False)
                lp = ps.log_prob(x[:, None, :])
                if self.symmetric[j]:
                    lp_neg = PowerSpherical(-m, s, validate_args=False).log_prob(x[:, None, :])
                    lp = torch.logaddexp(lp, lp_neg) - math.log(2.0)
                total = total + lp
        return total

    def _broad_log_prob(self, h: torch.Tensor) -> torch.Tensor:
        total = h.new_zeros(h.shape[0])
        for (f, sl), centre in zip(self.factors, self.broad_centres):
            x = h[:, sl]
            if isinstance(f, Euclidean):
                n = f.ambient_dim
                total = total - 0.5 * ((x - centre) ** 2).sum(-1) / self.broad_scale**2 \
                    - n * math.log(self.broad_scale) - 0.5 * n * math.log(2 * math.pi)
            else:
                total = total - _log_sphere_area(f.n)
        return total

    def _mixture_parts(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log of (1 - eps) w_k q_k (N, K), log of eps b (N,))."""
        local = self._local_log_probs(h) + self.log_weights + math.log1p(-self.defensive)
        broad = self._broad_log_prob(h) + math.log(self.defensive)
        return local, broad

    def log_prob(self, h: torch.Tensor) -> torch.Tensor:
        """log q(h): (N, D) -> (N,), normalised (surface measure on spheres)."""
        local, broad = self._mixture_parts(h)
        return torch.logsumexp(torch.cat([local, broad[:, None]], dim=1), dim=1)

    # -------------------------------------------------------------- sampling
    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        """``n`` draws (n, D) from q."""
        g = generator
        broad = torch.rand(n, generator=g, dtype=self.dtype) < self.defensive
        comp = torch.multinomial(self.log_weights.exp(), n, replacement=True, generator=g)
        parts = []
        for j, (f, sl) in enumerate(self.factors):
            dim = f.ambient_dim
            if isinstance(f, Euclidean):
                z = torch.randn(n, dim, generator=g, dtype=self.dtype)
                local = self.means[comp, sl] + self.scales[comp, j, None] * z
                wide = self.broad_centres[j] + self.broad_scale * z
                parts.append(torch.where(broad[:, None], wide, local))
            else:
                loc = self.means[comp, sl]
                if self.symmetric[j]:
                    flip = torch.rand(n, generator=g, dtype=self.dtype) < 0.5
                    loc = torch.where(flip[:, None], -loc, loc)
                local = PowerSpherical(loc, self.scales[comp, j], validate_args=False).sample(generator=g)
                wide = torch.randn(n, dim, generator=g, dtype=self.dtype)
                wide = wide / wide.norm(dim=-1, keepdim=True).clamp_min(1e-12)
                parts.append(torch.where(broad[:, None], wide, local))
        return torch.cat(parts, dim=-1)

    # ------------------------------------------------------------ adaptation
    def adapt(self, h: torch.Tensor, log_target: torch.Tensor, *, min_ess: float = 5.0, inflate: float = 1.0) -> float:
        """One weighted-moment update of the local components from pilot draws of q.

        Args:
            h: (N, D) draws from this proposal.
            log_target: (N,) unnormalised log posterior at them (-inf allowed).
            min_ess: a component whose responsibility-weighted ESS is below this
                keeps its present parameters (too little information).
            inflate: the fitted spreads are widened by this factor (std x inflate,
                kappa / inflate^2): an independence sampler sticks where q is thinner
                than the target, so a proposal slightly wider than the fit mixes better.

        Returns:
            The importance-sampling ESS of the batch (before the update).  When it is
            below ``max(min_ess, N / 10)`` the moments use tempered weights w^beta (the
            largest beta reaching that ESS), so a far-off q moves part of the way per round.
        """
        local, broad = self._mixture_parts(h)
        log_q = torch.logsumexp(torch.cat([local, broad[:, None]], dim=1), dim=1)
        log_w = log_target - log_q
        finite = torch.isfinite(log_w)
        if not bool(finite.any()):
            return 0.0
        log_w = torch.where(finite, log_w, torch.full_like(log_w, -math.inf))
        ess = _ess(log_w, 1.0)
        # Tempered weights w^beta when the batch is degenerate (a far-off initial q): the
        # largest beta whose ESS reaches the target, so each round moves q part of the way.
        target_ess = min(max(min_ess, 0.1 * h.shape[0]), float(finite.sum()))
        beta = 1.0
        if ess < target_ess:
            lo, hi = 0.0, 1.0
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _ess(log_w, mid) >= target_ess else (lo, mid)
            beta = max(lo, 1e-3)
        w = torch.exp(beta * (log_w - log_w.max()))
        w = w / w.sum()
        resp = torch.exp(local - log_q[:, None])  # (N, K): share of each local component
        resp = torch.where(finite[:, None], resp, torch.zeros_like(resp))
        omega = w[:, None] * resp  # (N, K)
        mass = omega.sum(0)  # (K,)
        total = float(mass.sum())
        if total <= 0:
            return ess
        new_log_w = torch.log(mass / total).clamp_min(math.log(1e-6))
        self.log_weights = new_log_w - torch.logsumexp(new_log_w, 0)
        for k in range(self.n_components):
            ok = omega[:, k]
            if float(mass[k]) <= 0:
                continue
            ok = ok / ok.sum()
            if float(1.0 / (ok * ok).sum()) < min_ess:
                continue
            for j, (f, sl) in enumerate(self.factors):
                x = h[:, sl]
                if isinstance(f, Euclidean):
                    mean = (ok[:, None] * x).sum(0)
                    var = (ok * ((x - mean) ** 2).sum(-1)).sum() / f.ambient_dim
                    self.means[k, sl] = mean
                    self.scales[k, j] = (inflate * var.sqrt()).clamp(min=1e-4, max=self.broad_scale)
                else:
                    if self.symmetric[j]:
                        # Principal axis of the weighted scatter: the mean of an antipodal law.
                        scatter = (ok[:, None, None] * x[:, :, None] * x[:, None, :]).sum(0)
                        _, vecs = torch.linalg.eigh(scatter)
                        mu = vecs[:, -1]
                        cos = (x @ mu).abs()
                    else:
                        mu = (ok[:, None] * x).sum(0)
                        if float(mu.norm()) < 1e-6:
                            continue
                        mu = mu / mu.norm()
                        cos = x @ mu
                    m = float((ok * cos).sum())
                    m = min(max(m, 1e-3), 1.0 - 1e-6)
                    self.means[k, sl] = mu
                    self.scales[k, j] = min(max((f.ambient_dim - 1) * m / (1.0 - m) / inflate**2, 1.0), 1e5)
        return ess


def _ess(log_w: torch.Tensor, beta: float) -> float:
    """Importance ESS (sum w)^2 / sum w^2 of the weights exp(beta log_w)."""
    a = beta * (log_w - log_w.max())
    return float(torch.exp(2 * torch.logsumexp(a, 0) - torch.logsumexp(2 * a, 0)))


def _check_int(value: object, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    return value


def independence_mh(
    posterior: Posterior,
    modes: torch.Tensor,
    n_per_chain: int,
    *,
    generator: SeedLike,
    log_weights: torch.Tensor | None = None,
    n_chains: int = 4,
    thin: int = 2,
    burn_in: int = 10,
    n_pilot: int = 512,
    n_adapt: int = 1,
    chunk_size: int = 4096,
    inflate: float = 1.0,
    **proposal_options: float,
) -> IMHResult:
    """Sample ``posterior`` by independence Metropolis-Hastings with a mixture around ``modes``.

    Args:
        posterior: unnormalised target on a product of Euclidean and Sphere factors.
        modes: (K, D) points on the manifold (e.g. the MAP's optimised starts); rows
            with non-finite posterior are allowed (they only centre components).
        n_per_chain: states kept per chain.
        generator: the only randomness (pilot, proposals, uniforms).
        log_weights: (K,) initial log weights of the components centred at ``modes``
            (e.g. importance weights of prior draws); default equal.
        n_chains: independent chains C, each over its own proposals.
        thin, burn_in: keep every ``thin``-th state after ``burn_in`` transitions.
        n_pilot: pilot draws for adapting the proposal (0: no adaptation).
        n_adapt: adaptation rounds on fresh pilot batches.
        chunk_size: posterior evaluations per batch.
        inflate: widening of the adapted spreads (:meth:`ModeMixtureProposal.adapt`).
        **proposal_options: :class:`ModeMixtureProposal` options (``position_scale``,
            ``rotation_concentration``, ``broad_scale``, ``defensive``, ``symmetric``).

    Returns:
        :class:`IMHResult` with samples (n_per_chain, C, D).
    """
    t0 = time.perf_counter()
    if not isinstance(posterior, Posterior):
        raise TypeError(f"posterior must be a Posterior, got {type(posterior).__name__}")
    _check_int(n_per_chain, "n_per_chain", 1)
    _check_int(n_chains, "n_chains", 1)
    _check_int(thin, "thin", 1)
    _check_int(burn_in, "burn_in", 0)
    _check_int(n_pilot, "n_pilot", 0)
    _check_int(n_adapt, "n_adapt", 0)
    _check_int(chunk_size, "chunk_size", 1)
    g = torch_generator(generator)
    q = ModeMixtureProposal(posterior.manifold, modes.detach(), log_weights=log_weights, **proposal_options)
    n_eval = 0

    def target(h: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return posterior.log_prob(h, chunk_size=chunk_size)

    pilot_ess = float("nan")
    if n_pilot > 0:
        for _ in range(n_adapt):
            hp = q.sample(n_pilot, generator=g)
            pilot_ess = q.adapt(hp, target(hp), inflate=inflate)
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
