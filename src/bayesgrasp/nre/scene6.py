"""The ratio network of the seed's Ch. 8: scene-conditioned 6-DoF grasping from a TSDF.

One member, :class:`TSDFRatio`, estimates log r(S=1 | h, V) for a 6-DoF hand
configuration h = (x, q) (``(*, 7)``: the grasp centre x in the world frame,
metres, and quat_xyzw q, q ~ -q) and an observation V made of the 40^3 TSDF
grid (:meth:`~bayesgrasp.perception.tsdf.TSDFVolume.vgn_grid`) and the object's
4-D pose ``(x, y, z, yaw)`` read from it
(:func:`~bayesgrasp.perception.tsdf.object_box_from_tsdf`).  In tensors the
observation is one flat vector ``(*, R^3 + 4)``: the grid (x, y, z index order,
flattened) followed by the pose (:func:`pack_observation`), so that a
:class:`~bayesgrasp.nre.ensembles.RatioEnsemble` of members takes it like any
other observation.

Architecture (the seed's): 4 Conv3d layers (3^3, stride 2: 40 -> 20 -> 10 -> 5 -> 3)
and an FC layer embed the grid once per scene (:meth:`TSDFRatio.embed_x`); the
head, 2 FC layers of 256, sees [h's encoding, the pose's encoding, the
embedding] (:meth:`TSDFRatio.forward_embedded`), so an optimiser's steps run
the head only.  The encodings: x scaled from the workspace cube
``[0, workspace_size]^3`` to [-1, 1] (3; the seed scales x through the object box's
bijection instead), the flattened rotation matrix R(q)
(9); the object's centre scaled the same way (3) and its yaw as
``(cos 4 yaw, sin 4 yaw)`` (2: the box's yaw is defined modulo pi/2); and x
relative to the object's centre in units of 0.1 m (3; a function of the
inputs above, given to the head so that a small data set need not learn the
subtraction).

Training makes each member a *balanced* classifier of S given (h, V): its logit
l estimates log p(h | V, S=1) / p(h | V, S=0) + c(V); with the training data's
base rate pi, :meth:`TSDFRatio.forward_embedded` returns
l - log(pi e^l + 1 - pi), the log ratio r(S=1 | h, V) up to a per-scene
constant, which changes no argmax over h (as :class:`~bayesgrasp.nre.multifinger.SuccessRatio`
does for the grasp-only classifier of Ch. 7).  Weights are drawn from ``seed``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from bayesgrasp._checks import check_finite, check_tensor
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.models.checkpoint import register_checkpointable
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.multifinger import _init_, _mlp
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["POSE_DIM", "SCENE6_HAND_DIM", "RELATIVE_SCALE", "pack_observation", "TSDFRatio", "tsdf_ensemble"]

#: The object's pose (x, y, z, yaw) that follows the grid in an observation vector.
POSE_DIM = 4
#: Size of h: x (3) + quat_xyzw (4).
SCENE6_HAND_DIM = 7
#: Unit (m) of the grasp centre relative to the object's centre in the head's input.
RELATIVE_SCALE = 0.1


def pack_observation(grid: torch.Tensor | np.ndarray, pose_4d: torch.Tensor | np.ndarray) -> torch.Tensor:
    """One observation vector from a grid ``(*, [1,] R, R, R)`` and a pose ``(*, 4)``: ``(*, R^3 + 4)`` float32."""
    g = torch.as_tensor(grid, dtype=torch.float32)
    p = torch.as_tensor(pose_4d, dtype=torch.float32)
    if p.shape[-1:] != (POSE_DIM,):
        raise ValueError(f"pose_4d must have shape (*, 4) (x, y, z, yaw), got {tuple(p.shape)}")
    if g.dim() >= 4 and g.shape[-4] == 1 and g.dim() == p.dim() + 3:
        g = g.squeeze(-4)
    if g.dim() < 3 or not (g.shape[-1] == g.shape[-2] == g.shape[-3]):
        raise ValueError(f"grid must have shape (*, R, R, R), got {tuple(g.shape)}")
    if g.shape[:-3] != p.shape[:-1]:
        raise ValueError(f"grid batch {tuple(g.shape[:-3])} and pose batch {tuple(p.shape[:-1])} differ")
    return torch.cat([g.flatten(-3), p], dim=-1)


@register_checkpointable("TSDFRatio")
class TSDFRatio(nn.Module):
    """log r(S=1 | h, V): a 3D-CNN embedding of the TSDF, the object's 4-D pose and h (see the module docstring).

    Args:
        resolution: the grid's voxels per side (the seed: 40).
        workspace_size: the grid's cube side (m; the workspace ``[0, size]^3``); x is scaled from it.
        channels: the 4 Conv3d layers' widths.
        embed_dim: size of the grid's embedding.
        hidden: the head's hidden widths (the seed: 2 of 256).
        base_rate: p(S=1) of the training data (:meth:`set_base_rate`).
        seed: initial weights.
    """

    def __init__(self, resolution: int = 40, workspace_size: float = 0.3, channels: Sequence[int] = (4, 8, 16, 16),
                 embed_dim: int = 32, hidden: Sequence[int] = (256, 256), base_rate: float = 0.5, *,
                 seed: SeedLike = 0) -> None:
        super().__init__()
        if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 8:
            raise ValueError(f"resolution must be an int >= 8, got {resolution!r}")
        if not (math.isfinite(workspace_size) and workspace_size > 0):
            raise ValueError(f"workspace_size must be finite and > 0, got {workspace_size!r}")
        self.resolution, self.workspace_size = int(resolution), float(workspace_size)
        self.channels = tuple(int(c) for c in channels)
        self.hidden = tuple(int(h) for h in hidden)
        if len(self.channels) != 4 or min(self.channels) < 1:
            raise ValueError(f"channels must hold 4 widths >= 1, got {channels!r}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must hold widths >= 1, got {hidden!r}")
        if isinstance(embed_dim, bool) or not isinstance(embed_dim, int) or embed_dim < 1:
            raise ValueError(f"embed_dim must be an int >= 1, got {embed_dim!r}")
        g = torch_generator(seed)
        convs: list[nn.Module] = []
        c_in = 1
        for c in self.channels:
            convs += [nn.utils.skip_init(nn.Conv3d, c_in, c, 3, stride=2, padding=1), nn.SiLU()]
            c_in = c
        self.conv = nn.Sequential(*convs)
        r = self.resolution
        for _ in range(4):
            r = (r + 1) // 2
        self.fc = nn.utils.skip_init(nn.Linear, c_in * r ** 3, embed_dim)
        _init_([m for m in self.conv if isinstance(m, nn.Conv3d)] + [self.fc], g, gain=math.sqrt(6.0))
        self.embed_dim = embed_dim
        #: What :meth:`embed_x` returns per observation: the embedding and the raw pose.
        self.x_embedded_features = embed_dim + POSE_DIM
        self.head = _mlp([12 + 5 + 3 + embed_dim, *self.hidden, 1])
        _init_([m for m in self.head if isinstance(m, nn.Linear)], g)
        self.register_buffer("base_rate", torch.tensor(0.5))
        self.set_base_rate(base_rate)

    @property
    def x_dim(self) -> int:
        """Size of an observation vector: R^3 + 4."""
        return self.resolution ** 3 + POSE_DIM

    def set_base_rate(self, base_rate: float) -> None:
        """Set p(S=1) of the training data, 0 < base_rate < 1."""
        if not (0.0 < float(base_rate) < 1.0):
            raise ValueError(f"base_rate must lie in (0, 1), got {base_rate!r}")
        self.base_rate.fill_(float(base_rate))

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """Observation vectors ``(*, R^3 + 4)`` -> ``(*, embed_dim + 4)`` (the grid's embedding, then the pose)."""
        check_tensor(x, "x")
        if x.dim() < 1 or x.shape[-1] != self.x_dim:
            raise ValueError(f"x must be observation vectors (*, {self.x_dim}) (grid {self.resolution}^3 and the "
                             f"4-D pose; see pack_observation), got {tuple(x.shape)}")
        check_finite(x, "x")
        batch = x.shape[:-1]
        flat = x.reshape(-1, self.x_dim).to(self.fc.weight.dtype)
        r = self.resolution
        grid = flat[:, :-POSE_DIM].reshape(-1, 1, r, r, r) - 0.5  # centred: empty 0 -> -0.5, surface ~0
        e = torch.nn.functional.silu(self.fc(self.conv(grid).flatten(1)))
        return torch.cat([e, flat[:, -POSE_DIM:]], dim=-1).reshape(*batch, self.x_embedded_features)

    def _features(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        check_tensor(theta, "theta")
        if theta.dim() < 1 or theta.shape[-1] != SCENE6_HAND_DIM:
            raise ValueError(f"theta (h = x, quat_xyzw) must have shape (*, 7), got {tuple(theta.shape)}")
        check_tensor(x_embedded, "x_embedded")
        if x_embedded.dim() < 1 or x_embedded.shape[-1] != self.x_embedded_features:
            raise ValueError(f"x_embedded must have shape (*, {self.x_embedded_features}), got {tuple(x_embedded.shape)}")
        t = theta.to(self.fc.weight.dtype)
        e = x_embedded.to(t.dtype)
        batch = torch.broadcast_shapes(t.shape[:-1], e.shape[:-1])
        t = t.expand(*batch, SCENE6_HAND_DIM)
        e = e.expand(*batch, self.x_embedded_features)
        half = 0.5 * self.workspace_size
        x = t[..., :3]
        q = t[..., 3:7]
        R = quat_xyzw_to_matrix(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)).flatten(-2)
        pose = e[..., -POSE_DIM:]
        centre = pose[..., :3]
        yaw = pose[..., 3:4]
        return torch.cat([(x - half) / half, R, (centre - half) / half, torch.cos(4.0 * yaw), torch.sin(4.0 * yaw),
                          (x - centre) / RELATIVE_SCALE, e[..., :-POSE_DIM]], dim=-1)

    def logit_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """The balanced classifier's logit for h ``(*a, 7)`` and embeddings ``(*b, E + 4)`` -> ``broadcast(*a, *b)``."""
        return self.head(self._features(theta, x_embedded)).squeeze(-1)

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """log r(S=1 | h, V) (up to a per-scene constant): h ``(*a, 7)``, embeddings ``(*b, E + 4)`` -> ``broadcast(*a, *b)``."""
        lg = self.logit_embedded(theta, x_embedded)
        pi = self.base_rate.to(lg.dtype)
        return lg - torch.logaddexp(torch.log(pi) + lg, torch.log1p(-pi))

    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log r(S=1 | h, V) for h ``(*a, 7)`` and observation vectors ``(*b, R^3 + 4)`` -> ``broadcast(*a, *b)``."""
        return self.forward_embedded(theta, self.embed_x(x))

    def get_config(self) -> dict[str, Any]:
        return {"resolution": self.resolution, "workspace_size": self.workspace_size, "channels": list(self.channels),
                "embed_dim": self.embed_dim, "hidden": list(self.hidden), "base_rate": float(self.base_rate)}


def tsdf_ensemble(members: Sequence[TSDFRatio]) -> RatioEnsemble:
    """The seed's Ch. 8 ensemble: log r = log mean_k exp(log r_k) (``RatioEnsemble(combine="mean_ratio")``)."""
    members = list(members)
    if not members or not all(isinstance(m, TSDFRatio) for m in members):
        raise TypeError("members must be one or more TSDFRatio networks")
    return RatioEnsemble(members, combine="mean_ratio")
