"""The occupancy prior of the seed's Ch. 9-10 and the grasp prior built on it.

Point prior.  For an observation P and an occupancy model p(o = 1 | x, P),

    p(x | o = 1, P) = p(o = 1 | x, P) U_B(x) / Z,   Z = E_{U_B}[p(o = 1 | x, P)],

with U_B the uniform density on the workspace box B.  :class:`OccupancyPointPrior`
evaluates it (``log_prob`` is exact up to ``log Z``; :meth:`estimate_log_normalizer`
estimates ``log Z`` by Monte Carlo, and the estimate can be stored so that
``log_prob`` is normalised) and samples it two ways:

- exact rejection sampling (:meth:`~OccupancyPointPrior.sample_rejection`):
  propose x ~ U_B, accept with probability p(o = 1 | x, P).  This is valid
  because the target is bounded by ``1 * U_B(x) / Z`` (an occupancy is a
  probability, so it never exceeds 1); accepted points are i.i.d. draws from
  the target and the acceptance rate is Z itself (reported);
- geodesic HMC (:meth:`~OccupancyPointPrior.sample_hmc`, as the seed does)
  with :class:`~bayesgrasp.inference.hmc.GeodesicHMC` on Euclidean(3): the box
  is a hard support (log p = -inf outside, so every proposal leaving B is
  rejected), chains start from a few rejection samples.

Grasp prior.  The seed assumes that at a successful grasp the *closed
fingertips* lie inside an object, so the occupancy prior is about the point
between the fingertip pads, not the grasp frame's origin.  In this project a
grasp h = (x, q) puts the grasp (TCP) frame at x; for the Panda hand
(:class:`bayesgrasp.sim.gripper.PandaHand`) that frame sits at the palm centre
between the finger bases, +z approach, and the fingertips are at z = +0.05
(``finger_depth``).  The prior's point is therefore

    c(h) = x + d * R(q) e_z,   d = 0.05 m (:data:`PANDA_FINGERTIP_OFFSET`),

and :class:`OccupancyGraspPrior` is the density

    p(h | o = 1, P) = p(c(h) | o = 1, P) * U(q),    U uniform on S^1 or S^3.

For each fixed q the map x -> c is a translation (unit Jacobian), so this is
the push-forward of ``p(c | o = 1, P) x U(q)`` under (c, q) -> (c - d R(q) e_z, q):
normalised whenever the point prior is, and sampled exactly by drawing c and q
and moving back to the grasp frame.  A palm-centred prior (d = 0) puts the
hand inside the object and never succeeds (``docs/simulator-costs.md``).

4-DoF grasps are top-down: h = (x, cos a, sin a) on R^3 x S^1 with
R(q) = Rz(a) Rx(pi) (:func:`bayesgrasp.geometry.rotations.s1_to_top_down_quat_xyzw`),
so the approach axis is world -z and c = x - d e_z.  6-DoF grasps are
h = (x, quat_xyzw) on R^3 x S^3.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.distributions import Distribution, constraints

from bayesgrasp._checks import check_finite, check_last_dim, check_positive, check_tensor
from bayesgrasp.distributions.uniform import UniformBox, UniformSphere
from bayesgrasp.geometry.hand import PANDA_FINGER_DEPTH
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, R3S1, R3S3
from bayesgrasp.geometry.rotations import quat_xyzw_rotate
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "PANDA_FINGERTIP_OFFSET",
    "PriorExhaustedError",
    "LogOccupancy",
    "RejectionResult",
    "EnvelopeResult",
    "PriorHMCResult",
    "NormalizerEstimate",
    "OccupancyPointPrior",
    "OccupancyGraspPrior",
    "network_log_occupancy",
    "smooth_box_log_occupancy",
    "grasp_point",
]

PANDA_FINGERTIP_OFFSET: float = PANDA_FINGER_DEPTH
"""Distance (m) along the grasp frame's +z from the Panda TCP (palm centre) to
the closed fingertip pads (:data:`bayesgrasp.geometry.hand.PANDA_FINGER_DEPTH`,
``PandaHand.finger_depth``)."""



class PriorExhaustedError(RuntimeError):
    """The rejection sampler gave up: the occupancy is (almost) zero everywhere, the prior finds no matter.

    A RuntimeError, as before it had a type of its own; ``accepted`` and
    ``proposed`` are the counts when it stopped.
    """

    def __init__(self, message: str, *, accepted: int, proposed: int) -> None:
        super().__init__(message)
        self.accepted, self.proposed = int(accepted), int(proposed)


LogOccupancy = Callable[[torch.Tensor], torch.Tensor]
"""log p(o = 1 | x, P): points (N, 3) -> (N,), every value <= 0."""


@dataclass(frozen=True)
class RejectionResult:
    """Output of :meth:`OccupancyPointPrior.sample_rejection`.

    Attributes:
        samples: (n, 3) exact draws from p(x | o = 1, P).
        n_proposed: uniform proposals drawn in total.
        acceptance_rate: accepted / proposed; an unbiased estimate of Z.
        time_s: wall-clock seconds.
    """

    samples: torch.Tensor
    n_proposed: int
    acceptance_rate: float
    time_s: float


@dataclass(frozen=True)
class EnvelopeResult:
    """Output of :meth:`OccupancyPointPrior.sample_envelope`.

    Attributes:
        samples: (n, 3) draws from p(x | o = 1, P) (exact where the envelope bounds the occupancy).
        n_proposed: envelope proposals drawn in the final (violation-free) pass.
        n_grid: occupancy evaluations spent building the envelope.
        z_estimate: accepted / proposed x the envelope's mean over the box: an unbiased
            estimate of Z = E_U[p(o = 1 | x, P)].
        n_violations: proposals whose occupancy exceeded the envelope (each raised its
            cell's bound and restarted the pass); 0 when the first envelope held.
        time_s: wall-clock seconds.
        fell_back: the envelope was still violated after ``max_restarts`` passes, so the
            final pass ran under the flat bound 1 (plain rejection from the box: exact, slower).
    """

    samples: torch.Tensor
    n_proposed: int
    n_grid: int
    z_estimate: float
    n_violations: int
    time_s: float
    fell_back: bool = False


@dataclass(frozen=True)
class PriorHMCResult:
    """Output of :meth:`OccupancyPointPrior.sample_hmc`.

    Attributes:
        samples: (n_samples * n_chains, 3), kept states of all chains.
        chains: (n_samples, n_chains, 3), the same states per chain.
        acceptance_rate: mean Metropolis acceptance over the sampling phase.
        n_divergent: rejected non-finite / exploding trajectories (sampling phase).
        time_s: wall-clock seconds (initialisation and burn-in included).
    """

    samples: torch.Tensor
    chains: torch.Tensor
    acceptance_rate: float
    n_divergent: int
    time_s: float


@dataclass(frozen=True)
class NormalizerEstimate:
    """Monte Carlo estimate of Z = E_{U_B}[p(o = 1 | x, P)].

    Attributes:
        log_z: log of the sample mean.
        z: the sample mean.
        stderr: standard error of ``z``.
        n: number of uniform points used.
    """

    log_z: float
    z: float
    stderr: float
    n: int


def _check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def network_log_occupancy(network: Any, planes: Any) -> LogOccupancy:
    """log p(o = 1 | x, P) of a trained occupancy network for one encoded observation.

    Args:
        network: a :class:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork`
            (anything with ``log_occupancy(planes, x (1, M, 3)) -> (1, M)``).
        planes: its :class:`~bayesgrasp.perception.occupancy.FeaturePlanes` of
            batch size 1 (encode the observation once, query many points).

    Returns:
        A callable points (N, 3) -> (N,), differentiable in the points only (network and
        planes are constants; a network's ``log_occupancy_evaluator(planes)``, when it has one,
        gives the same values with a cheaper hand-written gradient).
    """
    if not callable(getattr(network, "log_occupancy", None)):
        raise TypeError(f"network needs a log_occupancy(planes, x) method, got {type(network).__name__}")
    if getattr(planes, "batch_size", None) != 1:
        raise ValueError(f"planes must hold exactly one observation, got batch size {getattr(planes, 'batch_size', None)}")
    dtype = planes.xy.dtype
    # A network with an inference evaluator (values equal, gradient to x by a hand-written backward).
    make = getattr(network, "log_occupancy_evaluator", None)
    evaluate = make(planes) if callable(make) else (lambda x: network.log_occupancy(planes, x))

    def log_occupancy(x: torch.Tensor) -> torch.Tensor:
        return evaluate(x.to(dtype).unsqueeze(0))[0].to(x.dtype)

    return log_occupancy


def smooth_box_log_occupancy(
    boxes: Sequence[tuple[Sequence[float], Sequence[float]]], *, sharpness: float = 0.002, peak: float = 1.0
) -> LogOccupancy:
    """An analytic occupancy: a smooth indicator of a union of axis-aligned boxes.

    ``p(o = 1 | x) = peak * (1 - prod_b (1 - s_b(x)))`` with
    ``s_b(x) = prod_axes sigmoid((half_b - |x - centre_b|) / sharpness)``, which
    is below ``peak`` <= 1 everywhere.  Used for tests and benchmarks where
    the exact answer must be known (no trained network involved).

    Args:
        boxes: (centre (3,), half_extents (3,)) per box, metres.
        sharpness: logistic width of the box walls, metres.
        peak: maximum occupancy in (0, 1].

    Returns:
        Callable points (N, 3) -> log occupancy (N,).
    """
    if len(boxes) == 0:
        raise ValueError("boxes must hold at least one (centre, half_extents) pair")
    check_positive(sharpness, "sharpness")
    if not (0.0 < float(peak) <= 1.0):
        raise ValueError(f"peak must be in (0, 1], got {peak!r}")
    centres = torch.tensor([list(map(float, c)) for c, _ in boxes], dtype=torch.float64)
    halves = torch.tensor([list(map(float, h)) for _, h in boxes], dtype=torch.float64)
    if centres.shape[-1] != 3 or halves.shape[-1] != 3:
        raise ValueError("every box needs a 3-vector centre and 3-vector half_extents")
    check_positive(halves, "half_extents")
    log_peak = math.log(float(peak))

    def log_occupancy(x: torch.Tensor) -> torch.Tensor:
        c = centres.to(x.dtype)
        hlf = halves.to(x.dtype)
        d = (hlf - (x[..., None, :] - c).abs()) / sharpness  # (N, nb, 3)
        log_s = torch.nn.functional.logsigmoid(d).sum(-1)  # (N, nb)
        # log(1 - prod_b (1 - s_b)) with log1p(-s_b) summed in log space.
        log_not = torch.log1p(-torch.exp(log_s).clamp(max=1.0 - 1e-12)).sum(-1)
        return log_peak + torch.log(-torch.expm1(log_not)).clamp(min=-1e4)

    return log_occupancy


class _PointTarget:
    """Unnormalised log p(x | o = 1, P) on Euclidean(3), for GeodesicHMC."""

    def __init__(self, prior: OccupancyPointPrior) -> None:
        self.prior = prior
        self.manifold: Manifold = Euclidean(3)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        return self.prior.log_prob_unnormalized(x)


class OccupancyPointPrior(Distribution):
    """p(x | o = 1, P) proportional to p(o = 1 | x, P) * Uniform(box), on R^3.

    Args:
        log_occupancy: callable points (N, 3) -> log p(o = 1 | x, P) (N,),
            values <= 0 (e.g. :func:`network_log_occupancy`).
        low, high: (3,) corners of the workspace box B (metres).
        log_normalizer: log Z if known (see :meth:`estimate_log_normalizer`);
            ``None`` leaves ``log_prob`` unnormalised (off by the constant
            ``-log Z``, which MAP and MCMC do not need).
        sampler: what :meth:`sample` uses: ``"rejection"`` (exact, default),
            ``"envelope"`` (rejection from a piecewise-constant envelope fitted on a coarse
            grid, :meth:`sample_envelope`; several times fewer occupancy evaluations) or ``"hmc"``.
        hmc_options: keyword arguments for :meth:`sample_hmc` when
            ``sampler="hmc"``.
    """

    arg_constraints: dict = {}
    has_rsample = False

    def __init__(
        self,
        log_occupancy: LogOccupancy,
        low: torch.Tensor | Sequence[float],
        high: torch.Tensor | Sequence[float],
        *,
        log_normalizer: float | None = None,
        sampler: str = "rejection",
        hmc_options: dict[str, Any] | None = None,
    ) -> None:
        if not callable(log_occupancy):
            raise TypeError(f"log_occupancy must be callable, got {type(log_occupancy).__name__}")
        low_t = low if isinstance(low, torch.Tensor) else torch.tensor(list(map(float, low)), dtype=torch.float64)
        high_t = high if isinstance(high, torch.Tensor) else torch.tensor(list(map(float, high)), dtype=torch.float64)
        check_last_dim(check_tensor(low_t, "low"), 3, "low")
        check_last_dim(check_tensor(high_t, "high"), 3, "high")
        if low_t.dim() != 1 or high_t.dim() != 1:
            raise ValueError(f"low and high must have shape (3,), got {tuple(low_t.shape)} and {tuple(high_t.shape)}")
        self.box = UniformBox(low_t, high_t)  # validates finiteness and high > low
        if log_normalizer is not None and not (isinstance(log_normalizer, (int, float)) and math.isfinite(log_normalizer) and log_normalizer <= 1e-9):
            raise ValueError(f"log_normalizer must be a finite number <= 0 (Z <= 1), got {log_normalizer!r}")
        if sampler not in ("rejection", "envelope", "hmc"):
            raise ValueError(f"sampler must be 'rejection', 'envelope' or 'hmc', got {sampler!r}")
        self.log_occupancy = log_occupancy
        self.log_normalizer = None if log_normalizer is None else float(log_normalizer)
        self.sampler = sampler
        self.hmc_options = dict(hmc_options or {})
        super().__init__(torch.Size(), torch.Size([3]), validate_args=False)

    @property
    def low(self) -> torch.Tensor:
        return self.box.low

    @property
    def high(self) -> torch.Tensor:
        return self.box.high

    @constraints.dependent_property(is_discrete=False, event_dim=1)
    def support(self) -> constraints.Constraint:
        return self.box.support

    @property
    def normalized(self) -> bool:
        """Whether ``log_prob`` includes ``-log Z``."""
        return self.log_normalizer is not None

    # ------------------------------------------------------------------ density
    def _log_occ(self, x: torch.Tensor) -> torch.Tensor:
        flat = x.reshape(-1, 3)
        lo = self.log_occupancy(flat)
        if not isinstance(lo, torch.Tensor) or lo.shape != flat.shape[:1]:
            got = tuple(lo.shape) if isinstance(lo, torch.Tensor) else type(lo).__name__
            raise ValueError(f"log_occupancy(points (N, 3)) must return shape (N,) = ({flat.shape[0]},), got {got}")
        return lo.to(x.dtype).reshape(x.shape[:-1])

    def log_prob_unnormalized(self, x: torch.Tensor) -> torch.Tensor:
        """log p(o = 1 | x, P) + log U_B(x): (*, 3) -> (*,), -inf outside the box."""
        x = check_tensor(x, "x")
        check_last_dim(x, 3, "x")
        check_finite(x, "x")
        inside = ((x >= self.low.to(x.dtype)) & (x <= self.high.to(x.dtype))).all(-1)
        # Clamp queries into B so the occupancy model never sees far-off points
        # (their value is masked to -inf anyway).
        xc = torch.minimum(torch.maximum(x, self.low.to(x.dtype)), self.high.to(x.dtype))
        lp = self._log_occ(xc) - self.box.log_volume.to(x.dtype)
        return torch.where(inside, lp, torch.full_like(lp, -math.inf))

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """log p(x | o = 1, P): (*, 3) -> (*,); exact up to ``-log Z`` unless ``normalized``."""
        lp = self.log_prob_unnormalized(value)
        return lp - self.log_normalizer if self.log_normalizer is not None else lp

    def estimate_log_normalizer(self, n: int = 65536, *, generator: SeedLike, batch_size: int = 16384) -> NormalizerEstimate:
        """Z = E_{U_B}[p(o = 1 | x, P)] by plain Monte Carlo with ``n`` uniform points."""
        _check_int(n, "n", 2)
        _check_int(batch_size, "batch_size", 1)
        g = torch_generator(generator)
        total, total_sq, done = 0.0, 0.0, 0
        with torch.no_grad():
            while done < n:
                m = min(batch_size, n - done)
                x = self.box.sample((m,), generator=g)
                p = torch.exp(self._log_occ(x)).to(torch.float64)
                total += float(p.sum())
                total_sq += float((p * p).sum())
                done += m
        z = total / n
        var = max(total_sq / n - z * z, 0.0) * n / (n - 1)
        if z <= 0.0:
            raise ValueError("the occupancy is 0 at every sampled point: the prior has (numerically) no mass")
        return NormalizerEstimate(math.log(z), z, math.sqrt(var / n), n)

    def with_log_normalizer(self, log_normalizer: float) -> OccupancyPointPrior:
        """A copy whose ``log_prob`` subtracts ``log_normalizer``."""
        return OccupancyPointPrior(
            self.log_occupancy, self.low, self.high, log_normalizer=log_normalizer,
            sampler=self.sampler, hmc_options=self.hmc_options,
        )

    # ----------------------------------------------------------------- sampling
    def sample_rejection(
        self, n: int, *, generator: SeedLike, batch_size: int = 8192, max_proposals: int = 10_000_000
    ) -> RejectionResult:
        """``n`` exact draws by rejection from the uniform box (bound M = 1).

        Raises:
            PriorExhaustedError: more than ``max_proposals`` proposals were
                needed (the occupancy is nearly zero everywhere); the message
                gives the acceptance seen so far.
        """
        _check_int(n, "n", 1)
        _check_int(batch_size, "batch_size", 1)
        _check_int(max_proposals, "max_proposals", 1)
        t0 = time.perf_counter()
        g = torch_generator(generator)
        kept: list[torch.Tensor] = []
        n_kept, proposed = 0, 0
        with torch.no_grad():
            while n_kept < n:
                if proposed >= max_proposals:
                    raise PriorExhaustedError(
                        f"rejection sampling accepted {n_kept} of {proposed} proposals "
                        f"(rate {n_kept / max(proposed, 1):.2e}); raise max_proposals or use sample_hmc",
                        accepted=n_kept, proposed=proposed,
                    )
                x = self.box.sample((batch_size,), generator=g)
                u = torch.rand(batch_size, generator=g, dtype=torch.float64)
                log_p = self._log_occ(x).to(torch.float64)
                if bool((log_p > 1e-6).any()):
                    raise ValueError("log_occupancy returned values > 0: an occupancy must be a probability <= 1")
                acc = torch.log(u) < log_p
                kept.append(x[acc])
                n_kept += int(acc.sum())
                proposed += batch_size
        samples = torch.cat(kept)[:n]
        return RejectionResult(samples, proposed, n_kept / proposed, time.perf_counter() - t0)

    def envelope(self, grid: int = 24, *, margin: float = 2.0, floor: float = 0.05,
                 batch_size: int = 16384) -> torch.Tensor:
        """A piecewise-constant bound of the occupancy on a ``grid^3`` partition of the box.

        The occupancy is read at the ``(grid + 1)^3`` cell corners; a cell's bound is
        ``min(1, margin * m + floor)`` with ``m`` the largest corner value of the cell and its 26
        neighbours (a 3-cell-wide window, so a surface between corners still raises the cells
        around it).  Not a proof of a bound for an arbitrary network (a feature thinner than a
        cell could peak between corners): :meth:`sample_envelope` checks every proposal.

        Returns:
            (grid, grid, grid) bounds in (0, 1], cell (i, j, k) spanning
            ``low + (i, j, k) * (high - low) / grid`` to the next corner.
        """
        _check_int(grid, "grid", 1)
        _check_int(batch_size, "batch_size", 1)
        if not (math.isfinite(margin) and margin >= 1.0):
            raise ValueError(f"margin must be >= 1, got {margin!r}")
        if not (math.isfinite(floor) and 0.0 < floor <= 1.0):
            raise ValueError(f"floor must be in (0, 1], got {floor!r}")
        low, high = self.low.to(torch.float64), self.high.to(torch.float64)
        axes = [torch.linspace(float(low[i]), float(high[i]), grid + 1, dtype=torch.float64) for i in range(3)]
        corners = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        with torch.no_grad():
            occ = torch.cat([torch.exp(self._log_occ(c.to(self.low.dtype))).to(torch.float64)
                             for c in torch.split(corners, batch_size)])
        occ = occ.reshape(1, 1, grid + 1, grid + 1, grid + 1)
        cell = torch.nn.functional.max_pool3d(occ, kernel_size=2, stride=1)  # (1, 1, G, G, G)
        window = torch.nn.functional.max_pool3d(cell, kernel_size=3, stride=1, padding=1)
        return (margin * window[0, 0] + floor).clamp(max=1.0)

    def sample_envelope(
        self, n: int, *, generator: SeedLike, grid: int = 24, margin: float = 2.0, floor: float = 0.05,
        batch_size: int = 4096, max_proposals: int = 10_000_000, max_restarts: int = 20,
        on_exhausted: str = "rejection",
    ) -> EnvelopeResult:
        """``n`` draws by rejection from the piecewise-constant :meth:`envelope`.

        A cell is chosen with probability proportional to its bound times its volume (all
        cells are equal), a point uniformly inside it, and accepted with probability
        occupancy / bound: exact whenever the bound holds, since the accepted points then
        have density proportional to the occupancy on the box.  A proposal whose occupancy
        exceeds its cell's bound is a violation: that cell's bound is raised to
        ``min(1, margin * occupancy + floor)`` and the pass restarts from nothing (so the
        returned draws all come from one pass under one envelope that held at every
        proposal of it).  With the default ``floor`` 0.05 the proposals cost about
        ``(mean bound) / Z`` per draw against ``1 / Z`` for :meth:`sample_rejection`
        (docs/BENCHMARKS.md section 12 measures both, and their agreement, on benchmark scenes).

        A network with peaks narrower than a cell can break the envelope pass after pass
        (a pile scene of seeds 2100272-2100275 did, in a generation run). After ``max_restarts`` violated passes,
        ``on_exhausted="rejection"`` (the default) runs the last pass under the flat bound 1,
        which is plain rejection from the box: still exact, only slower
        (:attr:`EnvelopeResult.fell_back` is set). ``"raise"`` raises instead.

        Raises:
            PriorExhaustedError: more than ``max_proposals`` proposals in one pass.
            RuntimeError: ``on_exhausted="raise"`` and the envelope was violated more than
                ``max_restarts`` times.
        """
        _check_int(n, "n", 1)
        _check_int(batch_size, "batch_size", 1)
        _check_int(max_proposals, "max_proposals", 1)
        _check_int(max_restarts, "max_restarts", 0)
        if on_exhausted not in ("rejection", "raise"):
            raise ValueError(f"on_exhausted must be 'rejection' or 'raise', got {on_exhausted!r}")
        t0 = time.perf_counter()
        g = torch_generator(generator)
        env = self.envelope(grid, margin=margin, floor=floor)
        fell_back = False
        n_grid = (grid + 1) ** 3
        low, high = self.low.to(torch.float64), self.high.to(torch.float64)
        size = (high - low) / grid
        dtype = self.low.dtype
        violations, restarts = 0, 0
        with torch.no_grad():
            while True:
                flat = env.reshape(-1)
                kept: list[torch.Tensor] = []
                n_kept, proposed, violated = 0, 0, False
                while n_kept < n:
                    if proposed >= max_proposals:
                        raise PriorExhaustedError(
                            f"envelope rejection accepted {n_kept} of {proposed} proposals "
                            f"(rate {n_kept / max(proposed, 1):.2e}); raise max_proposals or use sample_hmc",
                            accepted=n_kept, proposed=proposed,
                        )
                    idx = torch.multinomial(flat, batch_size, replacement=True, generator=g)
                    ijk = torch.stack([idx // (grid * grid), (idx // grid) % grid, idx % grid], dim=-1)
                    x = low + (ijk.to(torch.float64) + torch.rand(batch_size, 3, generator=g, dtype=torch.float64)) * size
                    x = torch.minimum(torch.maximum(x, low), high).to(dtype)
                    u = torch.rand(batch_size, generator=g, dtype=torch.float64)
                    log_p = self._log_occ(x).to(torch.float64)
                    if bool((log_p > 1e-6).any()):
                        raise ValueError("log_occupancy returned values > 0: an occupancy must be a probability <= 1")
                    bound = flat[idx]
                    p = torch.exp(log_p)
                    over = p > bound
                    if bool(over.any()):
                        violations += int(over.sum())
                        restarts += 1
                        if restarts > max_restarts:
                            if on_exhausted == "raise":
                                raise RuntimeError(
                                    f"the occupancy exceeded the envelope at {violations} proposals in {restarts} "
                                    "passes; use a finer grid, a larger margin or floor, or sampler='rejection'")
                            # An occupancy is <= 1, so the flat bound 1 cannot be violated.
                            env, fell_back = torch.ones_like(env), True
                        else:
                            raised = (margin * p[over] + floor).clamp(max=1.0)
                            flat = flat.scatter_reduce(0, idx[over], raised, reduce="amax")
                            env = flat.reshape(env.shape)
                        violated = True
                        break
                    acc = torch.log(u) < log_p - torch.log(bound)
                    kept.append(x[acc])
                    n_kept += int(acc.sum())
                    proposed += batch_size
                if not violated:
                    break
        samples = torch.cat(kept)[:n]
        z = n_kept / proposed * float(env.mean())
        return EnvelopeResult(samples, proposed, n_grid, z, violations, time.perf_counter() - t0, fell_back)

    def sample_hmc(
        self,
        n_samples: int,
        *,
        generator: SeedLike,
        n_chains: int = 32,
        burn_in: int = 100,
        step_size: float = 0.004,
        n_leapfrog: int = 10,
        jitter: float = 0.2,
        init: torch.Tensor | None = None,
        thin: int = 1,
    ) -> PriorHMCResult:
        """Geodesic HMC on Euclidean(3) with the box as hard support.

        Args:
            n_samples: states kept per chain.
            generator: the only randomness (initial rejection draws, momenta).
            n_chains: independent chains.
            burn_in: transitions discarded first.
            step_size, n_leapfrog, jitter: see
                :class:`~bayesgrasp.inference.hmc.GeodesicHMC`.
            init: (n_chains, 3) starting points inside the box with positive
                occupancy; default: ``n_chains`` rejection samples.
            thin: keep every ``thin``-th transition.
        """
        from bayesgrasp.inference.hmc import GeodesicHMC

        _check_int(n_samples, "n_samples", 1)
        _check_int(n_chains, "n_chains", 1)
        t0 = time.perf_counter()
        g = torch_generator(generator)
        if init is None:
            init = self.sample_rejection(n_chains, generator=g).samples
        else:
            init = check_tensor(init, "init")
            if init.dim() != 2 or init.shape[-1] != 3:
                raise ValueError(f"init must have shape (n_chains, 3), got {tuple(init.shape)}")
        hmc = GeodesicHMC(_PointTarget(self), step_size, n_leapfrog, jitter=float(jitter))
        res = hmc.sample(init, n_samples, burn_in=burn_in, thin=thin, generator=g)
        return PriorHMCResult(
            samples=res.samples.reshape(-1, 3),
            chains=res.samples,
            acceptance_rate=float(res.overall_acceptance),
            n_divergent=int(res.n_divergent),
            time_s=time.perf_counter() - t0,
        )

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = torch.Size(), generator: SeedLike | None = None) -> torch.Tensor:
        """Draws (*sample_shape, 3) with the configured ``sampler``."""
        if generator is None:
            raise TypeError("sample needs generator (an int seed or torch.Generator); bayesgrasp never uses the global RNG")
        shape = torch.Size(sample_shape)
        if math.prod(shape) == 0:  # e.g. a mixture component given no rows
            return self.low.new_zeros(*shape, 3)
        n = max(int(math.prod(shape)), 1)
        if self.sampler == "rejection":
            x = self.sample_rejection(n, generator=generator).samples
        elif self.sampler == "envelope":
            x = self.sample_envelope(n, generator=generator).samples
        else:
            opts = dict(self.hmc_options)
            chains = min(int(opts.pop("n_chains", 32)), n)
            per_chain = math.ceil(n / chains)
            x = self.sample_hmc(per_chain, generator=generator, n_chains=chains, **opts).chains
            # Interleave chains so a prefix of the draws mixes all chains.
            x = x.reshape(-1, 3)[:n]
        return x.reshape(*shape, 3)

    def __repr__(self) -> str:
        return f"OccupancyPointPrior(low={self.low.tolist()}, high={self.high.tolist()}, sampler={self.sampler!r})"


def grasp_point(h: torch.Tensor, offset: float = PANDA_FINGERTIP_OFFSET) -> torch.Tensor:
    """The prior's point c(h) = x + offset * R(q) e_z (closed-fingertip centre).

    Args:
        h: (*, 5) top-down grasps (x, cos a, sin a) or (*, 7) (x, quat_xyzw).
        offset: metres along the grasp frame's +z (approach) axis.

    Returns:
        (*, 3), differentiable in h.
    """
    h = check_tensor(h, "h")
    if h.dim() == 0 or h.shape[-1] not in (5, 7):
        raise ValueError(f"h must have shape (*, 5) or (*, 7), got {tuple(h.shape)}")
    x = h[..., :3]
    if offset == 0.0:
        return x
    if h.shape[-1] == 5:
        # Top-down: R = Rz(a) Rx(pi), approach axis = world -z whatever the angle.
        down = torch.tensor([0.0, 0.0, -1.0], dtype=h.dtype, device=h.device)
        return x + offset * down
    e_z = torch.tensor([0.0, 0.0, 1.0], dtype=h.dtype, device=h.device).expand(h.shape[:-1] + (3,))
    return x + offset * quat_xyzw_rotate(h[..., 3:], e_z)


class OccupancyGraspPrior(Distribution):
    """p(h | o = 1, P) = p(c(h) | o = 1, P) * Uniform(S^1 or S^3) (module docstring).

    Args:
        point_prior: the occupancy prior of the fingertip centre.
        dof: 4 (top-down, h on R^3 x S^1, D = 5) or 6 (R^3 x S^3, D = 7).
        fingertip_offset: d, metres from the grasp frame origin along +z to
            the point the prior is about (Panda: 0.05).
        orientation: 6-DoF only: the orientation factor instead of the uniform one, a
            distribution on S^3 with ``log_prob`` and ``sample(shape, generator)``, e.g.
            :class:`~bayesgrasp.distributions.approach.ApproachVonMisesFisher` (approach from above).
            ``None`` (default): uniform, p(h) = p(c(h)) / area(S^k).
    """

    arg_constraints: dict = {}
    has_rsample = False

    def __init__(self, point_prior: OccupancyPointPrior, dof: int, *, fingertip_offset: float = PANDA_FINGERTIP_OFFSET,
                 orientation: Distribution | None = None) -> None:
        if not isinstance(point_prior, OccupancyPointPrior):
            raise TypeError(f"point_prior must be an OccupancyPointPrior, got {type(point_prior).__name__}")
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        if not (isinstance(fingertip_offset, (int, float)) and math.isfinite(fingertip_offset) and fingertip_offset >= 0):
            raise ValueError(f"fingertip_offset must be a finite number >= 0, got {fingertip_offset!r}")
        self.point_prior = point_prior
        self.dof = dof
        self.fingertip_offset = float(fingertip_offset)
        if orientation is not None:
            if dof != 6:
                raise ValueError("an orientation prior applies to 6-DoF grasps (top-down ones approach straight down)")
            if not (callable(getattr(orientation, "log_prob", None)) and callable(getattr(orientation, "sample", None))):
                raise TypeError(f"orientation needs log_prob and sample, got {type(orientation).__name__}")
        self.uniform_orientation = orientation is None
        self.orientation = UniformSphere(1 if dof == 4 else 3, dtype=torch.float64) if orientation is None else orientation
        self.manifold: Manifold = R3S1() if dof == 4 else R3S3()
        super().__init__(torch.Size(), torch.Size([self.manifold.ambient_dim]), validate_args=False)

    def grasp_point(self, h: torch.Tensor) -> torch.Tensor:
        """c(h): (*, D) -> (*, 3)."""
        return grasp_point(h, self.fingertip_offset)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*, D) -> (*,): log p(c(h) | o = 1, P) - log area(S^k)."""
        h = check_tensor(value, "h")
        self.manifold.check_point(h, "h")
        if self.uniform_orientation:
            return self.point_prior.log_prob(self.grasp_point(h)) - self.orientation.log_area
        return self.point_prior.log_prob(self.grasp_point(h)) + self.orientation.log_prob(h[..., 3:]).to(h.dtype)

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = torch.Size(), generator: SeedLike | None = None) -> torch.Tensor:
        """(*sample_shape, D): c from the point prior, q uniform, x = c - d R(q) e_z."""
        if generator is None:
            raise TypeError("sample needs generator (an int seed or torch.Generator); bayesgrasp never uses the global RNG")
        g = torch_generator(generator)
        shape = torch.Size(sample_shape)
        c = self.point_prior.sample(shape, generator=g)
        q = self.orientation.sample(shape, generator=g).to(c.dtype)
        h0 = torch.cat([torch.zeros_like(c), q], dim=-1)
        # grasp_point(h0) is the offset vector alone (x = 0).
        return torch.cat([c - grasp_point(h0, self.fingertip_offset), q], dim=-1)

    def __repr__(self) -> str:
        extra = "" if self.uniform_orientation else f", orientation={self.orientation!r}"
        return f"OccupancyGraspPrior(dof={self.dof}, fingertip_offset={self.fingertip_offset}, {self.point_prior!r}{extra})"
