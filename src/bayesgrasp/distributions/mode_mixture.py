"""A defensive mixture around given modes on R^n x S^d products: the independence proposal of IMH.

``q(h) = (1 - eps) sum_k w_k prod_f q_{k,f}(h_f) + eps prod_f b_f(h_f)``: per factor f of the
product manifold a normal N(m_k, s_k^2 I) on a Euclidean factor and a power spherical
PS(m_k, kappa_k) on a sphere (on S^3 the symmetric 1/2 PS(m) + 1/2 PS(-m): q and -q are one
rotation), and a broad component b (a normal of ``broad_scale`` around the modes' centre,
uniform on spheres).  Every component has positive density everywhere, so q does too.
:meth:`ModeMixtureProposal.adapt` refits the local components on a weighted pilot batch
(population Monte Carlo, Cappe et al. 2004): each draw's importance weight pi / q shared out by
responsibility gives each component a weight, a mean, a position variance and a mean |cos| to
its rotation mean, from which kappa follows by E[mu . x] = kappa / (kappa + d - 1) for PS on
S^{d-1}; a degenerate batch is tempered (w^beta) so a far-off q moves part of the way.
Used by :func:`bayesgrasp.inference.imh.independence_mh` (the planner builds it around its
optimised grasps).
"""

from __future__ import annotations

import math

import torch

from bayesgrasp._checks import check_finite, check_tensor
from bayesgrasp.distributions.power_spherical import PowerSpherical
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, Product, Sphere

__all__ = ["ModeMixtureProposal"]


def _factors(manifold: Manifold) -> list[tuple[Manifold, slice]]:
    parts = manifold.factors if isinstance(manifold, Product) else [manifold]
    out, start = [], 0
    for f in parts:
        if not isinstance(f, (Euclidean, Sphere)):
            raise TypeError(f"ModeMixtureProposal supports Euclidean and Sphere factors, got {type(f).__name__}")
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
    def adapt(self, h: torch.Tensor, log_target: torch.Tensor, *, min_ess: float = 5.0) -> float:
        """One weighted-moment update of the local components from pilot draws of q.

        Args:
            h: (N, D) draws from this proposal.
            log_target: (N,) unnormalised log posterior at them (-inf allowed).
            min_ess: a component whose responsibility-weighted ESS is below this
                keeps its present parameters (too little information).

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
                    self.scales[k, j] = var.sqrt().clamp(min=1e-4, max=self.broad_scale)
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
                    self.scales[k, j] = min(max((f.ambient_dim - 1) * m / (1.0 - m), 1.0), 1e5)
        return ess


def _ess(log_w: torch.Tensor, beta: float) -> float:
    """Importance ESS (sum w)^2 / sum w^2 of the weights exp(beta log_w)."""
    a = beta * (log_w - log_w.max())
    return float(torch.exp(2 * torch.logsumexp(a, 0) - torch.logsumexp(2 * a, 0)))


def _ess(log_w: torch.Tensor, beta: float) -> float:
    """Importance ESS (sum w)^2 / sum w^2 of the weights exp(beta log_w)."""
    a = beta * (log_w - log_w.max())
    return float(torch.exp(2 * torch.logsumexp(a, 0) - torch.logsumexp(2 * a, 0)))
