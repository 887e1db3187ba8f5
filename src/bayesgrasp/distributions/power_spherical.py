"""The power spherical distribution on S^{d-1} (De Cao and Aziz, 2020).

Density on unit vectors x in R^d, with mean direction mu and concentration
kappa > 0:

    p(x; mu, kappa) = (1 + mu^T x)^kappa / N(kappa, d),
    N(kappa, d) = 2^{alpha + beta} pi^beta Gamma(alpha) / Gamma(alpha + beta),
    alpha = (d - 1) / 2 + kappa,   beta = (d - 1) / 2.

Unlike von Mises-Fisher it has a closed-form normaliser and an exact
reparameterised sampler: t = mu^T x follows 2 Z - 1 with Z ~ Beta(alpha, beta),
the tangent direction is uniform on S^{d-2}, and a Householder reflection
carries the first basis vector e1 onto mu.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import Distribution, constraints

from bayesgrasp._checks import broadcast_shapes, check_finite, check_tensor
from bayesgrasp.distributions.uniform import (
    _as_sample_shape,
    _check_point,
    _check_unit,
    _householder_from_e1,
    _normalise,
    _resolve_generator,
    _uniform_direction,
    unit_sphere,
)
from bayesgrasp.rng import SeedLike

__all__ = ["PowerSpherical", "power_spherical_log_normalizer"]


def power_spherical_log_normalizer(scale: torch.Tensor, d: int) -> torch.Tensor:
    """log N(kappa, d) for kappa = ``scale`` (*,), differentiable in kappa."""
    beta = 0.5 * (d - 1)
    alpha = beta + scale
    return (
        (alpha + beta) * math.log(2.0)
        + beta * math.log(math.pi)
        + torch.lgamma(alpha)
        - torch.lgamma(alpha + beta)
    )


def _check_scale(scale: object, like: torch.Tensor, name: str = "scale") -> torch.Tensor:
    if isinstance(scale, (int, float)) and not isinstance(scale, bool):
        scale = torch.tensor(float(scale), dtype=like.dtype, device=like.device)
    scale = check_tensor(scale, name)
    if not bool(torch.isfinite(scale).all()) or not bool((scale > 0).all()):
        raise ValueError(f"{name} (concentration kappa) must be finite and > 0, got {scale}")
    return scale


def _check_loc(loc: object, name: str = "loc") -> torch.Tensor:
    loc = check_tensor(loc, name)
    if loc.dim() == 0 or loc.shape[-1] < 2:
        raise ValueError(f"{name} must have shape (..., d) with d >= 2, got {tuple(loc.shape)}")
    check_finite(loc, name)
    _check_unit(loc, name)
    return loc


class PowerSpherical(Distribution):
    """Power spherical distribution PS(mu, kappa) on S^{d-1}, batched.

    Args:
        loc: mean direction mu, (*, d) unit vectors, d >= 2. It is
            renormalised after the unit-norm check so float32 rounding does
            not bias the density.
        scale: concentration kappa > 0, (*,) or a Python float; broadcast
            with ``loc.shape[:-1]`` to give batch_shape.
        validate_args: check values passed to ``log_prob`` (shape, finite,
            unit norm). Parameters are always checked.

    ``log_prob(-mu) = -inf`` exactly (the density vanishes at the antipode,
    since (1 + mu^T x)^kappa = 0); it is returned without NaN.
    """

    arg_constraints = {"loc": unit_sphere, "scale": constraints.positive}
    support = unit_sphere
    has_rsample = True

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor | float,
        validate_args: bool = True,
    ) -> None:
        loc = _check_loc(loc)
        scale = _check_scale(scale, loc)
        try:
            batch_shape = broadcast_shapes(loc.shape[:-1], scale.shape)
        except RuntimeError as exc:
            raise ValueError(
                f"scale {tuple(scale.shape)} does not broadcast with loc batch shape "
                f"{tuple(loc.shape[:-1])}"
            ) from exc
        d = loc.shape[-1]
        self.loc = _normalise(loc).expand(*batch_shape, d)
        self.scale = scale.to(loc.dtype).expand(batch_shape)
        self._validate_values = bool(validate_args)
        super().__init__(batch_shape, torch.Size([d]), validate_args=False)

    def expand(self, batch_shape: torch.Size | tuple[int, ...], _instance=None) -> "PowerSpherical":
        """The same distribution broadcast to ``batch_shape`` (parameters shared)."""
        batch_shape = torch.Size(batch_shape)
        return PowerSpherical(
            self.loc.expand(*batch_shape, self.dim),
            self.scale.expand(batch_shape),
            validate_args=self._validate_values,
        )

    @property
    def dim(self) -> int:
        """Ambient dimension d (points live on S^{d-1})."""
        return self.event_shape[0]

    @property
    def _alpha_beta(self) -> tuple[torch.Tensor, float]:
        beta = 0.5 * (self.dim - 1)
        return self.scale + beta, beta

    def log_normalizer(self) -> torch.Tensor:
        """log N(kappa, d): batch_shape."""
        return power_spherical_log_normalizer(self.scale, self.dim)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*sample, *batch, d) unit vectors -> (*sample, *batch)."""
        if self._validate_values:
            _check_point(value, self.dim)
        dot = (value * self.loc).sum(-1)
        # Rounding can push mu^T x a hair below -1; the one-sided clamp keeps
        # log1p at -inf instead of NaN and leaves gradients elsewhere intact.
        return self.scale * torch.log1p(dot.clamp_min(-1.0)) - self.log_normalizer()

    def rsample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Reparameterised draws (*sample_shape, *batch_shape, d) on the sphere.

        Gradients reach ``loc`` (through the reflection) and ``scale``
        (through the implicit reparameterisation of the Gamma draws).
        """
        g = _resolve_generator(generator, self.loc.device)
        shape = _as_sample_shape(sample_shape) + self.batch_shape
        alpha, beta = self._alpha_beta
        dtype, device = self.loc.dtype, self.loc.device
        # Beta(alpha, beta) as Ga(alpha) / (Ga(alpha) + Ga(beta)); keeping the
        # two Gamma draws gives 1 - t^2 = 4 ga gb / (ga + gb)^2 without the
        # cancellation of 1 - t^2 near t = 1 (large kappa).
        ga = torch._standard_gamma(alpha.expand(shape).contiguous(), generator=g)
        gb = torch._standard_gamma(
            torch.full(shape, beta, dtype=dtype, device=device), generator=g
        )
        tiny = torch.finfo(dtype).tiny
        total = (ga + gb).clamp_min(tiny)
        t = (ga - gb) / total
        sin = 2.0 * torch.sqrt((ga * gb).clamp_min(tiny)) / total
        v = _uniform_direction(shape, self.dim - 1, g, dtype, device)
        y = torch.cat([t.unsqueeze(-1), sin.unsqueeze(-1) * v], dim=-1)
        x = _householder_from_e1(y, self.loc.expand(*shape, self.dim))
        return _normalise(x)

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Draws (*sample_shape, *batch_shape, d) without gradient tracking."""
        with torch.no_grad():
            return self.rsample(sample_shape, generator)

    @property
    def mean_cosine(self) -> torch.Tensor:
        """E[mu^T x] = (alpha - beta) / (alpha + beta): batch_shape."""
        alpha, beta = self._alpha_beta
        return (alpha - beta) / (alpha + beta)

    @property
    def mean(self) -> torch.Tensor:
        """E[x] = E[mu^T x] mu (ambient mean, inside the ball): (*batch, d)."""
        return self.mean_cosine.unsqueeze(-1) * self.loc

    def entropy(self) -> torch.Tensor:
        """log N - kappa (log 2 + psi(alpha) - psi(alpha + beta)): batch_shape."""
        alpha, beta = self._alpha_beta
        e_log = math.log(2.0) + torch.digamma(alpha) - torch.digamma(alpha + beta)
        return self.log_normalizer() - self.scale * e_log

    def __repr__(self) -> str:
        return f"PowerSpherical(batch_shape={tuple(self.batch_shape)}, d={self.dim})"
