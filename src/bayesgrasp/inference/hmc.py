"""Likelihood-free geodesic Hamiltonian Monte Carlo on R^n x S^d product manifolds.

The sampler follows Algorithm 1 of the seed's Ch. 9 appendix (the embedded-
manifold integrator of Byrne and Girolami, 2013): the target is the posterior
``log p(h) = log r(S | h, obs) + log p(h | obs)`` with respect to the manifold's
surface (Hausdorff) measure, points live in ambient coordinates and velocities
in the tangent space.  One transition of every chain:

1. draw ``v ~ N(0, I)`` in ambient coordinates and project it to ``T_h M``
   (this is exactly the standard normal on the tangent space);
2. ``L`` leapfrog steps, each: half kick ``v += eps/2 * grad_R log p(h)``,
   project, flow ``(h, v)`` along the geodesic for time ``eps`` (Euclidean
   factor: a straight line; sphere factor: the closed-form great-circle
   rotation of ``(h, v)``, which keeps ``|v|``), project, half kick, project;
3. Metropolis with ``H = -log p(h) + |v|^2 / 2``.

Every chain accepts or rejects on its own.  A step size per factor of the
product (e.g. 0.008 m for position, 0.005 rad for rotation) is the same as a
constant mass matrix ``M = (eps_0 / eps_i)^2 I`` on factor i, so detailed
balance still holds.  With ``jitter`` each chain draws, per transition, its
step size from ``eps * U(1 - j, 1 + j)`` and its number of steps uniformly
from ``{ceil((1 - j) L), ..., L}``: a fixed trajectory length near half a
period of the target otherwise makes chains oscillate and keep their starting
spread.  Steps past a chain's own count leave it frozen (the batch still does
``L`` gradient evaluations per transition).

Non-finite energies, positions or gradients reject the proposal and count as
divergences; a chain never moves to a NaN state.

Optional step-size adaptation (``adapt_step_size=True``, off by default to
match the seed's fixed eps 0.01, L 20) runs Nesterov dual averaging
(Hoffman and Gelman 2014, Alg. 5) during burn-in on one log-multiplier shared
by all factors and chains, driven by the chains' mean acceptance probability;
the averaged multiplier is frozen when sampling starts.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch

from bayesgrasp._checks import check_finite, check_positive, check_tensor
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, Product, Sphere
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["GeodesicHMC", "HMCResult"]


class _Target(Protocol):
    manifold: Manifold

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class HMCResult:
    """Output of :meth:`GeodesicHMC.sample`.

    Attributes:
        samples: (n_samples, C, D) kept states of the C chains, after burn-in
            and thinning.
        log_prob: (n_samples, C) ``log p`` of each kept state.
        acceptance_rate: (C,) fraction of accepted proposals per chain over
            the sampling phase (every transition after burn-in, kept or not).
        overall_acceptance: mean of ``acceptance_rate``.
        mean_accept_prob: mean Metropolis acceptance probability
            ``min(1, exp(-dH))`` over chains and sampling transitions.
        n_divergent: number of (chain, transition) pairs in the sampling phase
            whose trajectory hit a non-finite value or an energy error above
            ``max_energy_error``; each was rejected.
        n_divergent_burn_in: the same count during burn-in.
        step_size: the per-factor step sizes used while sampling (after
            adaptation, before jitter).
        n_leapfrog: the (maximum) number of leapfrog steps per transition.
        time_s: wall-clock seconds of the whole run (burn-in included).
    """

    samples: torch.Tensor
    log_prob: torch.Tensor
    acceptance_rate: torch.Tensor
    overall_acceptance: float
    mean_accept_prob: float
    n_divergent: int
    n_divergent_burn_in: int
    step_size: tuple[float, ...]
    n_leapfrog: int
    time_s: float


def _factors(manifold: Manifold) -> list[Manifold]:
    return list(manifold.factors) if isinstance(manifold, Product) else [manifold]


def _sphere_flow(x: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Great-circle flow on S^n for time t: x (*, n+1), v (*, n+1) tangent, t (*, 1)."""
    speed = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    angle = speed * t
    cos = torch.cos(angle)
    sin = torch.sin(angle)
    # sin(a t) / a written through sinc keeps the v -> 0 limit (x stays, v stays) exact.
    sin_over_speed = t * torch.sinc(angle / math.pi)
    x_new = cos * x + sin_over_speed * v
    v_new = cos * v - (speed * sin) * x
    # Renormalise against round-off drift; the flow itself conserves both norms.
    x_new = x_new / torch.linalg.vector_norm(x_new, dim=-1, keepdim=True)
    v_new = v_new - (v_new * x_new).sum(-1, keepdim=True) * x_new
    new_speed = torch.linalg.vector_norm(v_new, dim=-1, keepdim=True)
    v_new = v_new * torch.where(new_speed > 0, speed / new_speed.clamp_min(torch.finfo(v.dtype).tiny), 1.0)
    return x_new, v_new


class _Layout:
    """The factors of a manifold as (kind, columns, factor), for fast per-factor maps.

    ``kind`` is "euclidean", "sphere" or "other"; the first two get closed forms
    written on column slices (one ``torch.cat`` per call instead of the generic
    split/join), "other" falls back to the factor's own methods.
    """

    def __init__(self, manifold: Manifold) -> None:
        if isinstance(manifold, Product):
            cols = [slice(s.start, s.stop) for s in manifold.slices]
        else:
            cols = [slice(0, manifold.ambient_dim)]
        self.parts: list[tuple[str, slice, Manifold]] = []
        for f, c in zip(_factors(manifold), cols):
            kind = "euclidean" if isinstance(f, Euclidean) else "sphere" if isinstance(f, Sphere) else "other"
            self.parts.append((kind, c, f))
        # For Euclidean and sphere factors the Riemannian gradient of the induced
        # metric is the tangent projection of the Euclidean one.
        self.induced_metric = all(k != "other" for k, _, _ in self.parts)

    def _join(self, pieces: list[torch.Tensor]) -> torch.Tensor:
        return pieces[0] if len(pieces) == 1 else torch.cat(pieces, dim=-1)

    def proju(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Tangent projection (C, D) of ambient u (C, D) at x (C, D)."""
        out = []
        for kind, c, f in self.parts:
            xi, ui = x[..., c], u[..., c]
            if kind == "euclidean":
                out.append(ui)
            elif kind == "sphere":
                out.append(ui - (xi * ui).sum(-1, keepdim=True) * xi)
            else:
                out.append(f.proju(xi, ui))
        return self._join(out)

    def flow(self, x: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Geodesic flow of (x, v) (C, D) for times t (C, F), one column per factor."""
        xs, vs = [], []
        for i, (kind, c, f) in enumerate(self.parts):
            xi, vi, ti = x[..., c], v[..., c], t[..., i : i + 1]
            if kind == "euclidean":
                xs.append(xi + ti * vi)
                vs.append(vi)
            elif kind == "sphere":
                xn, vn = _sphere_flow(xi, vi, ti)
                xs.append(xn)
                vs.append(vn)
            else:
                # The exponential map gives the position, parallel transport of
                # the initial velocity along that geodesic gives the velocity.
                yi = f.expmap(xi, ti * vi)
                xs.append(yi)
                vs.append(f.transp(xi, yi, vi))
        return self._join(xs), self._join(vs)


class GeodesicHMC:
    """Batched geodesic HMC with independent per-chain Metropolis decisions.

    Args:
        posterior: the target: an object with ``manifold`` (a
            :class:`~bayesgrasp.geometry.manifolds.Manifold`) and
            ``log_prob(theta (C, D)) -> (C,)``, e.g.
            :class:`~bayesgrasp.inference.posterior.Posterior`.  Gradients come
            from its ``log_prob_and_grad`` (Euclidean, then projected; used when
            every factor is Euclidean or a sphere) or ``log_prob_and_rgrad``,
            else from autograd through ``log_prob`` and ``manifold.egrad2rgrad``.
        step_size: eps > 0, one float for every factor or a tuple with one per
            factor of a :class:`Product` manifold (e.g. ``(0.008, 0.005)`` on R3S3).
        n_leapfrog: L >= 1 leapfrog steps per transition (the maximum when jittered).
        jitter: True (relative jitter 0.2), False/0.0 (fixed eps and L, the
            seed's setting), or a float j in [0, 1): per chain and transition,
            eps is scaled by U(1 - j, 1 + j) and L drawn from
            {ceil((1 - j) L), ..., L}.
        adapt_step_size: dual-averaging adaptation of a common step-size
            multiplier during burn-in (see module docstring).
        target_accept: the mean acceptance probability adaptation aims at.
        max_energy_error: a proposal with ``H_new - H_old`` above this is a
            divergence (rejected and counted).
    """

    def __init__(
        self,
        posterior: _Target,
        step_size: float | Sequence[float],
        n_leapfrog: int,
        *,
        jitter: bool | float = True,
        adapt_step_size: bool = False,
        target_accept: float = 0.8,
        max_energy_error: float = 1000.0,
    ) -> None:
        manifold = getattr(posterior, "manifold", None)
        if not isinstance(manifold, Manifold):
            raise TypeError(
                "posterior must have a `manifold` attribute that is a bayesgrasp Manifold, "
                f"got {type(manifold).__name__}"
            )
        if not callable(getattr(posterior, "log_prob", None)):
            raise TypeError("posterior must have a log_prob(theta) method")
        self.posterior = posterior
        self.manifold: Manifold = manifold
        self._factors = _factors(manifold)
        n_factors = len(self._factors)

        if isinstance(step_size, (int, float)) and not isinstance(step_size, bool):
            steps = (float(step_size),) * n_factors
        elif isinstance(step_size, Sequence) and not isinstance(step_size, str):
            steps = tuple(float(s) for s in step_size)
            if len(steps) != n_factors:
                raise ValueError(
                    f"step_size must be one float or a tuple of {n_factors} (one per factor of "
                    f"{getattr(manifold, 'name', type(manifold).__name__)}), got {len(steps)} values"
                )
        else:
            raise TypeError(f"step_size must be a float or a tuple of floats, got {type(step_size).__name__}")
        check_positive(torch.tensor(steps, dtype=torch.float64), "step_size")
        self.step_size: tuple[float, ...] = steps

        if isinstance(n_leapfrog, bool) or not isinstance(n_leapfrog, int):
            raise TypeError(f"n_leapfrog must be an int, got {type(n_leapfrog).__name__}")
        if n_leapfrog < 1:
            raise ValueError(f"n_leapfrog must be >= 1, got {n_leapfrog}")
        self.n_leapfrog = n_leapfrog

        if jitter is True:
            j = 0.2
        elif jitter is False:
            j = 0.0
        elif isinstance(jitter, (int, float)):
            j = float(jitter)
        else:
            raise TypeError(f"jitter must be a bool or a float in [0, 1), got {type(jitter).__name__}")
        if not (0.0 <= j < 1.0) or not math.isfinite(j):
            raise ValueError(f"jitter must be in [0, 1), got {jitter!r}")
        self.jitter = j

        if not (0.0 < float(target_accept) < 1.0):
            raise ValueError(f"target_accept must be in (0, 1), got {target_accept!r}")
        check_positive(max_energy_error, "max_energy_error")
        self.adapt_step_size = bool(adapt_step_size)
        self.target_accept = float(target_accept)
        self.max_energy_error = float(max_energy_error)

        self._layout = _Layout(manifold)
        self._slices = [c for _, c, _ in self._layout.parts]

    # ------------------------------------------------------------------ energy
    def log_prob_and_rgrad(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``log p(theta)`` (C,) and its Riemannian gradient (C, D), both detached."""
        if self._layout.induced_metric:
            fn = getattr(self.posterior, "log_prob_and_grad", None)
            if callable(fn):
                lp, eg = fn(theta)
                return lp.detach(), self._layout.proju(theta, eg.detach())
        fn = getattr(self.posterior, "log_prob_and_rgrad", None)
        if callable(fn):
            lp, g = fn(theta)
            return lp.detach(), g.detach()
        with torch.enable_grad():
            th = theta.detach().requires_grad_(True)
            lp = self.posterior.log_prob(th)
            eg = None
            if lp.requires_grad:
                (eg,) = torch.autograd.grad(lp.sum(), th, allow_unused=True)
        if eg is None:  # the density does not depend on theta
            eg = torch.zeros_like(theta)
        return lp.detach(), self.manifold.egrad2rgrad(theta, eg).detach()

    def hamiltonian(self, theta: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``H = -log p(theta) + |v|^2 / 2`` for theta (C, D), tangent v (C, D) -> (C,)."""
        lp = self.posterior.log_prob(theta).detach()
        return -lp + 0.5 * (v * v).sum(-1)

    # ------------------------------------------------------------- integrator
    def _expand_steps(self, eps_factor: torch.Tensor, dim: int) -> torch.Tensor:
        """Per-factor step sizes (C, F) -> per-ambient-coordinate (C, D)."""
        cols = [eps_factor[:, i : i + 1].expand(-1, s.stop - s.start) for i, s in enumerate(self._slices)]
        out = torch.cat(cols, dim=-1)
        if out.shape[-1] != dim:
            raise ValueError(f"manifold slices cover {out.shape[-1]} columns, points have {dim}")
        return out

    def _leapfrog(
        self,
        theta: torch.Tensor,
        v: torch.Tensor,
        lp: torch.Tensor,
        g: torch.Tensor,
        eps_factor: torch.Tensor,
        n_steps: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Integrate each chain for its own ``n_steps`` (C,) leapfrog steps.

        Returns the end (theta, v, lp, g) and a (C,) bool mask of chains that
        hit a non-finite value (those keep their last finite state).
        """
        layout = self._layout
        half_eps = 0.5 * self._expand_steps(eps_factor, theta.shape[-1])
        bad = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
        n_max = int(n_steps.max())
        n_min = int(n_steps.min())
        for k in range(n_max):
            active = ~bad if k < n_min else (n_steps > k) & ~bad
            if not bool(active.any()):
                break
            v_half = layout.proju(theta, v + half_eps * g)
            th_new, v_new = layout.flow(theta, v_half, eps_factor)
            lp_new, g_new = self.log_prob_and_rgrad(th_new)
            v_new = layout.proju(th_new, v_new + half_eps * g_new)
            # One reduction catches NaN/inf anywhere (sums propagate them).
            ok = torch.isfinite(lp_new + (th_new + v_new + g_new).sum(-1))
            move = active & ok
            if bool(move.all()):
                theta, v, lp, g = th_new, v_new, lp_new, g_new
                continue
            bad = bad | (active & ~ok)
            mc = move[:, None]
            theta = torch.where(mc, th_new, theta)
            v = torch.where(mc, v_new, v)
            g = torch.where(mc, g_new, g)
            lp = torch.where(move, lp_new, lp)
        return theta, v, lp, g, bad

    def integrate(
        self, theta: torch.Tensor, v: torch.Tensor, n_steps: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run ``n_steps`` leapfrog steps at the nominal step sizes, no jitter.

        For diagnostics and tests (reversibility, energy error).

        Args:
            theta: (C, D) points on the manifold.
            v: (C, D) velocities; projected to the tangent space first.
            n_steps: number of leapfrog steps (>= 0).

        Returns:
            (theta, v) after the steps, both (C, D); chains that hit a
            non-finite value stop at their last finite state.
        """
        theta = self._check_init(theta, "theta")
        v = check_finite(check_tensor(v, "v"), "v")
        if v.shape != theta.shape:
            raise ValueError(f"v must have the shape of theta {tuple(theta.shape)}, got {tuple(v.shape)}")
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 0:
            raise ValueError(f"n_steps must be an int >= 0, got {n_steps!r}")
        v = self._layout.proju(theta, v)
        lp, g = self.log_prob_and_rgrad(theta)
        eps_factor = torch.tensor(self.step_size, dtype=theta.dtype, device=theta.device).expand(theta.shape[0], -1)
        counts = torch.full((theta.shape[0],), n_steps, dtype=torch.long, device=theta.device)
        theta, v, *_ = self._leapfrog(theta, v, lp, g, eps_factor, counts)
        return theta, v

    # ------------------------------------------------------------------ sample
    def _check_init(self, init: torch.Tensor, name: str) -> torch.Tensor:
        init = check_tensor(init, name)
        if init.dim() != 2:
            raise ValueError(f"{name} must have shape (C, D) = (chains, {self.manifold.ambient_dim}), got {tuple(init.shape)}")
        self.manifold.check_point(init, name=name)
        return init.detach()

    def sample(
        self,
        init: torch.Tensor,
        n_samples: int,
        *,
        burn_in: int = 0,
        thin: int = 1,
        generator: SeedLike,
        progress: Callable[[int, int], None] | None = None,
    ) -> HMCResult:
        """Run C chains from ``init`` and keep ``n_samples`` states of each.

        Args:
            init: (C, D) starting points on the manifold, one per chain; their
                log_prob must be finite.  The dtype and device of the run.
            n_samples: states kept per chain (>= 1).
            burn_in: transitions discarded first (>= 0); step-size adaptation,
                if on, happens here.
            thin: keep every ``thin``-th transition after burn-in (>= 1); the
                run makes ``burn_in + n_samples * thin`` transitions.
            generator: torch.Generator or int seed; the only source of
                randomness (momenta, jitter, Metropolis uniforms).
            progress: optional ``progress(done, total)`` after each transition.

        Returns:
            :class:`HMCResult` with samples (n_samples, C, D).

        Raises:
            ValueError: init of the wrong shape, off the manifold, non-finite, or
                with non-finite log_prob; bad counts.
        """
        t0 = time.perf_counter()
        theta = self._check_init(init, "init")
        for name, value, low in (("n_samples", n_samples, 1), ("burn_in", burn_in, 0), ("thin", thin, 1)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"{name} must be an int, got {type(value).__name__}")
            if value < low:
                raise ValueError(f"{name} must be >= {low}, got {value}")
        gen = torch_generator(generator)
        n_chains, dim = theta.shape
        dtype, device = theta.dtype, theta.device
        n_factors = len(self._factors)

        lp, g = self.log_prob_and_rgrad(theta)
        if lp.shape != (n_chains,):
            raise ValueError(f"posterior.log_prob must return shape ({n_chains},), got {tuple(lp.shape)}")
        if not bool(torch.isfinite(lp).all()) or not bool(torch.isfinite(g).all()):
            bad = torch.nonzero(~(torch.isfinite(lp) & torch.isfinite(g).all(-1))).flatten().tolist()
            raise ValueError(f"init: log_prob or its gradient is not finite at chain(s) {bad[:10]}")

        def draw(shape: tuple[int, ...], normal: bool) -> torch.Tensor:
            f = torch.randn if normal else torch.rand
            return f(shape, generator=gen, dtype=dtype, device=gen.device).to(device)

        base = torch.tensor(self.step_size, dtype=dtype, device=device)
        # Dual-averaging state (Hoffman and Gelman 2014, Alg. 5).
        log_mult, log_mult_bar, h_bar = 0.0, 0.0, 0.0
        da_mu = math.log(10.0)
        da_gamma, da_t0, da_kappa = 0.05, 10.0, 0.75

        total = burn_in + n_samples * thin
        kept_theta = torch.empty((n_samples, n_chains, dim), dtype=dtype, device=device)
        kept_lp = torch.empty((n_samples, n_chains), dtype=dtype, device=device)
        n_accept = torch.zeros(n_chains, dtype=torch.long, device=device)
        sum_accept_prob = 0.0
        n_div = 0
        n_div_burn = 0
        j = self.jitter
        low_steps = max(1, math.ceil((1.0 - j) * self.n_leapfrog))

        for it in range(total):
            sampling = it >= burn_in
            mult = math.exp(log_mult)
            if j > 0:
                scale = 1.0 + j * (2.0 * draw((n_chains, 1), normal=False) - 1.0)
                n_steps = torch.randint(
                    low_steps, self.n_leapfrog + 1, (n_chains,), generator=gen, device=gen.device
                ).to(device)
            else:
                scale = torch.ones((n_chains, 1), dtype=dtype, device=device)
                n_steps = torch.full((n_chains,), self.n_leapfrog, dtype=torch.long, device=device)
            eps_factor = (base * mult).expand(n_chains, n_factors) * scale

            v0 = self._layout.proju(theta, draw((n_chains, dim), normal=True))
            h0 = -lp + 0.5 * (v0 * v0).sum(-1)
            th1, v1, lp1, g1, bad = self._leapfrog(theta, v0, lp, g, eps_factor, n_steps)
            h1 = -lp1 + 0.5 * (v1 * v1).sum(-1)
            dh = h1 - h0
            divergent = bad | ~torch.isfinite(dh) | (dh > self.max_energy_error)
            dh = torch.where(divergent, torch.full_like(dh, math.inf), dh)
            # log u < -dH  <=>  u < min(1, exp(-dH)); -inf never accepts.
            log_u = torch.log(draw((n_chains,), normal=False))
            accept = log_u < -dh
            accept_prob = torch.exp(torch.clamp(-dh, max=0.0))

            a = accept[:, None]
            theta = torch.where(a, th1, theta)
            g = torch.where(a, g1, g)
            lp = torch.where(accept, lp1, lp)

            if sampling:
                n_accept += accept.long()
                sum_accept_prob += float(accept_prob.mean())
                n_div += int(divergent.sum())
                s = it - burn_in
                if (s + 1) % thin == 0:
                    kept_theta[s // thin] = theta
                    kept_lp[s // thin] = lp
            else:
                n_div_burn += int(divergent.sum())
                if self.adapt_step_size:
                    t = it + 1
                    h_bar = (1 - 1 / (t + da_t0)) * h_bar + (self.target_accept - float(accept_prob.mean())) / (t + da_t0)
                    # da_mu anchors the search at 10x the initial step size.
                    log_mult = min(da_mu - math.sqrt(t) / da_gamma * h_bar, math.log(1e6))
                    w = t ** (-da_kappa)
                    log_mult_bar = w * log_mult + (1 - w) * log_mult_bar
                    if it == burn_in - 1:
                        log_mult = log_mult_bar
            if progress is not None:
                progress(it + 1, total)

        n_sampling = n_samples * thin
        acc = n_accept.to(dtype) / n_sampling
        return HMCResult(
            samples=kept_theta,
            log_prob=kept_lp,
            acceptance_rate=acc,
            overall_acceptance=float(acc.mean()),
            mean_accept_prob=sum_accept_prob / n_sampling,
            n_divergent=n_div,
            n_divergent_burn_in=n_div_burn,
            step_size=tuple(float(s) * math.exp(log_mult) for s in self.step_size),
            n_leapfrog=self.n_leapfrog,
            time_s=time.perf_counter() - t0,
        )
