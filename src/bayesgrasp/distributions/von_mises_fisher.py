"""The von Mises-Fisher distribution on S^{d-1}.

Density on unit vectors x in R^d with mean direction mu and concentration
kappa > 0:

    p(x; mu, kappa) = C_d(kappa) exp(kappa mu^T x),
    C_d(kappa) = kappa^{d/2 - 1} / ((2 pi)^{d/2} I_{d/2 - 1}(kappa)).

The Bessel function is evaluated as log I_v(k) = log ive(v, k) + k
(``scipy.special.ive`` is exponentially scaled, so it neither overflows for
large kappa nor loses the mass for small kappa); its kappa-derivative
I_{v+1}/I_v + v/k is supplied to autograd. Sampling uses Wood's (1994)
rejection algorithm for t = mu^T x, a uniform tangent direction and a
Householder reflection, computed in float64.

The toy problem of the seed (Ch. 9 App. B) draws x ~ vMF(theta, 20); with a
uniform prior on theta its exact posterior is vMF(x, 20).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.special
import torch
from torch.distributions import Distribution, constraints

from bayesgrasp._checks import broadcast_shapes
from bayesgrasp.distributions.power_spherical import _check_loc, _check_scale
from bayesgrasp.distributions.uniform import (
    _as_sample_shape,
    _check_point,
    _householder_from_e1,
    _normalise,
    _resolve_generator,
    _uniform_direction,
    unit_sphere,
)
from bayesgrasp.rng import SeedLike

__all__ = ["VonMisesFisher", "log_bessel_iv"]


def _ive_unique(v: float, k: np.ndarray) -> np.ndarray:
    """scipy.special.ive(v, k), evaluated once per distinct k.

    Batches usually share one concentration (e.g. 1e6 simulations at kappa
    20); the Bessel series costs ~1 us per element, the unique pass far less.
    """
    k = np.asarray(k, dtype=np.float64)
    if k.size < 64:
        return np.asarray(scipy.special.ive(v, k))
    uniq, inverse = np.unique(k, return_inverse=True)
    return scipy.special.ive(v, uniq)[inverse].reshape(k.shape)


class _LogBesselIv(torch.autograd.Function):
    """log I_v(k) for fixed order v, differentiable in k > 0."""

    @staticmethod
    def forward(ctx, k: torch.Tensor, v: float) -> torch.Tensor:  # type: ignore[override]
        kn = k.detach().cpu().double().numpy()
        out = np.asarray(np.log(_ive_unique(v, kn)) + kn, dtype=np.float64)
        ctx.v = v
        ctx.save_for_backward(k)
        return torch.from_numpy(out).to(dtype=k.dtype, device=k.device)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        (k,) = ctx.saved_tensors
        kn = k.detach().cpu().double().numpy()
        v = ctx.v
        ratio = _ive_unique(v + 1.0, kn) / _ive_unique(v, kn)
        dlog = torch.from_numpy(np.asarray(ratio + v / kn, dtype=np.float64)).to(dtype=k.dtype, device=k.device)
        return grad * dlog, None


def log_bessel_iv(v: float, k: torch.Tensor) -> torch.Tensor:
    """log I_v(k) elementwise for k > 0 (*,) -> (*,), differentiable in k."""
    return _LogBesselIv.apply(k, float(v))


def _wood_cosines(
    kappa: torch.Tensor, d: int, generator: torch.Generator
) -> torch.Tensor:
    """Draw t = mu^T x for vMF(kappa) on S^{d-1} by Wood's rejection sampler.

    kappa: flat float64 tensor (n,); returns (n,) float64 in [-1, 1].
    """
    m1 = float(d - 1)
    # b written as m1 / (2k + sqrt(4k^2 + m1^2)) avoids cancellation at large k.
    b = m1 / (2.0 * kappa + torch.sqrt(4.0 * kappa**2 + m1**2))
    x0 = (1.0 - b) / (1.0 + b)
    c = kappa * x0 + m1 * torch.log1p(-x0 * x0)
    out = torch.empty_like(kappa)
    pending = torch.arange(kappa.numel(), device=kappa.device)
    half = torch.full((1,), 0.5 * m1, dtype=kappa.dtype, device=kappa.device)
    # Acceptance is >= ~0.66 for every d and kappa, so a few rounds suffice.
    for _ in range(1000):
        if pending.numel() == 0:
            break
        n = pending.numel()
        ga = torch._standard_gamma(half.expand(n).contiguous(), generator=generator)
        gb = torch._standard_gamma(half.expand(n).contiguous(), generator=generator)
        z = ga / (ga + gb)
        u = torch.rand(n, generator=generator, dtype=kappa.dtype, device=kappa.device)
        bp, x0p, cp, kp = b[pending], x0[pending], c[pending], kappa[pending]
        w = (1.0 - (1.0 + bp) * z) / (1.0 - (1.0 - bp) * z)
        accept = kp * w + m1 * torch.log1p(-x0p * w) - cp >= torch.log(u)
        out[pending[accept]] = w[accept]
        pending = pending[~accept]
    else:  # pragma: no cover - probability below 1e-100
        raise RuntimeError("Wood's sampler did not converge")
    return out.clamp(-1.0, 1.0)


class VonMisesFisher(Distribution):
    """Von Mises-Fisher distribution vMF(mu, kappa) on S^{d-1}, batched.

    Args:
        loc: mean direction mu, (*, d) unit vectors, d >= 2.
        concentration: kappa > 0, (*,) or a Python float; broadcast with
            ``loc.shape[:-1]`` to give batch_shape.
        validate_args: check values passed to ``log_prob``.

    ``sample`` is exact (rejection) but not reparameterised.
    """

    arg_constraints = {"loc": unit_sphere, "concentration": constraints.positive}
    support = unit_sphere
    has_rsample = False

    def __init__(
        self,
        loc: torch.Tensor,
        concentration: torch.Tensor | float,
        validate_args: bool = True,
    ) -> None:
        loc = _check_loc(loc)
        kappa = _check_scale(concentration, loc, "concentration")
        try:
            batch_shape = broadcast_shapes(loc.shape[:-1], kappa.shape)
        except RuntimeError as exc:
            raise ValueError(
                f"concentration {tuple(kappa.shape)} does not broadcast with loc batch "
                f"shape {tuple(loc.shape[:-1])}"
            ) from exc
        d = loc.shape[-1]
        self.loc = _normalise(loc).expand(*batch_shape, d)
        self.concentration = kappa.to(loc.dtype).expand(batch_shape)
        self._validate_values = bool(validate_args)
        super().__init__(batch_shape, torch.Size([d]), validate_args=False)

    def expand(self, batch_shape: torch.Size | tuple[int, ...], _instance=None) -> "VonMisesFisher":
        """The same distribution broadcast to ``batch_shape`` (parameters shared)."""
        batch_shape = torch.Size(batch_shape)
        return VonMisesFisher(
            self.loc.expand(*batch_shape, self.dim),
            self.concentration.expand(batch_shape),
            validate_args=self._validate_values,
        )

    @property
    def dim(self) -> int:
        """Ambient dimension d."""
        return self.event_shape[0]

    def log_normalizer(self) -> torch.Tensor:
        """log C_d(kappa) (so log p = log C + kappa mu^T x): batch_shape."""
        d = self.dim
        k = self.concentration
        v = 0.5 * d - 1.0
        return v * torch.log(k) - 0.5 * d * math.log(2.0 * math.pi) - log_bessel_iv(v, k)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*sample, *batch, d) unit vectors -> (*sample, *batch)."""
        if self._validate_values:
            _check_point(value, self.dim)
        return self.concentration * (value * self.loc).sum(-1) + self.log_normalizer()

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Exact draws (*sample_shape, *batch_shape, d) on the sphere."""
        g = _resolve_generator(generator, self.loc.device)
        shape = _as_sample_shape(sample_shape) + self.batch_shape
        with torch.no_grad():
            kappa = self.concentration.double().expand(shape).reshape(-1)
            t = _wood_cosines(kappa, self.dim, g).reshape(shape)
            v = _uniform_direction(shape, self.dim - 1, g, torch.float64, self.loc.device)
            sin = torch.sqrt((1.0 - t * t).clamp_min(0.0))
            y = torch.cat([t.unsqueeze(-1), sin.unsqueeze(-1) * v], dim=-1)
            x = _householder_from_e1(y, self.loc.double().expand(*shape, self.dim))
            return _normalise(x).to(self.loc.dtype)

    @property
    def mean_cosine(self) -> torch.Tensor:
        """E[mu^T x] = A_d(kappa) = I_{d/2}(kappa) / I_{d/2-1}(kappa): batch_shape."""
        v = 0.5 * self.dim - 1.0
        k = self.concentration
        return torch.exp(log_bessel_iv(v + 1.0, k) - log_bessel_iv(v, k))

    @property
    def mean(self) -> torch.Tensor:
        """E[x] = A_d(kappa) mu: (*batch, d)."""
        return self.mean_cosine.unsqueeze(-1) * self.loc

    def entropy(self) -> torch.Tensor:
        """-log C_d(kappa) - kappa A_d(kappa): batch_shape."""
        return -self.log_normalizer() - self.concentration * self.mean_cosine

    def __repr__(self) -> str:
        return f"VonMisesFisher(batch_shape={tuple(self.batch_shape)}, d={self.dim})"
