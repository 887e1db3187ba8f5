"""The grasp posterior of one observation: p(h | S = 1, o = 1, P) ~ r(S = 1 | h, o, P) p(h | o = 1, P).

:class:`GraspModel` bundles what a planner needs (one checkpoint): the
occupancy network, a ratio estimator or ensemble over h
(:mod:`bayesgrasp.nre.grasp_estimators`), the DoF, the prior's workspace box
and fingertip offset, and the gripper opening.  :class:`GraspPosterior`
encodes one observation once (point cloud -> feature planes -> every
member's embedding) and exposes the :class:`~bayesgrasp.inference.posterior.Posterior`
that MAP, HMC and the benchmark consume.

Why a ratio trained on proposal data still gives the posterior under the stated prior
-------------------------------------------------------------------------------------
Data are (h_i, S_i, obs_i) with h ~ q(h | obs) (a proposal, e.g. mixed with
surface-normal grasps or a previous round's posterior) and S ~ p(S | h, obs),
the simulator, which does not care who proposed h.  The stated prior is
p(h | obs) (here the occupancy prior).  For any function f,

    E_{q(h|obs) p(S|h,obs)} [ w(h) f(h, S) ] = E_{p(h|obs) p(S|h,obs)} [ f(h, S) ],
    w(h) = p(h | obs) / q(h | obs),

as long as q > 0 wherever p > 0.  The labelled NRE loss
(:class:`~bayesgrasp.nre.losses.LabelledNRELoss`) is a sum of such
expectations - the joint term over (h, S, obs) and the negative term over
(h', S, obs) with h' another grasp of the same scene, weighted by w(h) w(h')
- so with the importance weights its expectation, and hence its minimiser,
is the loss one would have on prior data.  The Bayes-optimal classifier of
prior data has logit

    log r(S | h, obs) = log p(S | h, obs) - log p_p(S | obs),
    p_p(S | obs) = integral p(S | h, obs) p(h | obs) dh,

and therefore

    r(S = 1 | h, obs) p(h | obs) = p(S = 1 | h, obs) p(h | obs) / p_p(S = 1 | obs) = p(h | S = 1, obs)

exactly, for the stated prior p.  What the weights buy, concretely: with the
labelled loss and within-scene negatives, q(h | obs) appears in both the
joint and the negative pairs, so an *unweighted* fit on q-data has the optimum
log p(S | h, obs) - log p_q(S | obs): the same function of h up to a constant,
hence the same posterior shape, but calibrated to the proposal (E_p[r] =
p_p(S) / p_q(S) != 1, and r p_p(S) is then not p(S | h)).  The weighted fit is
calibrated to the stated prior (E_p[r(S | h)] = 1), which the success
probabilities below and any mixing of rounds or proposals rely on; with
finite capacity it also spends its accuracy where the prior, not the
proposal, puts mass.  ``tests/planning/test_posterior.py`` checks the loss
identity above directly, trains a small classifier on q-data of an analytic
1-D problem with the weights and compares the implied posterior and
E_p[r] with the exact ones (and, marked slow, shows the unweighted fit's
constant is p_p(S) / p_q(S)).

The same argument for the theta = h formulation (the shipped models)
-------------------------------------------------------------------
:func:`bayesgrasp.planning.training.positive_loss` contrasts successful grasps
of a scene (h ~ q(h | S = 1, obs) = q(h) p(S = 1 | h, obs) / q(S = 1 | obs))
with any grasp of it (h ~ q(h | obs)), each weighted by w = p / q and
normalised.  Weighted, the two sides are p(h | S = 1, obs) and p(h | obs)
(the normalisers q(S = 1 | obs) and the weights' own mean cancel in the
self-normalisation), so the optimal logit is log p(h | S = 1, obs) - log
p(h | obs) = log r(S = 1 | h, obs) for the stated prior p, and
r p = p(h | S = 1, obs) again.  Unweighted, it is log r for the proposal's
conditional instead: p(S = 1 | h) / q(S = 1 | obs) — again only a constant
away in h, so MAP and HMC are unaffected, but then E_p[r] != 1.

Estimating p(S = 1 | h, obs)
----------------------------
The ratio alone does not fix the success probability: p(S = 1 | h, obs) =
r(S = 1 | h, obs) p(S = 1 | obs).  The marginal p(S = 1 | obs) is, by
definition, the prior mean of p(S = 1 | h, obs); but E_prior[r(S | h)] = 1 for
each S, so it cannot be read off r(S = 1 | .) alone.  A labelled estimator
also gives r(S = 0 | h), and for every h, r(1 | h) p + r(0 | h) (1 - p) = 1
at the true p = p(S = 1 | obs).  :meth:`GraspPosterior.estimate_success_rate`
solves this identity in the least-squares sense over prior samples,

    p = sum_i (r1_i - r0_i)(1 - r0_i) / sum_i (r1_i - r0_i)^2,   clipped to [0, 1],

and reports p(S = 1 | h, obs) = r1 p / (r1 p + r0 (1 - p)) (a probability for
any learned ratios; equal to r1 p when the identity holds).  It also reports
the prior mean of that p(S = 1 | h, obs), which equals p for calibrated
ratios - a cheap self-check.  An unlabelled estimator (theta = h) needs the
marginal from elsewhere: pass ``success_rate`` (e.g. the training data's
positive rate under the prior), and p(S = 1 | h) = min(1, r p).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from bayesgrasp.distributions.approach import ApproachVonMisesFisher
from bayesgrasp.distributions.occupancy_prior import (
    PANDA_FINGERTIP_OFFSET,
    OccupancyGraspPrior,
    OccupancyPointPrior,
    network_log_occupancy,
)
from bayesgrasp.geometry.hand import PANDA_MAX_OPENING
from bayesgrasp.geometry.manifolds import Manifold
from bayesgrasp.inference.calibration import Calibrator, as_calibrator
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.inference.sir import SIRResult, sampling_importance_resampling
from bayesgrasp.models.checkpoint import (
    module_from_config,
    module_to_config,
    register_checkpointable,
)
from bayesgrasp.nre.grasp_estimators import planes_to_tensor
from bayesgrasp.nre.losses import LabelledNRELoss
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW, N_POINTS
from bayesgrasp.planning.observation import Observation
from bayesgrasp.rng import NumpySeedLike, SeedLike, torch_generator

__all__ = ["GraspModel", "GraspPosterior", "SuccessRateEstimate"]


def _check_approach_kappa(kappa: object, dof: int) -> None:
    if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or not (math.isfinite(kappa) and kappa >= 0):
        raise ValueError(f"approach_kappa must be a finite number >= 0, got {kappa!r}")
    if kappa > 0 and dof != 6:
        raise ValueError("approach_kappa applies to 6-DoF models (top-down grasps approach straight down)")


@register_checkpointable("GraspModel")
class GraspModel(nn.Module):
    """Occupancy network + ratio (ensemble) + prior settings: everything ``plan`` needs.

    Args:
        occupancy: a :class:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork`
            (``encode(points (1, N, 3)) -> FeaturePlanes``, ``log_occupancy``).
        ratio: a :class:`~bayesgrasp.nre.grasp_estimators.GraspRatioEstimator`
            or a :class:`~bayesgrasp.nre.ensembles.RatioEnsemble` of them
            (``embed_x`` / ``forward_embedded`` on stacked planes).
        dof: 4 or 6; must match the ratio's.
        labelled: the ratio's theta is [h, S] (True) or h (False).
        prior_low, prior_high: box of the prior's point (the fingertip centre), m.
        fingertip_offset: d of that point along the grasp frame's +z, m.
        n_points: size of the point cloud P.
        max_opening: gripper opening reported as each grasp's width, m.
        success_rate: p(S = 1 | obs) for unlabelled ratios (else None).
        calibrator: optional fitted :class:`~bayesgrasp.inference.calibration.Calibrator` (or its
            ``to_dict()``), stored in the checkpoint's config, applied to every p(S = 1 | h, obs)
            reported (:meth:`GraspPosterior.success_probability`); None: the raw estimate.
        optimum_calibrator: optional calibrator of the grasps the planner optimised (the MAP and
            its ranked alternatives, ``success_probability(..., optimised=True)``), fitted on the
            outcomes of such grasps: a local maximum of the learned ratio is where it is most
            over-confident (the winner's curse; docs/BENCHMARKS.md section 11.7), so a map fitted
            on prior and posterior draws does not hold there.  None: ``calibrator`` for them too.
        approach_kappa: 6-DoF: the concentration of the approach prior the model plans with by
            default (:class:`~bayesgrasp.distributions.approach.ApproachVonMisesFisher`; 0: uniform
            orientations, every model before issue 13's classifier round). Part of the model because
            a ratio is paired with the prior it was selected with; ``plan(..., approach_kappa=)``
            overrides it.
    """

    def __init__(
        self,
        occupancy: nn.Module,
        ratio: nn.Module,
        dof: int,
        *,
        labelled: bool = True,
        prior_low: Sequence[float] = CROP_LOW,
        prior_high: Sequence[float] = CROP_HIGH,
        fingertip_offset: float = PANDA_FINGERTIP_OFFSET,
        n_points: int = N_POINTS,
        max_opening: float = PANDA_MAX_OPENING,
        success_rate: float | None = None,
        calibrator: Calibrator | dict[str, Any] | None = None,
        optimum_calibrator: Calibrator | dict[str, Any] | None = None,
        approach_kappa: float = 0.0,
    ) -> None:
        super().__init__()
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        _check_approach_kappa(approach_kappa, dof)
        for name, mod in (("occupancy", occupancy), ("ratio", ratio)):
            if not isinstance(mod, nn.Module):
                raise TypeError(f"{name} must be an nn.Module, got {type(mod).__name__}")
        if not callable(getattr(occupancy, "encode", None)) or not callable(getattr(occupancy, "log_occupancy", None)):
            raise TypeError("occupancy needs encode(points) and log_occupancy(planes, x) (a ConvOccupancyNetwork)")
        if not callable(getattr(ratio, "embed_x", None)) or not callable(getattr(ratio, "forward_embedded", None)):
            raise TypeError("ratio needs embed_x and forward_embedded (a GraspRatioEstimator or RatioEnsemble of them)")
        members = list(getattr(ratio, "members", [ratio]))
        for m in members:
            if getattr(m, "dof", dof) != dof:
                raise ValueError(f"ratio estimator has dof {m.dof}, the model {dof}")
            if getattr(m, "labelled", labelled) != labelled:
                raise ValueError(f"ratio estimator has labelled={m.labelled}, the model labelled={labelled}")
        if len(prior_low) != 3 or len(prior_high) != 3 or not all(h > lo for lo, h in zip(prior_low, prior_high)):
            raise ValueError(f"prior_low/prior_high must be 3 numbers each with high > low, got {prior_low!r}, {prior_high!r}")
        if not (math.isfinite(fingertip_offset) and fingertip_offset >= 0):
            raise ValueError(f"fingertip_offset must be finite and >= 0, got {fingertip_offset!r}")
        if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 1:
            raise ValueError(f"n_points must be a positive int, got {n_points!r}")
        if not (math.isfinite(max_opening) and max_opening > 0):
            raise ValueError(f"max_opening must be finite and > 0, got {max_opening!r}")
        if success_rate is not None and not (0.0 < float(success_rate) <= 1.0):
            raise ValueError(f"success_rate must be in (0, 1] or None, got {success_rate!r}")
        if not labelled and success_rate is None:
            raise ValueError("an unlabelled ratio (theta = h) needs success_rate = p(S = 1 | obs) to report p(S = 1 | h)")
        self.occupancy = occupancy
        self.ratio = ratio
        self.dof = dof
        self.labelled = bool(labelled)
        self.prior_low = tuple(float(v) for v in prior_low)
        self.prior_high = tuple(float(v) for v in prior_high)
        self.fingertip_offset = float(fingertip_offset)
        self.n_points = n_points
        self.max_opening = float(max_opening)
        self.success_rate = None if success_rate is None else float(success_rate)
        self.calibrator = as_calibrator(calibrator)
        self.optimum_calibrator = as_calibrator(optimum_calibrator)
        self.approach_kappa = float(approach_kappa)

    def get_config(self) -> dict[str, Any]:
        return {
            "occupancy": module_to_config(self.occupancy),
            "ratio": module_to_config(self.ratio),
            "dof": self.dof,
            "labelled": self.labelled,
            "prior_low": list(self.prior_low),
            "prior_high": list(self.prior_high),
            "fingertip_offset": self.fingertip_offset,
            "n_points": self.n_points,
            "max_opening": self.max_opening,
            "success_rate": self.success_rate,
            **({} if self.calibrator is None else {"calibrator": self.calibrator.to_dict()}),
            **({} if self.optimum_calibrator is None else {"optimum_calibrator": self.optimum_calibrator.to_dict()}),
            # Left out at 0: the configs (and checksums) of the models shipped before it stay the same.
            **({} if self.approach_kappa == 0.0 else {"approach_kappa": self.approach_kappa}),
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> GraspModel:
        cfg = dict(config)
        occ = module_from_config(cfg.pop("occupancy"))
        ratio = module_from_config(cfg.pop("ratio"))
        return cls(occ, ratio, cfg.pop("dof"), **cfg)


@dataclass(frozen=True)
class SuccessRateEstimate:
    """p(S = 1 | obs) from the ratio (module docstring).

    Attributes:
        success_rate: p, the least-squares solution of r1 p + r0 (1 - p) = 1
            (or the given ``success_rate`` for unlabelled ratios).
        prior_mean: the prior mean of the reported p(S = 1 | h, obs) (after the model's
            calibrator, when it has one): the scene's success probability consistent with
            the per-grasp ones; equals ``success_rate`` for calibrated ratios.
        residual: root-mean-square of r1 p + r0 (1 - p) - 1 over the samples
            (0 for exact ratios; NaN for unlabelled ratios).
        n: prior samples used.
    """

    success_rate: float
    prior_mean: float
    residual: float
    n: int


class GraspPosterior:
    """p(h | S = 1, o = 1, P) for one observation, built from its parts.

    Args:
        prior: density over h with ``log_prob`` and ``sample(shape, generator)``
            (usually :class:`~bayesgrasp.distributions.occupancy_prior.OccupancyGraspPrior`).
        log_ratio_fn: ``(h (*, D), S) -> log r(S | h, obs) (*,)`` for S in
            {0, 1} (S = 0 may raise for unlabelled ratios).
        manifold: R^3 x S^1 or R^3 x S^3.
        dof: 4 or 6.
        T_world_workspace: (4, 4) workspace pose in the world (reports).
        max_opening: reported grasp width, m.
        labelled: whether ``log_ratio_fn`` can evaluate S = 0.
        success_rate: p(S = 1 | obs) to use instead of the estimate (needed
            when not ``labelled``).
        points: (N, 3) the point cloud used, if any (for figures).
    """

    def __init__(
        self,
        prior: Any,
        log_ratio_fn: Callable[[torch.Tensor, float], torch.Tensor],
        manifold: Manifold,
        dof: int,
        *,
        T_world_workspace: np.ndarray | None = None,
        max_opening: float = PANDA_MAX_OPENING,
        labelled: bool = True,
        success_rate: float | None = None,
        points: torch.Tensor | None = None,
        chunk_size: int | None = 4096,
    ) -> None:
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        if manifold.ambient_dim != (5 if dof == 4 else 7):
            raise ValueError(f"manifold {manifold.name} does not match dof {dof}")
        if not callable(log_ratio_fn):
            raise TypeError("log_ratio_fn must be callable (h, S) -> log r")
        if not labelled and success_rate is None:
            raise ValueError("an unlabelled ratio needs success_rate")
        self.prior = prior
        self.log_ratio_fn = log_ratio_fn
        self.manifold = manifold
        self.dof = dof
        self.T_world_workspace = np.eye(4) if T_world_workspace is None else np.asarray(T_world_workspace, dtype=np.float64)
        self.max_opening = float(max_opening)
        self.labelled = bool(labelled)
        self.success_rate = success_rate
        self.points = points
        self.planes: Any | None = None  # the encoded observation, when built from a model
        self.calibrator: Calibrator | None = None  # applied by success_probability (the model's, if any)
        #: applied instead by ``success_probability(..., optimised=True)`` when set (the model's, if any)
        self.optimum_calibrator: Calibrator | None = None
        #: ``(h (*, D), S) -> (K, *)`` per-member log r of an ensemble (None: a single ratio).
        self.member_log_ratio_fn: Callable[[torch.Tensor, float], torch.Tensor] | None = None
        self.posterior = Posterior(prior, lambda h: log_ratio_fn(h, 1.0), manifold, chunk_size=chunk_size)

    # ------------------------------------------------------------------ build
    @classmethod
    def from_model(
        cls,
        model: GraspModel,
        observation: Observation | np.ndarray | torch.Tensor,
        *,
        rng: NumpySeedLike,
        prior_sampler: str = "envelope",
        hmc_options: dict[str, Any] | None = None,
        approach_kappa: float | None = None,
    ) -> GraspPosterior:
        """Encode ``observation`` once and assemble prior + ratio.

        Args:
            model: the networks and settings.
            observation: an :class:`Observation`, or a ready point cloud (N, 3)
                in the workspace frame.
            rng: seed of the point-cloud resampling.
            prior_sampler: "envelope" (default: rejection from a grid envelope,
                checked at every proposal, docs/BENCHMARKS.md section 12), "rejection" (from the
                uniform box, exact, several times slower) or "hmc" for prior draws.
            approach_kappa: None (default): the model's own (:attr:`GraspModel.approach_kappa`);
                0 keeps the uniform orientation prior; kappa > 0 (6-DoF only) makes the approach
                axis von Mises-Fisher about straight down with that concentration
                (:class:`~bayesgrasp.distributions.approach.ApproachVonMisesFisher`): the MAP, the
                prior draws and p(S = 1 | obs) are then under that prior.
        """
        if not isinstance(model, GraspModel):
            raise TypeError(f"model must be a GraspModel, got {type(model).__name__}")
        T_ww = np.eye(4)
        if isinstance(observation, Observation):
            points_np = observation.point_cloud(model.n_points, rng=rng)
            T_ww = observation.T_world_workspace
        elif isinstance(observation, (np.ndarray, torch.Tensor)):
            points_np = np.asarray(observation.detach().cpu() if isinstance(observation, torch.Tensor) else observation)
            if points_np.ndim != 2 or points_np.shape[1] != 3 or not np.isfinite(points_np).all():
                raise ValueError(f"observation as points must be a finite (N, 3) array, got shape {points_np.shape}")
        else:
            raise TypeError(f"observation must be an Observation or an (N, 3) point cloud, got {type(observation).__name__}")
        dtype = next(model.occupancy.parameters()).dtype
        points = torch.as_tensor(points_np, dtype=dtype)
        with torch.no_grad():
            planes = model.occupancy.encode(points[None])
            x_emb = model.ratio.embed_x(planes_to_tensor(planes))[0].detach()
        planes = planes.map(lambda p: p.detach())
        point_prior = OccupancyPointPrior(
            network_log_occupancy(model.occupancy, planes), model.prior_low, model.prior_high,
            sampler=prior_sampler, hmc_options=hmc_options,
        )
        kappa = getattr(model, "approach_kappa", 0.0) if approach_kappa is None else approach_kappa
        _check_approach_kappa(kappa, model.dof)
        orientation = ApproachVonMisesFisher(float(kappa)) if kappa > 0 else None
        prior = OccupancyGraspPrior(point_prior, model.dof, fingertip_offset=model.fingertip_offset, orientation=orientation)
        ratio = model.ratio
        labelled = model.labelled
        # An ensemble evaluates its members in one batched pass against planes prepared once here.
        make_evaluator = getattr(ratio, "embedded_evaluator", None)
        evaluate: Callable[[torch.Tensor], torch.Tensor] = make_evaluator(x_emb) if callable(make_evaluator) \
            else (lambda theta: ratio.forward_embedded(theta, x_emb))

        def log_ratio_fn(h: torch.Tensor, success: float) -> torch.Tensor:
            if labelled:
                theta = LabelledNRELoss.join(h.to(dtype), float(success))
            elif success == 1.0:
                theta = h.to(dtype)
            else:
                raise ValueError("an unlabelled ratio only evaluates S = 1")
            return evaluate(theta).to(h.dtype)

        post = cls(
            prior, log_ratio_fn, prior.manifold, model.dof, T_world_workspace=T_ww,
            max_opening=model.max_opening, labelled=labelled, success_rate=model.success_rate, points=points,
        )
        post.planes = planes
        post.calibrator = model.calibrator
        post.optimum_calibrator = getattr(model, "optimum_calibrator", None)
        if callable(getattr(ratio, "member_log_r_embedded", None)) and len(getattr(ratio, "members", [])) > 1:

            def member_log_ratio_fn(h: torch.Tensor, success: float) -> torch.Tensor:
                theta = LabelledNRELoss.join(h.to(dtype), float(success)) if labelled else h.to(dtype)
                return ratio.member_log_r_embedded(theta, x_emb).to(h.dtype)

            post.member_log_ratio_fn = member_log_ratio_fn
        return post

    @classmethod
    def from_occupancy(
        cls,
        occupancy: nn.Module,
        observation: Observation | np.ndarray | torch.Tensor,
        dof: int,
        *,
        rng: NumpySeedLike,
        prior_low: Sequence[float] = CROP_LOW,
        prior_high: Sequence[float] = CROP_HIGH,
        fingertip_offset: float = PANDA_FINGERTIP_OFFSET,
        n_points: int = N_POINTS,
        prior_sampler: str = "envelope",
    ) -> GraspPosterior:
        """The occupancy grasp prior p(h | o = 1, P) alone, from an already-loaded occupancy network.

        Assembled by :meth:`from_model` for a model whose ratio is r = 1 (log r = 0 for
        every h), so prior and encoding are exactly the planner's: ``log_prob`` is the
        (unnormalised, see :meth:`with_normalised_prior`) log prior and ``prior`` samples it.

        Args:
            occupancy: a ConvOccupancyNetwork (``encode``, ``log_occupancy``).
            observation: an :class:`Observation`, or a point cloud (N, 3) in the workspace frame.
            dof: 4 (h (5,) on R^3 x S^1) or 6 (h (7,) on R^3 x S^3).
            rng: seed of the point-cloud resampling (an :class:`Observation` only).
            prior_low, prior_high: box of the fingertip centre, m.
            fingertip_offset: d of c(h) = x + d R e_z, m.
            n_points: size of the point cloud drawn from an :class:`Observation`.
            prior_sampler: as in :meth:`from_model`.
        """
        model = GraspModel(occupancy, _UnitRatio(dof), dof, labelled=False, success_rate=1.0, prior_low=prior_low,
                           prior_high=prior_high, fingertip_offset=fingertip_offset, n_points=n_points)
        return cls.from_model(model, observation, rng=rng, prior_sampler=prior_sampler)

    def with_normalised_prior(self, n_normalizer: int, *, generator: SeedLike) -> GraspPosterior:
        """This posterior with its occupancy grasp prior normalised (``log_prior`` a density, not up to log Z).

        Z = E_U[p(o = 1 | c, P)] over the prior's box is estimated by plain Monte Carlo
        from ``n_normalizer`` uniform points drawn with ``generator`` (relative standard
        error about sqrt((1 - Z) / (n Z)): ~2 % for Z = 0.1, n = 2^15) and clipped to
        Z <= 1.  Ratio, manifold, encoding and settings are shared with ``self``; sampling
        the prior is unchanged (the rejection sampler ignores Z).

        Raises:
            TypeError: the prior is not an :class:`OccupancyGraspPrior` (see :meth:`from_model`).
        """
        prior = self.prior
        if not isinstance(prior, OccupancyGraspPrior):
            raise TypeError(f"with_normalised_prior needs an OccupancyGraspPrior, got {type(prior).__name__}")
        point_prior = prior.point_prior
        est = point_prior.estimate_log_normalizer(n_normalizer, generator=generator)
        normalised = OccupancyGraspPrior(point_prior.with_log_normalizer(min(est.log_z, 0.0)), self.dof,
                                         fingertip_offset=prior.fingertip_offset,
                                         orientation=None if prior.uniform_orientation else prior.orientation)
        out = copy.copy(self)
        out.prior = normalised
        out.posterior = Posterior(normalised, self.posterior.log_ratio, self.manifold,
                                  chunk_size=self.posterior.chunk_size, validate=self.posterior.validate)
        return out

    def sample_sir(self, n: int, n_candidates: int, *, generator: SeedLike) -> SIRResult:
        """Sampling-importance-resampling of p(h | S = 1, obs) with the prior as the proposal.

        ``n_candidates`` prior draws h_i (n_candidates, D), weighted by r(S = 1 | h_i, obs)
        (the posterior's density over the prior's: ``log_weights`` are log r exactly), and
        ``n`` of them resampled with replacement in proportion to r
        (:func:`~bayesgrasp.inference.sir.sampling_importance_resampling`, all randomness
        from ``generator``: candidates first, then the resampling).  The draws follow the
        posterior as ``n_candidates`` grows (for a finite pool they are a little closer to
        the prior); ``log_evidence`` = log mean_i r_i estimates log Z_r = log E_p[r(S = 1 | h, obs)]
        (0 for a ratio calibrated to this prior).  ``n = 0`` draws and weighs the candidates only.
        """
        return sampling_importance_resampling(_RatioOverPrior(self), _PriorAsBase(self.prior), n_candidates, n,
                                              generator=generator)

    # ---------------------------------------------------------------- density
    def log_prob(self, h: torch.Tensor) -> torch.Tensor:
        """Unnormalised log p(h | S = 1, obs): (*, D) -> (*,)."""
        return self.posterior.log_prob(h)

    def log_prior(self, h: torch.Tensor) -> torch.Tensor:
        """log p(h | o = 1, P): (*, D) -> (*,)."""
        return self.prior.log_prob(h)

    def log_ratio(self, h: torch.Tensor, success: float = 1.0) -> torch.Tensor:
        """log r(S | h, obs): (*, D) -> (*,)."""
        self.manifold.check_point(h, "h")
        return self.log_ratio_fn(h, success)

    # ------------------------------------------------------- success estimate
    def estimate_success_rate(self, n: int = 2000, *, generator: SeedLike | None = None,
                              samples: torch.Tensor | None = None,
                              log_r1: torch.Tensor | None = None) -> SuccessRateEstimate:
        """p(S = 1 | obs) from ``n`` fresh prior samples, or from given prior ``samples`` (module docstring).

        Args:
            n: fresh prior draws (ignored when ``samples`` is given).
            generator: randomness of the fresh draws.
            samples: (m, D) draws from the prior to reuse (e.g. the planner's initial ones).
            log_r1: (m,) their log r(S = 1 | h, obs), if already computed.
        """
        if samples is None:
            if isinstance(n, bool) or not isinstance(n, int) or n < 2:
                raise ValueError(f"n must be an int >= 2, got {n!r}")
            if generator is None:
                raise TypeError("estimate_success_rate needs generator (or samples)")
            h = self.posterior.sample_prior(n, generator=torch_generator(generator))
        else:
            h = samples
            n = int(h.shape[0])
            if n < 2:
                raise ValueError(f"samples must hold at least 2 prior draws, got {n}")
        with torch.no_grad():
            r1 = torch.exp((self.log_ratio(h, 1.0) if log_r1 is None else log_r1).to(torch.float64))
            if not self.labelled:
                p = float(self.success_rate)  # type: ignore[arg-type]
                return SuccessRateEstimate(p, float(self._calibrated((r1 * p).clamp(max=1.0)).mean()), float("nan"), n)
            r0 = torch.exp(self.log_ratio(h, 0.0).to(torch.float64))
        if self.success_rate is not None:
            p = float(self.success_rate)
        else:
            d = r1 - r0
            denom = float((d * d).sum())
            p = float((d * (1.0 - r0)).sum()) / denom if denom > 0 else float("nan")
            p = min(max(p, 0.0), 1.0) if math.isfinite(p) else float("nan")
        ps = self._calibrated(self._normalised_success(r1, r0, p))
        residual = float(torch.sqrt(((r1 * p + r0 * (1 - p) - 1.0) ** 2).mean()))
        return SuccessRateEstimate(p, float(ps.mean()), residual, n)

    @staticmethod
    def _normalised_success(r1: torch.Tensor, r0: torch.Tensor, p: float) -> torch.Tensor:
        num = r1 * p
        den = num + r0 * (1.0 - p)
        return torch.where(den > 0, num / den.clamp_min(1e-300), torch.zeros_like(num))

    def success_probability(self, h: torch.Tensor, success_rate: float, *, optimised: bool = False) -> torch.Tensor:
        """p(S = 1 | h, obs) given p(S = 1 | obs) = ``success_rate``: (*, D) -> (*,) in [0, 1].

        Mapped through :attr:`calibrator` when there is one (a model's stored calibrator), or,
        with ``optimised=True`` (grasps an optimiser of this posterior returned, as ``plan``'s),
        through :attr:`optimum_calibrator` when there is one."""
        return self._probability(self.log_ratio, h, success_rate, optimised)

    def member_success_probabilities(self, h: torch.Tensor, success_rate: float, *,
                                     optimised: bool = False) -> torch.Tensor | None:
        """Each ensemble member's p(S = 1 | h, obs), formed and calibrated like the ensemble's: (K, *).

        None for a single ratio.  Their spread (e.g. the standard deviation over K) is the
        ensemble's uncertainty about a grasp's probability; the ensemble's own number is not
        their mean (it combines the members' ratios first).
        """
        if self.member_log_ratio_fn is None:
            return None
        self.manifold.check_point(h, "h")
        return self._probability(self.member_log_ratio_fn, h, success_rate, optimised)

    def _probability(self, log_ratio: Callable[[torch.Tensor, float], torch.Tensor], h: torch.Tensor,
                     success_rate: float, optimised: bool = False) -> torch.Tensor:
        """The calibrated p(S = 1 | h, obs) from a log-ratio function ``(h, S) -> (..., *)``."""
        if not (isinstance(success_rate, (int, float)) and 0.0 <= success_rate <= 1.0):
            raise ValueError(f"success_rate must be in [0, 1], got {success_rate!r}")
        with torch.no_grad():
            r1 = torch.exp(log_ratio(h, 1.0).to(torch.float64))
            if not self.labelled:
                return self._calibrated((r1 * success_rate).clamp(max=1.0), optimised)
            r0 = torch.exp(log_ratio(h, 0.0).to(torch.float64))
        return self._calibrated(self._normalised_success(r1, r0, float(success_rate)), optimised)

    def _calibrated(self, p: torch.Tensor, optimised: bool = False) -> torch.Tensor:
        calibrator = self.optimum_calibrator if optimised and self.optimum_calibrator is not None else self.calibrator
        return p if calibrator is None else calibrator(p)


class _UnitRatio(nn.Module):
    """log r = 0 for every h: a :class:`GraspModel` of it has its prior as the posterior (:meth:`GraspPosterior.from_occupancy`)."""

    labelled = False

    def __init__(self, dof: int) -> None:
        super().__init__()
        self.dof = dof

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """Stacked planes (*, 3, C, R, R) -> (*, 1) zeros (nothing to embed)."""
        return x.new_zeros(*x.shape[:-4], 1)

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """theta (*, T) -> log r = 0 (*,)."""
        return theta.new_zeros(theta.shape[:-1])


class _RatioOverPrior:
    """SIR's target as a density over the prior: log r(S = 1 | h, obs), (n, D) -> (n,)."""

    def __init__(self, posterior: GraspPosterior) -> None:
        self.posterior = posterior

    def log_prob(self, h: torch.Tensor) -> torch.Tensor:
        return self.posterior.log_ratio(h, 1.0)


class _PriorAsBase:
    """The prior as SIR's proposal, its own measure the base: draws from it, log density 0 (n, D) -> (n,)."""

    def __init__(self, prior: Any) -> None:
        self.prior = prior

    def sample(self, sample_shape: torch.Size | tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
        return self.prior.sample(sample_shape, generator=generator)

    def log_prob(self, h: torch.Tensor) -> torch.Tensor:
        return torch.zeros(h.shape[:-1], dtype=h.dtype, device=h.device)
