"""Plan grasps: MAP of p(h | S = 1, o = 1, P) by the seed's Ch. 10 recipe, plus posterior samples.

``plan(observation, model, generator=...)``:

1. build the :class:`~bayesgrasp.planning.posterior.GraspPosterior` (point
   cloud, occupancy planes and ratio embeddings computed once);
2. draw ``n_prior`` samples from the occupancy grasp prior (default 1000; the
   seed: 1800) and keep the ``k`` with the highest log posterior (default 10;
   the seed: 20);
3. run batched Riemannian optimisation (:func:`~bayesgrasp.inference.map.find_map`,
   50 steps by default; the seed: 100) from those; every start keeps the best point it
   has seen, its initial point included, so the plan's best value is never
   below the best of all the prior samples;
4. rank the starts' results, drop near-duplicates (``min_separation``) and
   report each as a :class:`~bayesgrasp.planning.grasp.Grasp`: pose in the world frame
   (``T_world_grasp``; the grasp/TCP frame of the gripper spec), score (the density
   relative to the best grasp's, ``exp(log_posterior - max)``), width (the gripper's
   opening: the planner does not predict a narrower pre-grasp width), log posterior, log ratio, log prior and
   p(S = 1 | h, obs) = r(S = 1 | h, obs) p(S = 1 | obs) with p(S = 1 | obs)
   estimated from prior samples
   (:meth:`~bayesgrasp.planning.posterior.GraspPosterior.estimate_success_rate`);
5. optionally (``n_posterior_samples > 0``) draw posterior samples by
   geodesic HMC with chains started at the optimised points.

``plan(..., amortised=head)`` replaces steps 2-3 by an amortised head distilled from the model's
own plans (:func:`plan_amortised`, :mod:`bayesgrasp.planning.amortised`): one forward pass on the
encoded observation proposes ranked grasps, the posterior scores them in one batch, and a few
optimiser steps (default 5) refine the best.

Wall times of every stage are in :attr:`GraspPlan.timing`.

Nothing to grasp is explicit: :func:`plan` raises
:class:`~bayesgrasp.planning.observation.EmptyObservationError` (a ValueError;
``reason`` names the case) when the observation holds no object above the
table, and when the occupancy network sees no matter so that the grasp prior
cannot be sampled (``reason="no_occupancy"``). A point cloud given instead of an
observation is checked first (:func:`~bayesgrasp.perception.pointcloud.validate_cloud`:
shape, dtype, finite values, metres, in the workspace) and must hold an object too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from bayesgrasp._checks import check_finite, trusted_values
from bayesgrasp.distributions.mode_mixture import ModeMixtureProposal
from bayesgrasp.distributions.occupancy_prior import PriorExhaustedError
from bayesgrasp.geometry.rotations import (
    quat_xyzw_angle,
    quat_xyzw_to_matrix,
    s1_to_top_down_quat_xyzw,
)
from bayesgrasp.geometry.transforms import check_transform
from bayesgrasp.inference.diagnostics import effective_sample_size
from bayesgrasp.inference.hmc import GeodesicHMC, HMCResult
from bayesgrasp.inference.imh import IMHResult, independence_mh
from bayesgrasp.inference.map import MAPResult, find_map
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.perception.pointcloud import TABLE_HEIGHT, validate_cloud
from bayesgrasp.perception.table import detect_objects
from bayesgrasp.planning.amortised import AmortisedHead
from bayesgrasp.planning.grasp import Grasp
from bayesgrasp.planning.observation import EmptyObservationError, Observation
from bayesgrasp.planning.posterior import (
    GraspModel,
    GraspPosterior,
    SuccessRateEstimate,
)
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "DEFAULT_STEPS",
    "Grasp",
    "GraspPlan",
    "check_point_cloud",
    "grasp_pose_workspace",
    "plan",
    "plan_amortised",
    "plan_posterior",
    "prior_exhausted",
]


def prior_exhausted(err: BaseException) -> EmptyObservationError | None:
    """The typed "nothing to grasp" error for the occupancy prior's rejection sampler giving up.

    :meth:`~bayesgrasp.distributions.occupancy_prior.OccupancyPointPrior.sample_rejection`
    raises :class:`~bayesgrasp.distributions.occupancy_prior.PriorExhaustedError` when the
    occupancy is (almost) zero everywhere; this turns it into the planner's
    observation-level error (callers re-raise the returned error ``from err``).
    Returns None for any other error.
    """
    if isinstance(err, PriorExhaustedError):
        return EmptyObservationError(
            f"nothing to grasp: the occupancy network sees (almost) no matter, the grasp prior cannot be sampled ({err})",
            reason="no_occupancy",
        )
    return None


def check_point_cloud(points: np.ndarray | torch.Tensor, name: str = "observation") -> np.ndarray:
    """Validate an (N, 3) cloud given to :func:`plan` in place of an observation.

    :func:`~bayesgrasp.perception.pointcloud.validate_cloud` (floating dtype, (N, 3),
    finite, metres, within 0.1 m of the workspace cube), then the observation's
    object test (:func:`~bayesgrasp.perception.table.detect_objects`, heights above
    the known table z = 0.05).

    Returns:
        ``(N, 3)`` numpy array (the input's dtype).

    Raises:
        TypeError, ValueError: a malformed cloud (the message says what is wrong).
        EmptyObservationError: the cloud holds no object above the table.
    """
    arr = validate_cloud(points, name)
    found = detect_objects(arr)
    if not found.found:
        raise EmptyObservationError(
            f"nothing to grasp: the {name} point cloud holds no object above the table z = {TABLE_HEIGHT}: "
            f"{found.describe()}", reason="nothing_to_grasp", detection=found,
        )
    return arr


@dataclass
class GraspPlan:
    """Result of :func:`plan`.

    Attributes:
        grasps: ranked grasps, best first (``grasps[0]`` is the MAP).
        map_result: the optimiser's full output (all k starts).
        prior_values: (n_prior,) log posterior of every prior sample drawn
            for initialisation (the plan's best value is >= their max); of an amortised plan
            (:func:`plan_amortised`), the log posterior of its candidate starts: the head's
            2 n_cells proposals, then (``prior_starts``) its prior draws.
        success_rate: the p(S = 1 | obs) estimate used.
        samples: (n, D) posterior samples (``posterior_sampler``: IMH or HMC), or None.
        hmc: the output of HMC when it drew the samples, else None.
        timing: seconds per stage ("posterior", "success_rate", "init",
            "optimise", "imh" or "hmc" (the sampler), "total"; amortised plans also "head").
        dof: 4 or 6.
        motion: with ``plan(..., arm=)``: the :class:`~bayesgrasp.planning.motion.GraspMotion`
            executing ``grasps[0]`` (None when no grasp is reachable); else None.
        reachability: with ``arm=``: the :class:`~bayesgrasp.planning.motion.ReachabilityLog`; else None.
    """

    grasps: list[Grasp]
    map_result: MAPResult
    prior_values: torch.Tensor
    success_rate: SuccessRateEstimate
    samples: torch.Tensor | None
    hmc: HMCResult | None
    timing: dict[str, float]
    dof: int
    posterior: GraspPosterior | None = field(default=None, repr=False)
    motion: Any = field(default=None, repr=False)
    reachability: Any = field(default=None, repr=False)
    #: the output of independence Metropolis-Hastings when it drew the samples, else None.
    imh: IMHResult | None = field(default=None, repr=False)

    @property
    def sampler(self) -> HMCResult | IMHResult | None:
        """Whichever sampler drew :attr:`samples` (None without samples)."""
        return self.imh if self.imh is not None else self.hmc

    @property
    def effective_sample_size(self) -> float:
        """The smallest per-coordinate ESS of :attr:`samples` (NaN without samples)."""
        if self.imh is not None:
            return self.imh.min_ess
        if self.hmc is None or self.hmc.samples.shape[0] < 4:
            return float("nan")
        ess = effective_sample_size(self.hmc.samples)
        ess = ess[torch.isfinite(ess)]
        return float(ess.min()) if ess.numel() else float("nan")

    @property
    def best(self) -> Grasp:
        return self.grasps[0]


#: ``imh_options`` keys that configure the proposal rather than the sampler.
_PROPOSAL_OPTIONS = ("position_scale", "rotation_concentration", "broad_scale", "defensive", "symmetric")


def grasp_pose_workspace(h: torch.Tensor) -> torch.Tensor:
    """T_workspace_grasp: h (*, 5) or (*, 7) -> (*, 4, 4) (float64).

    4-DoF h = (x, cos a, sin a) is the top-down grasp R = Rz(a) Rx(pi).
    """
    h = h.detach().to(torch.float64)
    if h.shape[-1] == 5:
        q = s1_to_top_down_quat_xyzw(h[..., 3:5])
    elif h.shape[-1] == 7:
        q = h[..., 3:7]
    else:
        raise ValueError(f"h must have shape (*, 5) or (*, 7), got {tuple(h.shape)}")
    T = torch.zeros(*h.shape[:-1], 4, 4, dtype=torch.float64)
    T[..., :3, :3] = quat_xyzw_to_matrix(q)
    T[..., :3, 3] = h[..., :3]
    T[..., 3, 3] = 1.0
    return T


def _distinct(points: torch.Tensor, dof: int, min_position: float, min_angle: float) -> list[int]:
    """Greedy: indices of ranked points at least min_position (m) or min_angle (rad) from all kept."""
    kept: list[int] = []
    for i in range(points.shape[0]):
        far = True
        for j in kept:
            dpos = float((points[i, :3] - points[j, :3]).norm())
            if dof == 4:
                dang = float(torch.arccos(torch.clamp((points[i, 3:5] * points[j, 3:5]).sum(), -1.0, 1.0)))
            else:
                dang = float(quat_xyzw_angle(points[i, 3:7], points[j, 3:7]))
            if dpos < min_position and dang < min_angle:
                far = False
                break
        if far:
            kept.append(i)
    return kept


class _SupportOnly:
    """The prior's support as a flat density: 0 where the prior is > 0, -inf elsewhere (MLE);
    with ``weight`` w > 0, w log p there instead (a tempered prior, p^w up to a constant)."""

    def __init__(self, prior: Any, weight: float = 0.0) -> None:
        self.prior = prior
        self.weight = float(weight)

    def log_prob(self, h: torch.Tensor) -> torch.Tensor:
        lp = self.prior.log_prob(h)
        inside = self.weight * lp if self.weight > 0 else torch.zeros_like(lp)
        return torch.where(torch.isfinite(lp), inside, lp)

    def sample(self, sample_shape: Any = (), generator: Any = None) -> torch.Tensor:
        return self.prior.sample(sample_shape, generator=generator)


def _check_avoid(avoid: Sequence[np.ndarray] | np.ndarray | None,
                 avoid_separation: Sequence[float]) -> tuple[np.ndarray | None, tuple[float, float]]:
    """``avoid`` as ``(M, 4, 4)`` world-frame poses (None when empty), ``avoid_separation`` checked."""
    try:
        sep = tuple(float(v) for v in avoid_separation)
    except (TypeError, ValueError):
        sep = ()
    if len(sep) != 2 or not all(math.isfinite(v) and v > 0 for v in sep):
        raise ValueError(f"avoid_separation must be (metres, radians), both > 0, got {avoid_separation!r}")
    if avoid is None or len(avoid) == 0:
        return None, (sep[0], sep[1])
    T = np.asarray(avoid, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    return check_transform(T, "avoid", batch=True), (sep[0], sep[1])


def near_poses(T_a: np.ndarray, T_b: np.ndarray, max_position: float, max_angle: float) -> np.ndarray:
    """``(K,)`` bool: is grasp ``T_a[i]`` within ``max_position`` (m) and ``max_angle`` (rad) of any ``T_b[j]``?

    A parallel-jaw grasp turned by pi about its approach axis (its z) is the same grasp, so the
    angle is the smaller of the two.  ``T_a``: ``(K, 4, 4)``, ``T_b``: ``(M, 4, 4)``, one frame.
    """
    dpos = np.linalg.norm(T_a[:, None, :3, 3] - T_b[None, :, :3, 3], axis=-1)
    R_rel = np.einsum("kji,mjl->kmil", T_a[:, :3, :3], T_b[:, :3, :3])  # R_a^T R_b
    cos = np.clip((np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    # R_a^T R_b Rz(pi): the trace changes sign on its first two diagonal entries
    tr_flip = -R_rel[..., 0, 0] - R_rel[..., 1, 1] + R_rel[..., 2, 2]
    cos_flip = np.clip((tr_flip - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(np.maximum(cos, cos_flip))
    return ((dpos < max_position) & (angle < max_angle)).any(axis=1)


def _ranked_grasps(posterior: GraspPosterior, result: MAPResult, success: SuccessRateEstimate, n_alternatives: int,
                   min_separation: tuple[float, float], avoid: np.ndarray | None = None,
                   avoid_separation: tuple[float, float] = (0.02, 0.35)) -> list[Grasp]:
    """The distinct ranked optimiser results as :class:`Grasp` objects (world frame, scores, probabilities).

    With ``avoid`` (``(M, 4, 4)`` world-frame poses) the results within ``avoid_separation`` of one
    of them (:func:`near_poses`) are moved after all the others, in their order, with score 0.
    """
    points, values = result.points, result.values
    demoted = torch.zeros(values.shape, dtype=torch.bool)
    if avoid is not None:
        T_world = posterior.T_world_workspace @ grasp_pose_workspace(points).numpy()
        near = torch.from_numpy(near_poses(T_world, avoid, *avoid_separation))
        order = torch.cat([torch.nonzero(~near).flatten(), torch.nonzero(near).flatten()])
        points, values, demoted = points[order], values[order], near[order]
    keep = _distinct(points, posterior.dof, *min_separation)[:n_alternatives]
    pts = points[keep]
    with torch.no_grad():
        log_r = posterior.log_ratio(pts, 1.0)
        log_p = posterior.log_prior(pts)
    # the optimised grasps' calibration (the model's optimum calibrator, when it has one)
    p_succ = posterior.success_probability(pts, success.success_rate, optimised=True) \
        if math.isfinite(success.success_rate) else torch.full((len(keep),), float("nan"))
    members = posterior.member_success_probabilities(pts, success.success_rate, optimised=True) \
        if math.isfinite(success.success_rate) else None
    spread = members.std(dim=0, unbiased=False) if members is not None else torch.full((len(keep),), float("nan"))
    T_ws = grasp_pose_workspace(pts).numpy()
    values = [float(values[idx]) for idx in keep]
    ranked = [math.isfinite(v) and not bool(demoted[idx]) for v, idx in zip(values, keep)]
    best = max((v for v, r in zip(values, ranked) if r), default=math.nan)
    grasps = []
    for i, log_posterior in enumerate(values):
        grasps.append(Grasp(
            T_world_grasp=posterior.T_world_workspace @ T_ws[i],
            width=posterior.max_opening,
            score=min(1.0, math.exp(log_posterior - best)) if ranked[i] else 0.0,
            success_probability=float(p_succ[i]),
            success_probability_spread=float(spread[i]),
            h=pts[i].clone(),
            log_posterior=log_posterior,
            log_ratio=float(log_r[i]),
            log_prior=float(log_p[i]),
        ))
    return grasps


#: Riemannian Adam steps of the full MAP planner per DoF (``plan_posterior(steps=None)``): the 4-DoF
#: posterior (R^3 x S^1) reaches its optimum in 15 (median 0.014 nat below 25 steps on 30 held-out
#: scenes, every scene within 0.1 nat; the same benchmark success on 300 paired pile rounds,
#: docs/BENCHMARKS.md 12.9), the 6-DoF one (R^3 x S^3) needs 25 (0.06 nat lost at 15).
DEFAULT_STEPS: dict[int, int] = {4: 15, 6: 25}


def plan_posterior(
    posterior: GraspPosterior,
    *,
    generator: SeedLike,
    objective: str = "posterior",
    prior_weight: float = 1.0,
    n_prior: int = 1000,
    k: int = 10,
    steps: int | None = None,
    method: str = "adam",
    step_sizes: float | Sequence[float] | None = None,
    normalize: bool = False,
    n_alternatives: int = 5,
    min_separation: tuple[float, float] = (0.01, 0.2),
    avoid: Sequence[np.ndarray] | np.ndarray | None = None,
    avoid_separation: Sequence[float] = (0.02, 0.35),
    n_success_samples: int | None = None,
    n_posterior_samples: int = 0,
    posterior_sampler: str = "imh",
    imh_options: dict[str, Any] | None = None,
    hmc_step_size: float | Sequence[float] = (0.004, 0.01),
    hmc_leapfrog: int = 20,
    hmc_burn_in: int = 100,
    extra_timing: dict[str, float] | None = None,
) -> GraspPlan:
    """MAP + ranked alternatives + optional HMC samples for a ready :class:`GraspPosterior`.

    Args:
        posterior: the grasp posterior of one observation.
        generator: the only randomness (prior draws, HMC).
        objective: ``"posterior"`` (MAP of p(h | S = 1, obs), default) or
            ``"ratio"`` (the seed's MLE baseline: argmax r(S = 1 | h, obs) over
            the prior's support, prior draws only as starting points).
        prior_weight: with ``objective="posterior"``, the exponent w of the prior in the
            optimised log r + w log p (default 1: the MAP; 0 is the ``"ratio"`` objective; in
            between a tempered prior, docs/BENCHMARKS.md section 11.8).  The reported
            ``log_posterior`` of each grasp is then that objective, and posterior samples, if
            asked for, are drawn from the tempered density r p^w.
        n_prior, k, steps: prior draws, optimised starts, optimiser steps; ``steps`` None
            (default) is :data:`DEFAULT_STEPS` for the posterior's DoF (15 for 4-DoF, 25 for
            6-DoF).  The defaults 1000 / 10 / 25 plan in about a quarter of the time of the
            seed's Ch. 10 recipe 1800 / 20 / 100; 1000 / 10 / 50 (the default before issue 16)
            had the same first-grasp success on held-out scenes (docs/BENCHMARKS.md, section 6),
            25 steps the same benchmark success on the same rounds (section 12), and for 4-DoF
            15 steps too (section 12.9; 6-DoF loses 0.06 nat of log posterior at 15); pass the
            seed's for the seed's.
        method, step_sizes, normalize: see :func:`~bayesgrasp.inference.map.find_map`;
            the default is Riemannian Adam with learning rates 0.008 m and
            0.005 rad (the seed's step sizes), whose steps do not scale with
            the magnitude of the learned log ratio (raw-gradient "gd" does).
        n_alternatives: grasps reported (distinct ones, best first).
        min_separation: (metres, radians): two results closer than both are
            the same grasp.
        avoid: None (default) or world-frame grasp poses ``(M, 4, 4)`` (e.g. the grasps that already
            failed on this scene): results within ``avoid_separation`` of one of them (metres and
            radians, a grasp turned by pi about its approach axis counting as the same) are ranked
            after all the others, with score 0, so the plan's best grasp is another one whenever
            the optimiser found another.  The benchmark's MAP planner passes the round's failed
            grasps with ``remember_failures=True``.
        avoid_separation: (metres, radians) of ``avoid`` (default (0.02, 0.35)).
        n_success_samples: fresh prior samples for p(S = 1 | obs); None (default)
            reuses the ``n_prior`` initial draws, which are prior samples too.
        n_posterior_samples: posterior samples in total (0: none).
        posterior_sampler: ``"imh"`` (default): independence Metropolis-Hastings from a
            mixture around the k optimised points, adapted on a pilot batch
            (:func:`~bayesgrasp.inference.imh.independence_mh`; exact, gradient-free, batched:
            ~20x faster than HMC here for the same effective sample size, docs/BENCHMARKS.md
            section 12); ``"hmc"``: geodesic HMC, chains started at the k optimised points,
            ``ceil(n / k)`` kept per chain (the seed's sampler).
        imh_options: :func:`~bayesgrasp.inference.imh.independence_mh` options
            (``n_chains`` 8, ``thin`` 4, ``burn_in`` 10, ``n_pilot`` 512, ``n_adapt`` 2) and
            :class:`~bayesgrasp.distributions.mode_mixture.ModeMixtureProposal` ones
            (``position_scale`` 0.01 m, ``rotation_concentration`` 200, ``broad_scale``,
            ``defensive``, ``symmetric``).
        hmc_step_size, hmc_leapfrog, hmc_burn_in: HMC settings (per
            factor: position m, rotation rad).
    """
    if not isinstance(posterior, GraspPosterior):
        raise TypeError(f"posterior must be a GraspPosterior, got {type(posterior).__name__}")
    if steps is None:
        steps = DEFAULT_STEPS.get(posterior.dof, 25)
    for name, value, low in (("n_prior", n_prior, 1), ("k", k, 1), ("steps", steps, 0), ("n_alternatives", n_alternatives, 1),
                             ("n_success_samples", 2 if n_success_samples is None else n_success_samples, 2),
                             ("n_posterior_samples", n_posterior_samples, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    if k > n_prior:
        raise ValueError(f"k ({k}) must not exceed n_prior ({n_prior})")
    if objective not in ("posterior", "ratio"):
        raise ValueError(f"objective must be 'posterior' or 'ratio', got {objective!r}")
    if isinstance(prior_weight, bool) or not isinstance(prior_weight, (int, float)) \
            or not (math.isfinite(prior_weight) and 0.0 <= prior_weight <= 1.0):
        raise ValueError(f"prior_weight must be a number in [0, 1], got {prior_weight!r}")
    if objective == "ratio":
        prior_weight = 0.0
    if posterior_sampler not in ("imh", "hmc"):
        raise ValueError(f"posterior_sampler must be 'imh' or 'hmc', got {posterior_sampler!r}")
    avoid_T, avoid_sep = _check_avoid(avoid, avoid_separation)
    t_total = time.perf_counter()
    timing: dict[str, float] = dict(extra_timing or {})
    g = torch_generator(generator)
    post = posterior.posterior
    if prior_weight != 1.0:
        post = Posterior(_SupportOnly(posterior.prior, prior_weight), post.log_ratio, posterior.manifold,
                         chunk_size=post.chunk_size)

    # Every posterior evaluation below is on points this function made (prior draws, retracted iterates):
    # their value checks are skipped (~9 % of a 6-DoF plan) and the result is checked once after.
    with trusted_values():
        t = time.perf_counter()
        try:
            theta0 = post.sample_prior(n_prior, generator=g)
        except PriorExhaustedError as err:
            raise prior_exhausted(err) from err
        with torch.no_grad():
            log_r1 = posterior.log_ratio(theta0, 1.0)
            # The objective at each draw, from the one ratio pass (the draws are in the prior's support).
            prior_values = log_r1 if prior_weight == 0.0 else log_r1 + prior_weight * posterior.log_prior(theta0)
        init = theta0[torch.topk(prior_values, k).indices]
        timing["init"] = time.perf_counter() - t

        t = time.perf_counter()
        # The initial draws are prior samples: reuse them (and their ratios) for p(S = 1 | obs)
        # unless a separate sample size is asked for.
        success = posterior.estimate_success_rate(samples=theta0, log_r1=log_r1) if n_success_samples is None \
            else posterior.estimate_success_rate(n_success_samples, generator=g)
        timing["success_rate"] = time.perf_counter() - t

        t = time.perf_counter()
        result = find_map(post, init, method=method, steps=steps, step_sizes=step_sizes, normalize=normalize) if method != "cg" \
            else find_map(post, init, method="cg", steps=steps)
        timing["optimise"] = time.perf_counter() - t

        grasps = _ranked_grasps(posterior, result, success, n_alternatives, min_separation, avoid_T, avoid_sep)
    check_finite(result.points, "the optimised grasps (a non-finite posterior value or gradient?)")

    samples = hmc_result = imh_result = None
    if n_posterior_samples > 0:
        t = time.perf_counter()
        finite = torch.isfinite(result.values)
        chains = result.points[finite]
        if posterior_sampler == "imh":
            opts = dict(imh_options or {})
            q_opts = {key: opts.pop(key) for key in _PROPOSAL_OPTIONS if key in opts}
            proposal = ModeMixtureProposal(post.manifold, chains, **q_opts)
            per_chain = math.ceil(n_posterior_samples / int(opts.get("n_chains", 8)))
            imh_result = independence_mh(post, proposal, per_chain, generator=g, **opts)
            samples = imh_result.samples.reshape(-1, chains.shape[-1])[:n_posterior_samples]
        else:
            per_chain = math.ceil(n_posterior_samples / chains.shape[0])
            sampler = GeodesicHMC(post, hmc_step_size, hmc_leapfrog)
            hmc_result = sampler.sample(chains, per_chain, burn_in=hmc_burn_in, generator=g)
            samples = hmc_result.samples.reshape(-1, chains.shape[-1])[:n_posterior_samples]
        timing[posterior_sampler] = time.perf_counter() - t
    timing["total"] = time.perf_counter() - t_total + timing.get("posterior", 0.0)
    return GraspPlan(grasps, result, prior_values, success, samples, hmc_result, timing, posterior.dof, posterior,
                     imh=imh_result)


def plan_amortised(
    posterior: GraspPosterior,
    head: AmortisedHead,
    *,
    generator: SeedLike,
    n_cells: int = 32,
    k: int = 10,
    steps: int = 5,
    method: str = "adam",
    step_sizes: float | Sequence[float] | None = None,
    n_alternatives: int = 5,
    min_separation: tuple[float, float] = (0.01, 0.2),
    avoid: Sequence[np.ndarray] | np.ndarray | None = None,
    avoid_separation: Sequence[float] = (0.02, 0.35),
    n_success_samples: int = 256,
    prior_starts: bool = True,
    extra_timing: dict[str, float] | None = None,
) -> GraspPlan:
    """Amortised MAP: the head's ranked proposals, scored by the posterior, optionally refined.

    1. one forward pass of ``head`` on the posterior's feature planes (:attr:`GraspPosterior.planes`,
       computed when the posterior was assembled): the ``n_cells`` best cells, each as a grasp and
       its turn by pi about the approach axis (``2 n_cells`` proposals,
       :meth:`~bayesgrasp.planning.amortised.AmortisedHead.propose`);
    2. their log posterior in one gradient-free batch; the ``k`` best of them and of the
       ``n_success_samples`` prior draws drawn for p(S = 1 | obs) (``prior_starts``) are kept;
    3. ``steps`` optimiser steps from those (:func:`~bayesgrasp.inference.map.find_map`, the full
       planner's Riemannian Adam; 0: none), every start keeping the best point it has seen;
    4. ranked, distinct grasps as in :func:`plan_posterior`.

    The head must have been distilled from the model of ``posterior`` (:func:`plan` checks this;
    here the caller is responsible). ``GraspPlan.prior_values`` holds the candidates' log posterior
    (the head's proposals first, then the prior draws when ``prior_starts``).

    Args:
        posterior: the grasp posterior of one observation, built by
            :meth:`GraspPosterior.from_model` (it carries the planes).
        head: the amortised head.
        generator: the only randomness (the prior draws for p(S = 1 | obs)).
        n_cells, k, steps: cells proposed, starts kept, optimiser steps.
        method, step_sizes: of :func:`~bayesgrasp.inference.map.find_map` (``"adam"`` or ``"gd"``).
        n_alternatives, min_separation, avoid, avoid_separation: as in :func:`plan_posterior`.
        n_success_samples: fresh prior draws for p(S = 1 | obs) (labelled ratios); 0 skips the
            estimate (success probabilities are then NaN; an unlabelled model's given rate is used
            without draws either way).
        prior_starts: let those ``n_success_samples`` prior draws compete with the head's
            proposals for the ``k`` starts (default True; drawn for an unlabelled model too: a
            mode the head's shortlist misses can still be found, at the cost of one prior pass
            on the draws); False: the head's proposals only, as before issue 16's third step
            (docs/BENCHMARKS.md section 12.8).

    Raises:
        TypeError: not a GraspPosterior / AmortisedHead, or a posterior without planes.
        ValueError: bad sizes, or a head of another DoF.
    """
    if not isinstance(posterior, GraspPosterior):
        raise TypeError(f"posterior must be a GraspPosterior, got {type(posterior).__name__}")
    if not isinstance(head, AmortisedHead):
        raise TypeError(f"head must be an AmortisedHead, got {type(head).__name__}")
    if posterior.planes is None:
        raise TypeError("plan_amortised needs a posterior built by GraspPosterior.from_model (it carries the planes)")
    if head.dof != posterior.dof:
        raise ValueError(f"the head is {head.dof}-DoF, the posterior {posterior.dof}-DoF")
    for name, value, low in (("n_cells", n_cells, 1), ("k", k, 1), ("steps", steps, 0),
                             ("n_alternatives", n_alternatives, 1), ("n_success_samples", n_success_samples, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    if n_cells > head.n_cells:
        raise ValueError(f"n_cells ({n_cells}) must not exceed the head's {head.n_cells} cells")
    if k > 2 * n_cells:
        raise ValueError(f"k ({k}) must not exceed the 2 n_cells = {2 * n_cells} proposals")
    if not isinstance(prior_starts, bool):
        raise TypeError(f"prior_starts must be a bool, got {prior_starts!r}")
    if n_success_samples == 1:
        raise ValueError("n_success_samples must be 0 or >= 2")
    if method not in ("adam", "gd"):
        raise ValueError(f"method must be 'adam' or 'gd', got {method!r}")
    avoid_T, avoid_sep = _check_avoid(avoid, avoid_separation)
    t_total = time.perf_counter()
    timing: dict[str, float] = dict(extra_timing or {})
    g = torch_generator(generator)
    post = posterior.posterior

    t = time.perf_counter()
    from bayesgrasp.nre.grasp_estimators import planes_to_tensor

    proposals, _ = head.propose(planes_to_tensor(posterior.planes), n_cells)
    timing["head"] = time.perf_counter() - t

    t = time.perf_counter()
    with torch.no_grad():
        values = posterior.log_prob(proposals).to(torch.float64)
    if not bool(torch.isfinite(values).any()):
        raise EmptyObservationError("nothing to grasp: every proposal of the amortised head has zero posterior density",
                                    reason="no_occupancy")
    timing["init"] = time.perf_counter() - t

    t = time.perf_counter()
    draws = draw_values = None
    estimate = n_success_samples > 0 and posterior.labelled
    if estimate or (prior_starts and n_success_samples > 0):
        # The prior draws of p(S = 1 | obs) (the same draws estimate_success_rate(n, generator=g)
        # would take) also compete as starts: their log posterior costs one prior pass more. An
        # unlabelled model needs no draws for the rate; with prior_starts it draws them as starts.
        try:
            draws = post.sample_prior(n_success_samples, generator=g)
        except PriorExhaustedError as err:
            raise prior_exhausted(err) from err
        with torch.no_grad():
            log_r1 = posterior.log_ratio(draws, 1.0)
            if prior_starts:
                draw_values = (log_r1 + posterior.log_prior(draws)).to(torch.float64)
    if estimate:
        success = posterior.estimate_success_rate(samples=draws, log_r1=log_r1)
    else:
        rate = float(posterior.success_rate) if posterior.success_rate is not None else float("nan")
        success = SuccessRateEstimate(rate, float("nan"), float("nan"), 0)
    timing["success_rate"] = time.perf_counter() - t

    t = time.perf_counter()
    candidates, candidate_values = proposals, values
    if draw_values is not None:
        candidates = torch.cat([proposals, draws.to(proposals.dtype)])
        candidate_values = torch.cat([values, draw_values])
    init = candidates[torch.topk(candidate_values, min(k, candidates.shape[0])).indices]
    timing["init"] += time.perf_counter() - t

    t = time.perf_counter()
    result = find_map(post, init, method=method, steps=steps, step_sizes=step_sizes)
    timing["optimise"] = time.perf_counter() - t

    grasps = _ranked_grasps(posterior, result, success, n_alternatives, min_separation, avoid_T, avoid_sep)
    timing["total"] = time.perf_counter() - t_total + timing.get("posterior", 0.0)
    return GraspPlan(grasps, result, candidate_values, success, None, None, timing, posterior.dof, posterior)


def plan(
    observation: Observation | np.ndarray | torch.Tensor,
    model: GraspModel,
    *,
    generator: SeedLike,
    prior_sampler: str = "envelope",
    approach_kappa: float | None = None,
    arm: Any = None,
    max_replans: int = 3,
    min_probability: float | None = None,
    amortised: AmortisedHead | None = None,
    **options: Any,
) -> GraspPlan:
    """Plan grasps for one observation with a trained :class:`GraspModel`.

    A three-finger :class:`~bayesgrasp.planning.multifinger.MultiFingerModel` (the seed's Ch. 7,
    ``bayesgrasp.models.load_default_three_finger_model()``) is planned by
    :func:`~bayesgrasp.planning.multifinger.plan_multifinger` instead (options ``n_prior``,
    ``cg_steps``), which returns a :class:`~bayesgrasp.planning.multifinger.HandPlan`; a
    :class:`~bayesgrasp.planning.scene6.Scene6Model` (the seed's Ch. 8,
    ``bayesgrasp.models.load_default_scene6_model()``) by
    :func:`~bayesgrasp.planning.scene6.plan_scene6` (a TSDF from the observation's views; options
    ``n_prior``, ``steps``, ``n_starts``, ``use_prior``), which returns a
    :class:`~bayesgrasp.planning.scene6.Scene6Plan`.

    Args:
        observation: depth view(s) + K + T_world_camera, or an (N, 3) point
            cloud in the workspace frame.
        model: occupancy network + ratio ensemble + prior settings.
        generator: int seed or torch.Generator; the only randomness (the
            point-cloud resampling seed is drawn from it too).
        prior_sampler: "envelope" (default: rejection from a grid envelope,
            checked at every proposal: several times fewer occupancy evaluations, the same law,
            docs/BENCHMARKS.md section 12), "rejection" (from the uniform box, exact) or "hmc".
        approach_kappa: None (default: the model's :attr:`GraspModel.approach_kappa`, 0 for the
            models shipped before it), 0 (uniform orientations) or, 6-DoF, the concentration of a
            von Mises-Fisher prior on the approach axis about straight down (a grasp from above is
            preferred; docs/BENCHMARKS.md 11.12); see :meth:`GraspPosterior.from_model`.
        arm: None (default: grasps for a free hand, as always) or a
            :class:`~bayesgrasp.planning.motion.MotionPlanner` (an arm in a world holding the
            scene; on a real robot ``MotionPlanner.from_observation(observation, arm_spec, hand)``,
            whose world is built from the observed cloud): then only grasps the arm can reach are returned, the first with its
            collision-free motion in :attr:`GraspPlan.motion`: ranked grasps without an IK
            solution are dropped, the others tried in order, moving on when a motion fails, at
            most ``max_replans`` times after the first (:func:`~bayesgrasp.planning.motion.first_reachable`);
            the grasps before the one chosen are dropped, those after it kept if IK reaches them.
            No reachable grasp: ``grasps == []`` and ``motion is None``.
        max_replans: with ``arm``: failed motions allowed after the first (default 3, the thesis').
        min_probability: None (default: every ranked grasp) or a probability in [0, 1]: grasps
            whose ``success_probability`` (the model's calibrated estimate when its checkpoint
            carries a calibrator) is below it are dropped before any motion is planned;
            ``grasps == []`` then means "no grasp worth trying" (the plan is still returned,
            with its ``success_rate``, so the caller can report how low the odds were).
        amortised: None (default: the full MAP planner, :func:`plan_posterior`) or an
            :class:`~bayesgrasp.planning.amortised.AmortisedHead` distilled from ``model``
            (e.g. ``bayesgrasp.models.load_amortised_head("amortised6_r1")``): amortised MAP,
            :func:`plan_amortised` (its options: ``n_cells``, ``k``, ``steps``, ...); a head of
            another model is refused (:class:`~bayesgrasp.planning.amortised.AmortisedModelMismatchError`).
        **options: see :func:`plan_posterior` (n_prior, k, steps, method,
            n_alternatives, n_posterior_samples, ...), or :func:`plan_amortised` with ``amortised``.

    Returns:
        :class:`GraspPlan` with ranked grasps (world frame) and timings (with ``arm``, also
        ``timing["motion"]``, included in ``timing["total"]``).

    Raises:
        EmptyObservationError: nothing to grasp (``err.reason``: ``"nothing_to_grasp"``,
            ``"no_points"``, ``"no_occupancy"``); catch it to report the empty case.
        TypeError, ValueError: a malformed observation or point cloud.
        AmortisedModelMismatchError: ``amortised`` was distilled from another model (a ValueError).
    """
    from bayesgrasp.planning.multifinger import MultiFingerModel, plan_multifinger
    from bayesgrasp.planning.scene6 import Scene6Model, plan_scene6

    if isinstance(model, MultiFingerModel):
        return plan_multifinger(observation, model, generator=generator, **options)
    if isinstance(model, Scene6Model):
        return plan_scene6(observation, model, generator=generator, **options)
    if isinstance(observation, (np.ndarray, torch.Tensor)):
        observation = check_point_cloud(observation)
    elif not isinstance(observation, Observation):
        raise TypeError(f"observation must be an Observation or an (N, 3) point cloud, got {type(observation).__name__}")
    if arm is not None:
        from bayesgrasp.planning.motion import MotionPlanner

        if not isinstance(arm, MotionPlanner):
            raise TypeError(f"arm must be a bayesgrasp.planning.motion.MotionPlanner, got {type(arm).__name__}")
        if isinstance(max_replans, bool) or not isinstance(max_replans, int) or max_replans < 0:
            raise ValueError(f"max_replans must be an int >= 0, got {max_replans!r}")
    if min_probability is not None and not (
            isinstance(min_probability, (int, float)) and not isinstance(min_probability, bool)
            and 0.0 <= float(min_probability) <= 1.0):
        raise ValueError(f"min_probability must be None or a probability in [0, 1], got {min_probability!r}")
    if amortised is not None:
        if not isinstance(amortised, AmortisedHead):
            raise TypeError(f"amortised must be an AmortisedHead or None, got {type(amortised).__name__}")
        amortised.check_model(model)
    g = torch_generator(generator)
    t = time.perf_counter()
    cloud_seed = int(torch.randint(0, 2**62, (1,), generator=g))
    posterior = GraspPosterior.from_model(model, observation, rng=cloud_seed, prior_sampler=prior_sampler,
                                          approach_kappa=approach_kappa)
    planner = plan_posterior if amortised is None else (
        lambda post, **kw: plan_amortised(post, amortised, **kw))
    result = planner(posterior, generator=g, extra_timing={"posterior": time.perf_counter() - t}, **options)
    if min_probability is not None:
        result = replace(result, grasps=[gr for gr in result.grasps
                                         if gr.success_probability >= float(min_probability)])
    if arm is None:
        return result
    return _restrict_to_arm(result, arm, int(torch.randint(0, 2**62, (1,), generator=g)), max_replans)


def _restrict_to_arm(result: GraspPlan, arm: Any, seed: int, max_replans: int) -> GraspPlan:
    """``result`` with only the grasps ``arm`` reaches, the first one's motion attached."""
    from bayesgrasp.planning.motion import first_reachable

    index, motion, log = first_reachable(arm, [gr.T_world_grasp for gr in result.grasps], seed=seed,
                                         max_replans=max_replans)
    kept = [] if index is None else [result.grasps[index]] + [
        gr for j, gr in enumerate(result.grasps) if j > index and log.ik_reachable[j]]
    timing = dict(result.timing)
    timing["motion"] = log.planning_time_s
    timing["total"] = timing["total"] + log.planning_time_s
    return replace(result, grasps=kept, timing=timing, motion=motion, reachability=log)
