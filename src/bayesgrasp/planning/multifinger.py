"""Planning for the three-finger hand (the seed's Ch. 7): h = (x, q, g) from one depth image.

The prior is p(h) = U_box(x) p(q) U(g) with p(q) the 4-mode antipodal
power-spherical mixture (kappa 30, gripper pointing down, modes 90 deg apart
about z) (:func:`pose_prior`); grasp types g in
:data:`~bayesgrasp.nre.multifinger.GRASP_TYPES` are enumerated.  h is ``(*, 8)``:
x (3, world frame, metres), quat_xyzw (4), the grasp-type index (1).

:func:`optimise_hands` is the seed's Algorithm 2, batched: for every objective
and grasp type, the best of ``n_prior`` prior samples starts ``cg_steps``
Riemannian conjugate-gradient steps on R^3 x S^3
(:func:`~bayesgrasp.inference.map.find_map`, ``method="cg"``); the grasp type
with the best final value wins.  All (objective, type) starts run in one
``find_map`` call on R^3 x S^3 x R^2 whose last two coordinates tag the type
and the objective; they enter only through ``detach``, so their gradient is 0,
CG never moves them, and each start's line search is its own (batching changes
no result).

:class:`MultiFingerModel` (one checkpoint) holds the factorised ratio
r(S=1 | h) r(i | S=1, h) of :mod:`bayesgrasp.nre.multifinger`, the prior's
settings and the camera it was trained with;
:func:`plan_multifinger` (also reached through :func:`bayesgrasp.planning.plan`)
returns the MAP of p(h | S=1, i) for an :class:`~bayesgrasp.planning.observation.Observation`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Distribution

from bayesgrasp.distributions import ProductDistribution, UniformBox, seed_ch7_orientation_prior
from bayesgrasp.geometry.manifolds import R3S3, Euclidean, Product, Sphere
from bayesgrasp.geometry.transforms import quat_xyzw_to_matrix_np
from bayesgrasp.inference.map import find_map
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.models.checkpoint import module_from_config, module_to_config, register_checkpointable
from bayesgrasp.nre.multifinger import GRASP_TYPES, ImageRatio, SuccessRatio, preprocess_depth
from bayesgrasp.planning.observation import Observation
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "pose_prior",
    "PriorSupport",
    "join_hand",
    "sample_hands",
    "HandObjective",
    "HandOptimum",
    "optimise_hands",
    "MultiFingerModel",
    "PlannedHand",
    "HandPlan",
    "plan_multifinger",
    "THREE_FINGER_MAX_OPENING",
]

#: Opening of the open three-finger hand (``sim.gripper.ThreeFingerHand``: 2 x 0.05 - 0.016 m).
THREE_FINGER_MAX_OPENING = 0.084


# ------------------------------------------------------------------------------------------ prior
def pose_prior(low: Sequence[float], high: Sequence[float], kappa: float = 30.0) -> ProductDistribution:
    """p(x, q): uniform box x 4-mode orientation prior, on R^3 x S^3 (samples (*, 7), float32)."""
    box = UniformBox(torch.tensor([float(v) for v in low]), torch.tensor([float(v) for v in high]))
    return ProductDistribution([box, seed_ch7_orientation_prior(kappa)], manifold=R3S3())


class PriorSupport:
    """The prior's support as a flat "prior": log_prob 0 inside the box, -inf outside.

    Maximising ``log r + PriorSupport.log_prob`` is the maximum-likelihood estimate over
    the prior's support; ``sample`` draws from ``prior``.
    """

    def __init__(self, prior: ProductDistribution) -> None:
        self.prior = prior

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        """(*, 7) -> (*,): 0 where the prior is positive, -inf elsewhere."""
        lp = self.prior.log_prob(theta)
        return torch.where(torch.isfinite(lp), torch.zeros_like(lp), lp)

    def sample(self, sample_shape: Sequence[int] | torch.Size, generator: SeedLike) -> torch.Tensor:
        return self.prior.sample(sample_shape, generator=torch_generator(generator))


def join_hand(pose: torch.Tensor, grasp_type: int | torch.Tensor) -> torch.Tensor:
    """(*, 7) pose and a grasp-type index (int or (*,)) -> h (*, 8)."""
    g = torch.as_tensor(grasp_type, dtype=pose.dtype).expand(pose.shape[:-1])
    return torch.cat([pose, g.unsqueeze(-1)], dim=-1)


def sample_hands(prior: Distribution, n: int, generator: SeedLike) -> torch.Tensor:
    """``n`` hand configurations h ~ p(x, q) U(g): (n, 8) float32."""
    g = torch_generator(generator)
    pose = prior.sample((int(n),), generator=g)
    types = torch.randint(0, len(GRASP_TYPES), (int(n),), generator=g)
    return join_hand(pose, types.to(pose.dtype))


# ------------------------------------------------------------------------------- optimisation
@dataclass(frozen=True)
class HandObjective:
    """One objective over h: ``log_ratio(h (N, 8)) -> (N,)`` (None: 0) plus log p(x, q) (``use_prior``)
    or the prior's support only (``use_prior=False``: maximum likelihood)."""

    log_ratio: Callable[[torch.Tensor], torch.Tensor] | None
    use_prior: bool = True


@dataclass
class HandOptimum:
    """The best h (8,) of one objective, its value and every grasp type's final value (3,)."""

    h: torch.Tensor
    value: float
    type_values: list[float]


class _Tagged:
    """Every objective on one batch: theta (N, 9) = (x, q, type tag, objective tag) -> (N,)."""

    def __init__(self, objectives: Sequence[HandObjective], prior: ProductDistribution) -> None:
        self.objectives = list(objectives)
        self.prior = prior
        self.use_prior = torch.tensor([o.use_prior for o in self.objectives])

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        row = theta[..., 8].detach().round().long()
        lp = self.prior.log_prob(theta[..., :7])
        sup = torch.where(torch.isfinite(lp), torch.zeros_like(lp), lp)
        return torch.where(self.use_prior[row], lp, sup)

    def log_ratio(self, theta: torch.Tensor) -> torch.Tensor:
        h = torch.cat([theta[..., :7], theta[..., 7:8].detach().round()], dim=-1)
        row = theta[..., 8].detach().round().long()
        total = torch.zeros(theta.shape[:-1], dtype=theta.dtype)
        for j, o in enumerate(self.objectives):
            sel = row == j
            if o.log_ratio is not None and bool(sel.any()):
                total = total + torch.where(sel, o.log_ratio(h).to(theta.dtype), torch.zeros_like(total))
        return total


def optimise_hands(objectives: Sequence[HandObjective], prior: ProductDistribution, *, n_prior: int = 1000,
                   cg_steps: int = 20, generators: Sequence[SeedLike]) -> list[HandOptimum]:
    """The best h of every objective: per grasp type, the best of ``n_prior`` prior samples
    (drawn from that objective's generator) starts ``cg_steps`` Riemannian CG steps.

    Args:
        objectives: what to maximise (see :class:`HandObjective`).
        prior: p(x, q) (:func:`pose_prior`).
        n_prior: prior samples per objective (the same samples start every grasp type).
        cg_steps: CG steps (0: the best prior sample per type).
        generators: one seed or generator per objective.

    Returns:
        One :class:`HandOptimum` per objective, in order.
    """
    if len(generators) != len(objectives):
        raise ValueError(f"need one generator per objective: {len(objectives)} objectives, "
                         f"{len(generators)} generators")
    if isinstance(n_prior, bool) or not isinstance(n_prior, int) or n_prior < 1:
        raise ValueError(f"n_prior must be an int >= 1, got {n_prior!r}")
    if not objectives:
        return []
    n_types = len(GRASP_TYPES)
    tagged = _Tagged(objectives, prior)
    post = Posterior(tagged, tagged.log_ratio, Product([Euclidean(3), Sphere(3), Euclidean(2)]), validate=False)
    init = []
    with torch.no_grad():
        for j, gen in enumerate(generators):
            xq = prior.sample((int(n_prior),), generator=torch_generator(gen))
            for t in range(n_types):
                cand = torch.cat([xq, torch.tensor([float(t), float(j)]).expand(len(xq), 2)], dim=-1)
                init.append(cand[torch.argmax(post.log_prob(cand))])
    res = find_map(post, torch.stack(init), method="cg", steps=cg_steps)
    final = torch.empty_like(res.points)
    values = torch.empty_like(res.values)
    final[res.start_index] = res.points  # back to start order (res is ranked)
    values[res.start_index] = res.values
    out = []
    for j in range(len(objectives)):
        v = values[j * n_types:(j + 1) * n_types]
        t = int(torch.argmax(v))
        out.append(HandOptimum(join_hand(final[j * n_types + t, :7].detach(), t), float(v[t]),
                               [float(a) for a in v]))
    return out


# ------------------------------------------------------------------------------------- model
def _as_list(a: Any) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


@register_checkpointable("MultiFingerModel")
class MultiFingerModel(nn.Module):
    """The three-finger planner's model: r(S=1 | h) r(i | S=1, h), the prior, the training camera.

    Args:
        success: the grasp-only success classifier.
        image: the image factor (its ``image_shape`` is the depth image it takes).
        prior_low, prior_high: the position box (world frame, metres).
        kappa: the orientation prior's concentration.
        K: (3, 3) intrinsics of the training camera (at ``image.image_shape``).
        T_world_camera: (4, 4) its pose; the image factor knows only this view.
        n_prior, cg_steps: planning defaults (the seed: 1000, 20).
        camera_tolerance: (metres, radians) an observation's camera may differ from the training one.
    """

    def __init__(self, success: SuccessRatio, image: ImageRatio, prior_low: Sequence[float],
                 prior_high: Sequence[float], kappa: float, K: Any, T_world_camera: Any, *, n_prior: int = 1000,
                 cg_steps: int = 20, camera_tolerance: Sequence[float] = (0.01, math.radians(2.0))) -> None:
        super().__init__()
        if not isinstance(success, SuccessRatio) or not isinstance(image, ImageRatio):
            raise TypeError("success must be a SuccessRatio and image an ImageRatio")
        self.success, self.image = success, image
        self.prior_low, self.prior_high = [float(v) for v in prior_low], [float(v) for v in prior_high]
        self.kappa = float(kappa)
        self.K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.T_world_camera = np.asarray(T_world_camera, dtype=np.float64).reshape(4, 4)
        self.n_prior, self.cg_steps = int(n_prior), int(cg_steps)
        self.camera_tolerance = (float(camera_tolerance[0]), float(camera_tolerance[1]))
        pose_prior(self.prior_low, self.prior_high, self.kappa)  # validates the box

    def prior(self) -> ProductDistribution:
        """p(x, q) of this model."""
        return pose_prior(self.prior_low, self.prior_high, self.kappa)

    def get_config(self) -> dict[str, Any]:
        return {"success": module_to_config(self.success), "image": module_to_config(self.image),
                "prior_low": self.prior_low, "prior_high": self.prior_high, "kappa": self.kappa,
                "K": _as_list(self.K), "T_world_camera": _as_list(self.T_world_camera), "n_prior": self.n_prior,
                "cg_steps": self.cg_steps, "camera_tolerance": list(self.camera_tolerance)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> MultiFingerModel:
        cfg = dict(config)
        success = module_from_config(cfg.pop("success"))
        image = module_from_config(cfg.pop("image"))
        return cls(success, image, **cfg)

    def image_from(self, observation: Observation) -> torch.Tensor:
        """The preprocessed image (H, W) the image factor takes, from a one-view observation.

        The view must be the training camera's (pose within ``camera_tolerance``); a depth image
        k times larger than ``image_shape`` (intrinsics k times the training ones) is subsampled
        at the training pixels' centres (nearest pixel).

        Raises:
            ValueError: more than one view, another camera pose, or intrinsics that do not match.
        """
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be an Observation, got {type(observation).__name__}")
        if observation.depth.shape[0] != 1:
            raise ValueError(f"the three-finger model takes one depth view, got {observation.depth.shape[0]}")
        T = observation.T_world_camera[0]
        dp = float(np.linalg.norm(T[:3, 3] - self.T_world_camera[:3, 3]))
        cos = (np.trace(T[:3, :3].T @ self.T_world_camera[:3, :3]) - 1.0) / 2.0
        da = float(np.arccos(np.clip(cos, -1.0, 1.0)))
        if dp > self.camera_tolerance[0] or da > self.camera_tolerance[1]:
            raise ValueError(f"the observation's camera is {dp:.3f} m / {math.degrees(da):.1f} deg from the view "
                             f"this model was trained with (T_world_camera = {_as_list(self.T_world_camera)}); "
                             f"render or capture that view")
        H, W = self.image.image_shape
        depth = observation.depth[0]
        h, w = depth.shape
        if h % H or w % W or h // H != w // W:
            raise ValueError(f"depth image {h}x{w} is not an integer multiple of the model's {H}x{W}")
        k = h // H
        Ko = observation.K[0]
        # A k-times finer image: f scales by k, and the coarse pixel u's centre sits at fine u k + (k - 1) / 2.
        f_ok = np.allclose([Ko[0, 0] / k, Ko[1, 1] / k], [self.K[0, 0], self.K[1, 1]], rtol=0.02)
        c_ok = np.allclose([(Ko[0, 2] + 0.5) / k - 0.5, (Ko[1, 2] + 0.5) / k - 0.5], [self.K[0, 2], self.K[1, 2]],
                           atol=1.0)
        if not (f_ok and c_ok):
            raise ValueError(f"intrinsics {Ko.tolist()} are not {k} x the model's {self.K.tolist()}")
        if k > 1:
            depth = depth[k // 2::k, k // 2::k]
        return preprocess_depth(torch.as_tensor(np.ascontiguousarray(depth)))

    def log_ratio_fn(self, image: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """h (*, 8) -> log r(S=1 | h) + log r(i | S=1, h) for one preprocessed image (H, W)."""
        emb = self.image.embed_x(image)
        return lambda h: self.success(h) + self.image.forward_embedded(h, emb)


@dataclass
class PlannedHand:
    """One planned hand configuration (world frame).

    Attributes:
        h: (8,) x, quat_xyzw, grasp-type index.
        grasp_type: "basic", "wide" or "pinch".
        T_world_grasp: (4, 4) the grasp frame (palm-face centre, +z approach).
        position: (3,), quat_xyzw: (4,).
        width: the open hand's opening, metres.
        log_posterior: log r(S=1 | h) + log r(i | S=1, h) + log p(h) (unnormalised).
        log_ratio: log r(S=1 | h) + log r(i | S=1, h).
        log_prior: log p(x, q) (p(g) = 1/3 omitted: a constant).
        success_probability: the grasp-only classifier's p(S=1 | h) (it does not see the image).
    """

    h: torch.Tensor
    grasp_type: str
    T_world_grasp: np.ndarray
    position: np.ndarray
    quat_xyzw: np.ndarray
    width: float
    log_posterior: float
    log_ratio: float
    log_prior: float
    success_probability: float


@dataclass
class HandPlan:
    """Result of :func:`plan_multifinger`: ``grasps`` (``[MAP]``), ``type_values`` (each grasp type's
    best log posterior after CG; the MAP's type has the highest) and ``timing`` (seconds)."""

    grasps: list[PlannedHand]
    type_values: dict[str, float]
    timing: dict[str, float] = field(default_factory=dict)


def _planned(model: MultiFingerModel, h: torch.Tensor, image: torch.Tensor) -> PlannedHand:
    with torch.no_grad():
        lr = float(model.log_ratio_fn(image)(h))
        lp = float(model.prior().log_prob(h[:7]))
        ps = float(model.success.log_success_probability(h).exp())
    q = (h[3:7] / h[3:7].norm()).to(torch.float64).numpy()
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix_np(q)
    T[:3, 3] = h[:3].to(torch.float64).numpy()
    return PlannedHand(h.detach().clone(), GRASP_TYPES[int(round(float(h[7])))], T, T[:3, 3].copy(), q,
                       THREE_FINGER_MAX_OPENING, lr + lp, lr, lp, ps)


def plan_multifinger(observation: Observation, model: MultiFingerModel, *, generator: SeedLike,
                     n_prior: int | None = None, cg_steps: int | None = None) -> HandPlan:
    """MAP of p(h | S=1, i) for one depth image: Riemannian CG per grasp type from the best of
    ``n_prior`` prior samples (defaults: the model's, the seed's 1000 and 20).

    Args:
        observation: one depth view from the model's training camera (:meth:`MultiFingerModel.image_from`).
        model: a :class:`MultiFingerModel` (e.g. ``bayesgrasp.models.load_default_three_finger_model()``).
        generator: int seed or torch.Generator (the prior draws).
        n_prior, cg_steps: override the model's planning defaults.

    Returns:
        :class:`HandPlan`; ``grasps[0]`` is the MAP.
    """
    if not isinstance(model, MultiFingerModel):
        raise TypeError(f"model must be a MultiFingerModel, got {type(model).__name__}")
    t0 = time.perf_counter()
    image = model.image_from(observation)
    n_prior = model.n_prior if n_prior is None else n_prior
    cg_steps = model.cg_steps if cg_steps is None else cg_steps
    prior = model.prior()
    g = torch_generator(generator)
    opt = optimise_hands([HandObjective(model.log_ratio_fn(image), True)], prior, n_prior=n_prior,
                         cg_steps=cg_steps, generators=[g])[0]
    t1 = time.perf_counter()
    best = _planned(model, opt.h, image)
    return HandPlan([best], dict(zip(GRASP_TYPES, opt.type_values)),
                    {"optimise": t1 - t0, "total": time.perf_counter() - t0})
