"""Feature maps for points on the grasp manifolds, fed to ratio estimators.

Every embedding is an ``nn.Module`` mapping ``(*, in_features) ->
(*, out_features)`` and exposes both sizes as attributes, which is how
:class:`~bayesgrasp.nre.estimators.RatioEstimator` sizes its MLP.  All are
differentiable and registered for :mod:`bayesgrasp.models.checkpoint`.

Why embed at all: a unit quaternion and its negative are the same rotation,
so a network fed raw ``q`` must learn that symmetry; the rotation matrix has it
built in (the seed feeds h as a 13-vector: position + flattened R + grasp
type).  Positions are rescaled to ``[-1, 1]`` so that no input dominates.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from bayesgrasp._checks import check_finite, check_last_dim, check_tensor
from bayesgrasp.models.checkpoint import (
    module_from_config,
    module_to_config,
    register_checkpointable,
)


def _check_input(x: torch.Tensor, size: int, name: str) -> torch.Tensor:
    check_tensor(x, name)
    check_last_dim(x, size, name)
    return check_finite(x, name)


@register_checkpointable("IdentityEmbedding")
class IdentityEmbedding(nn.Module):
    """Pass-through ``(*, features) -> (*, features)``."""

    def __init__(self, features: int) -> None:
        super().__init__()
        if isinstance(features, bool) or not isinstance(features, int) or features < 1:
            raise ValueError(f"features must be a positive int, got {features!r}")
        self.in_features = features
        self.out_features = features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (*, features) -> (*, features)."""
        return _check_input(x, self.in_features, "x")

    def get_config(self) -> dict[str, Any]:
        return {"features": self.in_features}


def quat_xyzw_to_matrix_flat(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a quaternion, flattened row-major: (*, 4) -> (*, 9).

    The quaternion need not be unit: the homogeneous form
    ``R = I + (2 / |q|^2) * (...)`` is used, so ``q`` and ``c q`` (any ``c != 0``,
    in particular ``c = -1``) give the same matrix.  Callers must refuse
    ``q = 0`` (see :class:`QuaternionToMatrix`).
    """
    x, y, z, w = quat_xyzw.unbind(-1)
    s = 2.0 / (quat_xyzw * quat_xyzw).sum(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = (
        1.0 - s * (yy + zz), s * (xy - wz), s * (xz + wy),
        s * (xy + wz), 1.0 - s * (xx + zz), s * (yz - wx),
        s * (xz - wy), s * (yz + wx), 1.0 - s * (xx + yy),
    )  # fmt: skip
    return torch.stack(rows, dim=-1)


@register_checkpointable("QuaternionToMatrix")
class QuaternionToMatrix(nn.Module):
    """Unit quaternion ``x, y, z, w`` -> flattened rotation matrix, (*, 4) -> (*, 9).

    Invariant to ``q ~ -q`` (the matrix is quadratic in q) and to the scale of
    ``q``, so points slightly off the sphere during optimisation still map to
    rotations.  A quaternion with norm below ``min_norm`` is refused.
    """

    def __init__(self, min_norm: float = 1e-6) -> None:
        super().__init__()
        if not min_norm > 0:
            raise ValueError(f"min_norm must be > 0, got {min_norm!r}")
        self.min_norm = float(min_norm)
        self.in_features = 4
        self.out_features = 9

    def forward(self, quat_xyzw: torch.Tensor) -> torch.Tensor:
        """quat_xyzw (*, 4) -> flattened R (*, 9), row-major."""
        _check_input(quat_xyzw, 4, "quat_xyzw")
        if bool((quat_xyzw.norm(dim=-1) < self.min_norm).any()):
            raise ValueError(
                f"quat_xyzw holds a quaternion with norm < {self.min_norm}: not a rotation"
            )
        return quat_xyzw_to_matrix_flat(quat_xyzw)

    def get_config(self) -> dict[str, Any]:
        return {"min_norm": self.min_norm}


@register_checkpointable("AngleS1")
class AngleS1(nn.Module):
    """Planar angle as a unit complex number ``(cos a, sin a)`` -> Fourier features.

    Output ``(cos k1 a, sin k1 a, cos k2 a, sin k2 a, ...)`` of size
    ``2 * harmonics``, with ``k = 1, 2, ..., harmonics``; with
    ``pi_symmetric=True``, ``k = 2, 4, ..., 2 * harmonics`` so the features are
    invariant under ``a -> a + pi`` (a parallel-jaw grasp turned by half a turn
    is the same grasp).  ``harmonics=1, pi_symmetric=False`` passes the input
    through unchanged.

    Harmonics come from powers of the complex number ``z = cos a + i sin a``
    (no ``atan2``, which has a branch cut), so the input should be unit.
    """

    def __init__(self, harmonics: int = 1, pi_symmetric: bool = False) -> None:
        super().__init__()
        if isinstance(harmonics, bool) or not isinstance(harmonics, int) or harmonics < 1:
            raise ValueError(f"harmonics must be an int >= 1, got {harmonics!r}")
        self.harmonics = harmonics
        self.pi_symmetric = bool(pi_symmetric)
        self.in_features = 2
        self.out_features = 2 * harmonics

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """z (*, 2) = (cos a, sin a) -> (*, 2 * harmonics)."""
        _check_input(z, 2, "z")
        c, s = z[..., 0], z[..., 1]
        if self.pi_symmetric:
            # z^2 = cos 2a + i sin 2a
            c, s = c * c - s * s, 2.0 * c * s
        if self.harmonics == 1:
            return torch.stack((c, s), dim=-1) if self.pi_symmetric else z
        feats = [c, s]
        ck, sk = c, s
        for _ in range(self.harmonics - 1):
            ck, sk = ck * c - sk * s, sk * c + ck * s
            feats += [ck, sk]
        return torch.stack(feats, dim=-1)

    def get_config(self) -> dict[str, Any]:
        return {"harmonics": self.harmonics, "pi_symmetric": self.pi_symmetric}


@register_checkpointable("BoxScale")
class BoxScale(nn.Module):
    """Affine map of the box ``[low, high]`` onto ``[-1, 1]^n``: (*, n) -> (*, n).

    ``u = 2 (x - low) / (high - low) - 1``.  Points outside the box map outside
    ``[-1, 1]`` (no clamping, which would kill gradients).
    """

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, low: Sequence[float] | torch.Tensor, high: Sequence[float] | torch.Tensor) -> None:
        super().__init__()
        low_t = torch.as_tensor(low, dtype=torch.float64).detach().clone()
        high_t = torch.as_tensor(high, dtype=torch.float64).detach().clone()
        if low_t.dim() != 1 or high_t.shape != low_t.shape or low_t.numel() == 0:
            raise ValueError(
                f"low and high must be 1-D of equal length, got {tuple(low_t.shape)} and {tuple(high_t.shape)}"
            )
        check_finite(low_t, "low")
        check_finite(high_t, "high")
        if not bool((high_t > low_t).all()):
            raise ValueError(f"high must exceed low in every axis, got low={low_t.tolist()} high={high_t.tolist()}")
        # Kept in float64 (exact box) and cast to the input's dtype per call.
        self.register_buffer("low", low_t)
        self.register_buffer("high", high_t)
        self._low_list = low_t.tolist()
        self._high_list = high_t.tolist()
        self.in_features = low_t.numel()
        self.out_features = low_t.numel()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (*, n) -> (*, n)."""
        _check_input(x, self.in_features, "x")
        low = self.low.to(x.dtype)
        high = self.high.to(x.dtype)
        return 2.0 * (x - low) / (high - low) - 1.0

    def get_config(self) -> dict[str, Any]:
        return {"low": list(self._low_list), "high": list(self._high_list)}


@register_checkpointable("ProductEmbedding")
class ProductEmbedding(nn.Module):
    """Embed each factor of a product-manifold point and concatenate.

    A point ``(*, sum(sizes))`` is split along its last axis into pieces of
    ``sizes`` (e.g. ``[3, 4]`` for R^3 x S^3 as position + quaternion); piece k
    goes through ``parts[k]``; outputs are concatenated to
    ``(*, sum(part.out_features))``.
    """

    def __init__(self, parts: Sequence[nn.Module], sizes: Sequence[int]) -> None:
        super().__init__()
        parts = list(parts)
        sizes = [int(s) for s in sizes]
        if not parts or len(parts) != len(sizes):
            raise ValueError(f"parts and sizes must be non-empty and of equal length, got {len(parts)} and {len(sizes)}")
        for k, (part, size) in enumerate(zip(parts, sizes)):
            if not isinstance(part, nn.Module):
                raise TypeError(f"parts[{k}] must be an nn.Module, got {type(part).__name__}")
            if size < 1:
                raise ValueError(f"sizes[{k}] must be >= 1, got {size}")
            if not isinstance(getattr(part, "out_features", None), int):
                raise TypeError(f"parts[{k}] ({type(part).__name__}) needs an int attribute out_features")
            in_f = getattr(part, "in_features", size)
            if in_f != size:
                raise ValueError(f"parts[{k}] takes {in_f} features but sizes[{k}] = {size}")
        self.parts = nn.ModuleList(parts)
        self.sizes = sizes
        self.in_features = sum(sizes)
        self.out_features = sum(p.out_features for p in parts)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (*, sum(sizes)) -> (*, out_features)."""
        check_tensor(x, "x")
        check_last_dim(x, self.in_features, "x")
        pieces = x.split(self.sizes, dim=-1)
        return torch.cat([part(p) for part, p in zip(self.parts, pieces)], dim=-1)

    def get_config(self) -> dict[str, Any]:
        return {"parts": [module_to_config(p) for p in self.parts], "sizes": list(self.sizes)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> ProductEmbedding:
        return cls([module_from_config(p) for p in config["parts"]], config["sizes"])


def r3s3_embedding(low: Sequence[float], high: Sequence[float]) -> ProductEmbedding:
    """6-DoF grasp ``(x (3), quat_xyzw (4))`` -> 12 features: box-scaled x + flattened R."""
    return ProductEmbedding([BoxScale(low, high), QuaternionToMatrix()], [3, 4])


def r3s1_embedding(
    low: Sequence[float], high: Sequence[float], harmonics: int = 1, pi_symmetric: bool = False
) -> ProductEmbedding:
    """Top-down grasp ``(x (3), (cos a, sin a))`` -> box-scaled x + angle features."""
    return ProductEmbedding([BoxScale(low, high), AngleS1(harmonics, pi_symmetric)], [3, 2])
