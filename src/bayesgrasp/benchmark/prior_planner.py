"""Prior-sampling planners: draw grasps from a prior and execute them without ranking.

Two baselines of the seed (its Table II "sampling strategies"):

- :class:`UniformPriorPlanner`, the seed's *uniform prior sample*: the point the
  prior is about is uniform in the workspace crop box and the orientation is
  uniform on S^3 (6-DoF) or a uniform yaw of a top-down grasp (4-DoF);
- :class:`OccupancyPriorPlanner`, the *occupancy prior sample* p_0(h | o, P):
  the point is drawn from p(x | o = 1, P) of the shipped occupancy network
  (exact rejection sampling, :class:`~bayesgrasp.distributions.occupancy_prior.OccupancyPointPrior`)
  with the same uniform orientations.

Both use the convention of :mod:`bayesgrasp.distributions.occupancy_prior`:
the prior is about the closed-fingertip centre ``c(h) = x + 0.05 R(q) e_z``
(``PANDA_FINGERTIP_OFFSET``; :class:`bayesgrasp.sim.gripper.PandaHand` has its
fingertips at grasp-frame z = +0.05), and the grasp frame's origin (palm
centre, the benchmark's :class:`~bayesgrasp.benchmark.planner.Grasp`
position) is ``x = c - 0.05 R(q) e_z``. The uniform planner is exactly the
occupancy planner with occupancy 1 everywhere, so the two differ only in the
point prior.

Scores: ``"uniform"`` gives each of the ``n_samples`` grasps ``1 / n`` (draw
order is kept: the first draw is executed); ``"occupancy"`` scores each grasp
by the occupancy at its fingertip centre (1 for the uniform prior) and sorts.

Randomness: each planner carries one ``torch.Generator`` seeded at
construction; :meth:`reseed` restarts it. The benchmark builds one planner per
round from the round's seed (``run_benchmark(make_planner, ...)``), so resumed
and fresh runs replay the same draws.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from bayesgrasp.benchmark.planner import Grasp, Observation, PlannerOutput
from bayesgrasp.distributions.occupancy_prior import (
    PANDA_FINGERTIP_OFFSET,
    OccupancyGraspPrior,
    OccupancyPointPrior,
    PriorExhaustedError,
    grasp_point,
    network_log_occupancy,
)
from bayesgrasp.geometry.hand import PANDA_MAX_OPENING
from bayesgrasp.geometry.rotations import s1_to_top_down_quat_xyzw
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW, N_POINTS
from bayesgrasp.rng import torch_generator

__all__ = [
    "MAX_OPENING",
    "OccupancyPriorPlanner",
    "PriorSamplingPlanner",
    "UniformPriorPlanner",
    "grasps_from_h",
]

#: Opening requested for every sampled grasp (the lift test spawns the Panda hand fully open).
MAX_OPENING: float = PANDA_MAX_OPENING


def _check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _check_seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise TypeError(f"seed must be an int >= 0 (seed 0 is a seed), got {seed!r}")
    return int(seed)


def grasps_from_h(h: torch.Tensor, scores: Sequence[float], planner: str = "") -> list[Grasp]:
    """Benchmark :class:`Grasp` objects from prior samples.

    Args:
        h: ``(n, 5)`` top-down grasps ``(x, cos a, sin a)`` (R = Rz(a) Rx(pi)) or
            ``(n, 7)`` ``(x, quat_xyzw)``; x is the grasp-frame origin (palm centre).
        scores: ``n`` scores in [0, 1].
        planner: name stored in each grasp.
    """
    if not isinstance(h, torch.Tensor) or h.dim() != 2 or h.shape[-1] not in (5, 7):
        got = tuple(h.shape) if isinstance(h, torch.Tensor) else type(h).__name__
        raise ValueError(f"h must be a tensor of shape (n, 5) or (n, 7), got {got}")
    if len(scores) != h.shape[0]:
        raise ValueError(f"scores has {len(scores)} entries for {h.shape[0]} grasps")
    h = h.detach().to(torch.float64)
    q = s1_to_top_down_quat_xyzw(h[:, 3:]) if h.shape[-1] == 5 else h[:, 3:]
    return [
        Grasp.from_pose(h[i, :3].numpy(), q[i].numpy(), MAX_OPENING, float(s), planner)
        for i, s in enumerate(scores)
    ]


class PriorSamplingPlanner:
    """Base class: sample ``n_samples`` grasps from a per-observation prior over h.

    Subclasses implement :meth:`point_prior` (the prior of the fingertip centre
    for one observation). The rest is shared: orientations uniform on S^1
    (top-down, ``dof=4``) or S^3 (``dof=6``), grasp frame moved back from the
    fingertip centre by ``fingertip_offset`` along the approach.

    Args:
        seed: int >= 0; seeds the planner's ``torch.Generator``.
        dof: 4 (top-down, uniform yaw) or 6 (uniform S^3).
        n_samples: grasps drawn per call (>= 1).
        score: ``"uniform"`` (1 / n, draw order) or ``"occupancy"`` (sorted by
            the occupancy at each fingertip centre).
        low, high: ``(3,)`` corners of the box the point prior lives on
            (default the protocol's crop volume).
        fingertip_offset: grasp frame origin to fingertip centre (m).
        max_proposals: rejection-sampling cap per call; an observation whose
            occupancy is almost zero everywhere then yields no grasp (the round
            ends with ``no_grasp``) instead of a near-endless loop.
    """

    name = "prior"

    def __init__(
        self,
        seed: int,
        *,
        dof: int = 6,
        n_samples: int = 1,
        score: str = "uniform",
        low: Sequence[float] = CROP_LOW,
        high: Sequence[float] = CROP_HIGH,
        fingertip_offset: float = PANDA_FINGERTIP_OFFSET,
        max_proposals: int = 2_000_000,
    ) -> None:
        self.seed = _check_seed(seed)
        self.max_proposals = _check_int(max_proposals, "max_proposals", 1)
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        self.dof = dof
        self.n_samples = _check_int(n_samples, "n_samples", 1)
        if score not in ("uniform", "occupancy"):
            raise ValueError(f"score must be 'uniform' or 'occupancy', got {score!r}")
        self.score = score
        self.low = torch.tensor([float(v) for v in low], dtype=torch.float64)
        self.high = torch.tensor([float(v) for v in high], dtype=torch.float64)
        if self.low.shape != (3,) or self.high.shape != (3,):
            raise ValueError(f"low and high must be 3 numbers, got {tuple(self.low.shape)} and {tuple(self.high.shape)}")
        if not (math.isfinite(fingertip_offset) and fingertip_offset >= 0):
            raise ValueError(f"fingertip_offset must be a finite number >= 0, got {fingertip_offset!r}")
        self.fingertip_offset = float(fingertip_offset)
        self.generator = torch_generator(self.seed)

    def reseed(self, seed: int) -> None:
        """Restart the planner's generator from ``seed`` (e.g. a round's seed)."""
        self.seed = _check_seed(seed)
        self.generator = torch_generator(self.seed)

    def point_prior(self, observation: Observation) -> OccupancyPointPrior:  # pragma: no cover - abstract
        """The prior of the fingertip centre for ``observation``."""
        raise NotImplementedError

    def grasp_prior(self, observation: Observation) -> OccupancyGraspPrior:
        """p(h | o = 1, P) of ``observation`` (dof and offset of this planner)."""
        return OccupancyGraspPrior(self.point_prior(observation), self.dof, fingertip_offset=self.fingertip_offset)

    def sample(self, observation: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """``(h (n, D), occupancy (n,))``: prior draws and the occupancy at their fingertip centres.

        Raises:
            bayesgrasp.planning.observation.EmptyObservationError: nothing to grasp (no object
                above the table, or the rejection sampler gave up: ``reason="no_occupancy"``).
        """
        from bayesgrasp.planning.planner import prior_exhausted

        prior = self.grasp_prior(observation)
        with torch.no_grad():
            # OccupancyGraspPrior.sample, with a cap on the rejection sampler's proposals.
            try:
                c = prior.point_prior.sample_rejection(
                    self.n_samples, generator=self.generator, max_proposals=self.max_proposals
                ).samples
            except PriorExhaustedError as err:
                raise prior_exhausted(err) from err
            q = prior.orientation.sample((self.n_samples,), generator=self.generator).to(c.dtype)
            offset = grasp_point(torch.cat([torch.zeros_like(c), q], dim=-1), self.fingertip_offset)
            h = torch.cat([c - offset, q], dim=-1)
            occ = torch.exp(prior.point_prior.log_occupancy(c)).clamp(0.0, 1.0).to(torch.float64)
        return h, occ

    def __call__(self, observation: Observation) -> PlannerOutput:
        """Sampled grasps for ``observation`` (see the class docstring for the scores)."""
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be an Observation, got {type(observation).__name__}")
        t0 = time.perf_counter()
        h, occ = self.sample(observation)
        if self.score == "occupancy":
            order = torch.argsort(-occ, stable=True)
            h, scores = h[order], occ[order].tolist()
        else:
            scores = [1.0 / self.n_samples] * self.n_samples
        grasps = grasps_from_h(h, scores, self.name)
        return PlannerOutput(tuple(grasps), np.asarray(scores, dtype=np.float64), time.perf_counter() - t0)


def _log_one(x: torch.Tensor) -> torch.Tensor:
    """log p(o = 1 | x) = 0: the uniform prior as the occupancy prior of a box full of matter."""
    return torch.zeros(x.shape[:-1], dtype=x.dtype)


class UniformPriorPlanner(PriorSamplingPlanner):
    """The seed's uniform prior sample: fingertip centre uniform in the crop box, uniform orientation.

    Ignores the observation (except that it must be one). ``dof=6`` (default)
    draws q uniformly on S^3; ``dof=4`` draws a uniform yaw of a top-down grasp.
    See :class:`PriorSamplingPlanner` for the arguments.
    """

    def __init__(self, seed: int, *, dof: int = 6, **kwargs: Any) -> None:
        super().__init__(seed, dof=dof, **kwargs)
        self.name = f"uniform{dof}"

    def point_prior(self, observation: Observation) -> OccupancyPointPrior:
        return OccupancyPointPrior(_log_one, self.low, self.high, log_normalizer=0.0)


class OccupancyPriorPlanner(PriorSamplingPlanner):
    """The occupancy prior sample p_0(h | o = 1, P) from a trained occupancy network.

    Per observation: the network input P (the dataset engine's point-cloud
    pipeline: crop, table removal, 3 mm voxels, views merged, resampled to
    ``n_points``; the resampling is seeded from the planner's generator), one
    encoding, then exact rejection sampling of the fingertip centre and a
    uniform orientation.

    Args:
        seed: int >= 0, the planner's generator.
        network: a ConvOccupancyNetwork (default :func:`bayesgrasp.models.load_default_occupancy`;
            pass one loaded network to many planners to avoid reloading it per round).
        dof: 4 (top-down, uniform yaw) or 6 (uniform S^3).
        n_points: size of the network's input cloud.
        **kwargs: see :class:`PriorSamplingPlanner`.
    """

    def __init__(
        self,
        seed: int,
        *,
        network: Any | None = None,
        dof: int = 4,
        n_points: int = N_POINTS,
        **kwargs: Any,
    ) -> None:
        super().__init__(seed, dof=dof, **kwargs)
        if network is None:
            from bayesgrasp.models import load_default_occupancy

            network = load_default_occupancy()
        if not callable(getattr(network, "encode", None)) or not callable(getattr(network, "log_occupancy", None)):
            raise TypeError(f"network needs encode() and log_occupancy() (a ConvOccupancyNetwork), got {type(network).__name__}")
        self.network = network
        self.n_points = _check_int(n_points, "n_points", 1)
        self.name = f"occupancy{dof}"

    def network_input(self, observation: Observation) -> np.ndarray:
        """``(n_points, 3)`` float32 network input P of ``observation`` (workspace frame).

        Raises:
            bayesgrasp.planning.observation.EmptyObservationError: nothing above the table.
        """
        rng_seed = int(torch.randint(0, 2**62, (1,), generator=self.generator))
        return observation.depth_views_only().point_cloud(self.n_points, rng=rng_seed)

    def point_prior(self, observation: Observation) -> OccupancyPointPrior:
        points = torch.from_numpy(self.network_input(observation)).unsqueeze(0)
        with torch.no_grad():
            planes = self.network.encode(points)
        return OccupancyPointPrior(network_log_occupancy(self.network, planes), self.low, self.high)

    def __call__(self, observation: Observation) -> PlannerOutput:
        from bayesgrasp.planning.observation import EmptyObservationError

        try:
            return super().__call__(observation)
        except EmptyObservationError:
            # Nothing to grasp: no object above the table, or no occupancy to sample (typed in sample()).
            return PlannerOutput((), np.zeros(0), 0.0)
