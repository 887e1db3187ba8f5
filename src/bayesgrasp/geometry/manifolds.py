"""Riemannian manifolds for grasp poses: R^n, S^n, RP^3 (antipodal S^3) and products.

Points live in an ambient space R^D (the last axis of a tensor); every method
is batched over any leading dimensions, differentiable, and works in float32
and float64. Near zero-norm tangent vectors the closed forms switch to Taylor
expansions (per-dtype thresholds, ``torch.where``) so that values *and*
gradients stay finite, including the gradient of ``expmap`` at ``u = 0``.

Shapes: ``x, y`` are points ``(*, D)``; ``u, v, g`` are tangent or ambient
vectors ``(*, D)``; scalar results (``dist``, ``inner``, ``norm``) are ``(*,)``.
Leading dimensions broadcast.

Example:
    >>> import torch
    >>> from bayesgrasp.geometry.manifolds import R3S3
    >>> M = R3S3()
    >>> x = M.random(5, generator=torch.Generator().manual_seed(0))
    >>> u = M.proju(x, 0.1 * torch.ones(5, 7))
    >>> y = M.expmap(x, u)
    >>> bool(torch.allclose(M.dist(x, y), M.norm(x, u), atol=1e-5))
    True
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch

from bayesgrasp._checks import broadcast_shapes, check_finite, check_last_dim, check_tensor, values_trusted
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "Manifold",
    "Euclidean",
    "Sphere",
    "Product",
    "R3S3",
    "R3S1",
    "point_tolerance",
]


def point_tolerance(dtype: torch.dtype) -> float:
    """Tolerance used by ``check_point``/``check_vector`` for ``dtype``.

    Loose enough for points computed in the dtype (or converted from float32),
    tight enough to catch points that are plainly off the manifold.
    """
    if dtype == torch.float64:
        return 1e-6
    if dtype == torch.float32:
        return 1e-4
    return 1e-2  # float16 / bfloat16


def _small_threshold(dtype: torch.dtype) -> float:
    # Below this norm the Taylor series (error O(n^4)) is more accurate than the
    # closed form, whose autograd derivative cancels catastrophically.
    return 1e-6 if dtype == torch.float64 else 1e-3


def _sq_norm(u: torch.Tensor) -> torch.Tensor:
    return (u * u).sum(dim=-1, keepdim=True)


def _safe_norm_from_sq(sq: torch.Tensor, small: torch.Tensor) -> torch.Tensor:
    # sqrt has an infinite derivative at 0; feed it 1 where the Taylor branch is used.
    return torch.sqrt(torch.where(small, torch.ones_like(sq), sq))


class Manifold(ABC):
    """A Riemannian manifold embedded in R^D (``D = ambient_dim``).

    Attributes:
        dim: intrinsic dimension.
        ambient_dim: size ``D`` of the last axis of a point.
        name: short human-readable name, e.g. ``"S3"`` or ``"R3xS3"``.
    """

    dim: int
    ambient_dim: int
    name: str

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name})"

    # -- validation -----------------------------------------------------------------
    def check_point(self, x: torch.Tensor, name: str = "x") -> torch.Tensor:
        """Raise ValueError/TypeError unless ``x`` ``(*, D)`` is a finite point on the manifold."""
        check_tensor(x, name)
        check_last_dim(x, self.ambient_dim, name)
        if values_trusted():  # the planner's own iterates (bayesgrasp._checks.trusted_values)
            return x
        check_finite(x, name)
        self._check_on_manifold(x, name)
        return x

    def check_vector(self, x: torch.Tensor, u: torch.Tensor, name: str = "u") -> torch.Tensor:
        """Raise unless ``u`` ``(*, D)`` is a finite tangent vector at the point ``x``."""
        self.check_point(x, "x")
        check_tensor(u, name)
        check_last_dim(u, self.ambient_dim, name)
        check_finite(u, name)
        try:
            broadcast_shapes(x.shape, u.shape)
        except RuntimeError as exc:
            raise ValueError(
                f"{name} with shape {tuple(u.shape)} does not broadcast against x "
                f"with shape {tuple(x.shape)}"
            ) from exc
        self._check_tangent(x, u, name)
        return u

    def _check_on_manifold(self, x: torch.Tensor, name: str) -> None:
        """Subclasses raise ValueError if ``x`` is off the manifold."""

    def _check_tangent(self, x: torch.Tensor, u: torch.Tensor, name: str) -> None:
        """Subclasses raise ValueError if ``u`` is not tangent at ``x``."""

    # -- geometry ---------------------------------------------------------------------
    @abstractmethod
    def projx(self, x: torch.Tensor) -> torch.Tensor:
        """Closest point on the manifold to an ambient ``x`` ``(*, D)``."""

    @abstractmethod
    def proju(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Orthogonal projection of an ambient ``u`` onto the tangent space at ``x``."""

    def egrad2rgrad(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """Riemannian gradient from the Euclidean (ambient) gradient ``g``; ``(*, D)``.

        For an embedded submanifold with the induced metric this is ``proju``.
        """
        return self.proju(x, g)

    @abstractmethod
    def expmap(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Exponential map: the end point of the geodesic from ``x`` with velocity ``u``."""

    @abstractmethod
    def logmap(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Inverse of ``expmap``: tangent vector at ``x`` pointing to ``y`` with length ``dist``."""

    @abstractmethod
    def retr(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """A cheap retraction (agrees with ``expmap`` to second order in ``u``)."""

    @abstractmethod
    def dist(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Geodesic distance ``(*,)``."""

    @abstractmethod
    def transp(self, x: torch.Tensor, y: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Parallel transport of ``v`` in T_x along the minimising geodesic to T_y."""

    def inner(self, x: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Riemannian inner product ``<u, v>_x`` ``(*,)`` (the induced Euclidean one)."""
        return (u * v).sum(dim=-1)

    def norm(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Riemannian norm ``|u|_x`` ``(*,)``; its gradient at ``u = 0`` is 0, not NaN."""
        return torch.linalg.vector_norm(u, dim=-1)

    @abstractmethod
    def random(
        self,
        *shape: int,
        generator: SeedLike,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Random points ``(*shape, D)`` (see the subclass for the distribution)."""

    def randn_tangent(self, x: torch.Tensor, *, generator: SeedLike) -> torch.Tensor:
        """Standard normal vectors in the tangent space at ``x``; ``(*, D)`` like ``x``.

        The ambient standard normal projected to T_x is N(0, I) in the intrinsic
        coordinates of T_x (used e.g. for HMC momenta).
        """
        g = torch_generator(generator, device=x.device)
        z = torch.randn(x.shape, generator=g, dtype=x.dtype, device=x.device)
        return self.proju(x, z)


def _resolve_generator(generator: SeedLike, device: torch.device | str | None) -> torch.Generator:
    dev = torch.device(device) if device is not None else torch.device("cpu")
    return torch_generator(generator, device=dev)


class Euclidean(Manifold):
    """Flat R^n. ``random`` draws standard normal points (R^n has no uniform law)."""

    def __init__(self, n: int) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        self.dim = n
        self.ambient_dim = n
        self.name = f"R{n}"

    def projx(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def proju(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.broadcast_to(u, broadcast_shapes(x.shape, u.shape))

    def expmap(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + u

    def logmap(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return y - x

    def retr(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + u

    def dist(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(y - x, dim=-1)

    def transp(self, x: torch.Tensor, y: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return torch.broadcast_to(v, broadcast_shapes(x.shape, y.shape, v.shape))

    def random(
        self,
        *shape: int,
        generator: SeedLike,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Standard normal points ``(*shape, n)``."""
        g = _resolve_generator(generator, device)
        return torch.randn(*shape, self.ambient_dim, generator=g, dtype=dtype, device=device)


class Sphere(Manifold):
    """The unit sphere S^n in R^{n+1}, optionally with antipodal points identified.

    ``Sphere(1)`` holds a planar angle a as the unit complex number (cos a, sin a);
    ``Sphere(3)`` holds unit quaternions (x, y, z, w). With ``antipodal=True``
    (``Sphere(3, antipodal=True)`` is the rotation group's double cover quotient,
    RP^3) q and -q are one point: ``dist`` and ``logmap`` use the representative
    of ``y`` nearer to ``x`` (so ``dist <= pi/2``; for quaternions the rotation
    angle between q1 and q2 is ``2 * dist``), while ``expmap``/``retr`` act on the
    given representative. ``random`` draws uniformly on the sphere.
    """

    def __init__(self, n: int, antipodal: bool = False) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        if not isinstance(antipodal, bool):
            raise TypeError(f"antipodal must be a bool, got {type(antipodal).__name__}")
        self.n = n
        self.antipodal = antipodal
        self.dim = n
        self.ambient_dim = n + 1
        self.name = f"RP{n}" if antipodal else f"S{n}"

    def __repr__(self) -> str:
        return f"Sphere({self.n}, antipodal={self.antipodal})"

    def _check_on_manifold(self, x: torch.Tensor, name: str) -> None:
        tol = point_tolerance(x.dtype)
        err = (torch.linalg.vector_norm(x.detach(), dim=-1) - 1.0).abs()
        if err.numel() and float(err.max()) > tol:
            raise ValueError(
                f"{name} must lie on the unit sphere S^{self.n} (unit norm within {tol:g} "
                f"for {x.dtype}); the largest deviation of the norm from 1 is {float(err.max()):.3g}"
            )

    def _check_tangent(self, x: torch.Tensor, u: torch.Tensor, name: str) -> None:
        tol = point_tolerance(x.dtype)
        x, u = x.detach(), u.detach()
        err = (x * u).sum(-1).abs() / (1.0 + torch.linalg.vector_norm(u, dim=-1))
        if err.numel() and float(err.max()) > tol:
            raise ValueError(
                f"{name} must be tangent to the sphere at x (orthogonal to x within {tol:g}); "
                f"the largest relative inner product with x is {float(err.max()):.3g}"
            )

    def projx(self, x: torch.Tensor) -> torch.Tensor:
        tiny = torch.finfo(x.dtype).tiny
        return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(tiny)

    def proju(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return u - (x * u).sum(-1, keepdim=True) * x

    def expmap(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        sq = _sq_norm(u)
        small = sq < _small_threshold(u.dtype) ** 2
        n = _safe_norm_from_sq(sq, small)
        cos = torch.where(small, 1.0 - sq / 2.0, torch.cos(n))
        sinc = torch.where(small, 1.0 - sq / 6.0, torch.sin(n) / n)
        return self.projx(cos * x + sinc * u)

    def _nearer(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Representative of y nearer to x, and the sign used (``(*, 1)``)."""
        if not self.antipodal:
            return y, torch.ones_like((x * y).sum(-1, keepdim=True))
        c = (x * y).sum(-1, keepdim=True)
        s = torch.where(c < 0, -torch.ones_like(c), torch.ones_like(c))
        return s * y, s

    def logmap(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``atan2(sin t, cos t) / sin t * (y - <x, y> x)``; length ``dist(x, y)``.

        Undefined at the cut locus y = -x of S^n (no unique geodesic); there it
        returns a vector of (near) zero length rather than NaN.
        """
        y, _ = self._nearer(x, y)
        c = (x * y).sum(-1, keepdim=True)
        w = y - c * x  # component of y orthogonal to x, |w| = sin(theta)
        sq = _sq_norm(w)
        small = sq < _small_threshold(w.dtype) ** 2
        s = _safe_norm_from_sq(sq, small)
        theta = torch.atan2(s, c)
        # theta / sin(theta) = 1 + sin^2/6 + O(sin^4) near theta = 0
        factor = torch.where(small, 1.0 + sq / 6.0, theta / s)
        return factor * w

    def retr(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.projx(x + u)

    def dist(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Great-circle angle ``(*,)`` in [0, pi] ([0, pi/2] with ``antipodal=True``)."""
        y, _ = self._nearer(x, y)
        # 2 atan2(|x - y|, |x + y|) is accurate at both small and large angles.
        return 2.0 * torch.atan2(
            torch.linalg.vector_norm(x - y, dim=-1), torch.linalg.vector_norm(x + y, dim=-1)
        )

    def transp(self, x: torch.Tensor, y: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Parallel transport along the geodesic x -> y (closed form, undefined at y = -x).

        ``P(v) = v - <y, v> / (1 + <x, y>) (x + y)`` for v in T_x. With
        ``antipodal=True`` the transport goes to the nearer representative y' = s y
        and is returned as a vector at y itself (the antipodal map's differential
        is -I, hence the factor s).
        """
        yn, s = self._nearer(x, y)
        c = (x * yn).sum(-1, keepdim=True)
        out = v - (yn * v).sum(-1, keepdim=True) / (1.0 + c) * (x + yn)
        return s * out

    def random(
        self,
        *shape: int,
        generator: SeedLike,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Uniform points on the sphere ``(*shape, n + 1)`` (normalised Gaussians)."""
        g = _resolve_generator(generator, device)
        z = torch.randn(*shape, self.ambient_dim, generator=g, dtype=dtype, device=device)
        return self.projx(z)


class Product(Manifold):
    """Cartesian product of manifolds; a point concatenates the factors' points.

    The last axis is split by ``slices``; every operation acts per factor. The
    metric is the product metric: ``inner``/squared ``norm`` sum over factors and
    ``dist = sqrt(sum_i dist_i^2)``. ``random`` draws each factor's own law.
    """

    def __init__(self, factors: Sequence[Manifold]) -> None:
        factors = list(factors)
        if not factors:
            raise ValueError("factors must hold at least one Manifold")
        for i, f in enumerate(factors):
            if not isinstance(f, Manifold):
                raise TypeError(f"factors[{i}] must be a Manifold, got {type(f).__name__}")
        self.factors: list[Manifold] = factors
        self.slices: list[slice] = []
        start = 0
        for f in factors:
            self.slices.append(slice(start, start + f.ambient_dim))
            start += f.ambient_dim
        self.ambient_dim = start
        self.dim = sum(f.dim for f in factors)
        self.name = "x".join(f.name for f in factors)

    def __repr__(self) -> str:
        return f"Product([{', '.join(repr(f) for f in self.factors)}])"

    def split(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Split ``x`` ``(*, D)`` into the factors' parts ``[(*, D_1), (*, D_2), ...]``."""
        check_last_dim(x, self.ambient_dim, "x")
        return [x[..., s] for s in self.slices]

    def join(self, parts: Sequence[torch.Tensor]) -> torch.Tensor:
        """Concatenate factor parts ``[(*, D_i)]`` (broadcast) into ``(*, D)``."""
        parts = list(parts)
        if len(parts) != len(self.factors):
            raise ValueError(f"parts must hold {len(self.factors)} tensors, got {len(parts)}")
        for i, (p, f) in enumerate(zip(parts, self.factors)):
            check_last_dim(p, f.ambient_dim, f"parts[{i}]")
        shape = broadcast_shapes(*(p.shape[:-1] for p in parts))
        return torch.cat([p.expand(*shape, p.shape[-1]) for p in parts], dim=-1)

    def _map(self, fn: str, *tensors: torch.Tensor) -> torch.Tensor:
        split = [[t[..., s] for s in self.slices] for t in tensors]
        parts = [getattr(f, fn)(*(sp[i] for sp in split)) for i, f in enumerate(self.factors)]
        lead = parts[0].shape[:-1]
        if all(p.shape[:-1] == lead for p in parts[1:]):  # the factors' own outputs: no checks, no broadcast
            return torch.cat(parts, dim=-1)
        return self.join(parts)

    def _stack(self, fn: str, *tensors: torch.Tensor) -> torch.Tensor:
        split = [[t[..., s] for s in self.slices] for t in tensors]
        vals = [getattr(f, fn)(*(sp[i] for sp in split)) for i, f in enumerate(self.factors)]
        shape = broadcast_shapes(*(v.shape for v in vals))
        return torch.stack([v.expand(shape) for v in vals], dim=-1)

    def _check_on_manifold(self, x: torch.Tensor, name: str) -> None:
        # shape and finiteness are checked once by check_point; only the factors'
        # own constraints remain (this runs on every posterior evaluation)
        for i, (f, s) in enumerate(zip(self.factors, self.slices)):
            f._check_on_manifold(x[..., s], f"{name}[..., {s.start}:{s.stop}] (factor {i}, {f.name})")

    def _check_tangent(self, x: torch.Tensor, u: torch.Tensor, name: str) -> None:
        for i, (f, s) in enumerate(zip(self.factors, self.slices)):
            f._check_tangent(x[..., s], u[..., s], f"{name}[..., {s.start}:{s.stop}] (factor {i})")

    def projx(self, x: torch.Tensor) -> torch.Tensor:
        return self._map("projx", x)

    def proju(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._map("proju", x, u)

    def egrad2rgrad(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return self._map("egrad2rgrad", x, g)

    def expmap(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._map("expmap", x, u)

    def logmap(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return self._map("logmap", x, y)

    def retr(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._map("retr", x, u)

    def transp(self, x: torch.Tensor, y: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return self._map("transp", x, y, v)

    def dist(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(self._stack("dist", x, y), dim=-1)

    def inner(self, x: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return self._stack("inner", x, u, v).sum(-1)

    def norm(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(self._stack("norm", x, u), dim=-1)

    def random(
        self,
        *shape: int,
        generator: SeedLike,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Each factor's ``random`` in order, drawn from one generator; ``(*shape, D)``."""
        g = _resolve_generator(generator, device)
        return torch.cat(
            [f.random(*shape, generator=g, dtype=dtype, device=device) for f in self.factors],
            dim=-1,
        )


def R3S3(antipodal: bool = False) -> Product:
    """Position x quaternion (x, y, z, w): ``Product([Euclidean(3), Sphere(3)])``, D = 7.

    ``antipodal=True`` identifies q with -q (the same rotation).
    """
    return Product([Euclidean(3), Sphere(3, antipodal=antipodal)])


def R3S1() -> Product:
    """Position x planar angle as (cos a, sin a): ``Product([Euclidean(3), Sphere(1)])``, D = 5."""
    return Product([Euclidean(3), Sphere(1)])
