"""MAP planners of the clutter benchmark: plan with a trained grasp model, execute the MAP grasp.

:class:`MAPPlanner` wraps :func:`bayesgrasp.planning.plan` in the benchmark's
planner protocol (``planner(observation) -> PlannerOutput``):

- the :class:`~bayesgrasp.planning.observation.Observation` is planned on without
  its views that have no valid pixel (they carry nothing);
- ``objective="posterior"`` (default) is the seed's MAP of p(h | S = 1, o = 1, P);
  ``objective="ratio"`` is its MLE baseline, argmax r(S = 1 | h, obs) over the
  prior's support; ``amortised=head`` plans the MAP by an
  :class:`~bayesgrasp.planning.amortised.AmortisedHead` distilled from the model
  (``map4-fast`` / ``map6-fast``, :func:`~bayesgrasp.planning.planner.plan_amortised`);
- the plan's ranked, distinct :class:`~bayesgrasp.planning.grasp.Grasp` objects (world
  frame, the gripper opening of the model as width) are returned named after the planner,
  each pose rounded once through its quaternion as the benchmark has always executed it
  (:func:`_executed_quat_xyzw`).

Scores: a benchmark score lies in [0, 1], a log posterior does not. Each
grasp's score is the plan's, ``exp(log_posterior - max log_posterior)``: the posterior
density relative to the MAP's (1 for the best grasp), which ranks exactly as the
log posterior does (for ``"ratio"``: the ratio relative to the best one). The
raw values and the stage timings of the last call are in :attr:`MAPPlanner.last_plan`;
each grasp's p(S = 1 | h, obs) estimate (calibrated when the model carries a
calibrator) travels as :attr:`Grasp.success_probability` into the logs (``p_success``).

Randomness: one ``torch.Generator`` seeded at construction feeds every plan
(the point-cloud resampling seed, the prior draws); :meth:`reseed` restarts
it. The benchmark builds one planner per round from the round's seed
(``run_benchmark(make_planner, ...)``) around one model loaded once.
"""

from __future__ import annotations

import inspect
import math
import time
from typing import Any

import numpy as np
import torch

from bayesgrasp.benchmark.planner import Grasp, Observation, PlannerOutput
from bayesgrasp.geometry.transforms import matrix_to_quat_xyzw
from bayesgrasp.planning.amortised import AmortisedHead
from bayesgrasp.planning.observation import EmptyObservationError
from bayesgrasp.planning.planner import GraspPlan, plan, plan_amortised, plan_posterior
from bayesgrasp.planning.posterior import GraspModel
from bayesgrasp.rng import torch_generator

__all__ = ["MAPPlanner", "planning_observation"]

#: Keyword options of :func:`~bayesgrasp.planning.planner.plan` a planner may set (``generator``
#: belongs to the planner, ``objective`` is its own argument, ``extra_timing`` is ``plan``'s).
_PLAN_OPTIONS = (frozenset(inspect.signature(plan_posterior).parameters) | {"prior_sampler", "approach_kappa"}) - {
    "posterior", "generator", "objective", "extra_timing"}
#: The same for the amortised planner (:func:`~bayesgrasp.planning.planner.plan_amortised`).
_AMORTISED_OPTIONS = (frozenset(inspect.signature(plan_amortised).parameters) | {"prior_sampler", "approach_kappa"}) - {
    "posterior", "head", "generator", "extra_timing"}


def planning_observation(observation: Observation) -> Observation:
    """What the MAP planner plans on: ``observation`` without its all-missing views.

    :meth:`~bayesgrasp.planning.observation.Observation.depth_views_only` after a type check.
    """
    if not isinstance(observation, Observation):
        raise TypeError(f"observation must be an Observation, got {type(observation).__name__}")
    return observation.depth_views_only()


class MAPPlanner:
    """Benchmark planner: MAP (or MLE) grasps of a :class:`~bayesgrasp.planning.posterior.GraspModel`.

    Args:
        model: the trained grasp model (occupancy network + ratio ensemble);
            load it once and share it between the per-round planners.
        seed: int >= 0; seeds the planner's ``torch.Generator``.
        objective: ``"posterior"`` (MAP) or ``"ratio"`` (MLE baseline).
        name: name in the logs (default ``map{dof}`` / ``mle{dof}``, ``map{dof}-fast`` with ``amortised``).
        amortised: None (the full MAP planner) or an
            :class:`~bayesgrasp.planning.amortised.AmortisedHead` distilled from ``model``: amortised
            MAP (:func:`~bayesgrasp.planning.planner.plan_amortised`; ``plan_options`` are then its
            options). A head of another model is refused here, before any round.
        remember_failures: False (default: every plan sees only its observation, as VGN's and
            GIGA's planners) or True: the grasps :meth:`report_outcome` reports failed in this
            round are passed to ``plan`` as ``avoid`` (a memory of the round; the benchmark builds
            one planner per round).
        **plan_options: passed to :func:`~bayesgrasp.planning.planner.plan`
            (``prior_sampler``, ``n_prior``, ``k``, ``steps``, ``method``, ``n_alternatives``,
            ``n_success_samples``, ``n_posterior_samples``, ...); default ``plan``'s
            1000 / 10 / 25 (the seed's recipe: ``n_prior=1800, k=20, steps=100``).

    Calling it on an observation with nothing to grasp (no object above the table,
    or an occupancy (almost) zero everywhere so that the prior cannot be sampled:
    :func:`~bayesgrasp.planning.planner.plan` raises
    :class:`~bayesgrasp.planning.observation.EmptyObservationError` for both)
    returns no grasp (the round ends with ``no_grasp``).
    """

    def __init__(
        self,
        model: GraspModel,
        *,
        seed: int,
        objective: str = "posterior",
        name: str | None = None,
        amortised: AmortisedHead | None = None,
        remember_failures: bool = False,
        **plan_options: Any,
    ) -> None:
        if not isinstance(model, GraspModel):
            raise TypeError(f"model must be a GraspModel, got {type(model).__name__}")
        if objective not in ("posterior", "ratio"):
            raise ValueError(f"objective must be 'posterior' or 'ratio', got {objective!r}")
        if amortised is not None:
            if not isinstance(amortised, AmortisedHead):
                raise TypeError(f"amortised must be an AmortisedHead or None, got {type(amortised).__name__}")
            if objective != "posterior":
                raise ValueError("an amortised planner plans the MAP (objective 'posterior')")
            amortised.check_model(model)
        if not isinstance(remember_failures, bool):
            raise TypeError(f"remember_failures must be a bool, got {remember_failures!r}")
        if remember_failures and "avoid" in plan_options:
            raise ValueError("remember_failures passes the round's failed grasps as avoid: give one or the other")
        known = _PLAN_OPTIONS if amortised is None else _AMORTISED_OPTIONS
        unknown = sorted(set(plan_options) - known)
        if unknown:
            raise TypeError(f"unknown plan option(s) {unknown}; known: {sorted(known)}")
        if name is not None and (not isinstance(name, str) or not name):
            raise TypeError(f"name must be a non-empty str or None, got {name!r}")
        self.model = model
        self.dof = int(model.dof)
        self.objective = objective
        self.plan_options = dict(plan_options)
        self.amortised = amortised
        self.name = name if name is not None else (
            f"{'map' if objective == 'posterior' else 'mle'}{self.dof}{'' if amortised is None else '-fast'}")
        self.seed = self._check_seed(seed)
        self.generator = torch_generator(self.seed)
        self.last_plan: GraspPlan | None = None
        self.remember_failures = remember_failures
        #: world-frame poses ``(4, 4)`` of the grasps reported failed (:meth:`report_outcome`), with ``remember_failures``
        self.failed: list[np.ndarray] = []

    @staticmethod
    def _check_seed(seed: object) -> int:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise TypeError(f"seed must be an int >= 0 (seed 0 is a seed), got {seed!r}")
        return int(seed)

    def reseed(self, seed: int) -> None:
        """Restart the planner's generator from ``seed`` (e.g. a round's seed) and forget the failed grasps."""
        self.seed = self._check_seed(seed)
        self.generator = torch_generator(self.seed)
        self.failed = []

    def report_outcome(self, grasp: Grasp, success: bool) -> None:
        """The executed ``grasp``'s outcome (the clutter benchmark reports every attempt of a round).

        With ``remember_failures`` a failed grasp's pose joins :attr:`failed`, and later plans rank
        the results near it last (``plan(..., avoid=...)``): the failure is evidence against that
        grasp in this scene, which the next observation, a fresh noisy view of a scene the failed
        grasp may barely have moved, does not carry.  Without it the outcome is ignored.
        """
        if self.remember_failures and not success:
            self.failed.append(np.array(grasp.T_world_grasp, dtype=np.float64))

    def plan(self, observation: Observation) -> GraspPlan:
        """The full :class:`~bayesgrasp.planning.planner.GraspPlan` of ``observation`` (advances the generator).

        Raises:
            EmptyObservationError: nothing observed above the table.
        """
        obs = planning_observation(observation)
        options = dict(self.plan_options)
        if self.failed:
            options["avoid"] = np.stack(self.failed)
        if self.amortised is not None:
            return plan(obs, self.model, generator=self.generator, amortised=self.amortised, **options)
        return plan(obs, self.model, generator=self.generator, objective=self.objective, **options)

    def __call__(self, observation: Observation) -> PlannerOutput:
        """Ranked grasps (world frame) for ``observation``; see the module docstring for the scores."""
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be an Observation, got {type(observation).__name__}")
        t0 = time.perf_counter()
        self.last_plan = None
        try:
            result = self.plan(observation)
        except EmptyObservationError:
            # Nothing to grasp (no object above the table, or no occupancy for the prior: plan() types both).
            return PlannerOutput((), np.zeros(0), time.perf_counter() - t0)
        self.last_plan = result
        kept = [g for g in result.grasps if math.isfinite(g.log_posterior)]
        if not kept:
            return PlannerOutput((), np.zeros(0), time.perf_counter() - t0)
        grasps = tuple(
            Grasp.from_pose(g.position, _executed_quat_xyzw(g.T_world_grasp), g.width, g.score, self.name,
                            _probability(g.success_probability),
                            success_probability_spread=g.success_probability_spread, h=g.h,
                            log_posterior=g.log_posterior, log_ratio=g.log_ratio, log_prior=g.log_prior)
            for g in kept
        )
        return PlannerOutput(grasps, np.array([g.score for g in grasps]), time.perf_counter() - t0)


def _executed_quat_xyzw(T_world_grasp: np.ndarray) -> np.ndarray:
    """``(4,)`` the quaternion through which the benchmark executes a planned pose ``(4, 4)``.

    The benchmark has always executed a MAP grasp as the rotation of this quaternion (the
    torch :func:`~bayesgrasp.geometry.transforms.matrix_to_quat_xyzw`, then
    :func:`~bayesgrasp.geometry.transforms.quat_xyzw_to_matrix_np` in
    :meth:`~bayesgrasp.planning.grasp.Grasp.from_pose`), which differs from the plan's own
    rotation in the last bits. Lift outcomes are chaotic in those bits (executing the plan's
    matrix as is changes the map6 log of benchmark seed 0 from round 1, attempt 3 on), so this
    rounding is kept until the benchmark's logs are re-baselined.
    """
    return matrix_to_quat_xyzw(torch.from_numpy(np.array(T_world_grasp[:3, :3], dtype=np.float64))).numpy()


def _probability(p: float) -> float:
    """A success probability for the logs: clipped into [0, 1], NaN kept."""
    return p if math.isnan(p) else min(1.0, max(0.0, float(p)))
