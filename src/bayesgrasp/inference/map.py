"""MAP estimation: batched multi-start Riemannian optimisation of ``Posterior.log_prob``.

Three optimisers, all *maximising* the log posterior on the posterior's manifold
(usually a ``Product`` such as R^3 x S^3), batched over starts and with every
start independent of the others (no shared step size, no shared line search,
no shared stopping beyond the global step budget):

- ``"gd"``: Riemannian gradient ascent with the exponential map and per-factor
  step sizes, ``x_i <- Exp_{x_i}(alpha_i * grad_i f)`` (the seed's eq. 16;
  Ch. 8 uses alpha = 0.008 for the position and 0.005 for the rotation, Ch. 10
  100 steps). By default the raw Riemannian gradient is used, as in the seed;
  ``normalize=True`` divides each factor's gradient by its norm so each step
  moves exactly alpha_i (robust to badly scaled log ratios).
- ``"adam"``: Riemannian Adam per factor (Becigneul & Ganea 2019): first moment
  parallel-transported along each step; second moment per coordinate on
  Euclidean factors and the squared Riemannian norm (one scalar) on curved
  factors; ``step_sizes`` are the learning rates.
- ``"cg"``: Riemannian conjugate gradients, Polak-Ribiere+ with restarts,
  Armijo backtracking line search run *per start*, vector transport by
  projection onto the new tangent space.

Initialisation follows the seed (Ch. 10): the ``k`` best of ``n_prior`` prior
samples (``best_of_prior``). Each start keeps the best point it has seen, so the
returned values are never below the initial values.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from bayesgrasp._checks import check_tensor
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, Product
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.rng import SeedLike

__all__ = ["MAPResult", "best_of_prior", "find_map", "METHODS", "default_step_sizes"]

METHODS = ("gd", "adam", "cg")
#: Seed Ch. 8 step sizes: metres for Euclidean factors, radians for spheres.
POSITION_STEP = 0.008
ROTATION_STEP = 0.005


@dataclass
class MAPResult:
    """Outcome of ``find_map``; every per-start tensor is ranked best first.

    Attributes:
        point: best point ``(D,)``.
        value: its log posterior (unnormalised).
        points: best point seen by each start ``(k, D)``.
        values: their log posteriors ``(k,)``, descending.
        init_values: log posterior of each of those starts' initial point ``(k,)``.
        grad_norm: Riemannian gradient norm at each returned point ``(k,)``.
        history: best value seen so far per start after each iteration
            ``(iterations + 1, k)`` (row 0 = initial values).
        start_index: index of each ranked start in the initial points ``(k,)``.
        iterations: optimisation steps taken.
        time_s: wall time of the optimisation (including initialisation).
        stop_reason: ``"max_steps"``, ``"grad_tol"`` (every start's gradient norm
            fell below ``tol``) or ``"no_progress"`` (every remaining start stalled:
            a failed line search, or no improvement within ``patience`` steps).
        method: the optimiser used.
    """

    point: torch.Tensor
    value: float
    points: torch.Tensor
    values: torch.Tensor
    init_values: torch.Tensor
    grad_norm: torch.Tensor
    history: torch.Tensor
    start_index: torch.Tensor
    iterations: int
    time_s: float
    stop_reason: str
    method: str


def _factor_slices(manifold: Manifold) -> list[tuple[Manifold, slice]]:
    if isinstance(manifold, Product):
        return list(zip(manifold.factors, manifold.slices))
    return [(manifold, slice(0, manifold.ambient_dim))]


def default_step_sizes(manifold: Manifold) -> list[float]:
    """Seed Ch. 8 step sizes per factor: 0.008 (Euclidean), 0.005 (spheres)."""
    return [
        POSITION_STEP if isinstance(f, Euclidean) else ROTATION_STEP
        for f, _ in _factor_slices(manifold)
    ]


def _check_posterior(posterior: object) -> Posterior:
    if not isinstance(posterior, Posterior):
        raise TypeError(f"posterior must be a Posterior, got {type(posterior).__name__}")
    return posterior


def _check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def best_of_prior(
    posterior: Posterior, n: int = 1800, k: int = 20, *, generator: SeedLike
) -> torch.Tensor:
    """The ``k`` highest-posterior points of ``n`` prior samples, ``(k, D)``, best first.

    The seed's (Ch. 10) initialisation: 20 best of 1800 prior samples.
    """
    _check_posterior(posterior)
    _check_int(n, "n", 1)
    _check_int(k, "k", 1)
    if k > n:
        raise ValueError(f"k ({k}) must not exceed n ({n})")
    theta = posterior.sample_prior(n, generator=generator)
    with torch.no_grad():
        vals = posterior.log_prob(theta)
    idx = torch.topk(vals, k).indices
    return theta[idx]


def _resolve_step_sizes(
    manifold: Manifold, step_sizes: float | Sequence[float] | None
) -> list[float]:
    n_f = len(_factor_slices(manifold))
    if step_sizes is None:
        return default_step_sizes(manifold)
    if isinstance(step_sizes, (int, float)) and not isinstance(step_sizes, bool):
        sizes = [float(step_sizes)] * n_f
    else:
        sizes = [float(s) for s in step_sizes]
    if len(sizes) != n_f:
        raise ValueError(f"step_sizes must hold one value per factor ({n_f}), got {len(sizes)}")
    if not all(s > 0 and s < float("inf") for s in sizes):
        raise ValueError(f"step_sizes must be finite and > 0, got {sizes}")
    return sizes


def _per_factor_scale(
    manifold: Manifold, sizes: Sequence[float], like: torch.Tensor
) -> torch.Tensor:
    """Ambient ``(D,)`` vector holding each factor's step size on its coordinates."""
    scale = torch.empty(manifold.ambient_dim, dtype=like.dtype, device=like.device)
    for (_, s), a in zip(_factor_slices(manifold), sizes):
        scale[s] = a
    return scale


class _Tracker:
    """Best point and value seen by each start, plus its gradient norm."""

    def __init__(self, x: torch.Tensor, f: torch.Tensor, gnorm: torch.Tensor) -> None:
        self.x, self.f, self.gnorm = x.clone(), f.clone(), gnorm.clone()
        self.init_f = f.clone()
        self.history = [f.clone()]
        self.since_improved = torch.zeros_like(f, dtype=torch.long)

    def update(self, x: torch.Tensor, f: torch.Tensor, gnorm: torch.Tensor) -> None:
        better = f > self.f
        self.x = torch.where(better[:, None], x, self.x)
        self.f = torch.where(better, f, self.f)
        self.gnorm = torch.where(better, gnorm, self.gnorm)
        self.since_improved = torch.where(better, 0, self.since_improved + 1)

    def record(self) -> None:
        self.history.append(self.f.clone())


def find_map(
    posterior: Posterior,
    init: torch.Tensor | None = None,
    *,
    method: str = "gd",
    steps: int = 100,
    n_prior: int = 1800,
    k: int = 20,
    step_sizes: float | Sequence[float] | None = None,
    tol: float = 1e-6,
    normalize: bool = False,
    patience: int | None = None,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    initial_step: float = 0.1,
    armijo_sigma: float = 1e-4,
    backtrack: float = 0.5,
    max_backtracks: int = 30,
    generator: SeedLike | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> MAPResult:
    """Maximise ``posterior.log_prob`` from many starts at once.

    Args:
        posterior: the target.
        init: starting points ``(k, D)`` or ``(D,)``; ``None`` draws the ``k`` best
            of ``n_prior`` prior samples (needs ``generator``).
        method: ``"gd"``, ``"adam"`` or ``"cg"`` (see the module docstring).
        steps: maximum number of iterations (0 returns the ranked starts).
        n_prior, k: initialisation sizes when ``init`` is None (seed: 1800, 20).
        step_sizes: per-factor step sizes (gd) or learning rates (adam), one float
            for all factors or one per factor; default 0.008 on Euclidean and
            0.005 on sphere factors. Not used by ``"cg"``.
        tol: a start stops once its Riemannian gradient norm is below ``tol``.
        normalize: gd only: step along the per-factor unit gradient.
        patience: gd/adam: a start stops after this many steps without
            improving its best value (``None``: never).
        betas, eps: Adam moment decay rates and denominator guard.
        initial_step: cg: length of the first trial step (manifold units).
        armijo_sigma, backtrack, max_backtracks: cg Armijo line search settings.
        generator: seed for the prior initialisation.
        progress: optional callback ``progress(step, steps)`` after each iteration.

    Returns:
        ``MAPResult`` (values never below the starts' initial values).
    """
    t0 = time.perf_counter()
    _check_posterior(posterior)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    _check_int(steps, "steps", 0)
    if not (isinstance(tol, (int, float)) and tol >= 0):
        raise ValueError(f"tol must be a number >= 0, got {tol!r}")
    if patience is not None:
        _check_int(patience, "patience", 1)
    if method == "cg" and step_sizes is not None:
        raise ValueError("step_sizes applies to method 'gd' and 'adam'; 'cg' uses a line search")
    for val, nm in ((initial_step, "initial_step"), (armijo_sigma, "armijo_sigma"), (eps, "eps")):
        if not (isinstance(val, (int, float)) and 0 < val < float("inf")):
            raise ValueError(f"{nm} must be finite and > 0, got {val!r}")
    if not (0 < backtrack < 1):
        raise ValueError(f"backtrack must lie in (0, 1), got {backtrack!r}")
    if not all(0 <= b < 1 for b in betas) or len(betas) != 2:
        raise ValueError(f"betas must be two numbers in [0, 1), got {betas!r}")
    _check_int(max_backtracks, "max_backtracks", 1)
    manifold = posterior.manifold
    sizes = _resolve_step_sizes(manifold, step_sizes) if method != "cg" else []

    if init is None:
        if generator is None:
            raise TypeError(
                "find_map needs generator (an int seed or torch.Generator) to draw the "
                "initial points from the prior, or pass init"
            )
        x = best_of_prior(posterior, n_prior, k, generator=generator)
    else:
        check_tensor(init, "init")
        x = init.detach()
        if x.dim() == 1:
            x = x[None]
        if x.dim() != 2:
            raise ValueError(f"init must have shape (k, D) or (D,), got {tuple(init.shape)}")
        manifold.check_point(x, "init")
        x = x.clone()

    with torch.no_grad():
        f, g = posterior.log_prob_and_rgrad(x)
        gnorm = manifold.norm(x, g)
        tracker = _Tracker(x, f, gnorm)
        active = (gnorm >= tol) & torch.isfinite(f)
        stop_reason = "max_steps"
        it = 0
        if method == "cg":
            runner = _CG(posterior, x, f, g, initial_step, armijo_sigma, backtrack, max_backtracks)
        elif method == "adam":
            runner = _Adam(manifold, x, g, sizes, betas, eps)
        else:
            runner = _GD(manifold, x, sizes, normalize)
        for it in range(1, steps + 1):
            if not bool(active.any()):
                it -= 1
                break
            x, f, g, stalled = runner.step(posterior, x, f, g, active)
            gnorm = manifold.norm(x, g)
            tracker.update(x, f, gnorm)
            tracker.record()
            active = active & ~stalled & (gnorm >= tol) & torch.isfinite(f)
            if patience is not None:
                active = active & (tracker.since_improved < patience)
            if progress is not None:
                progress(it, steps)
        if steps == 0:
            it = 0
        if not bool(active.any()) and steps > 0:
            converged = (tracker.gnorm < tol) & torch.isfinite(tracker.f)
            stop_reason = "grad_tol" if bool(converged.all()) else "no_progress"

    order = torch.argsort(tracker.f, descending=True, stable=True)
    history = torch.stack(tracker.history)[:, order]
    return MAPResult(
        point=tracker.x[order[0]].clone(),
        value=float(tracker.f[order[0]]),
        points=tracker.x[order].clone(),
        values=tracker.f[order].clone(),
        init_values=tracker.init_f[order].clone(),
        grad_norm=tracker.gnorm[order].clone(),
        history=history,
        start_index=order.clone(),
        iterations=it,
        time_s=time.perf_counter() - t0,
        stop_reason=stop_reason,
        method=method,
    )


class _GD:
    def __init__(self, manifold: Manifold, x: torch.Tensor, sizes: list[float], normalize: bool):
        self.M = manifold
        self.scale = _per_factor_scale(manifold, sizes, x)
        self.normalize = normalize

    def step(self, posterior, x, f, g, active):
        u = g
        if self.normalize:
            parts = []
            for fac, s in _factor_slices(self.M):
                gi = g[..., s]
                n = fac.norm(x[..., s], gi)[..., None]
                parts.append(torch.where(n > 0, gi / n.clamp_min(torch.finfo(g.dtype).tiny), 0 * gi))
            u = torch.cat(parts, dim=-1)
        u = torch.where(active[:, None], u * self.scale, torch.zeros_like(u))
        x_new = self.M.expmap(x, u)
        f_new, g_new = _eval(posterior, x_new, x, f, g, active)
        return x_new, f_new, g_new, torch.zeros_like(active)


class _Adam:
    def __init__(self, manifold, x, g, sizes, betas, eps):
        self.M = manifold
        self.fs = _factor_slices(manifold)
        self.lr = sizes
        self.b1, self.b2 = betas
        self.eps = eps
        self.m = torch.zeros_like(x)
        # second moment: per coordinate on Euclidean factors, one scalar per curved factor
        self.v = [torch.zeros_like(x[..., s]) if isinstance(fac, Euclidean)
                  else torch.zeros_like(x[..., :1]) for fac, s in self.fs]
        self.t = torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)

    def step(self, posterior, x, f, g, active):
        # While every start is active (the usual case) the masks select the new values
        # everywhere: skip them (the same numbers, a dozen fewer ops per step).
        every = bool(active.all())
        a = active[:, None]

        def keep(new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
            return new if every else torch.where(a if new.dim() > 1 else active, new, old)

        self.t = keep(self.t + 1, self.t)
        t = self.t.clamp_min(1)[:, None]
        self.m = keep(self.b1 * self.m + (1 - self.b1) * g, self.m)
        bias1, bias2 = 1 - self.b1**t, 1 - self.b2**t
        parts = []
        for i, (fac, s) in enumerate(self.fs):
            gi = g[..., s]
            sq = gi * gi if isinstance(fac, Euclidean) else fac.inner(x[..., s], gi, gi)[..., None]
            self.v[i] = keep(self.b2 * self.v[i] + (1 - self.b2) * sq, self.v[i])
            m_hat = self.m[..., s] / bias1
            v_hat = self.v[i] / bias2
            parts.append(self.lr[i] * m_hat / (v_hat.sqrt() + self.eps))
        u = keep(torch.cat(parts, dim=-1), torch.zeros_like(x))
        x_new = self.M.expmap(x, u)
        self.m = keep(self.M.transp(x, x_new, self.m), self.m)
        f_new, g_new = _eval(posterior, x_new, x, f, g, active)
        return x_new, f_new, g_new, torch.zeros_like(active)


def _eval(posterior, x_new, x, f, g, active):
    """Value and Riemannian gradient at the active rows of ``x_new``; others unchanged."""
    if bool(active.all()):
        return posterior.log_prob_and_rgrad(x_new)
    f_new, g_new = f.clone(), g.clone()
    idx = active.nonzero().squeeze(-1)
    if idx.numel():
        fa, ga = posterior.log_prob_and_rgrad(x_new[idx])
        f_new[idx], g_new[idx] = fa, ga
    return f_new, g_new


_BATCH = 8  # line-search trials evaluated per call after the first


class _CG:
    """Polak-Ribiere+ CG; every start runs its own Armijo backtracking."""

    def __init__(self, posterior, x, f, g, initial_step, sigma, backtrack, max_backtracks):
        M = posterior.manifold
        self.M = M
        self.d = g.clone()
        n = M.norm(x, g).clamp_min(torch.finfo(x.dtype).tiny)
        self.alpha = initial_step / n  # trial step as a multiple of d
        self.sigma, self.beta_bt, self.max_bt = sigma, backtrack, max_backtracks

    def step(self, posterior, x, f, g, active):
        M = self.M
        slope = M.inner(x, g, self.d)
        # restart with the gradient where d is not an ascent direction
        bad = slope <= 0
        self.d = torch.where(bad[:, None], g, self.d)
        slope = torch.where(bad, M.inner(x, g, g), slope)
        t = torch.where(active, self.alpha, torch.zeros_like(self.alpha))
        pending = active.clone()
        x_new, f_new, g_new = x.clone(), f.clone(), g.clone()
        # Backtracking t, b t, b^2 t, ... per start. After the first trial the next
        # ``_BATCH`` trials of every pending start are evaluated in one call; taking
        # the first acceptable one per start gives exactly sequential backtracking.
        tried = 0
        while tried < self.max_bt:
            idx = pending.nonzero().squeeze(-1)
            if idx.numel() == 0:
                break
            n = 1 if tried == 0 else min(_BATCH, self.max_bt - tried)
            powers = torch.arange(n, dtype=x.dtype, device=x.device)
            ts = t[idx, None] * self.beta_bt**powers  # (P, n)
            xi = x[idx, None].expand(-1, n, -1)
            xc = M.expmap(xi, ts[..., None] * self.d[idx, None])
            fc, gc = posterior.log_prob_and_rgrad(xc.reshape(-1, x.shape[-1]))
            fc, gc = fc.reshape(-1, n), gc.reshape(-1, n, x.shape[-1])
            ok = torch.isfinite(fc) & (fc >= f[idx, None] + self.sigma * ts * slope[idx, None])
            any_ok = ok.any(dim=1)
            first = torch.argmax(ok.to(torch.int8), dim=1)  # first acceptable trial
            rows = torch.arange(idx.numel(), device=x.device)
            acc = idx[any_ok]
            sel = (rows[any_ok], first[any_ok])
            x_new[acc], f_new[acc], g_new[acc] = xc[sel], fc[sel], gc[sel]
            t[acc] = ts[sel]
            pending[acc] = False
            rej = idx[~any_ok]
            t[rej] = ts[~any_ok, -1] * self.beta_bt
            tried += n
        stalled = pending  # line search failed: no Armijo step found
        moved = active & ~stalled
        # PR+ with transport by projection onto the new tangent space
        g_old_t = M.proju(x_new, g)
        d_t = M.proju(x_new, self.d)
        gg = M.inner(x, g, g).clamp_min(torch.finfo(x.dtype).tiny)
        beta = (M.inner(x_new, g_new, g_new - g_old_t) / gg).clamp_min(0.0)
        d_new = g_new + beta[:, None] * d_t
        bad = M.inner(x_new, g_new, d_new) <= 0
        d_new = torch.where(bad[:, None], g_new, d_new)
        self.d = torch.where(moved[:, None], d_new, self.d)
        # Next trial step (Nocedal & Wright eq. 3.60): the step that would repeat the
        # last increase to first order, slightly enlarged; else twice the last step.
        slope_new = M.inner(x_new, g_new, self.d).clamp_min(torch.finfo(x.dtype).tiny)
        guess = 1.01 * 2.0 * (f_new - f) / slope_new
        ok = torch.isfinite(guess) & (guess > 0)
        self.alpha = torch.where(moved, torch.where(ok, guess, 2.0 * t), self.alpha)
        return x_new, f_new, g_new, stalled
