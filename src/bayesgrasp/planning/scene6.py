"""Scene-conditioned 6-DoF planning for one object (the seed's Ch. 8): h = (x, q) from a TSDF.

The hand is the Panda hand (:class:`~bayesgrasp.sim.gripper.PandaHand`): the project's
lift test is checked for it against the clutter benchmark's reference
simulator (the faithful parallel-jaw closing, the fast lift test's agreement;
docs/BENCHMARKS.md section 11.1), while the three-finger hand's grasp frame
sits on the palm face, so a position drawn inside the object's box would put
the palm inside the object.  h is ``(*, 7)``: the **grasp centre** x (world or
workspace frame, metres) and quat_xyzw q.  The grasp centre is the point
:data:`GRASP_CENTRE_DEPTH` (4 cm) along the approach axis (+z) from the Panda's
grasp frame (the palm centre between the finger bases; fingertips at 5 cm), so
``T_world_grasp = [R(q) | x - 0.04 R(q) e_z]`` (:func:`grasp_frame`): a grasp
centre inside the object puts the object between the fingers.

The prior (:func:`scene_prior`) is the seed's bounding-box-conditioned one:
x ~ U(box) with the box the object's axis-aligned box from the TSDF
(:func:`~bayesgrasp.perception.tsdf.object_box_from_tsdf`, down to the table), and
q ~ the 20-mode power-spherical mixture of Ch. 8, kappa 8
(:func:`~bayesgrasp.distributions.seed_ch8_orientation_prior`).

:func:`optimise_scene6` is the seed's MAP step, batched: per objective the
``n_starts`` best of ``n_prior`` prior samples start ``steps`` steps of
Riemannian gradient ascent on R^3 x S^3 (:func:`~bayesgrasp.inference.map.find_map`,
``method="gd"``, step sizes 0.008 m and 0.005 rad); the best start is the
plan and the others, ranked, the replans.  MAP objectives add log p(h); MLE
objectives maximise the ratio over the prior's support.

:class:`Scene6Model` holds the ratio ensemble and the planning settings;
:func:`plan_scene6` (also reached through :func:`bayesgrasp.planning.plan`) fuses
the observation's views into the 40^3 TSDF (:meth:`Observation.tsdf`), boxes
the object and returns ranked grasps in the world frame.

Success probability (issue 15).  Each member k is a balanced classifier of S given
(h, V) with logit l_k and stored training base rate pi_k (:class:`~bayesgrasp.nre.scene6.TSDFRatio`),
so its raw p_k(S=1 | h, V) = sigmoid(l_k + logit pi_k) (= pi_k r_k, its ratio times the base
rate).  The ensemble's raw probability is the members' mean, p = mean_k p_k: an equal-weight
mixture of the members' predictive distributions (model averaging, which stays in [0, 1]
and is no more confident than its members), and, the members sharing one base rate pi (as
the shipped ones do), exactly pi r with r the ``mean_ratio`` ensemble's ratio that the
planner maximises, so p is an increasing function of the MLE objective and ranks grasps
as the planner does (a mean of logits would not match the ensemble's ratio).  The raw
number is over-confident where the planner optimised (the members agree on high ratios
the simulator does not confirm), so :class:`Scene6Model` may carry a fitted monotone
``calibrator`` (:mod:`bayesgrasp.inference.calibration`, stored in its config and covered
by the checkpoint's checksum; ``benchmarks/bench_scene6_calibration.py`` fits it on
held-out lift-tested Ch. 8 attempts).  :meth:`Scene6Model.success_probability` gives
raw, calibrated and per-member numbers; :func:`plan_scene6` fills each grasp's
``success_probability`` (calibrated when the model has a calibrator, else raw) and
``success_probability_spread`` (the members' standard deviation on that scale).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bayesgrasp.distributions import ProductDistribution, UniformBox, seed_ch8_orientation_prior
from bayesgrasp.geometry.manifolds import R3S3, Euclidean, Product, Sphere
from bayesgrasp.geometry.hand import PANDA_MAX_OPENING
from bayesgrasp.geometry.transforms import matrix_to_quat_xyzw_np, quat_xyzw_to_matrix_np
from bayesgrasp.inference.calibration import Calibrator, as_calibrator
from bayesgrasp.inference.map import find_map
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.models.checkpoint import module_from_config, module_to_config, register_checkpointable
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.scene6 import TSDFRatio, pack_observation
from bayesgrasp.perception.pointcloud import ObjectBox
from bayesgrasp.perception.tsdf import TSDFVolume, object_box_from_tsdf
from bayesgrasp.planning.observation import EmptyObservationError, Observation
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "GRASP_CENTRE_DEPTH",
    "MIN_BOX_EXTENT",
    "scene_prior",
    "prior_box",
    "grasp_frame",
    "observe_tsdf",
    "Scene6Optimum",
    "optimise_scene6",
    "Scene6Success",
    "Scene6Model",
    "Scene6Grasp",
    "Scene6Plan",
    "plan_scene6",
]

#: Distance (m) from the Panda's grasp frame to the grasp centre along the approach axis.
GRASP_CENTRE_DEPTH = 0.04
#: The prior's box is widened to at least this side (m) on each axis (a flat TSDF box has none).
MIN_BOX_EXTENT = 0.01


def prior_box(box: ObjectBox) -> tuple[np.ndarray, np.ndarray]:
    """The position prior's box ``(low (3,), high (3,))`` from an object's box: its AABB, each side
    widened symmetrically to at least :data:`MIN_BOX_EXTENT`."""
    lo, hi = np.asarray(box.aabb_low, np.float64), np.asarray(box.aabb_high, np.float64)
    pad = np.maximum(0.0, MIN_BOX_EXTENT - (hi - lo)) / 2.0
    return lo - pad, hi + pad


def scene_prior(low: Sequence[float], high: Sequence[float], kappa: float = 8.0) -> ProductDistribution:
    """p(x, q) = U_box(x) x the 20-mode orientation prior, on R^3 x S^3 (samples ``(*, 7)``, float32)."""
    box = UniformBox(torch.tensor([float(v) for v in low]), torch.tensor([float(v) for v in high]))
    return ProductDistribution([box, seed_ch8_orientation_prior(float(kappa))], manifold=R3S3())


def grasp_frame(h: np.ndarray | torch.Tensor, depth: float = GRASP_CENTRE_DEPTH) -> np.ndarray:
    """``T_frame_grasp`` ``(4, 4)`` of h ``(7,)`` (grasp centre, quat_xyzw in that frame): the Panda's grasp frame."""
    h = np.asarray(h.detach().cpu() if isinstance(h, torch.Tensor) else h, dtype=np.float64).reshape(-1)
    if h.shape != (7,) or not np.isfinite(h).all():
        raise ValueError(f"h must be 7 finite numbers (grasp centre, quat_xyzw), got shape {h.shape}")
    q = h[3:7] / np.linalg.norm(h[3:7])
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix_np(q)
    T[:3, 3] = h[:3] - depth * T[:3, 2]
    return T


def observe_tsdf(observation: Observation) -> tuple[TSDFVolume, ObjectBox, torch.Tensor]:
    """The observation's 40^3 TSDF (workspace frame), the object's box and the observation vector ``(R^3 + 4,)``.

    Raises:
        EmptyObservationError: the TSDF has no surface above the table (``reason="no_points"``).
    """
    if not isinstance(observation, Observation):
        raise TypeError(f"observation must be an Observation, got {type(observation).__name__}")
    vol = observation.tsdf()
    try:
        box = object_box_from_tsdf(vol)
    except ValueError as err:
        raise EmptyObservationError(f"no object in the TSDF: {err}", reason="no_points") from None
    return vol, box, pack_observation(vol.vgn_grid(), box.pose_4d)


@dataclass
class Scene6Optimum:
    """One objective's optimised starts, ranked: ``h (n_starts, 7)``, ``values (n_starts,)``, ``init_values``."""

    h: torch.Tensor
    values: torch.Tensor
    init_values: torch.Tensor


class _Tagged:
    """Every objective on one batch: theta ``(N, 8)`` = (x, q, objective tag) -> ``(N,)``."""

    def __init__(self, log_ratio: Callable[[torch.Tensor], torch.Tensor], prior: ProductDistribution,
                 use_prior: Sequence[bool]) -> None:
        self.log_ratio_fn, self.prior = log_ratio, prior
        self.use_prior = torch.tensor([bool(u) for u in use_prior])

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        row = theta[..., 7].detach().round().long()
        lp = self.prior.log_prob(theta[..., :7])
        sup = torch.where(torch.isfinite(lp), torch.zeros_like(lp), lp)
        return torch.where(self.use_prior[row], lp, sup)

    def log_ratio(self, theta: torch.Tensor) -> torch.Tensor:
        return self.log_ratio_fn(theta[..., :7]).to(theta.dtype)


def optimise_scene6(log_ratio: Callable[[torch.Tensor], torch.Tensor], prior: ProductDistribution,
                    use_prior: Sequence[bool], *, n_prior: int = 1000, n_starts: int = 4, steps: int = 300,
                    step_sizes: tuple[float, float] = (0.008, 0.005), normalize: bool = False,
                    generators: Sequence[SeedLike]) -> list[Scene6Optimum]:
    """MAP (``use_prior[j]``) or MLE (not) of ``log_ratio`` for each objective j, from the best prior samples.

    Per objective: ``n_prior`` samples of the prior (its generator ``generators[j]``), the
    ``n_starts`` best under its objective start ``steps`` steps of Riemannian gradient ascent
    (``find_map(method="gd", step_sizes=...)``); every start is independent, so all objectives
    run in one batch without changing any result.

    Args:
        log_ratio: h ``(N, 7)`` -> ``(N,)``, e.g. an ensemble's ``embedded_evaluator`` for one scene.
        prior: :func:`scene_prior`.
        use_prior: one flag per objective (True: MAP of log r + log p; False: MLE over the support).
        n_prior, n_starts: prior samples per objective and how many of the best are optimised.
        steps, step_sizes, normalize: the gradient ascent (the seed: 300, 0.008 m, 0.005 rad, raw gradient).
        generators: one seed or generator per objective.

    Returns:
        One :class:`Scene6Optimum` per objective (starts ranked by their final value, best first).
    """
    if len(generators) != len(use_prior):
        raise ValueError(f"need one generator per objective: {len(use_prior)} objectives, {len(generators)} generators")
    for name, v in (("n_prior", n_prior), ("n_starts", n_starts)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    if n_starts > n_prior:
        raise ValueError(f"n_starts ({n_starts}) must not exceed n_prior ({n_prior})")
    if not use_prior:
        return []
    tagged = _Tagged(log_ratio, prior, use_prior)
    post = Posterior(tagged, tagged.log_ratio, Product([Euclidean(3), Sphere(3), Euclidean(1)]), validate=False)
    init = []
    with torch.no_grad():
        for j, gen in enumerate(generators):
            xq = prior.sample((int(n_prior),), generator=torch_generator(gen))
            cand = torch.cat([xq, torch.full((len(xq), 1), float(j))], dim=-1)
            best = torch.topk(post.log_prob(cand), n_starts).indices
            init.append(cand[best])
    # The tag coordinate enters only through ``detach``: its gradient is 0 and gd never moves it.
    res = find_map(post, torch.cat(init), method="gd", steps=steps,
                   step_sizes=(float(step_sizes[0]), float(step_sizes[1]), 1.0), normalize=normalize)
    points = torch.empty_like(res.points)
    values = torch.empty_like(res.values)
    inits = torch.empty_like(res.init_values)
    points[res.start_index], values[res.start_index], inits[res.start_index] = res.points, res.values, res.init_values
    out = []
    for j in range(len(use_prior)):
        sl = slice(j * n_starts, (j + 1) * n_starts)
        order = torch.argsort(values[sl], descending=True, stable=True)
        out.append(Scene6Optimum(points[sl][order, :7].detach().clone(), values[sl][order].clone(),
                                 inits[sl][order].clone()))
    return out


# ------------------------------------------------------------------------------------- model
@register_checkpointable("Scene6Model")
class Scene6Model(torch.nn.Module):
    """The Ch. 8 planner: the TSDF ratio ensemble and the planning settings (one checkpoint).

    Args:
        ensemble: a :class:`~bayesgrasp.nre.ensembles.RatioEnsemble` of :class:`~bayesgrasp.nre.scene6.TSDFRatio`.
        kappa: the orientation prior's concentration (the seed: 8).
        grasp_centre_depth: see :data:`GRASP_CENTRE_DEPTH`.
        n_prior, n_starts, steps, step_sizes, normalize: :func:`optimise_scene6`'s settings
            (``n_starts`` = the plan and its replans).
        calibrator: optional fitted :class:`~bayesgrasp.inference.calibration.Calibrator` (or its
            ``to_dict()``) mapping the raw p(S=1 | h, V) to a calibrated one (module docstring).
            It is part of the config (so of the checkpoint's checksum) only when given: a model
            without one has the config, and the checksum, it had before calibrators existed.
    """

    def __init__(self, ensemble: RatioEnsemble, kappa: float = 8.0, grasp_centre_depth: float = GRASP_CENTRE_DEPTH,
                 *, n_prior: int = 1000, n_starts: int = 4, steps: int = 300,
                 step_sizes: Sequence[float] = (0.008, 0.005), normalize: bool = False,
                 calibrator: Calibrator | dict[str, Any] | None = None) -> None:
        super().__init__()
        if not isinstance(ensemble, RatioEnsemble) or not all(isinstance(m, TSDFRatio) for m in ensemble.members):
            raise TypeError("ensemble must be a RatioEnsemble of TSDFRatio members")
        if not (math.isfinite(kappa) and kappa > 0):
            raise ValueError(f"kappa must be finite and > 0, got {kappa!r}")
        self.ensemble = ensemble
        self.kappa, self.grasp_centre_depth = float(kappa), float(grasp_centre_depth)
        self.n_prior, self.n_starts, self.steps = int(n_prior), int(n_starts), int(steps)
        self.step_sizes = (float(step_sizes[0]), float(step_sizes[1]))
        self.normalize = bool(normalize)
        self.calibrator: Calibrator | None = as_calibrator(calibrator)
        m0 = ensemble.members[0]
        if (m0.resolution, m0.workspace_size) != (40, 0.3):
            raise ValueError("the members must take the 40^3 TSDF of the 0.3 m workspace (Observation.tsdf())")

    def get_config(self) -> dict[str, Any]:
        return {"ensemble": module_to_config(self.ensemble), "kappa": self.kappa,
                "grasp_centre_depth": self.grasp_centre_depth, "n_prior": self.n_prior, "n_starts": self.n_starts,
                "steps": self.steps, "step_sizes": list(self.step_sizes), "normalize": self.normalize,
                **({} if self.calibrator is None else {"calibrator": self.calibrator.to_dict()})}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Scene6Model:
        cfg = dict(config)
        return cls(module_from_config(cfg.pop("ensemble")), **cfg)

    def log_ratio_fn(self, x: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """h ``(*, 7)`` -> log r(S=1 | h, V) for one observation vector ``x (R^3 + 4,)``, its grid embedded once."""
        with torch.no_grad():
            emb = self.ensemble.embed_x(x)
        return self.ensemble.embedded_evaluator(emb)

    def member_logits(self, h: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """The members' balanced-classifier logits l_k: h ``(*a, 7)``, embeddings ``(*b, K (E + 4))`` (as
        ``ensemble.embed_x`` returns them) -> ``(K, broadcast(*a, *b))``."""
        sizes = [m.x_embedded_features for m in self.ensemble.members]
        if x_embedded.dim() < 1 or x_embedded.shape[-1] != sum(sizes):
            raise ValueError(f"x_embedded must have shape (*, {sum(sizes)}) (ensemble.embed_x), "
                             f"got {tuple(x_embedded.shape)}")
        parts = x_embedded.split(sizes, dim=-1)
        return torch.stack([m.logit_embedded(h, e) for m, e in zip(self.ensemble.members, parts)])

    def success_probability(self, h: torch.Tensor, x_embedded: torch.Tensor) -> Scene6Success:
        """p(S=1 | h, V), raw and calibrated, for h ``(*a, 7)`` and embeddings ``(*b, K (E + 4))``.

        Member k's raw probability is sigmoid(l_k + logit pi_k) (l_k its logit, pi_k its
        training base rate); the raw ensemble probability is their mean; the calibrated
        ones are :attr:`calibrator` applied to those (the raw numbers when there is none).
        Differentiable in h and the embeddings when no calibrator is applied.

        Args:
            h: ``(*a, 7)`` grasp centres (workspace frame, m) and quat_xyzw.
            x_embedded: ``(*b, K (E + 4))`` ``self.ensemble.embed_x(x)`` of observation vectors
                ``x (*b, R^3 + 4)`` (:func:`observe_tsdf`).

        Returns:
            :class:`Scene6Success` with tensors of shape ``broadcast(*a, *b)`` (``members``:
            ``(K, broadcast(*a, *b))``).
        """
        lg = self.member_logits(h, x_embedded)
        pi = torch.stack([m.base_rate for m in self.ensemble.members]).to(lg.dtype)
        shift = (torch.log(pi) - torch.log1p(-pi)).reshape(-1, *([1] * (lg.dim() - 1)))
        members_raw = torch.sigmoid(lg + shift)
        raw = members_raw.mean(dim=0)
        if self.calibrator is None:
            members, calibrated = members_raw, raw
        else:
            members = self.calibrator(members_raw.detach())
            calibrated = self.calibrator(raw.detach())
        spread = members.std(dim=0, unbiased=False)
        return Scene6Success(raw, calibrated, members_raw, members, spread)


@dataclass
class Scene6Success:
    """:meth:`Scene6Model.success_probability` of a batch (shapes ``(*,)``; per member ``(K, *)``).

    Attributes:
        raw: the ensemble's raw p(S=1 | h, V) (the members' mean).
        calibrated: ``raw`` through the model's calibrator (``raw`` itself without one).
        members_raw: each member's raw p_k = sigmoid(l_k + logit pi_k).
        members: each member's probability through the calibrator (``members_raw`` without one).
        spread: the members' standard deviation (population, over K) of ``members``, i.e. on the
            scale of ``calibrated``.
    """

    raw: torch.Tensor
    calibrated: torch.Tensor
    members_raw: torch.Tensor
    members: torch.Tensor
    spread: torch.Tensor


@dataclass
class Scene6Grasp:
    """One planned grasp (world frame).

    Attributes:
        h: ``(7,)`` grasp centre and quat_xyzw in the workspace frame.
        T_world_grasp: ``(4, 4)`` the Panda's grasp frame (palm centre, +z approach, y closing).
        position: ``(3,)`` the grasp centre in the world; quat_xyzw: ``(4,)``.
        width: the open hand's opening (m).
        log_posterior, log_ratio, log_prior: the objective's parts (unnormalised).
        success_probability: p(S=1 | h, V), calibrated when the model carries a calibrator
            (else the raw members' mean; :meth:`Scene6Model.success_probability`).
        success_probability_spread: the members' standard deviation on the same scale.
        success_probability_raw: the uncalibrated members' mean.
    """

    h: torch.Tensor
    T_world_grasp: np.ndarray
    position: np.ndarray
    quat_xyzw: np.ndarray
    width: float
    log_posterior: float
    log_ratio: float
    log_prior: float
    success_probability: float = math.nan
    success_probability_spread: float = math.nan
    success_probability_raw: float = math.nan


@dataclass
class Scene6Plan:
    """Result of :func:`plan_scene6`: ``grasps`` (the MAP, then the replans' grasps, ranked), the
    object's ``box`` (workspace frame), the prior's ``box_low`` / ``box_high`` and ``timing`` (s)."""

    grasps: list[Scene6Grasp]
    box: ObjectBox
    box_low: np.ndarray
    box_high: np.ndarray
    timing: dict[str, float] = field(default_factory=dict)


def plan_scene6(observation: Observation, model: Scene6Model, *, generator: SeedLike, n_prior: int | None = None,
                steps: int | None = None, n_starts: int | None = None, use_prior: bool = True) -> Scene6Plan:
    """MAP of p(h | S=1, V) (``use_prior=False``: the MLE over the prior's support) for one observation.

    Args:
        observation: depth views of one object on the table (fused into the 40^3 TSDF of the
            0.3 m workspace; a short trajectory of views, as in training, works best).
        model: a :class:`Scene6Model` (e.g. ``bayesgrasp.models.load_default_scene6_model()``).
        generator: int seed or torch.Generator (the prior draws).
        n_prior, steps, n_starts: override the model's settings.
        use_prior: MAP (default) or MLE.

    Returns:
        :class:`Scene6Plan`; ``grasps[0]`` is the plan, the others the replans in order, each with
        its ``success_probability`` (calibrated when the model has a calibrator) and spread.

    Raises:
        EmptyObservationError: no object in the TSDF.
    """
    if not isinstance(model, Scene6Model):
        raise TypeError(f"model must be a Scene6Model, got {type(model).__name__}")
    t0 = time.perf_counter()
    _, box, x = observe_tsdf(observation)
    low, high = prior_box(box)
    prior = scene_prior(low, high, model.kappa)
    with torch.no_grad():
        emb = model.ensemble.embed_x(x)
    f = model.ensemble.embedded_evaluator(emb)
    t1 = time.perf_counter()
    opt = optimise_scene6(f, prior, [bool(use_prior)], n_prior=model.n_prior if n_prior is None else n_prior,
                          n_starts=model.n_starts if n_starts is None else n_starts,
                          steps=model.steps if steps is None else steps, step_sizes=model.step_sizes,
                          normalize=model.normalize, generators=[torch_generator(generator)])[0]
    t2 = time.perf_counter()
    T_ww = observation.T_world_workspace
    grasps = []
    with torch.no_grad():
        lr = f(opt.h)
        lp = prior.log_prob(opt.h)
        sp = model.success_probability(opt.h, emb)
    for i, h in enumerate(opt.h):
        T = T_ww @ grasp_frame(h, model.grasp_centre_depth)
        pos = (T_ww @ np.append(h[:3].double().numpy(), 1.0))[:3]
        grasps.append(Scene6Grasp(h.clone(), T, pos, matrix_to_quat_xyzw_np(T[:3, :3]), float(PANDA_MAX_OPENING),
                                  float(lr[i] + lp[i]) if use_prior else float(lr[i]), float(lr[i]), float(lp[i]),
                                  float(sp.calibrated[i]), float(sp.spread[i]), float(sp.raw[i])))
    return Scene6Plan(grasps, box, low, high, {"observe": t1 - t0, "optimise": t2 - t1,
                                               "total": time.perf_counter() - t0})
