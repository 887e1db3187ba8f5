"""Uniform distributions on the sphere S^n and on an axis-aligned box.

Also holds the small sphere helpers the other distributions share (generator
resolution, unit-norm checks, uniform directions, the Householder map that
sends the first basis vector to a mean direction), so that this package does
not depend on :mod:`bayesgrasp.geometry`.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import Distribution, constraints

from bayesgrasp._checks import check_finite, check_last_dim, check_tensor
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["UniformSphere", "UniformBox", "log_sphere_area"]


# --------------------------------------------------------------------------- helpers


def _resolve_generator(generator: SeedLike | None, device: torch.device) -> torch.Generator:
    """A torch.Generator from a Generator or int seed; None is refused (TypeError)."""
    if generator is None:
        raise TypeError(
            "generator is required: pass a torch.Generator or an int seed (seed 0 is a "
            "seed); bayesgrasp distributions never draw from the global RNG"
        )
    return torch_generator(generator, device=device)


def _unit_tolerance(dtype: torch.dtype) -> float:
    # Loose enough for points produced by float32 retractions and network
    # round trips, tight enough to catch an unnormalised quaternion.
    return 1e-3 if dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-6


def _check_unit(x: torch.Tensor, name: str) -> None:
    """Raise ValueError unless every vector on the last axis has unit norm."""
    norm = torch.linalg.vector_norm(x.detach(), dim=-1)
    err = (norm - 1.0).abs()
    tol = _unit_tolerance(x.dtype)
    if err.numel() and bool((err > tol).any()):
        raise ValueError(
            f"{name} must lie on the unit sphere (|{name}| = 1 on the last axis, "
            f"tolerance {tol:g}); largest deviation {float(err.max()):.3g}"
        )


def _check_point(value: object, d: int, name: str = "value") -> torch.Tensor:
    """Validate a tensor of points on S^{d-1} in R^d: float, (..., d), finite, unit."""
    x = check_tensor(value, name)
    check_last_dim(x, d, name)
    check_finite(x, name)
    _check_unit(x, name)
    return x


def _as_sample_shape(sample_shape: torch.Size | tuple[int, ...] | list[int]) -> torch.Size:
    if isinstance(sample_shape, int):
        return torch.Size([sample_shape])
    return torch.Size(sample_shape)


def _uniform_direction(
    shape: torch.Size | tuple[int, ...],
    dim: int,
    generator: torch.Generator,
    dtype: torch.dtype,
    device: torch.device,
) -> torch.Tensor:
    """Uniform points on S^{dim-1}: (*shape, dim). A normalised Gaussian is uniform."""
    z = torch.randn(*shape, dim, generator=generator, dtype=dtype, device=device)
    n = torch.linalg.vector_norm(z, dim=-1, keepdim=True)
    # A Gaussian vector of exactly zero norm has probability zero; the clamp
    # only keeps the division finite.
    return z / n.clamp_min(torch.finfo(dtype).tiny)


def _householder_from_e1(y: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
    """Apply the reflection H with H e1 = loc to points y: (*, d) -> (*, d).

    H = I - 2 u u^T / |u|^2 with u = e1 - loc. When loc = e1 (u = 0) H is the
    identity; the torch.where keeps that case and its gradient finite.
    """
    e1 = torch.zeros_like(loc)
    e1[..., 0] = 1.0
    u = e1 - loc
    uu = (u * u).sum(-1, keepdim=True)
    small = uu <= torch.finfo(loc.dtype).eps
    safe_uu = torch.where(small, torch.ones_like(uu), uu)
    reflected = y - 2.0 * u * (u * y).sum(-1, keepdim=True) / safe_uu
    return torch.where(small, y, reflected)


def _normalise(x: torch.Tensor) -> torch.Tensor:
    """Project onto the unit sphere (samples drift by rounding otherwise)."""
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(
        torch.finfo(x.dtype).tiny
    )


def log_sphere_area(n: int) -> float:
    """log of the surface area of S^n in R^{n+1}: log(2 pi^{(n+1)/2} / Gamma((n+1)/2))."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an int >= 1 (S^n in R^(n+1)), got {n!r}")
    return math.log(2.0) + 0.5 * (n + 1) * math.log(math.pi) - math.lgamma(0.5 * (n + 1))


class _UnitSphere(constraints.Constraint):
    """Constraint: unit vectors on the last axis (event_dim 1)."""

    is_discrete = False
    event_dim = 1

    def check(self, value: torch.Tensor) -> torch.Tensor:
        tol = _unit_tolerance(value.dtype)
        return (torch.linalg.vector_norm(value, dim=-1) - 1.0).abs() <= tol

    def __repr__(self) -> str:
        return "UnitSphere()"


unit_sphere = _UnitSphere()


class _Box(constraints.Constraint):
    """Constraint: low <= x <= high elementwise (event_dim 1)."""

    is_discrete = False
    event_dim = 1

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        self.low = low
        self.high = high
        super().__init__()

    def check(self, value: torch.Tensor) -> torch.Tensor:
        return ((value >= self.low) & (value <= self.high)).all(-1)


# --------------------------------------------------------------------------- UniformSphere


class UniformSphere(Distribution):
    """The uniform distribution on S^n, embedded in R^{n+1}.

    ``log_prob(x) = -log area(S^n)`` for every unit vector x.  ``Sphere(1)``
    points are (cos a, sin a); ``Sphere(3)`` points are unit quaternions
    x, y, z, w (the uniform density is the same for q and -q).

    Args:
        n: intrinsic dimension (S^n); event_shape is (n + 1,), batch_shape ().
        dtype, device: of the samples.
    """

    arg_constraints: dict = {}
    support = unit_sphere
    has_rsample = False

    def __init__(
        self,
        n: int,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        self._log_area = log_sphere_area(n)  # validates n
        if not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating-point dtype, got {dtype}")
        self.n = n
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        super().__init__(torch.Size(), torch.Size([n + 1]), validate_args=False)

    @property
    def log_area(self) -> float:
        """log area(S^n)."""
        return self._log_area

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*, n+1) unit vectors -> (*,) constant -log area(S^n)."""
        x = _check_point(value, self.n + 1)
        return torch.full(x.shape[:-1], -self._log_area, dtype=x.dtype, device=x.device)

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Uniform unit vectors: (*sample_shape, n+1)."""
        g = _resolve_generator(generator, self.device)
        shape = _as_sample_shape(sample_shape)
        return _uniform_direction(shape, self.n + 1, g, self.dtype, self.device)

    def entropy(self) -> torch.Tensor:
        """log area(S^n), a 0-dim tensor."""
        return torch.tensor(self._log_area, dtype=self.dtype, device=self.device)

    @property
    def mean(self) -> torch.Tensor:
        return torch.zeros(self.n + 1, dtype=self.dtype, device=self.device)

    def __repr__(self) -> str:
        return f"UniformSphere(n={self.n})"


# --------------------------------------------------------------------------- UniformBox


class UniformBox(Distribution):
    """Uniform distribution on the box [low_1, high_1] x ... x [low_n, high_n].

    ``log_prob`` is ``-log volume`` inside the closed box and ``-inf`` outside.
    ``to_unit``/``from_unit`` are the affine bijection B with [-1, 1]^n that
    the seed's Ch. 8 uses to keep positions on the same numerical scale as
    quaternions: ``x = low + (u + 1) / 2 * (high - low)``.

    Args:
        low, high: (*, n) with low < high elementwise, finite; batch_shape is
            their broadcast leading shape, event_shape (n,).
    """

    arg_constraints = {"low": constraints.real, "high": constraints.real}
    has_rsample = True

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        low = check_tensor(low, "low")
        high = check_tensor(high, "high")
        if low.dim() == 0 or high.dim() == 0:
            raise ValueError(
                f"low and high must have shape (..., n), got {tuple(low.shape)} and "
                f"{tuple(high.shape)}"
            )
        check_last_dim(high, low.shape[-1], "high")
        check_finite(low, "low")
        check_finite(high, "high")
        try:
            low, high = torch.broadcast_tensors(low, high)
        except RuntimeError as exc:
            raise ValueError(
                f"low {tuple(low.shape)} and high {tuple(high.shape)} do not broadcast"
            ) from exc
        if not bool((high > low).all()):
            raise ValueError("high must be > low in every coordinate")
        self.low = low
        self.high = high
        super().__init__(low.shape[:-1], low.shape[-1:], validate_args=False)

    @constraints.dependent_property(is_discrete=False, event_dim=1)
    def support(self) -> constraints.Constraint:
        return _Box(self.low, self.high)

    def expand(self, batch_shape: torch.Size | tuple[int, ...], _instance=None) -> "UniformBox":
        """The same box broadcast to ``batch_shape``."""
        n = self.event_shape[0]
        batch_shape = torch.Size(batch_shape)
        return UniformBox(self.low.expand(*batch_shape, n), self.high.expand(*batch_shape, n))

    @property
    def width(self) -> torch.Tensor:
        """high - low: (*, n)."""
        return self.high - self.low

    @property
    def log_volume(self) -> torch.Tensor:
        """log prod(high - low): batch_shape."""
        return torch.log(self.width).sum(-1)

    def _check_value(self, value: object, name: str) -> torch.Tensor:
        x = check_tensor(value, name)
        check_last_dim(x, self.event_shape[0], name)
        if bool(torch.isnan(x).any()):
            raise ValueError(f"{name} holds NaN")
        return x

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*, n) -> (*,): -log volume inside (boundary included), -inf outside."""
        x = self._check_value(value, "value")
        inside = ((x >= self.low) & (x <= self.high)).all(-1)
        lp = (-self.log_volume).to(torch.result_type(x, self.low)).expand(inside.shape)
        # The 0 * x keeps value in the graph so autograd returns a (zero)
        # gradient instead of None for a flat density.
        lp = lp + 0.0 * x.sum(-1)
        return torch.where(inside, lp, torch.full_like(lp, -math.inf))

    def to_unit(self, x: torch.Tensor) -> torch.Tensor:
        """Map the box onto [-1, 1]^n: (*, n) -> (*, n)."""
        x = self._check_value(x, "x")
        return 2.0 * (x - self.low) / self.width - 1.0

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        """Map [-1, 1]^n onto the box: (*, n) -> (*, n)."""
        u = self._check_value(u, "u")
        return self.low + 0.5 * (u + 1.0) * self.width

    def rsample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Reparameterised uniform draws: (*sample_shape, *batch_shape, n)."""
        g = _resolve_generator(generator, self.low.device)
        shape = self._extended_shape(_as_sample_shape(sample_shape))
        u = torch.rand(shape, generator=g, dtype=self.low.dtype, device=self.low.device)
        return self.low + u * self.width

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Uniform draws: (*sample_shape, *batch_shape, n)."""
        with torch.no_grad():
            return self.rsample(sample_shape, generator)

    @property
    def mean(self) -> torch.Tensor:
        return 0.5 * (self.low + self.high)

    @property
    def variance(self) -> torch.Tensor:
        return self.width**2 / 12.0

    def entropy(self) -> torch.Tensor:
        return self.log_volume

    def __repr__(self) -> str:
        return f"UniformBox(low={self.low.tolist()}, high={self.high.tolist()})"
