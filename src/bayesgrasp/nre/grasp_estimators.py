"""Grasp ratio estimators r(S | h, o, P) on occupancy features (seed Ch. 9-10).

The observation enters only through the occupancy encoder's three feature
planes (c_xy, c_xz, c_yz; :class:`~bayesgrasp.perception.feature_planes.FeaturePlanes`):
the encoder (trained first, for occupancy, and shared by every ensemble
member) maps the point cloud P to planes once, and the estimator's ``x`` is
those planes stacked into one tensor, ``(*, 3, C, R, R)`` (:func:`planes_to_tensor`).
Each estimator then

1. ``embed_x``: mixes the C channels of every plane into C' by a learned 1x1
   convolution (its own adaptation of the shared features), once per
   observation -> flattened (*, 3 C' R R);
2. ``forward_embedded`` for every grasp h: reads the point-wise feature
   psi(P, c(h)) at the closed-fingertip centre ``c(h) = x + d R(q) e_z``
   (the point the occupancy prior is about, see
   :mod:`bayesgrasp.distributions.occupancy_prior`) and the local feature
   Psi(P, h) - for 4-DoF a k x k crop of c_xy centred at x and rotated by the
   yaw (:func:`~bayesgrasp.perception.features.local_features_s1`), for 6-DoF
   psi on a gripper-aligned 3-D grid covering the fingers
   (:func:`~bayesgrasp.perception.features.local_features_s3`) - and feeds
   them with an embedding of h (box-scaled position; (cos a, sin a, cos 2a,
   sin 2a) or the flattened rotation matrix, invariant to q ~ -q) and the
   label S to an MLP -> log r.

Thousands of grasps against one observation cost one ``grid_sample`` per
plane and one MLP pass; the planes are never copied per grasp.  Everything is
differentiable in h (bilinear sampling), which MAP and HMC need.

``theta`` follows :class:`~bayesgrasp.nre.losses.LabelledNRELoss`: with
``labelled=True`` (default) theta = [h, S] of size D + 1 and the estimator
learns log r(S | h, obs) = log p(S | h, obs) - log p(S | obs); at inference use
``estimator(LabelledNRELoss.join(h, 1.0), x)``.  With ``labelled=False``
theta = h (plain NRE on successful grasps).

Broadcasting: theta (*a, T) against x_embedded (*b, E) gives log r of shape
broadcast(*a, *b), exactly as :class:`~bayesgrasp.nre.estimators.RatioEstimator`;
e.g. (N, T) grasps against one observation (E,) or (1, E), or the loss's
(2, B, T) against (B, E).  Ensembles: :class:`~bayesgrasp.nre.ensembles.RatioEnsemble`
of these (:func:`grasp_ratio_ensemble`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from bayesgrasp._checks import broadcast_shapes, check_finite, check_last_dim, check_tensor
from bayesgrasp.distributions.occupancy_prior import PANDA_FINGERTIP_OFFSET, grasp_point
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.models.checkpoint import register_checkpointable
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.stacked_inference import member_log_r_6dof
from bayesgrasp.perception.features import box_offsets, local_features_s1, local_features_s3
from bayesgrasp.perception.feature_planes import WORKSPACE_HIGH, WORKSPACE_LOW, FeaturePlanes

__all__ = [
    "planes_to_tensor",
    "tensor_to_planes",
    "GraspRatioEstimator",
    "StackedGraspEstimators",
    "grasp_ratio_ensemble",
]


def planes_to_tensor(planes: FeaturePlanes) -> torch.Tensor:
    """Stack the planes of B observations: -> (B, 3, C, R, R), order xy, xz, yz."""
    if not isinstance(planes, FeaturePlanes):
        raise TypeError(f"planes must be FeaturePlanes, got {type(planes).__name__}")
    return torch.stack([planes.xy, planes.xz, planes.yz], dim=1)


def tensor_to_planes(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> FeaturePlanes:
    """Inverse of :func:`planes_to_tensor`: (B, 3, C, R, R) -> FeaturePlanes."""
    x = check_tensor(x, "x")
    if x.dim() != 5 or x.shape[1] != 3:
        raise ValueError(f"x must have shape (B, 3, C, R, R), got {tuple(x.shape)}")
    return FeaturePlanes(x[:, 0], x[:, 1], x[:, 2], low.to(x.dtype), high.to(x.dtype))


def _grouped_by_observation(
    theta: torch.Tensor,
    x_embedded: torch.Tensor,
    evaluate: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
) -> torch.Tensor:
    """Broadcast theta (*a, T) against x_embedded (*b, E), evaluate per observation, restore the order.

    ``evaluate(grouped (n_obs, M, T), x_obs (n_obs, E)) -> (*lead, n_obs, M)``
    (``lead`` e.g. the K members of a stacked ensemble); returns
    ``(*lead, broadcast(*a, *b))``.  Every observation appears equally often in
    a broadcast, so the grasps can be grouped by observation into one batch.
    """
    a, b = theta.shape[:-1], x_embedded.shape[:-1]
    try:
        shape = broadcast_shapes(a, b)
    except RuntimeError as err:
        raise ValueError(f"theta batch shape {tuple(a)} does not broadcast with x batch shape {tuple(b)}") from err
    n_obs = math.prod(b)
    t = theta.expand(*shape, theta.shape[-1]).reshape(-1, theta.shape[-1])
    if n_obs == 1:
        out = evaluate(t.unsqueeze(0), x_embedded.reshape(1, -1))
        return out.reshape(tuple(out.shape[:-2]) + tuple(shape))
    obs_index = torch.arange(n_obs, device=theta.device).reshape(b).expand(shape).reshape(-1)
    order = torch.argsort(obs_index, stable=True)
    grouped = t[order].reshape(n_obs, -1, theta.shape[-1])
    out_sorted = evaluate(grouped, x_embedded.reshape(n_obs, -1))
    out_sorted = out_sorted.reshape(*out_sorted.shape[:-2], -1)
    return out_sorted[..., torch.argsort(order)].reshape(tuple(out_sorted.shape[:-1]) + tuple(shape))


def _ints(value: int | Sequence[int], n: int, name: str) -> tuple[int, ...]:
    vals = (value,) * n if isinstance(value, int) else tuple(value)
    if len(vals) != n or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in vals):
        raise ValueError(f"{name} must be a positive int or {n} positive ints, got {value!r}")
    return vals


def _floats(value: float | Sequence[float], n: int, name: str, positive: bool = True) -> tuple[float, ...]:
    vals = (float(value),) * n if isinstance(value, (int, float)) else tuple(float(v) for v in value)
    if len(vals) != n or not all(math.isfinite(v) and (v > 0 or not positive) for v in vals):
        raise ValueError(f"{name} must be {'a positive' if positive else 'a finite'} number or {n} of them, got {value!r}")
    return vals


@register_checkpointable("GraspRatioEstimator")
class GraspRatioEstimator(nn.Module):
    """log r(S | h, o, P) from point-wise and local occupancy features.

    Args:
        dof: 4 (h = (x, cos a, sin a), top-down, D = 5) or 6 (h = (x, quat_xyzw), D = 7).
        feature_dim: C, channels of the encoder's planes.
        resolution: R, plane cells per side.
        low, high: workspace bounds of the planes (metres; the encoder's).
        reduced_dim: C', channels after the per-estimator 1x1 mixing.
        crop_size, crop_k: 4-DoF crop side (m) and cells per side.
        box_size, box_k, box_centre: 6-DoF grid in the grasp frame (sides in
            m, cells per axis, centre; default covers the closing region of
            the Panda fingers, z in [0, 0.08] from the palm).
        fingertip_offset: d of the point-wise feature's point c(h).
        hidden: MLP widths.
        labelled: theta = [h, S] (True) or theta = h (False).
        seed: int seed of the initial weights (global RNG untouched).
    """

    def __init__(
        self,
        dof: int,
        *,
        feature_dim: int = 32,
        resolution: int = 40,
        low: Sequence[float] = WORKSPACE_LOW,
        high: Sequence[float] = WORKSPACE_HIGH,
        reduced_dim: int = 16,
        crop_size: float = 0.08,
        crop_k: int = 8,
        box_size: float | Sequence[float] = (0.04, 0.08, 0.08),
        box_k: int | Sequence[int] = (2, 4, 4),
        box_centre: Sequence[float] = (0.0, 0.0, 0.04),
        fingertip_offset: float = PANDA_FINGERTIP_OFFSET,
        hidden: Sequence[int] = (256, 256),
        labelled: bool = True,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        for name, value in (("feature_dim", feature_dim), ("resolution", resolution), ("reduced_dim", reduced_dim), ("crop_k", crop_k)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        low_t = _floats(low, 3, "low", positive=False)
        high_t = _floats(high, 3, "high", positive=False)
        if not all(h > lo for lo, h in zip(low_t, high_t)):
            raise ValueError(f"need high > low on every axis, got low={low!r}, high={high!r}")
        if not (math.isfinite(crop_size) and crop_size > 0):
            raise ValueError(f"crop_size must be finite and > 0, got {crop_size!r}")
        box_size_t = _floats(box_size, 3, "box_size")
        box_k_t = _ints(box_k, 3, "box_k")
        box_centre_t = _floats(box_centre, 3, "box_centre", positive=False)
        if not (math.isfinite(fingertip_offset) and fingertip_offset >= 0):
            raise ValueError(f"fingertip_offset must be finite and >= 0, got {fingertip_offset!r}")
        hidden_t = tuple(int(w) for w in hidden)
        if any(w < 1 for w in hidden_t):
            raise ValueError(f"hidden widths must be >= 1, got {hidden!r}")
        self._config: dict[str, Any] = {
            "dof": dof, "feature_dim": feature_dim, "resolution": resolution,
            "low": list(low_t), "high": list(high_t), "reduced_dim": reduced_dim,
            "crop_size": float(crop_size), "crop_k": crop_k, "box_size": list(box_size_t),
            "box_k": list(box_k_t), "box_centre": list(box_centre_t),
            "fingertip_offset": float(fingertip_offset), "hidden": list(hidden_t),
            "labelled": bool(labelled), "seed": seed,
        }
        self.dof = dof
        self.labelled = bool(labelled)
        self.h_dim = 5 if dof == 4 else 7
        self.theta_dim = self.h_dim + (1 if self.labelled else 0)
        self.x_event_shape = (3, feature_dim, resolution, resolution)
        self.reduced_dim = reduced_dim
        self.resolution = resolution
        self.x_embedded_features = 3 * reduced_dim * resolution * resolution
        self.crop_size, self.crop_k = float(crop_size), crop_k
        self.box_size, self.box_k, self.box_centre = box_size_t, box_k_t, box_centre_t
        self.fingertip_offset = float(fingertip_offset)
        self.register_buffer("low", torch.tensor(low_t), persistent=False)
        self.register_buffer("high", torch.tensor(high_t), persistent=False)
        local_cells = crop_k * crop_k if dof == 4 else math.prod(box_k_t)
        pose_features = 3 + (4 if dof == 4 else 9) + (1 if self.labelled else 0)
        self.in_features = pose_features + reduced_dim * (1 + local_cells)
        # torch's initialisers draw from the global RNG: fork it, seeded, so
        # construction is reproducible and leaves the caller's stream alone.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.mix = nn.Conv2d(feature_dim, reduced_dim, kernel_size=1)
            layers: list[nn.Module] = []
            width = self.in_features
            for w in hidden_t:
                layers += [nn.Linear(width, w), nn.ReLU()]
                width = w
            layers.append(nn.Linear(width, 1))
            self.mlp = nn.Sequential(*layers)

    # ------------------------------------------------------------------ config
    def get_config(self) -> dict[str, Any]:
        return dict(self._config)

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> GraspRatioEstimator:
        cfg = dict(config)
        return cls(cfg.pop("dof"), **cfg)

    # ----------------------------------------------------------- observation
    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """Stacked planes (*, 3, C, R, R) -> (*, 3 C' R R), once per observation."""
        x = check_tensor(x, "x")
        if x.dim() < 4 or tuple(x.shape[-4:]) != self.x_event_shape:
            raise ValueError(f"x must have shape (*, {', '.join(map(str, self.x_event_shape))}) (stacked planes), got {tuple(x.shape)}")
        check_finite(x, "x")
        batch = x.shape[:-4]
        flat = x.reshape(-1, *self.x_event_shape[1:]).to(self.mix.weight.dtype)
        mixed = self.mix(flat)  # (B * 3, C', R, R)
        return mixed.reshape(*batch, self.x_embedded_features)

    def embedded_planes(self, x_embedded: torch.Tensor) -> FeaturePlanes:
        """(B, 3 C' R R) -> the reduced FeaturePlanes (B, C', R, R)."""
        r = self.resolution
        t = x_embedded.reshape(-1, 3, self.reduced_dim, r, r)
        return tensor_to_planes(t, self.low, self.high)

    # ----------------------------------------------------------------- grasps
    def _pose_features(self, h: torch.Tensor) -> torch.Tensor:
        pos = 2.0 * (h[..., :3] - self.low.to(h.dtype)) / (self.high - self.low).to(h.dtype) - 1.0
        if self.dof == 4:
            c, s = h[..., 3], h[..., 4]
            # Double angle: the Panda is symmetric under a half turn about z.
            rot = torch.stack([c, s, c * c - s * s, 2 * c * s], dim=-1)
        else:
            rot = quat_xyzw_to_matrix(h[..., 3:]).flatten(-2)
        return torch.cat([pos, rot], dim=-1)

    def features(self, planes: FeaturePlanes, theta: torch.Tensor) -> torch.Tensor:
        """MLP input for grasps theta (B, M, T) against reduced planes (B, ...) -> (B, M, F)."""
        h = theta[..., : self.h_dim]
        x = h[..., :3]
        psi = planes.sample(grasp_point(h, self.fingertip_offset))  # (B, M, C')
        if self.dof == 4:
            local = local_features_s1(planes, x, h[..., 3:5], size=self.crop_size, k=self.crop_k)
        else:
            local = local_features_s3(planes, x, h[..., 3:7], size=self.box_size, k=self.box_k, centre=self.box_centre)
        parts = [self._pose_features(h)]
        if self.labelled:
            parts.append(theta[..., self.h_dim :])
        parts += [psi, local.flatten(2)]
        return torch.cat(parts, dim=-1)

    def _check_theta(self, theta: torch.Tensor) -> torch.Tensor:
        theta = check_tensor(theta, "theta")
        check_last_dim(theta, self.theta_dim, "theta")
        check_finite(theta, "theta")
        rot = theta[..., 3 : self.h_dim]
        norm = rot.norm(dim=-1)
        tol = 1e-3 if theta.dtype != torch.float64 else 1e-6
        if bool(((norm - 1.0).abs() > tol).any()):
            what = "(cos a, sin a)" if self.dof == 4 else "quat_xyzw"
            raise ValueError(f"theta[..., 3:{self.h_dim}] must be a unit {what}; norms range {float(norm.min()):.4g}..{float(norm.max()):.4g}")
        return theta

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """theta (*a, T), embedded x (*b, E) -> log r (broadcast(*a, *b),)."""
        theta = self._check_theta(theta)
        x_embedded = check_tensor(x_embedded, "x_embedded")
        check_last_dim(x_embedded, self.x_embedded_features, "x_embedded")
        dtype = self.mix.weight.dtype

        def evaluate(grouped: torch.Tensor, x_obs: torch.Tensor) -> torch.Tensor:
            planes = self.embedded_planes(x_obs.to(dtype))
            return self.mlp(self.features(planes, grouped))[..., 0]

        return _grouped_by_observation(theta.to(dtype), x_embedded, evaluate)

    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """theta (*a, T), stacked planes x (*b, 3, C, R, R) -> log r (broadcast(*a, *b),)."""
        return self.forward_embedded(theta, self.embed_x(x))

    @classmethod
    def stack(cls, members: Sequence[nn.Module], *, detach: bool = True) -> StackedGraspEstimators | None:
        """The batched form of ``members`` (:class:`StackedGraspEstimators`), or None if they cannot be stacked.

        :class:`~bayesgrasp.nre.ensembles.RatioEnsemble` calls this to evaluate
        its members in one pass.
        """
        if not StackedGraspEstimators.compatible(members):
            return None
        return StackedGraspEstimators(members, detach=detach)  # type: ignore[arg-type]


class StackedGraspEstimators:
    """K :class:`GraspRatioEstimator` members of one configuration evaluated as one batched module.

    The members differ only in their weights (and seeds), so every member reads
    its features at the same points: their reduced planes are stacked along the
    channel axis, (B, K C', R, R), and sampled by one ``grid_sample`` per plane
    for all members, and the K MLPs run as batched matrix products with the
    weights stacked to (K, in, out).  The output equals the members' own
    ``forward_embedded`` up to float round-off (the sums of the matrix products
    may be taken in another order).  Built from the members as they are
    (:meth:`GraspRatioEstimator.stack`); the checkpoint format is the members'.

    Args:
        members: K >= 1 estimators with equal configurations up to ``seed``.
        detach: read the weights detached (inference: no gradient reaches the
            parameters; gradients with respect to theta still flow).  With
            ``detach=False`` the stacked weights are differentiable views of
            the members' (training through the ensemble).
    """

    def __init__(self, members: Sequence[GraspRatioEstimator], *, detach: bool = True) -> None:
        members = list(members)
        if not members:
            raise ValueError("members must hold at least one estimator")
        if not self.compatible(members):
            raise ValueError("members must be GraspRatioEstimators with one configuration (up to seed), dtype and device")
        first = members[0]
        self.first = first
        self.detached = bool(detach)
        self.k = len(members)
        self.dof = first.dof
        self.theta_dim = first.theta_dim
        self.x_embedded_features = first.x_embedded_features
        self.reduced_dim = first.reduced_dim
        self.resolution = first.resolution

        def get(t: torch.Tensor) -> torch.Tensor:
            return t.detach() if detach else t

        linears = [[layer for layer in m.mlp if isinstance(layer, nn.Linear)] for m in members]
        # (K, in, out) and (K, 1, out) per layer, for baddbmm.
        self.weights = [torch.stack([get(ls[i].weight) for ls in linears]).transpose(1, 2) for i in range(len(linears[0]))]
        self.biases = [torch.stack([get(ls[i].bias) for ls in linears])[:, None, :] for i in range(len(linears[0]))]
        self.dtype = first.mix.weight.dtype
        self.box_offsets = box_offsets(first.box_size, first.box_k, centre=first.box_centre, dtype=self.dtype,
                                       device=first.mix.weight.device)  # (kx, ky, kz, 3)

    @staticmethod
    def compatible(members: Sequence[nn.Module]) -> bool:
        """Whether ``members`` can be stacked: GraspRatioEstimators, equal configs up to seed, one dtype/device."""
        if not members or not all(type(m) is GraspRatioEstimator for m in members):
            return False
        def key(m: GraspRatioEstimator) -> tuple[Any, ...]:
            cfg = {k: v for k, v in m.get_config().items() if k != "seed"}
            layers = tuple(type(layer).__name__ for layer in m.mlp)
            return (repr(sorted(cfg.items())), layers, m.mix.weight.dtype, m.mix.weight.device)
        k0 = key(members[0])  # type: ignore[arg-type]
        return all(key(m) == k0 for m in members[1:])  # type: ignore[arg-type]

    # ----------------------------------------------------------- observation
    def stacked_planes(self, x_embedded: torch.Tensor) -> FeaturePlanes:
        """Concatenated member embeddings (B, K E) -> planes (B, K C', R, R), member-major channels."""
        r, c = self.resolution, self.reduced_dim
        t = x_embedded.reshape(-1, self.k, 3, c, r, r).to(self.dtype).transpose(1, 2)
        return tensor_to_planes(t.reshape(-1, 3, self.k * c, r, r), self.first.low, self.first.high)

    # ----------------------------------------------------------------- grasps
    def features(self, planes: FeaturePlanes, theta: torch.Tensor) -> torch.Tensor:
        """MLP inputs of every member: theta (B, M, T), stacked planes (B, K C', R, R) -> (K, B, M, F).

        The same layout per member as :meth:`GraspRatioEstimator.features`.
        """
        if self.first.dof == 4:
            return self._features_4dof(planes, theta)
        return self.features_6dof(planes.sample_normalized, theta)[0]

    def _features_4dof(self, planes: FeaturePlanes, theta: torch.Tensor) -> torch.Tensor:
        est, k, c = self.first, self.k, self.reduced_dim
        h = theta[..., : est.h_dim]
        x = h[..., :3]
        lead = theta.shape[:-1]  # (B, M)
        psi = planes.sample(grasp_point(h, est.fingertip_offset))  # (B, M, K C')
        local = local_features_s1(planes, x, h[..., 3:5], size=est.crop_size, k=est.crop_k)
        # (B, M, K C', k, k) -> (B, M, K, C' k k): member k's own flattened crop.
        local = local.reshape(*lead, k, -1)
        pose = [est._pose_features(h)]
        if est.labelled:
            pose.append(theta[..., est.h_dim :])
        return self._layout(pose, psi, local, lead)

    def features_6dof(self, sample: Callable[[torch.Tensor], torch.Tensor], theta: torch.Tensor
                      ) -> tuple[torch.Tensor, dict[str, Any]]:
        """6-DoF MLP inputs (K, B, M, F) and what a hand-written backward reads.

        As :meth:`GraspRatioEstimator.features`, with one rotation matrix per grasp for the pose
        feature and the box, and psi at c(h) and on the box read by one call of ``sample``
        (normalised points (B, M, 1 + cells, 3) -> (B, M, 1 + cells, K C'): the planes'
        ``sample_normalized``, or :func:`~bayesgrasp.perception.feature_planes.sample_stacked`).

        Returns:
            the features, and ``{"h", "rot", "u", "n_pose", "cells"}`` (the grasps, their rotation
            matrices, the normalised sample points, the pose feature's width, the box's cells).
        """
        est, k, c = self.first, self.k, self.reduced_dim
        h = theta[..., : est.h_dim]
        x = h[..., :3]
        lead = theta.shape[:-1]  # (B, M)
        rot = quat_xyzw_to_matrix(h[..., 3:7])  # (B, M, 3, 3)
        box = x[..., None, None, None, :] + torch.einsum("bmij,xyzj->bmxyzi", rot, self.box_offsets)
        points = torch.cat([grasp_point(h, est.fingertip_offset).unsqueeze(-2), box.reshape(*lead, -1, 3)], dim=-2)
        u = 2.0 * (points - est.low) / (est.high - est.low) - 1.0  # FeaturePlanes.normalize
        sampled = sample(u)  # (B, M, 1 + cells, K C')
        psi = sampled[..., 0, :]
        cells = sampled.shape[-2] - 1
        # (B, M, cells, K, C') -> (B, M, K, C' * cells): member k's own flattened box, channel-major.
        local = sampled[..., 1:, :].reshape(*lead, cells, k, c).permute(0, 1, 3, 4, 2).reshape(*lead, k, c * cells)
        pos = 2.0 * (x - est.low.to(h.dtype)) / (est.high - est.low).to(h.dtype) - 1.0
        pose = [torch.cat([pos, rot.flatten(-2)], dim=-1)]
        if est.labelled:
            pose.append(theta[..., est.h_dim :])
        feats = self._layout(pose, psi, local, lead)
        n_pose = sum(p.shape[-1] for p in pose)
        return feats, {"h": h, "rot": rot, "u": u, "n_pose": n_pose, "cells": cells}

    def _layout(self, pose: list[torch.Tensor], psi: torch.Tensor, local: torch.Tensor, lead: torch.Size) -> torch.Tensor:
        """Pose parts (B, M, *), psi (B, M, K C'), local (B, M, K, L) -> member-major inputs (K, B, M, F)."""
        k, c = self.k, self.reduced_dim
        pose_t = torch.cat(pose, dim=-1)
        shared = pose_t.unsqueeze(-2).expand(*lead, k, pose_t.shape[-1])
        feats = torch.cat([shared, psi.reshape(*lead, k, c), local], dim=-1)  # (B, M, K, F)
        return feats.movedim(-2, 0)

    def mlp(self, feats: torch.Tensor, activations: list[torch.Tensor] | None = None) -> torch.Tensor:
        """The K MLPs at once: (K, *, F) -> (K, *); appends each hidden ReLU output (K, N, H) to ``activations``."""
        lead = feats.shape[1:-1]
        net = feats.reshape(self.k, -1, feats.shape[-1])
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            net = torch.baddbmm(b, net, w)
            if i < last:
                net = torch.relu(net)
                if activations is not None:
                    activations.append(net)
        return net.reshape(self.k, *lead)

    def member_log_r_planes(self, theta: torch.Tensor, planes: FeaturePlanes) -> torch.Tensor:
        """Per-member log r of grasps theta (B, M, T) against stacked planes (B, ...) -> (K, B, M); no checks."""
        return self.mlp(self.features(planes, theta.to(self.dtype)))

    def member_log_r_inference(self, theta: torch.Tensor, planes: FeaturePlanes, planes_stacked: torch.Tensor) -> torch.Tensor:
        """:meth:`member_log_r_planes` for inference against fixed planes: (B, M, T) -> (K, B, M), no checks.

        6-DoF members built with ``detach=True`` run as one autograd node with a hand-written
        gradient in theta (:func:`~bayesgrasp.nre.stacked_inference.member_log_r_6dof`; the values
        are equal bit for bit); otherwise :meth:`member_log_r_planes`.

        Args:
            planes: :meth:`stacked_planes` of the observation.
            planes_stacked: ``planes.stack()``, prepared once per observation.
        """
        if self.dof == 6 and self.detached:
            return member_log_r_6dof(self, planes_stacked, theta.to(self.dtype))
        return self.member_log_r_planes(theta, planes)

    def member_log_r_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """theta (*a, T), concatenated embeddings (*b, K E) -> per-member log r (K, broadcast(*a, *b))."""
        theta = self.first._check_theta(theta)
        x_embedded = check_tensor(x_embedded, "x_embedded")
        check_last_dim(x_embedded, self.k * self.x_embedded_features, "x_embedded")

        def evaluate(grouped: torch.Tensor, x_obs: torch.Tensor) -> torch.Tensor:
            if grouped.shape[1] == 0:  # no grasps: nothing to crop or reshape
                return grouped.new_zeros(self.k, *grouped.shape[:2])
            return self.member_log_r_planes(grouped, self.stacked_planes(x_obs))

        return _grouped_by_observation(theta.to(self.dtype), x_embedded, evaluate)

    def check_theta(self, theta: torch.Tensor) -> torch.Tensor:
        """The members' theta check (shape (*, T), finite, unit rotation part)."""
        return self.first._check_theta(theta)


def grasp_ratio_ensemble(dof: int, n_members: int = 5, *, seed: int = 0, combine: str = "mean_ratio", **kwargs: Any) -> RatioEnsemble:
    """K :class:`GraspRatioEstimator` members with seeds ``seed, seed + 1, ...``.

    The seed's Ch. 10 uses 5 members and r = mean_k r_k (``"mean_ratio"``).
    """
    if isinstance(n_members, bool) or not isinstance(n_members, int) or n_members < 1:
        raise ValueError(f"n_members must be a positive int, got {n_members!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    return RatioEnsemble([GraspRatioEstimator(dof, seed=seed + k, **kwargs) for k in range(n_members)], combine)
