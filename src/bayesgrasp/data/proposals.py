"""Grasp proposals for data generation: samplers over h with computable densities.

A proposal draws grasps ``h`` and evaluates its own log density ``log q(h)``
at them.  Every row of a generated dataset stores ``log_q`` beside ``h``, so
an estimator can train on proposal data as if it had been drawn from the
prior ``p(h)``.

Correctness of training on proposal data
-----------------------------------------
Data are ``h ~ q(h)``, ``S ~ p(S | h, obs)`` (the simulator does not care who
proposed ``h``).  For any function ``f``,
``E_q[w(h) f(h, S)] = E_p[f(h, S)]`` with ``w = p(h) / q(h)``, provided
``q(h) > 0`` wherever ``p(h) > 0``.  Every loss an NRE minimises is such an
expectation over the joint ``p(h) p(S | h, obs) p(obs)`` (its negatives are
built from the same rows), so the importance-weighted loss on proposal data
has the same expectation, hence the same minimiser, as the loss on prior
data: the ratio still targets ``r(S | h, obs)`` under the stated prior.  The
proposals here keep ``q > 0`` on the whole support of the priors they are
meant for (Gaussian position kernels, power-spherical orientations with
``kappa < inf``, or uniform factors over the prior's own box), so the
condition holds; a mixture with a prior component keeps it by construction.
Weights only shift effort: variance grows where ``q << p``.

Representation and base measures
--------------------------------
6-DoF (``dof=6``): ``h = (position (3,), quat_xyzw (4,))`` on R^3 x S^3;
``log_q`` is a density w.r.t. Lebesgue measure on R^3 times the surface
(Hausdorff) measure of S^3 (area ``2 pi^2``), like
``UniformBox x UniformSphere(3)``.  A quaternion and its negative are the
same rotation; every proposal here gives both the same density.
4-DoF (``dof=4``): top-down grasps, ``h = (position (3,), angle)`` on
R^3 x S^1 (arc length, total ``2 pi``); the pose is still reported as
position + quat_xyzw (``top_down_angle_to_quat_xyzw``) and the angle kept.
Densities of different ``dof`` live on different spaces and never mix.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bayesgrasp._checks import check_finite, check_last_dim, check_tensor
from bayesgrasp.distributions import (
    PowerSpherical,
    ProductDistribution,
    UniformBox,
    UniformSphere,
)
from bayesgrasp.distributions.power_spherical import power_spherical_log_normalizer
from bayesgrasp.geometry.rotations import (
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_top_down_angle,
    top_down_angle_to_quat_xyzw,
)
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "LOG_SO3_TO_S3",
    "GraspBatch",
    "MixtureProposal",
    "OccupancyPriorProposal",
    "PosteriorProposal",
    "PriorProposal",
    "Proposal",
    "ProposalContext",
    "RatioPosteriorProposal",
    "SurfaceNormalProposal",
    "TopDownProposal",
    "TopDownSurfaceProposal",
    "build_proposal",
    "uniform_prior",
]

#: Default sampling volume of grasp positions (the protocol's cropping volume), m.
DEFAULT_LOW = (0.02, 0.02, 0.055)
DEFAULT_HIGH = (0.28, 0.28, 0.30)

#: log of the constant Jacobian between densities on SO(3) (w.r.t. the
#: measure area(S^2) x angle, total 8 pi^2) and on S^3 (area 2 pi^2; each
#: rotation has two quaternions): p_S3(q) = 4 p_SO3(R(q)).
LOG_SO3_TO_S3 = math.log(4.0)


@dataclass
class GraspBatch:
    """Grasps drawn by a proposal.

    Attributes:
        position: (n, 3) float64 grasp-frame origins, metres.
        quat_xyzw: (n, 4) float64 grasp-frame orientations.
        angle: (n,) float64 S^1 angle for 4-DoF proposals, else None.
        log_q: (n,) float64 log density of the proposal at each grasp.
        names: (n,) which component drew each grasp (mixtures), else None;
            ``log_q`` is always the density of the whole proposal.
    """

    position: torch.Tensor
    quat_xyzw: torch.Tensor
    angle: torch.Tensor | None
    log_q: torch.Tensor
    names: list[str] | None = None

    def __len__(self) -> int:
        return int(self.position.shape[0])

    @property
    def h(self) -> torch.Tensor:
        """(n, 7) position + quat_xyzw, or (n, 4) position + angle for 4-DoF."""
        if self.angle is not None:
            return torch.cat([self.position, self.angle.unsqueeze(-1)], dim=-1)
        return torch.cat([self.position, self.quat_xyzw], dim=-1)


@dataclass
class ProposalContext:
    """What observation-dependent proposals see of a scene.

    Attributes:
        points: (M, 3) float64 surface points, world frame (in generation: from
            the noise-free render, privileged information a proposal may use).
        normals: (M, 3) float64 unit outward normals (facing the camera).
        observation: the scene's stored observation arrays (``depth (V, H, W)``,
            ``T_world_camera (V, 4, 4)``, ``K (3, 3)``, noisy ``points``/``normals``
            when configured): what a trained posterior conditions on.
    """

    points: torch.Tensor
    normals: torch.Tensor
    observation: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.points = torch.as_tensor(np.asarray(self.points), dtype=torch.float64)
        self.normals = torch.as_tensor(np.asarray(self.normals), dtype=torch.float64)
        for name in ("points", "normals"):
            v = getattr(self, name)
            if v.dim() != 2:
                raise ValueError(f"{name} must have shape (M, 3), got {tuple(v.shape)}")
            check_last_dim(v, 3, name)
            check_finite(v, name)
        if self.points.shape != self.normals.shape:
            raise ValueError(
                f"points {tuple(self.points.shape)} and normals {tuple(self.normals.shape)} must match"
            )
        norms = self.normals.norm(dim=-1)
        if self.normals.shape[0] and float((norms - 1.0).abs().max()) > 1e-4:
            raise ValueError("normals must be unit vectors")


def _check_n(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    return int(n)


class Proposal(ABC):
    """A distribution over grasps that can be sampled and evaluated.

    Attributes:
        name: recorded in every row it proposes.
        dof: 6 (R^3 x S^3) or 4 (top-down, R^3 x S^1).
        needs_context: True when ``sample``/``log_prob`` need a :class:`ProposalContext`.
    """

    name: str = "proposal"
    dof: int = 6
    needs_context: bool = False

    @abstractmethod
    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        """Draw ``n`` grasps (with their ``log_q``)."""

    @abstractmethod
    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        """Log density at ``h`` (n, 7) [or (n, 4) for dof 4] -> (n,) float64."""

    def _check_h(self, h: torch.Tensor) -> torch.Tensor:
        check_tensor(h, "h")
        size = 7 if self.dof == 6 else 4
        if h.dim() != 2:
            raise ValueError(f"h must have shape (n, {size}), got {tuple(h.shape)}")
        check_last_dim(h, size, "h")
        check_finite(h, "h")
        h = h.to(torch.float64)
        if self.dof == 6:
            norms = h[:, 3:].norm(dim=-1)
            if h.shape[0] and float((norms - 1.0).abs().max()) > 1e-4:
                raise ValueError("h[:, 3:7] must be unit quaternions (x, y, z, w)")
        return h

    def _context(self, context: ProposalContext | None) -> ProposalContext:
        if context is None:
            raise ValueError(f"proposal {self.name!r} needs a ProposalContext (observed points and normals)")
        if not isinstance(context, ProposalContext):
            raise TypeError(f"context must be a ProposalContext, got {type(context).__name__}")
        if context.points.shape[0] == 0:
            raise ValueError(f"proposal {self.name!r} got a context without points")
        return context


def _box(low: Sequence[float], high: Sequence[float]) -> UniformBox:
    lo = torch.as_tensor(low, dtype=torch.float64)
    hi = torch.as_tensor(high, dtype=torch.float64)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"low and high must be 3 numbers, got {list(lo.shape)} and {list(hi.shape)}")
    if not bool((lo < hi).all()):
        raise ValueError(f"need low < high on every axis, got low={lo.tolist()}, high={hi.tolist()}")
    return UniformBox(lo, hi)


def uniform_prior(low: Sequence[float] = DEFAULT_LOW, high: Sequence[float] = DEFAULT_HIGH) -> ProductDistribution:
    """The uniform prior ``UniformBox(low, high) x UniformSphere(3)`` over R^3 x S^3 (float64)."""
    return ProductDistribution([_box(low, high), UniformSphere(3, dtype=torch.float64)])


class PriorProposal(Proposal):
    """Draws from a prior distribution over R^3 x S^3 (default: uniform box x uniform S^3).

    Args:
        distribution: anything with ``sample(sample_shape, generator) -> (n, 7)``
            and ``log_prob((n, 7)) -> (n,)`` (e.g. a ``ProductDistribution``).
        name: recorded name.
    """

    def __init__(self, distribution: Any | None = None, *, name: str = "uniform") -> None:
        self.distribution = uniform_prior() if distribution is None else distribution
        self.name = name

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        h = self.distribution.sample((n,), generator=g).to(torch.float64)
        q = h[:, 3:] / h[:, 3:].norm(dim=-1, keepdim=True)
        return GraspBatch(h[:, :3].contiguous(), q.contiguous(), None, self.log_prob(torch.cat([h[:, :3], q], -1)))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        return self.distribution.log_prob(h).to(torch.float64)


class TopDownProposal(Proposal):
    """4-DoF top-down grasps: position uniform in a box, angle uniform on S^1.

    The grasp approaches along world -z (``R = Rz(angle) Rx(pi)``).  Density on
    R^3 x S^1: ``-log volume(box) - log(2 pi)``.
    """

    dof = 4

    def __init__(self, low: Sequence[float] = DEFAULT_LOW, high: Sequence[float] = DEFAULT_HIGH,
                 *, name: str = "top_down") -> None:
        self.box = _box(low, high)
        self.name = name

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        pos = self.box.sample((n,), generator=g).to(torch.float64)
        angle = (torch.rand(n, generator=g, dtype=torch.float64) * 2.0 - 1.0) * math.pi
        h = torch.cat([pos, angle.unsqueeze(-1)], dim=-1)
        return GraspBatch(pos, top_down_angle_to_quat_xyzw(angle), angle, self.log_prob(h))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        return self.box.log_prob(h[:, :3]).to(torch.float64) - math.log(2.0 * math.pi)


def _frame_from_z(z: torch.Tensor) -> torch.Tensor:
    """A rotation (n, 3, 3) whose third column is the unit vector ``z`` (n, 3)."""
    # Reference axis: world x unless z is nearly parallel to it.
    ref = torch.zeros_like(z)
    use_y = z[:, 0].abs() > 0.9
    ref[~use_y, 0] = 1.0
    ref[use_y, 1] = 1.0
    y = torch.linalg.cross(z, ref)
    y = y / y.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(y, z)
    return torch.stack([x, y, z], dim=-1)


def _rot_z(angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1),
                        torch.stack([zero, zero, one], -1)], dim=-2)


def _log_ndtr_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """log(Phi(a) - Phi(b)) for a > b, stable in both tails."""
    # Use the upper tail when both are positive (Phi near 1 cancels otherwise).
    flip = b > 0
    a2 = torch.where(flip, -b, a)
    b2 = torch.where(flip, -a, b)
    la, lb = torch.special.log_ndtr(a2), torch.special.log_ndtr(b2)
    return la + torch.log1p(-torch.exp((lb - la).clamp_max(0.0)))


class SurfaceNormalProposal(Proposal):
    """The surface-normal ("antipodal") heuristic, made a mixture with an exact density.

    Like VGN's and GPD's data generation: pick an observed surface point
    ``p_i`` with outward normal ``n_i``, approach into the surface, rotate
    freely about the approach, and stand the palm off the surface.  Exact
    densities of such samplers are intractable; this one is instead *defined*
    as the mixture (uniform over the M observed points i)

        q(h) = (1 / M) sum_i q_R(R | n_i) q_x(x | R, p_i)

    - orientation: approach axis ``z = R[:, 2] ~ PowerSpherical(-n_i, kappa)``
      on S^2, rotation about it uniform on [0, 2 pi): a density on SO(3) of
      ``PS(z) / (2 pi)`` (w.r.t. area x angle), times 4 on S^3 (two
      quaternions per rotation, :data:`LOG_SO3_TO_S3`);
    - position: the palm at ``p_i - d z`` with standoff
      ``d ~ U[standoff_min, standoff_max]`` (the fingertips then reach
      ``finger_depth - d`` past the surface), blurred by an isotropic Gaussian
      of std ``sigma``.  With ``t = -(x - p_i) . z`` and ``r`` the part of
      ``x - p_i`` across z, the density is exact in closed form:
      ``N_2(r; 0, sigma^2) (Phi((t - d_lo) / sigma) - Phi((t - d_hi) / sigma)) / (d_hi - d_lo)``.

    Defaults (kappa 20, standoff U[2.5, 5] cm, sigma 4 mm) were chosen on packed
    scenes 500-505 among kappa in {20, 40, 60} and five standoff ranges
    (docs/BENCHMARKS.md (section 3) measures them on other scenes).

    ``q > 0`` everywhere on R^3 x S^3, so importance weights to any prior are
    finite.  Evaluating ``log_prob`` costs O(n M); ``max_points`` caps M (the
    context is thinned deterministically by a stride, the same for sampling
    and evaluation).
    """

    needs_context = True

    def __init__(self, *, kappa: float = 20.0, sigma: float = 0.004, standoff_min: float = 0.025,
                 standoff_max: float = 0.05, max_points: int = 1024, name: str = "surface") -> None:
        for k, v in (("kappa", kappa), ("sigma", sigma)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be finite and > 0, got {v!r}")
        if not (0 <= standoff_min < standoff_max and math.isfinite(standoff_max)):
            raise ValueError(f"need 0 <= standoff_min < standoff_max, got {standoff_min!r}, {standoff_max!r}")
        if int(max_points) != max_points or max_points < 1:
            raise ValueError(f"max_points must be a positive integer, got {max_points!r}")
        self.kappa, self.sigma = float(kappa), float(sigma)
        self.standoff = (float(standoff_min), float(standoff_max))
        self.max_points = int(max_points)
        self.name = name

    def _points(self, context: ProposalContext | None) -> tuple[torch.Tensor, torch.Tensor]:
        ctx = self._context(context)
        m = ctx.points.shape[0]
        stride = max(1, -(-m // self.max_points))
        return ctx.points[::stride], ctx.normals[::stride]

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        P, N = self._points(context)
        i = torch.randint(P.shape[0], (n,), generator=g)
        kappa = torch.full((n,), self.kappa, dtype=torch.float64)
        z = PowerSpherical(-N[i], kappa).sample((), generator=g) if n else torch.zeros(0, 3, dtype=torch.float64)
        z = z / z.norm(dim=-1, keepdim=True)
        yaw = torch.rand(n, generator=g, dtype=torch.float64) * 2.0 * math.pi
        R = _frame_from_z(z) @ _rot_z(yaw) if n else torch.zeros(0, 3, 3, dtype=torch.float64)
        lo, hi = self.standoff
        d = lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)
        x = P[i] - d.unsqueeze(-1) * z + self.sigma * torch.randn(n, 3, generator=g, dtype=torch.float64)
        q = matrix_to_quat_xyzw(R) if n else torch.zeros(0, 4, dtype=torch.float64)
        h = torch.cat([x, q], dim=-1)
        return GraspBatch(x, q, None, self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        P, N = self._points(context)
        x, q = h[:, :3], h[:, 3:] / h[:, 3:].norm(dim=-1, keepdim=True)
        z = quat_xyzw_to_matrix(q)[..., :, 2]  # (n, 3) approach axes
        kappa = torch.tensor(self.kappa, dtype=torch.float64)
        log_c = power_spherical_log_normalizer(kappa, 3)
        out = []
        lo, hi, s = self.standoff[0], self.standoff[1], self.sigma
        # Chunk over grasps so memory stays O(chunk * M).
        for a in range(0, h.shape[0], 256):
            zc, xc = z[a:a + 256], x[a:a + 256]
            dot = (zc @ (-N).T).clamp(-1.0, 1.0)  # (c, M)
            log_rot = kappa * torch.log1p(dot.clamp_min(-1.0)) - log_c - math.log(2 * math.pi) + LOG_SO3_TO_S3
            diff = xc[:, None, :] - P[None, :, :]  # (c, M, 3)
            t = -(diff * zc[:, None, :]).sum(-1)
            r2 = (diff * diff).sum(-1) - t * t
            log_perp = -r2.clamp_min(0.0) / (2 * s * s) - math.log(2 * math.pi * s * s)
            log_along = _log_ndtr_diff((t - lo) / s, (t - hi) / s) - math.log(hi - lo)
            out.append(torch.logsumexp(log_rot + log_perp + log_along, dim=-1) - math.log(P.shape[0]))
        if not out:
            return torch.zeros(0, dtype=torch.float64)
        return torch.cat(out)


class MixtureProposal(Proposal):
    """``q(h) = sum_k w_k q_k(h)``: counts per component drawn multinomially, rows shuffled.

    Components must share ``dof``.  A prior component keeps ``q > 0`` on the
    prior's whole support, which bounds the importance weights by ``1 / w_prior``.
    """

    def __init__(self, components: Sequence[Proposal], weights: Sequence[float] | None = None,
                 *, name: str = "mixture") -> None:
        comps = list(components)
        if not comps:
            raise ValueError("components must hold at least one proposal")
        for k, c in enumerate(comps):
            if not isinstance(c, Proposal):
                raise TypeError(f"components[{k}] must be a Proposal, got {type(c).__name__}")
        dofs = {c.dof for c in comps}
        if len(dofs) != 1:
            raise ValueError(f"components mix dof {sorted(dofs)}: their densities live on different spaces")
        w = torch.as_tensor([1.0] * len(comps) if weights is None else list(weights), dtype=torch.float64)
        if w.shape != (len(comps),) or not bool(torch.isfinite(w).all()) or not bool((w > 0).all()):
            raise ValueError(f"weights must be {len(comps)} finite numbers > 0, got {weights!r}")
        self.components, self.weights = comps, w / w.sum()
        self.dof = comps[0].dof
        self.needs_context = any(c.needs_context for c in comps)
        self.name = name

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        k = torch.multinomial(self.weights, n, replacement=True, generator=g) if n else torch.zeros(0, dtype=torch.long)
        counts = torch.bincount(k, minlength=len(self.components)).tolist()
        parts = [c.sample(m, g, context) for c, m in zip(self.components, counts)]
        names = [nm for c, p, m in zip(self.components, parts, counts) for nm in (p.names or [c.name] * m)]
        pos = torch.cat([p.position for p in parts])
        quat = torch.cat([p.quat_xyzw for p in parts])
        angle = torch.cat([p.angle for p in parts]) if self.dof == 4 else None
        perm = torch.randperm(n, generator=g)
        pos, quat = pos[perm], quat[perm]
        angle = angle[perm] if angle is not None else None
        h = torch.cat([pos, angle.unsqueeze(-1)], -1) if angle is not None else torch.cat([pos, quat], -1)
        return GraspBatch(pos, quat, angle, self.log_prob(h, context), [names[i] for i in perm.tolist()])

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        terms = [torch.log(w) + c.log_prob(h, context) for w, c in zip(self.weights, self.components)]
        return torch.logsumexp(torch.stack(terms, dim=0), dim=0)


class PosteriorProposal(Proposal):
    """Hook for a trained posterior (the seed's sequential rounds) as the proposal.

    Args:
        posterior: an object with ``sample(n, generator) -> (n, 7)`` and
            ``log_prob((n, 7)) -> (n,)``; or a callable ``context -> object``
            for a posterior conditioned on the scene's observation
            (``context.observation``, see :class:`ProposalContext`).  It must
            return normalised densities (e.g. a flow or a fitted mixture): an
            unnormalised posterior gives weights off by a constant factor,
            which self-normalised weighting tolerates but a plain one does not.
        dof: 6 (R^3 x S^3) or 4 (position + angle).
    """

    def __init__(self, posterior: Any, *, dof: int = 6, name: str = "posterior") -> None:
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        self.conditional = callable(posterior) and not hasattr(posterior, "sample")
        if not self.conditional and not (hasattr(posterior, "sample") and hasattr(posterior, "log_prob")):
            raise TypeError("posterior must have sample(n, generator) and log_prob(h), or be a callable of the context")
        self.posterior, self.dof, self.name = posterior, dof, name
        self.needs_context = self.conditional

    def _resolve(self, context: ProposalContext | None) -> Any:
        return self.posterior(self._context(context)) if self.conditional else self.posterior

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        post = self._resolve(context)
        h = torch.as_tensor(post.sample(n, torch_generator(generator)), dtype=torch.float64)
        h = self._check_h(h)
        if self.dof == 6:
            q = h[:, 3:] / h[:, 3:].norm(dim=-1, keepdim=True)
            h = torch.cat([h[:, :3], q], -1)
            return GraspBatch(h[:, :3], q, None, self.log_prob(h, context))
        angle = h[:, 3]
        return GraspBatch(h[:, :3], top_down_angle_to_quat_xyzw(angle), angle, self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        return torch.as_tensor(self._resolve(context).log_prob(h), dtype=torch.float64).reshape(h.shape[0])


class TopDownSurfaceProposal(Proposal):
    """4-DoF top-down grasps above observed upward-facing surface points, with an exact density.

    The top-down counterpart of :class:`SurfaceNormalProposal`, defined as the
    mixture (uniform over the M candidate points i)

        q(x, a) = (1 / M) sum_i q_x(x | p_i) / (2 pi),

    with the angle uniform on S^1 and the palm at ``p_i + d e_z`` (world up),
    ``d ~ U[standoff_min, standoff_max]``, blurred by an isotropic Gaussian of
    std ``sigma``: the same closed form as the 6-DoF heuristic with the
    approach axis fixed to world -z.  Candidates are the context points whose
    normal has ``n_z >= min_normal_z`` (tops of objects seen from the side);
    all points when none qualify.  ``q > 0`` everywhere on R^3 x S^1.
    """

    dof = 4
    needs_context = True

    def __init__(self, *, sigma: float = 0.004, standoff_min: float = 0.025, standoff_max: float = 0.05,
                 min_normal_z: float = 0.5, max_points: int = 1024, name: str = "top_down_surface") -> None:
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be finite and > 0, got {sigma!r}")
        if not (0 <= standoff_min < standoff_max and math.isfinite(standoff_max)):
            raise ValueError(f"need 0 <= standoff_min < standoff_max, got {standoff_min!r}, {standoff_max!r}")
        if not (isinstance(min_normal_z, (int, float)) and -1.0 <= min_normal_z <= 1.0):
            raise ValueError(f"min_normal_z must be in [-1, 1], got {min_normal_z!r}")
        if int(max_points) != max_points or max_points < 1:
            raise ValueError(f"max_points must be a positive integer, got {max_points!r}")
        self.sigma = float(sigma)
        self.standoff = (float(standoff_min), float(standoff_max))
        self.min_normal_z = float(min_normal_z)
        self.max_points = int(max_points)
        self.name = name

    def _points(self, context: ProposalContext | None) -> torch.Tensor:
        ctx = self._context(context)
        up = ctx.normals[:, 2] >= self.min_normal_z
        P = ctx.points[up] if bool(up.any()) else ctx.points
        stride = max(1, -(-P.shape[0] // self.max_points))
        return P[::stride]

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        P = self._points(context)
        i = torch.randint(P.shape[0], (n,), generator=g)
        lo, hi = self.standoff
        d = lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)
        x = P[i] + self.sigma * torch.randn(n, 3, generator=g, dtype=torch.float64)
        x[:, 2] += d
        angle = (torch.rand(n, generator=g, dtype=torch.float64) * 2.0 - 1.0) * math.pi
        h = torch.cat([x, angle.unsqueeze(-1)], dim=-1)
        return GraspBatch(x, top_down_angle_to_quat_xyzw(angle), angle, self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        P = self._points(context)
        lo, hi, s = self.standoff[0], self.standoff[1], self.sigma
        out = []
        for a in range(0, h.shape[0], 512):
            diff = h[a:a + 512, None, :3] - P[None, :, :]  # (c, M, 3)
            t = diff[..., 2]  # height of the palm above the point (approach is -z)
            r2 = diff[..., 0] ** 2 + diff[..., 1] ** 2
            log_perp = -r2 / (2 * s * s) - math.log(2 * math.pi * s * s)
            log_along = _log_ndtr_diff((t - lo) / s, (t - hi) / s) - math.log(hi - lo)
            out.append(torch.logsumexp(log_perp + log_along, dim=-1) - math.log(P.shape[0]) - math.log(2 * math.pi))
        if not out:
            return torch.zeros(0, dtype=torch.float64)
        return torch.cat(out)


def _to_prior_form(h: torch.Tensor, dof: int) -> torch.Tensor:
    """Proposal h (n, 4) position + angle -> the priors' (n, 5) position + (cos, sin); 6-DoF unchanged."""
    if dof == 6:
        return h
    a = h[:, 3]
    return torch.cat([h[:, :3], torch.cos(a)[:, None], torch.sin(a)[:, None]], dim=-1)


def _batch_from_prior_form(hp: torch.Tensor, dof: int, log_prob: Any) -> GraspBatch:
    """Draws in the priors' form (n, 5 | 7) -> a GraspBatch with ``log_q = log_prob(h)`` of the proposal's h."""
    if dof == 6:
        q = hp[:, 3:] / hp[:, 3:].norm(dim=-1, keepdim=True)
        h = torch.cat([hp[:, :3], q], dim=-1)
        return GraspBatch(h[:, :3].contiguous(), q.contiguous(), None, log_prob(h))
    angle = torch.atan2(hp[:, 4], hp[:, 3])
    h = torch.cat([hp[:, :3], angle[:, None]], dim=-1)
    return GraspBatch(h[:, :3].contiguous(), top_down_angle_to_quat_xyzw(angle), angle, log_prob(h))


class OccupancyPriorProposal(Proposal):
    """The planner's own prior p(h | o = 1, P) as a proposal (the seed's p_0), normalised.

    The scene's observed point cloud (``context.observation["points"]``, the
    noisy cloud the planner conditions on) is encoded by an occupancy network
    (default: the shipped one), and grasps are drawn exactly (rejection) from
    :class:`~bayesgrasp.distributions.occupancy_prior.OccupancyGraspPrior`.
    ``log_q`` includes ``-log Z`` with Z estimated by Monte Carlo from
    ``n_normalizer`` uniform points (seeded by ``normalizer_seed``, so the
    recorded density is a deterministic function of the scene); its relative
    standard error is about ``sqrt((1 - Z) / (n Z))`` (~2 % for Z = 0.1 and
    n = 2^15).  Mix it with a heuristic to keep importance weights to the
    prior bounded (by ``1 / w_prior``).

    Args:
        dof: 4 (R^3 x S^1, h stored as position + angle) or 6.
        low, high: the prior's box for the fingertip centre (m).
        fingertip_offset: d of c(h) = x + d R e_z.
        network: an occupancy network (``encode``, ``log_occupancy``); None
            loads :func:`~bayesgrasp.models.load_default_occupancy` on first use.
    """

    needs_context = True

    def __init__(self, dof: int = 6, *, low: Sequence[float] | None = None, high: Sequence[float] | None = None,
                 fingertip_offset: float | None = None, n_normalizer: int = 32768, normalizer_seed: int = 0,
                 network: Any | None = None, name: str = "occupancy_prior") -> None:
        from bayesgrasp.distributions.occupancy_prior import PANDA_FINGERTIP_OFFSET
        from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW

        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        if isinstance(n_normalizer, bool) or not isinstance(n_normalizer, int) or n_normalizer < 2:
            raise ValueError(f"n_normalizer must be an int >= 2, got {n_normalizer!r}")
        self.dof = dof
        self.low = tuple(CROP_LOW if low is None else low)
        self.high = tuple(CROP_HIGH if high is None else high)
        _box(self.low, self.high)
        self.fingertip_offset = PANDA_FINGERTIP_OFFSET if fingertip_offset is None else float(fingertip_offset)
        self.n_normalizer, self.normalizer_seed = n_normalizer, int(normalizer_seed)
        self.network = network
        self.name = name
        self._cache: tuple[int, Any] | None = None

    def prior(self, context: ProposalContext | None) -> Any:
        """The normalised OccupancyGraspPrior of this context (built once per context)."""
        from bayesgrasp.distributions.occupancy_prior import (
            OccupancyGraspPrior,
            OccupancyPointPrior,
            network_log_occupancy,
        )

        ctx = self._context(context)
        # Keyed by the context object itself (held, so its id cannot be reused by a later
        # context: an id()-keyed cache handed one scene's prior to another scene's context).
        if self._cache is not None and self._cache[0] is ctx:
            return self._cache[1]
        points = ctx.observation.get("points")
        if points is None:
            raise ValueError("the occupancy_prior proposal needs the observed point cloud (config point_cloud)")
        if self.network is None:
            from bayesgrasp.models import load_default_occupancy

            self.network = load_default_occupancy()
        net = self.network
        dtype = next(net.parameters()).dtype
        with torch.no_grad():
            planes = net.encode(torch.as_tensor(np.asarray(points), dtype=dtype)[None])
        point_prior = OccupancyPointPrior(network_log_occupancy(net, planes), self.low, self.high)
        est = point_prior.estimate_log_normalizer(self.n_normalizer, generator=self.normalizer_seed)
        prior = OccupancyGraspPrior(point_prior.with_log_normalizer(min(est.log_z, 0.0)), self.dof,
                                    fingertip_offset=self.fingertip_offset)
        self._cache = (ctx, prior)
        return prior

    def _to_prior_h(self, h: torch.Tensor) -> torch.Tensor:
        return _to_prior_form(h, self.dof)

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        prior = self.prior(context)
        with torch.no_grad():
            hp = prior.sample((n,), generator=g).to(torch.float64)
        return _batch_from_prior_form(hp, self.dof, lambda h: self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        prior = self.prior(context)
        with torch.no_grad():
            return prior.log_prob(self._to_prior_h(h)).to(torch.float64)


class RatioPosteriorProposal(Proposal):
    """A trained model's posterior q(h) = r(S = 1 | h, obs) p(h | o = 1, P) / Z_r (the seed's SNRE rounds).

    ``model`` is a :class:`~bayesgrasp.planning.posterior.GraspModel` (or the
    stem of its checkpoint, loaded lazily in the worker that needs it and
    checked against ``sha256`` when given).  Per scene, the prior is the
    normalised occupancy grasp prior of :class:`OccupancyPriorProposal` built
    from the model's own occupancy network, and

    - ``Z_r = E_p[r(S = 1 | h, obs)]`` is estimated once from ``n_candidates``
      prior draws seeded by ``normalizer_seed`` (so ``log_prob`` is a
      deterministic function of the scene; Z_r = 1 for a calibrated ratio);
    - draws are sampling-importance-resampling: ``n_candidates`` fresh prior
      draws, resampled with replacement in proportion to r.  SIR's draws
      follow q exactly only as ``n_candidates`` grows (for finite pools they
      are slightly closer to the prior); the recorded ``log_q`` is q's
      density.  Mix this proposal with the prior (``occupancy_prior``) so the
      importance weights stay bounded (``w <= 1 / w_prior``) whatever the
      ratio does.
    """

    needs_context = True

    def __init__(self, model: Any, *, dof: int | None = None, sha256: str | None = None, n_candidates: int = 8192,
                 normalizer_seed: int = 0, n_normalizer: int = 32768, name: str = "posterior") -> None:
        if isinstance(n_candidates, bool) or not isinstance(n_candidates, int) or n_candidates < 2:
            raise ValueError(f"n_candidates must be an int >= 2, got {n_candidates!r}")
        if isinstance(model, (str, bytes)) or hasattr(model, "__fspath__"):
            from pathlib import Path

            self._stem, self._model = str(Path(model)), None
            if dof is None:
                raise ValueError("dof is needed when the model is given as a checkpoint path")
        else:
            if not (hasattr(model, "ratio") and hasattr(model, "occupancy") and hasattr(model, "dof")):
                raise TypeError(f"model must be a GraspModel or a checkpoint stem, got {type(model).__name__}")
            self._stem, self._model = None, model
            if dof is not None and dof != model.dof:
                raise ValueError(f"dof {dof} differs from the model's {model.dof}")
            dof = model.dof
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        self.dof, self.sha256, self.n_candidates = dof, sha256, n_candidates
        self.normalizer_seed, self.n_normalizer, self.name = int(normalizer_seed), n_normalizer, name
        self._prior_prop: OccupancyPriorProposal | None = None
        self._cache: tuple[int, Any, torch.Tensor, float] | None = None

    @property
    def model(self) -> Any:
        if self._model is None:
            import hashlib

            from bayesgrasp.models import checkpoint

            if self.sha256 is not None:
                from pathlib import Path

                digest = hashlib.sha256(Path(self._stem + ".pt").read_bytes()).hexdigest()
                if digest != self.sha256:
                    raise ValueError(f"{self._stem}.pt has sha256 {digest}, the proposal expects {self.sha256}")
            model = checkpoint.load(self._stem).eval()
            if getattr(model, "dof", None) != self.dof:
                raise ValueError(f"{self._stem} is a {getattr(model, 'dof', '?')}-DoF model, the proposal is {self.dof}-DoF")
            self._model = model
        return self._model

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = None
        if state["_stem"] is not None:
            state["_model"] = None  # workers load it themselves
        return state

    def _scene(self, context: ProposalContext | None) -> tuple[Any, torch.Tensor, float]:
        from bayesgrasp.nre.grasp_estimators import planes_to_tensor

        ctx = self._context(context)
        # Keyed by the context object itself (held, so its id cannot be reused by a later
        # context: an id()-keyed cache handed one scene's prior to another scene's context).
        if self._cache is not None and self._cache[0] is ctx:
            return self._cache[1:]
        model = self.model
        if self._prior_prop is None:
            self._prior_prop = OccupancyPriorProposal(self.dof, n_normalizer=self.n_normalizer, network=model.occupancy,
                                                      fingertip_offset=model.fingertip_offset,
                                                      low=model.prior_low, high=model.prior_high)
        prior = self._prior_prop.prior(ctx)
        dtype = next(model.occupancy.parameters()).dtype
        points = torch.as_tensor(np.asarray(ctx.observation["points"]), dtype=dtype)
        with torch.no_grad():
            x_emb = model.ratio.embed_x(planes_to_tensor(model.occupancy.encode(points[None])))[0]
            pool = prior.sample((self.n_candidates,), generator=self.normalizer_seed)
            log_z = float(torch.logsumexp(self._log_r_prior_form(pool, x_emb), 0) - math.log(self.n_candidates))
        self._cache = (ctx, prior, x_emb, log_z)
        return prior, x_emb, log_z

    def _log_r_prior_form(self, hp: torch.Tensor, x_emb: torch.Tensor) -> torch.Tensor:
        model = self.model
        dtype = next(model.ratio.parameters()).dtype
        theta = hp.to(dtype)
        if getattr(model, "labelled", True):  # theta = [h, S = 1]
            theta = torch.cat([theta, torch.ones(hp.shape[0], 1, dtype=dtype)], dim=-1)
        return model.ratio.forward_embedded(theta, x_emb).to(torch.float64)

    def _to_prior_h(self, h: torch.Tensor) -> torch.Tensor:
        return _to_prior_form(h, self.dof)

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = _check_n(n)
        g = torch_generator(generator)
        prior, x_emb, _ = self._scene(context)
        with torch.no_grad():
            pool = prior.sample((self.n_candidates,), generator=g).to(torch.float64)
            logits = self._log_r_prior_form(pool, x_emb)
            idx = torch.multinomial(torch.softmax(logits, 0), n, replacement=True, generator=g) if n else \
                torch.zeros(0, dtype=torch.long)
        hp = pool[idx]
        return _batch_from_prior_form(hp, self.dof, lambda h: self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        h = self._check_h(h)
        prior, x_emb, log_z = self._scene(context)
        hp = self._to_prior_h(h)
        with torch.no_grad():
            return (prior.log_prob(hp).to(torch.float64) + self._log_r_prior_form(hp, x_emb) - log_z)


def top_down_angle(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """The S^1 angle (n,) of top-down grasp quaternions (n, 4)."""
    return quat_xyzw_to_top_down_angle(quat_xyzw)


def build_proposal(spec: Mapping[str, Any]) -> Proposal:
    """A proposal from its JSON description (generation configs).

    ``{"type": "uniform", "low": [..], "high": [..]}``,
    ``{"type": "top_down", "low", "high"}``,
    ``{"type": "surface", "kappa", "sigma", "standoff_min", "standoff_max", "max_points"}``,
    ``{"type": "top_down_surface", "sigma", "standoff_min", "standoff_max", "min_normal_z"}`` (4-DoF),
    ``{"type": "occupancy_prior", "dof", "low", "high", "n_normalizer"}`` (the shipped occupancy network),
    ``{"type": "posterior", "model": STEM, "dof", "sha256", "n_candidates"}`` (a trained GraspModel's posterior),
    ``{"type": "mixture", "components": [spec, ...], "weights": [..]}``.
    """
    if not isinstance(spec, Mapping):
        raise TypeError(f"proposal spec must be a mapping, got {type(spec).__name__}")
    spec = dict(spec)
    kind = spec.pop("type", None)
    name = spec.pop("name", None)
    kw = {"name": name} if name else {}
    if kind == "uniform":
        low, high = spec.pop("low", DEFAULT_LOW), spec.pop("high", DEFAULT_HIGH)
        out: Proposal = PriorProposal(uniform_prior(low, high), **kw)
    elif kind == "top_down":
        out = TopDownProposal(spec.pop("low", DEFAULT_LOW), spec.pop("high", DEFAULT_HIGH), **kw)
    elif kind == "surface":
        out = SurfaceNormalProposal(**spec, **kw)
        spec = {}
    elif kind == "top_down_surface":
        out = TopDownSurfaceProposal(**spec, **kw)
        spec = {}
    elif kind == "occupancy_prior":
        out = OccupancyPriorProposal(**spec, **kw)
        spec = {}
    elif kind == "posterior":
        out = RatioPosteriorProposal(spec.pop("model"), **spec, **kw)
        spec = {}
    elif kind == "mixture":
        comps = [build_proposal(c) for c in spec.pop("components", [])]
        out = MixtureProposal(comps, spec.pop("weights", None), **kw)
    else:
        raise ValueError(f"proposal type must be one of uniform, top_down, surface, top_down_surface, occupancy_prior, posterior, mixture; got {kind!r}")
    if spec:
        raise ValueError(f"unknown keys in the {kind} proposal spec: {sorted(spec)}")
    return out
