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

Proposals that condition on a scene through networks (the planner's occupancy
prior, a trained model's posterior) live above this layer, in
:mod:`bayesgrasp.planning.proposals`; they implement :class:`Proposal` and are
injected (``proposal=`` of the generation functions), or built from their specs
by the ``builders`` passed to :func:`build_proposal` (``PROPOSAL_BUILDERS`` there).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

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
    "DATA_PROPOSAL_TYPES",
    "AntipodalProposal",
    "GraspBatch",
    "MixtureProposal",
    "PosteriorProposal",
    "PriorProposal",
    "Proposal",
    "ProposalBuilder",
    "ProposalContext",
    "SurfaceNormalProposal",
    "TopDownAntipodalProposal",
    "TopDownProposal",
    "TopDownSurfaceProposal",
    "build_proposal",
    "check_count",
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


def check_count(n: object) -> int:
    """The number of grasps a proposal is asked for, as an int (raises ValueError unless an integer >= 0)."""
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
        n = check_count(n)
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
        n = check_count(n)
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
        n = check_count(n)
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


class _AntipodalAnchored(Proposal):
    """What the two antipodal proposals share: their arguments' checks, the search, its cache per context.

    A subclass turns the search's poses into its anchors (``_anchors_from``) and defines its kernels on them.
    """

    needs_context = True

    def __init__(self, *, sigma: float, kappa: float, n_samples: int, max_points: int, search_seed: int,
                 name: str, fallback: Proposal, tilts: tuple[float, ...] | None = None) -> None:
        for k, v in (("sigma", sigma), ("kappa", kappa)):
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be finite and > 0, got {v!r}")
        for k, v in (("n_samples", n_samples), ("max_points", max_points)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{k} must be an integer >= 1, got {v!r}")
        if isinstance(search_seed, bool) or not isinstance(search_seed, int) or search_seed < 0:
            raise ValueError(f"search_seed must be an integer >= 0, got {search_seed!r}")
        self.sigma, self.kappa = float(sigma), float(kappa)
        self.n_samples, self.max_points, self.search_seed = n_samples, max_points, search_seed
        self.name = name
        self._fallback = fallback
        self._tilts = tilts
        self._cache: tuple[ProposalContext, tuple[torch.Tensor, torch.Tensor] | None] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = None
        return state

    @abstractmethod
    def _anchors_from(self, poses: Any) -> tuple[torch.Tensor, torch.Tensor] | None:
        """This proposal's anchors from the search's non-empty ``AntipodalPoses`` (None: none kept)."""

    def _near_anchors(self, X: torch.Tensor, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Anchor indices (n,) drawn uniformly and positions (n, 3) from the Gaussian kernels around them."""
        k = torch.randint(X.shape[0], (n,), generator=g)
        return k, X[k] + self.sigma * torch.randn(n, 3, generator=g, dtype=torch.float64)

    def _log_position_kernels(self, x: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        """log N_3(x_i; X_k, sigma^2 I): (c, K) for positions x (c, 3) and anchors X (K, 3)."""
        s = self.sigma
        d2 = ((x[:, None, :] - X[None, :, :]) ** 2).sum(-1)
        return -d2 / (2 * s * s) - 1.5 * math.log(2 * math.pi * s * s)

    def _kernel_log_prob(self, h: torch.Tensor, context: ProposalContext | None,
                         log_rot: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """``log q(h) = log (1 / K) sum_k N_3(x; X_k, sigma^2 I) rot_k(h)``: (n,) for h (n, 7 | 4).

        ``log_rot(h_chunk (c, 7 | 4), rotation anchors)`` gives the rotation kernels' log densities (c, K);
        without anchors the fallback's density."""
        h = self._check_h(h)
        anchors = self.anchors(context)
        if anchors is None:
            return self._fallback.log_prob(h, context)
        X, Y = anchors
        out = [torch.logsumexp(self._log_position_kernels(c[:, :3], X) + log_rot(c, Y), dim=-1) - math.log(X.shape[0])
               for c in h.split(512)]
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64)

    def _cached_anchors(self, context: ProposalContext | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        from bayesgrasp.perception.antipodal import antipodal_poses

        ctx = self._context(context)
        # Keyed by the context object itself, held (as the occupancy proposals' caches).
        if self._cache is not None and self._cache[0] is ctx:
            return self._cache[1]
        extra = {} if self._tilts is None else {"tilts": self._tilts}
        poses = antipodal_poses(ctx.points.numpy(), ctx.normals.numpy(), rng=self.search_seed,
                                n_samples=self.n_samples, max_points=self.max_points, **extra)
        out = self._anchors_from(poses) if len(poses) else None
        self._cache = (ctx, out)
        return out


class AntipodalProposal(_AntipodalAnchored):
    """Kernels around the antipodal grasps of the context's cloud, with an exact density.

    The antipodal search (:func:`~bayesgrasp.perception.antipodal.antipodal_poses`) runs
    once per context on its points and normals (in generation: the noise-free render,
    privileged information; with ``point_cloud.proposal_views = "benchmark"`` the six
    views, so pairs across both sides of an object are found), seeded by
    ``search_seed`` so the density is a deterministic function of the scene.  Its K
    poses ``(x_k, q_k)`` define

        q(h) = (1 / K) sum_k N_3(x; x_k, sigma^2 I) (PS(q; q_k, kappa) + PS(q; -q_k, kappa)) / 2,

    a power-spherical kernel on S^3 (symmetric in the quaternion's sign, so both
    quaternions of a rotation get the same density).  Near-copies of the heuristic's
    grasps give the lift test successes where the heuristic is right and close misses
    around them where it is not (``sigma`` 5 mm, ``kappa`` 800: about 10 degrees RMS
    of rotation).  A context where the search finds nothing falls back to
    :class:`SurfaceNormalProposal` (its defaults), so ``q`` is always defined; ``q > 0``
    everywhere on R^3 x S^3.

    Args:
        sigma: position kernel std (m).
        kappa: power-spherical concentration on S^3.
        n_samples: contact points the search samples.
        max_points: the search's cloud is subsampled to this many points.
        search_seed: the search's seed.
        name: recorded in every row it proposes.
    """

    def __init__(self, *, sigma: float = 0.005, kappa: float = 800.0, n_samples: int = 300,
                 max_points: int = 12000, search_seed: int = 0, name: str = "antipodal") -> None:
        super().__init__(sigma=sigma, kappa=kappa, n_samples=n_samples, max_points=max_points,
                         search_seed=search_seed, name=name, fallback=SurfaceNormalProposal(name=name))

    def anchors(self, context: ProposalContext | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The search's poses: positions (K, 3) and unit quat_xyzw (K, 4) float64; None when it finds none."""
        return self._cached_anchors(context)

    def _anchors_from(self, poses: Any) -> tuple[torch.Tensor, torch.Tensor]:
        q = torch.as_tensor(poses.quat_xyzw, dtype=torch.float64)
        return torch.as_tensor(poses.position, dtype=torch.float64), q / q.norm(dim=-1, keepdim=True)

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = check_count(n)
        anchors = self.anchors(context)
        if anchors is None:
            return self._fallback.sample(n, generator, context)
        g = torch_generator(generator)
        X, Q = anchors
        k, x = self._near_anchors(X, n, g)
        if n:
            q = PowerSpherical(Q[k], torch.full((n,), self.kappa, dtype=torch.float64)).sample((), generator=g)
            q = q / q.norm(dim=-1, keepdim=True)
        else:
            q = torch.zeros(0, 4, dtype=torch.float64)
        h = torch.cat([x, q], dim=-1)
        return GraspBatch(x, q, None, self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        kappa = torch.tensor(self.kappa, dtype=torch.float64)
        log_c = power_spherical_log_normalizer(kappa, 4)

        def log_rot(c: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
            dot = ((c[:, 3:] / c[:, 3:].norm(dim=-1, keepdim=True)) @ Q.T).clamp(-1.0, 1.0)  # (c, K)
            # Both signs: (1 + dot)^kappa + (1 - dot)^kappa, halved.
            return torch.logaddexp(kappa * torch.log1p(dot), kappa * torch.log1p(-dot)) - math.log(2.0) - log_c

        return self._kernel_log_prob(h, context, log_rot)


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
        n = check_count(n)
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
        n = check_count(n)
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
        n = check_count(n)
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


class TopDownAntipodalProposal(_AntipodalAnchored):
    """4-DoF kernels around the antipodal heuristic's grasps straightened to top-down, with an exact density.

    The top-down counterpart of :class:`AntipodalProposal`.  The antipodal search
    (:func:`~bayesgrasp.perception.antipodal.antipodal_poses`, the approach as close to
    straight down as the contact pair allows, no extra tilts) runs once per context; a
    pose whose approach is within ``max_tilt`` of world -z becomes a top-down anchor
    ``(x_k, a_k)``: its closing axis projected on the table plane gives the angle (for
    ``R = Rz(a) Rx(pi)`` the closing axis is ``(sin a, -cos a, 0)``), and the point
    midway between its fingertips is kept, so the palm moves by at most
    ``finger_depth * sin(max_tilt)`` sideways.  Then

        q(x, a) = (1 / K) sum_k N_3(x; x_k, sigma^2 I) (PS(a; a_k, kappa) + PS(a; a_k + pi, kappa)) / 2

    with PS the power-spherical density on S^1 (arc length), symmetric under a half turn
    as the two-finger hand is (``kappa`` 100: about 8 degrees std).  Without anchors it
    falls back to :class:`TopDownSurfaceProposal` (its defaults), so ``q > 0``
    everywhere on R^3 x S^1.

    Args:
        sigma: position kernel std (m).
        kappa: power-spherical concentration on S^1.
        max_tilt: largest approach tilt (rad) of a heuristic pose kept as an anchor.
        n_samples: contact points the search samples.
        max_points: the search's cloud is subsampled to this many points.
        search_seed: the search's seed.
        name: recorded in every row it proposes.
    """

    dof = 4

    def __init__(self, *, sigma: float = 0.005, kappa: float = 100.0, max_tilt: float = math.radians(20.0),
                 n_samples: int = 300, max_points: int = 12000, search_seed: int = 0,
                 name: str = "top_down_antipodal") -> None:
        if isinstance(max_tilt, bool) or not (isinstance(max_tilt, (int, float)) and 0 < max_tilt < math.pi / 2):
            raise ValueError(f"max_tilt must be in (0, pi / 2), got {max_tilt!r}")
        super().__init__(sigma=sigma, kappa=kappa, n_samples=n_samples, max_points=max_points,
                         search_seed=search_seed, name=name, fallback=TopDownSurfaceProposal(name=name),
                         tilts=(0.0,))
        self.max_tilt = float(max_tilt)

    def anchors(self, context: ProposalContext | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Top-down anchors: positions (K, 3) and angles (K,) float64; None when the search keeps none."""
        return self._cached_anchors(context)

    def _anchors_from(self, poses: Any) -> tuple[torch.Tensor, torch.Tensor] | None:
        from bayesgrasp.perception.antipodal import HandGeometry

        q = torch.as_tensor(poses.quat_xyzw, dtype=torch.float64)
        R = quat_xyzw_to_matrix(q / q.norm(dim=-1, keepdim=True))
        y, z = R[..., 1], R[..., 2]
        keep = -z[:, 2] >= math.cos(self.max_tilt)
        if not bool(keep.any()):
            return None
        depth = HandGeometry().finger_depth
        x = torch.as_tensor(poses.position, dtype=torch.float64)[keep] + depth * z[keep]  # the fingertips' midpoint
        x[:, 2] += depth  # the palm straight above it
        return x, torch.atan2(y[keep, 0], -y[keep, 1])

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        n = check_count(n)
        anchors = self.anchors(context)
        if anchors is None:
            return self._fallback.sample(n, generator, context)
        g = torch_generator(generator)
        X, A = anchors
        k, x = self._near_anchors(X, n, g)
        half = torch.randint(2, (n,), generator=g).to(torch.float64) * math.pi
        if n:
            mu = torch.stack([torch.cos(A[k] + half), torch.sin(A[k] + half)], dim=-1)
            s = PowerSpherical(mu, torch.full((n,), self.kappa, dtype=torch.float64)).sample((), generator=g)
            angle = torch.atan2(s[:, 1], s[:, 0])
        else:
            angle = torch.zeros(0, dtype=torch.float64)
        h = torch.cat([x, angle.unsqueeze(-1)], dim=-1)
        return GraspBatch(x, top_down_angle_to_quat_xyzw(angle), angle, self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        kappa = torch.tensor(self.kappa, dtype=torch.float64)
        log_c = power_spherical_log_normalizer(kappa, 2)

        def log_rot(c: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
            cos = torch.cos(c[:, 3:4] - A[None, :]).clamp(-1.0, 1.0)  # (c, K)
            # Both half turns: (1 + cos)^kappa + (1 - cos)^kappa, halved.
            return torch.logaddexp(kappa * torch.log1p(cos), kappa * torch.log1p(-cos)) - math.log(2.0) - log_c

        return self._kernel_log_prob(h, context, log_rot)


def top_down_angle(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """The S^1 angle (n,) of top-down grasp quaternions (n, 4)."""
    return quat_xyzw_to_top_down_angle(quat_xyzw)


#: Proposal types :func:`build_proposal` builds by itself.
DATA_PROPOSAL_TYPES = ("uniform", "top_down", "surface", "antipodal", "top_down_surface", "top_down_antipodal",
                       "mixture")


class ProposalBuilder(Protocol):
    """Builds a proposal type defined above the data layer from its spec (``"type"`` removed, ``"name"`` kept)."""

    def __call__(self, spec: Mapping[str, Any]) -> Proposal: ...


def build_proposal(spec: Mapping[str, Any], builders: Mapping[str, ProposalBuilder] | None = None) -> Proposal:
    """A proposal from its JSON description (generation configs).

    ``{"type": "uniform", "low": [..], "high": [..]}``,
    ``{"type": "top_down", "low", "high"}``,
    ``{"type": "surface", "kappa", "sigma", "standoff_min", "standoff_max", "max_points"}``,
    ``{"type": "antipodal", "sigma", "kappa", "n_samples", "max_points", "search_seed"}`` (6-DoF),
    ``{"type": "top_down_surface", "sigma", "standoff_min", "standoff_max", "min_normal_z"}`` (4-DoF),
    ``{"type": "top_down_antipodal", "sigma", "kappa", "max_tilt", "n_samples", "max_points", "search_seed"}`` (4-DoF),
    ``{"type": "mixture", "components": [spec, ...], "weights": [..]}``; any spec may add ``"name"``.

    Args:
        spec: the description.
        builders: type -> builder of the types this layer does not build (mixture
            components included), e.g. ``bayesgrasp.planning.proposals.PROPOSAL_BUILDERS``
            for ``occupancy_prior`` and ``posterior``.

    Raises:
        ValueError: an unknown type (or one no builder was given for), unknown keys.
    """
    if not isinstance(spec, Mapping):
        raise TypeError(f"proposal spec must be a mapping, got {type(spec).__name__}")
    spec = dict(spec)
    kind = spec.pop("type", None)
    name = spec.pop("name", None)
    kw = {"name": name} if name else {}
    extra = dict(builders or {})
    if kind == "uniform":
        low, high = spec.pop("low", DEFAULT_LOW), spec.pop("high", DEFAULT_HIGH)
        out: Proposal = PriorProposal(uniform_prior(low, high), **kw)
    elif kind == "top_down":
        out = TopDownProposal(spec.pop("low", DEFAULT_LOW), spec.pop("high", DEFAULT_HIGH), **kw)
    elif kind == "surface":
        out = SurfaceNormalProposal(**spec, **kw)
        spec = {}
    elif kind == "antipodal":
        out = AntipodalProposal(**spec, **kw)
        spec = {}
    elif kind == "top_down_surface":
        out = TopDownSurfaceProposal(**spec, **kw)
        spec = {}
    elif kind == "top_down_antipodal":
        out = TopDownAntipodalProposal(**spec, **kw)
        spec = {}
    elif kind == "mixture":
        comps = [build_proposal(c, builders) for c in spec.pop("components", [])]
        out = MixtureProposal(comps, spec.pop("weights", None), **kw)
    elif isinstance(kind, str) and kind in extra:
        out = extra[kind]({**spec, **kw})
        if not isinstance(out, Proposal):
            raise TypeError(f"the builder of proposal type {kind!r} returned {type(out).__name__}, not a Proposal")
        spec = {}
    elif kind in ("occupancy_prior", "posterior"):
        raise ValueError(f"proposal type {kind!r} conditions on networks and is built above the data layer: "
                         "pass builders=bayesgrasp.planning.proposals.PROPOSAL_BUILDERS (or the built proposal)")
    else:
        known = ", ".join(DATA_PROPOSAL_TYPES + tuple(sorted(set(extra) - set(DATA_PROPOSAL_TYPES))))
        raise ValueError(f"proposal type must be one of {known}; got {kind!r}")
    if spec:
        raise ValueError(f"unknown keys in the {kind} proposal spec: {sorted(spec)}")
    return out
