"""The grasp posterior: log p(theta | S, obs) = log r(S | theta, obs) + log p(theta | obs) + const.

One object that MAP, HMC, SIR and the benchmark all consume. ``log_ratio`` is
any callable ``theta (*, D) -> (*,)``: typically a ratio estimator (or
ensemble) with one observation already embedded, e.g.
``lambda theta: est.forward_embedded(theta, x_emb)``.

Example:
    >>> import torch
    >>> from bayesgrasp.geometry.manifolds import Euclidean
    >>> class StdNormal:
    ...     def log_prob(self, t): return -0.5 * (t * t).sum(-1)
    ...     def sample(self, shape, generator):
    ...         return torch.randn(*shape, 3, generator=generator)
    >>> post = Posterior(StdNormal(), lambda t: t[..., 0], Euclidean(3))
    >>> post.grad(torch.ones(3))
    tensor([ 0., -1., -1.])
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import torch

from bayesgrasp._checks import check_tensor
from bayesgrasp.geometry.manifolds import Manifold
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["Posterior", "Prior"]


@runtime_checkable
class Prior(Protocol):
    """What ``Posterior`` needs from a prior (a torch Distribution fits)."""

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:  # (*, D) -> (*,)
        ...


class Posterior:
    """Unnormalised posterior density on a manifold.

    Args:
        prior: has ``log_prob(theta (*, D)) -> (*,)`` (may be ``-inf`` outside its
            support) and, for initialisation, ``sample(shape, generator)``.
        log_ratio: callable ``theta (*, D) -> (*,)``, log r(S | theta, obs).
        manifold: the manifold theta lives on (``ambient_dim == D``).
        chunk_size: evaluate at most this many theta per call of ``log_ratio``
            (``None``: all at once); bounds memory for big batches.
        validate: check every theta with ``manifold.check_point`` (cheap; turn
            off in hot loops that keep points on the manifold themselves).
    """

    def __init__(
        self,
        prior: Prior,
        log_ratio: Callable[[torch.Tensor], torch.Tensor],
        manifold: Manifold,
        *,
        chunk_size: int | None = None,
        validate: bool = True,
    ) -> None:
        if not callable(getattr(prior, "log_prob", None)):
            raise TypeError(f"prior must have a callable log_prob, got {type(prior).__name__}")
        if not callable(log_ratio):
            raise TypeError(f"log_ratio must be callable, got {type(log_ratio).__name__}")
        if not isinstance(manifold, Manifold):
            raise TypeError(f"manifold must be a Manifold, got {type(manifold).__name__}")
        if chunk_size is not None and (
            isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1
        ):
            raise ValueError(f"chunk_size must be a positive int or None, got {chunk_size!r}")
        self.prior = prior
        self.log_ratio = log_ratio
        self.manifold = manifold
        self.chunk_size = chunk_size
        self.validate = bool(validate)

    # -- helpers ------------------------------------------------------------------------
    def _check(self, theta: torch.Tensor) -> torch.Tensor:
        check_tensor(theta, "theta")
        if self.validate:
            self.manifold.check_point(theta, "theta")
        elif theta.dim() == 0 or theta.shape[-1] != self.manifold.ambient_dim:
            raise ValueError(
                f"theta must have shape (..., {self.manifold.ambient_dim}), got {tuple(theta.shape)}"
            )
        return theta

    def _log_prob_flat(self, t: torch.Tensor) -> torch.Tensor:
        """``t (N, D) -> (N,)`` without validation or chunking."""
        lp = self.prior.log_prob(t)
        lr = self.log_ratio(t)
        for val, what in ((lp, "prior.log_prob"), (lr, "log_ratio")):
            if not isinstance(val, torch.Tensor) or val.shape != t.shape[:-1]:
                got = tuple(val.shape) if isinstance(val, torch.Tensor) else type(val).__name__
                raise ValueError(
                    f"{what}(theta) must return shape {tuple(t.shape[:-1])} for theta of "
                    f"shape {tuple(t.shape)}, got {got}"
                )
        return lp.to(t.dtype) + lr.to(t.dtype)

    def _chunks(self, flat: torch.Tensor, chunk_size: int | None) -> list[torch.Tensor]:
        size = chunk_size if chunk_size is not None else self.chunk_size
        if size is None or flat.shape[0] <= size:
            return [flat]
        return list(torch.split(flat, size, dim=0))

    def _value_and_grad_flat(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            leaf = t.detach().requires_grad_(True)
            val = self._log_prob_flat(leaf)
            if val.requires_grad:
                (g,) = torch.autograd.grad(val.sum(), leaf, allow_unused=True)
            else:
                g = None
        if g is None:  # density does not depend on theta
            g = torch.zeros_like(leaf)
        val = val.detach()
        # Outside the prior's support log p = -inf: no ascent direction exists, and
        # inf - inf inside autograd would leave NaN; report a zero gradient instead.
        g = torch.where(torch.isfinite(val).unsqueeze(-1), g, torch.zeros_like(g))
        return val, g.detach()

    # -- public API ----------------------------------------------------------------------
    def log_prob(self, theta: torch.Tensor, *, chunk_size: int | None = None) -> torch.Tensor:
        """Unnormalised log posterior ``(*,)`` for ``theta (*, D)``.

        Differentiable when called with autograd enabled (chunks are concatenated).
        """
        self._check(theta)
        batch = theta.shape[:-1]
        flat = theta.reshape(-1, theta.shape[-1])
        vals = [self._log_prob_flat(c) for c in self._chunks(flat, chunk_size)]
        return torch.cat(vals).reshape(batch)

    def log_prob_and_grad(
        self, theta: torch.Tensor, *, chunk_size: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_prob (*,), Euclidean gradient (*, D))``, both detached, in one pass.

        Works under ``torch.no_grad()`` callers and retains no graph. The gradient
        is zero where ``log_prob`` is not finite (outside the prior's support).
        """
        self._check(theta)
        batch = theta.shape[:-1]
        flat = theta.reshape(-1, theta.shape[-1])
        vs, gs = zip(*(self._value_and_grad_flat(c) for c in self._chunks(flat, chunk_size)))
        return torch.cat(vs).reshape(batch), torch.cat(gs).reshape(theta.shape)

    def grad(self, theta: torch.Tensor, *, chunk_size: int | None = None) -> torch.Tensor:
        """Euclidean (ambient) gradient of ``log_prob`` ``(*, D)``, detached."""
        return self.log_prob_and_grad(theta, chunk_size=chunk_size)[1]

    def rgrad(self, theta: torch.Tensor, *, chunk_size: int | None = None) -> torch.Tensor:
        """Riemannian gradient ``manifold.egrad2rgrad(theta, grad)`` ``(*, D)``."""
        return self.log_prob_and_rgrad(theta, chunk_size=chunk_size)[1]

    def log_prob_and_rgrad(
        self, theta: torch.Tensor, *, chunk_size: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(log_prob (*,), Riemannian gradient (*, D))``, detached, in one pass."""
        val, g = self.log_prob_and_grad(theta, chunk_size=chunk_size)
        return val, self.manifold.egrad2rgrad(theta.detach(), g)

    def sample_prior(self, n: int, *, generator: SeedLike) -> torch.Tensor:
        """``n`` prior samples ``(n, D)`` via ``prior.sample((n,), generator=...)``."""
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        sample = getattr(self.prior, "sample", None)
        if not callable(sample):
            raise TypeError(
                f"prior ({type(self.prior).__name__}) has no sample(shape, generator); "
                "pass initial points explicitly"
            )
        g = torch_generator(generator)
        theta = sample(torch.Size((n,)), generator=g)
        check_tensor(theta, "prior.sample(...)")
        if tuple(theta.shape) != (n, self.manifold.ambient_dim):
            raise ValueError(
                f"prior.sample((n,)) must return shape ({n}, {self.manifold.ambient_dim}), "
                f"got {tuple(theta.shape)}"
            )
        return theta.detach()
