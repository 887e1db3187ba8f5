"""Amortised MAP: a small head from an observation's feature planes to ranked grasps in one pass.

The full planner (:func:`~bayesgrasp.planning.planner.plan_posterior`) draws ~1,000 prior
samples, scores them and runs 25 Riemannian Adam steps of the posterior from the best 10.
:class:`AmortisedHead` is distilled from that planner (``planning/amortised_training.py``):
it reads the occupancy network's feature planes of the observation (the
:class:`~bayesgrasp.planning.posterior.GraspPosterior` computes them anyway) and predicts, for
every cell of a 3-D grid over the prior's box (the fingertip centre c of a grasp),

- a quality logit (which cells hold the posterior's best grasps, ranked),
- an offset of c inside its cell (at most one cell size),
- an orientation: a 6-D rotation representation (the first two columns of R, Gram-Schmidt)
  for 6-DoF, a unit (cos a, sin a) for 4-DoF top-down grasps.

A parallel-jaw grasp and its turn by pi about the approach axis close on the same contacts,
so the orientation is learned up to that flip (the loss is the smaller of the two distances)
and both are proposed: :meth:`AmortisedHead.propose` returns ``2 n`` grasps h for the ``n``
best cells.  :func:`~bayesgrasp.planning.planner.plan_amortised` scores them with the real
posterior in one gradient-free batch and optionally refines the best by a few optimiser steps.

The head is valid only for the grasp model it was distilled from: it records that model's
:func:`model_fingerprint` (a sha256 of its config and weights) and :meth:`AmortisedHead.check_model`
refuses any other model (:class:`AmortisedModelMismatchError`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp.geometry.transforms import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from bayesgrasp.models.checkpoint import module_to_config, register_checkpointable

__all__ = ["AmortisedHead", "AmortisedModelMismatchError", "cell_grid", "cell_index", "model_fingerprint",
           "orientation_repr"]

#: Plane order of :func:`~bayesgrasp.nre.grasp_estimators.planes_to_tensor` and the coordinates
#: (W axis, H axis) each plane is indexed by.
_PLANE_AXES: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2))


class AmortisedModelMismatchError(ValueError):
    """An amortised head used with a grasp model other than the one it was distilled from."""


#: config keys of a grasp model that change reported probabilities only, never a plan
_CALIBRATOR_KEYS = ("calibrator", "optimum_calibrator")


def model_fingerprint(model: nn.Module) -> str:
    """sha256 (hex) of a module's checkpoint config and every state-dict tensor (name, dtype, shape, bytes).

    Two grasp models have the same fingerprint exactly when they plan alike: the same class,
    the same config (prior box, fingertip offset, ...) and the same weights.  The calibrators a
    config may carry (``calibrator``, ``optimum_calibrator``) are left out: a monotone map of the
    reported probability changes no plan, so a model recalibrated keeps its head.  It does not
    depend on where the model was loaded from.  About 10 ms for a shipped grasp model.
    """
    config = module_to_config(model)
    inner = config.get("config")
    if isinstance(inner, dict):
        config = {**config, "config": {k: v for k, v in inner.items() if k not in _CALIBRATOR_KEYS}}
    h = hashlib.sha256()
    h.update(json.dumps(config, sort_keys=True, separators=(",", ":")).encode())
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _model_state_key(model: nn.Module) -> tuple[Any, ...]:
    """What identifies a model's current state cheaply: identity, config, tensors' storage and versions."""
    config = json.dumps(module_to_config(model), sort_keys=True, separators=(",", ":"), default=str)
    tensors = tuple((name, t.data_ptr(), t._version) for name, t in model.state_dict(keep_vars=True).items())
    return id(model), config, tensors


def cell_grid(low: Sequence[float], high: Sequence[float], shape: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres ``(G, 3)`` (float64; index (iz * ny + iy) * nx + ix) and the cell size ``(3,)`` of a box grid."""
    lo = torch.tensor(list(low), dtype=torch.float64)
    hi = torch.tensor(list(high), dtype=torch.float64)
    n = torch.tensor(list(shape), dtype=torch.float64)
    size = (hi - lo) / n
    axes = [lo[i] + (torch.arange(int(shape[i]), dtype=torch.float64) + 0.5) * size[i] for i in range(3)]
    zz, yy, xx = torch.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return torch.stack([xx, yy, zz], dim=-1).reshape(-1, 3), size


def cell_index(c: torch.Tensor, low: Sequence[float], high: Sequence[float], shape: Sequence[int]) -> torch.Tensor:
    """Grid cell ``(*,)`` (int64) of points ``c`` ``(*, 3)`` (clamped into the grid), ordered as :func:`cell_grid`."""
    lo = torch.tensor(list(low), dtype=c.dtype)
    hi = torch.tensor(list(high), dtype=c.dtype)
    n = torch.tensor(list(shape))
    i = torch.floor((c - lo) / (hi - lo) * n.to(c.dtype)).long()
    i = torch.minimum(torch.clamp(i, min=0), n - 1)
    return (i[..., 2] * int(shape[1]) + i[..., 1]) * int(shape[0]) + i[..., 0]


def orientation_repr(h: torch.Tensor) -> torch.Tensor:
    """The head's orientation target of grasps h: ``(*, 7)`` -> ``(*, 6)`` (R's first two columns), ``(*, 5)`` -> ``(*, 2)``.

    Turning a grasp by pi about its approach axis negates this representation.
    """
    if h.shape[-1] == 5:
        return h[..., 3:5]
    if h.shape[-1] == 7:
        R = quat_xyzw_to_matrix(h[..., 3:7])
        return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)
    raise ValueError(f"h must have shape (*, 5) or (*, 7), got {tuple(h.shape)}")


def _gram_schmidt(v: torch.Tensor) -> torch.Tensor:
    """``(*, 6)`` -> rotation ``(*, 3, 3)`` whose first two columns are the orthonormalised halves."""
    a, b = v[..., :3], v[..., 3:]
    x = F.normalize(a, dim=-1, eps=1e-8)
    y = F.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1, eps=1e-8)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


@register_checkpointable("AmortisedHead")
class AmortisedHead(nn.Module):
    """Per-cell quality, offset and orientation from stacked feature planes (module docstring).

    Args:
        dof: 4 or 6.
        channels: C of the feature planes it reads.
        prior_low, prior_high: the grid's box: the teacher model's prior box (of c), m.
        grid: cells per axis (nx, ny, nz).
        fingertip_offset: d of c = x + d R e_z (the teacher model's), m.
        plane_low, plane_high: the feature planes' workspace box, m.
        hidden: width of the per-cell MLP (the plane convolutions keep the planes' C channels).
        teacher_fingerprint: :func:`model_fingerprint` of the grasp model distilled from.
        teacher_name: its name (for messages), e.g. ``"grasp6_r1"``.
        init_seed: seed of the initial weights (drawn in a forked RNG state: the global one is
            untouched). Not part of the config: a checkpoint's weights are in its state dict.
    """

    def __init__(
        self,
        dof: int,
        *,
        channels: int = 32,
        prior_low: Sequence[float] = (0.02, 0.02, 0.055),
        prior_high: Sequence[float] = (0.28, 0.28, 0.30),
        grid: Sequence[int] = (13, 13, 10),
        fingertip_offset: float = 0.05,
        plane_low: Sequence[float] = (0.0, 0.0, 0.0),
        plane_high: Sequence[float] = (0.3, 0.3, 0.3),
        hidden: int = 64,
        teacher_fingerprint: str = "",
        teacher_name: str = "",
        init_seed: int = 0,
    ) -> None:
        super().__init__()
        if isinstance(init_seed, bool) or not isinstance(init_seed, int):
            raise TypeError(f"init_seed must be an int, got {type(init_seed).__name__}")
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        if len(grid) != 3 or any(int(g) < 1 for g in grid):
            raise ValueError(f"grid must be 3 ints >= 1, got {grid!r}")
        self.dof = int(dof)
        self.channels = int(channels)
        self.prior_low = tuple(float(v) for v in prior_low)
        self.prior_high = tuple(float(v) for v in prior_high)
        self.grid = tuple(int(g) for g in grid)
        self.fingertip_offset = float(fingertip_offset)
        self.plane_low = tuple(float(v) for v in plane_low)
        self.plane_high = tuple(float(v) for v in plane_high)
        self.hidden = int(hidden)
        self.teacher_fingerprint = str(teacher_fingerprint)
        self.teacher_name = str(teacher_name)
        self.orientation_dim = 6 if dof == 6 else 2
        self._verified: tuple[Any, ...] | None = None
        # Context: the planes pooled to half resolution (15 mm cells), two 3x3 convolutions (~6 cm
        # receptive field); detail: the raw planes. Both sampled at the cell centres.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            self._build_layers(channels, hidden)
        centres, size = cell_grid(self.prior_low, self.prior_high, self.grid)
        plo = torch.tensor(self.plane_low, dtype=torch.float64)
        phi = torch.tensor(self.plane_high, dtype=torch.float64)
        unit = 2.0 * (centres - plo) / (phi - plo) - 1.0  # grid_sample coordinates of the centres
        box_lo = torch.tensor(self.prior_low, dtype=torch.float64)
        box_hi = torch.tensor(self.prior_high, dtype=torch.float64)
        self.register_buffer("centres", centres, persistent=False)
        self.register_buffer("cell_size", size, persistent=False)
        self.register_buffer("_unit", unit.float(), persistent=False)
        self.register_buffer("_box_unit", (2.0 * (centres - box_lo) / (box_hi - box_lo) - 1.0).float(), persistent=False)

    def _build_layers(self, channels: int, hidden: int) -> None:
        """The plane convolutions and the per-cell MLP (initialised from torch's current RNG state)."""
        self.conv = nn.Sequential(
            nn.AvgPool2d(2),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
        )
        self.mlp = nn.Sequential(
            nn.Linear(6 * channels + 3, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, 1 + 3 + self.orientation_dim),
        )

    @property
    def n_cells(self) -> int:
        return int(self.centres.shape[0])

    def get_config(self) -> dict[str, Any]:
        return {
            "dof": self.dof, "channels": self.channels, "prior_low": list(self.prior_low),
            "prior_high": list(self.prior_high), "grid": list(self.grid), "fingertip_offset": self.fingertip_offset,
            "plane_low": list(self.plane_low), "plane_high": list(self.plane_high), "hidden": self.hidden,
            "teacher_fingerprint": self.teacher_fingerprint, "teacher_name": self.teacher_name,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> AmortisedHead:
        cfg = dict(config)
        return cls(cfg.pop("dof"), **cfg)

    # ------------------------------------------------------------ model check
    def check_model(self, model: nn.Module, fingerprint: str | None = None) -> None:
        """Refuse a grasp model other than the teacher.

        Args:
            model: the :class:`~bayesgrasp.planning.posterior.GraspModel` to plan with.
            fingerprint: its :func:`model_fingerprint` if already computed.

        A model that passed is remembered (by identity, config and its tensors' storage and
        in-place version counters), so checking it again per plan costs no hashing; any change
        of its weights or config is hashed again.

        Raises:
            AmortisedModelMismatchError: another DoF, prior box or fingertip offset, or another
                fingerprint (other weights or config).
        """
        name = self.teacher_name or "its teacher"
        key = _model_state_key(model)
        if fingerprint is None and key == self._verified:
            return
        if int(getattr(model, "dof", -1)) != self.dof:
            raise AmortisedModelMismatchError(
                f"this amortised head is {self.dof}-DoF (distilled from {name}); the model is {getattr(model, 'dof', '?')}-DoF")
        fp = model_fingerprint(model) if fingerprint is None else fingerprint
        if not self.teacher_fingerprint or fp != self.teacher_fingerprint:
            raise AmortisedModelMismatchError(
                f"this amortised head was distilled from {name} (fingerprint {self.teacher_fingerprint[:16] or 'none'}...), "
                f"not from this grasp model (fingerprint {fp[:16]}...); distil a head from this model "
                "(bayesgrasp train-amortised) or plan without one")
        self._verified = key

    # --------------------------------------------------------------- forward
    def forward(self, planes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-cell outputs for stacked planes.

        Args:
            planes: ``(B, 3, C, R, R)`` (:func:`~bayesgrasp.nre.grasp_estimators.planes_to_tensor`).

        Returns:
            logits ``(B, G)``; fingertip centres c ``(B, G, 3)`` (cell centre + offset, inside the box);
            orientation ``(B, G, O)``: R's first two columns (O = 6) or (cos a, sin a) (O = 2), unit.
        """
        if planes.dim() != 5 or planes.shape[1] != 3 or planes.shape[2] != self.channels:
            raise ValueError(f"planes must have shape (B, 3, {self.channels}, R, R), got {tuple(planes.shape)}")
        B, _, C, Rh, Rw = planes.shape
        raw = planes.to(self._unit.dtype)
        feat = self.conv(raw.reshape(B * 3, C, Rh, Rw))
        feat = feat.reshape(B, 3, C, feat.shape[-2], feat.shape[-1])
        sampled = []
        for p, (wa, ha) in enumerate(_PLANE_AXES):
            uv = self._unit[:, [wa, ha]].reshape(1, -1, 1, 2).expand(B, -1, -1, -1)
            for grid in (feat[:, p], raw[:, p]):
                s = F.grid_sample(grid, uv, mode="bilinear", padding_mode="border", align_corners=False)
                sampled.append(s.squeeze(-1).transpose(1, 2))  # (B, G, C)
        x = torch.cat(sampled + [self._box_unit.unsqueeze(0).expand(B, -1, -1)], dim=-1)
        out = self.mlp(x)
        logits = out[..., 0]
        offset = torch.tanh(out[..., 1:4].double()) * self.cell_size
        lo = torch.tensor(self.prior_low, dtype=torch.float64)
        hi = torch.tensor(self.prior_high, dtype=torch.float64)
        c = torch.minimum(torch.maximum(self.centres + offset, lo), hi)
        rot = out[..., 4:]
        if self.dof == 6:
            R = _gram_schmidt(rot)
            orient = torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)
        else:
            orient = F.normalize(rot, dim=-1, eps=1e-8)
        return logits, c, orient

    def grasps(self, c: torch.Tensor, orient: torch.Tensor) -> torch.Tensor:
        """Grasps h from fingertip centres ``(*, 3)`` and orientations ``(*, O)``: ``(*, 7)`` or ``(*, 5)`` (float64).

        x = c - d R e_z (4-DoF top-down: R e_z = -e_z).
        """
        c = c.to(torch.float64)
        o = orient.to(torch.float64)
        if self.dof == 4:
            u = F.normalize(o, dim=-1, eps=1e-12)
            x = c + torch.tensor([0.0, 0.0, self.fingertip_offset], dtype=torch.float64)
            return torch.cat([x, u], dim=-1)
        R = _gram_schmidt(o)
        q = matrix_to_quat_xyzw(R)
        x = c - self.fingertip_offset * R[..., :, 2]
        return torch.cat([x, q], dim=-1)

    @torch.no_grad()
    def propose(self, planes: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``n`` best cells of one observation as ``2 n`` grasps (each and its turn by pi).

        Args:
            planes: ``(1, 3, C, R, R)`` stacked feature planes of the observation.
            n: cells (1 <= n <= :attr:`n_cells`).

        Returns:
            h ``(2 n, D)`` float64 (D = 7 or 5; cell order best first, the turned grasp after each),
            logits ``(2 n,)`` of their cells.
        """
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= self.n_cells:
            raise ValueError(f"n must be an int in [1, {self.n_cells}], got {n!r}")
        if planes.shape[0] != 1:
            raise ValueError(f"propose takes one observation's planes (1, 3, C, R, R), got {tuple(planes.shape)}")
        logits, c, orient = self(planes)
        top = torch.topk(logits[0], n).indices
        c, o = c[0, top], orient[0, top].to(torch.float64)
        both_c = torch.stack([c, c], dim=1).reshape(2 * n, 3)
        both_o = torch.stack([o, -o], dim=1).reshape(2 * n, -1)
        return self.grasps(both_c, both_o), logits[0, top].repeat_interleave(2)
