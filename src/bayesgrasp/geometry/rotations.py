"""Rotations (batched torch, differentiable). Quaternions are (x, y, z, w).

The matrix <-> quaternion conversions live in :mod:`bayesgrasp.geometry.transforms`
(:func:`quat_xyzw_to_matrix`, :func:`matrix_to_quat_xyzw`) and are re-exported here.

Conventions:
- A unit quaternion q and -q are the same rotation; ``matrix_to_quat_xyzw``
  returns the representative with ``w >= 0`` and ``quat_xyzw_angle`` is
  sign-invariant.
- Matrices act on column vectors: ``v_world = R @ v_local``.
- Grasp frame (see the clutter protocol): origin at the palm centre, +z the
  approach axis, +y the closing axis. A *top-down* grasp approaches along world
  -z, so its rotation is ``R = Rz(a) @ Rx(pi)``: grasp x = (cos a, sin a, 0),
  grasp y (closing) = (sin a, -cos a, 0), grasp z = (0, 0, -1). Its quaternion
  is (cos(a/2), sin(a/2), 0, 0). Angles a and a + pi give the same
  parallel-jaw grasp.
- S^1 angles are unit complex numbers ``(cos a, sin a)``.

Shapes: quaternions ``(*, 4)``, matrices ``(*, 3, 3)``, vectors ``(*, 3)``,
angles ``(*,)``; leading dimensions broadcast.
"""

from __future__ import annotations

import math

import torch

from bayesgrasp._checks import broadcast_shapes, check_finite, check_last_dim, check_tensor
from bayesgrasp.geometry.transforms import (
    _check_quat,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    quat_xyzw_to_matrix_backward,
)

__all__ = [
    "quat_xyzw_to_matrix",
    "quat_xyzw_to_matrix_backward",
    "matrix_to_quat_xyzw",
    "quat_xyzw_multiply",
    "quat_xyzw_conjugate",
    "quat_xyzw_rotate",
    "quat_xyzw_angle",
    "quat_xyzw_normalize",
    "yaw_to_quat_xyzw",
    "angle_to_s1",
    "s1_to_angle",
    "top_down_angle_to_quat_xyzw",
    "quat_xyzw_to_top_down_angle",
    "s1_to_top_down_quat_xyzw",
    "quat_xyzw_to_top_down_s1",
]


def quat_xyzw_normalize(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``(*, 4)`` from a non-zero ``q`` ``(*, 4)``."""
    _check_quat(q, "q")
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def quat_xyzw_multiply(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``q1 * q2`` ``(*, 4)``: the rotation q2 followed by q1."""
    for q, nm in ((q1, "q1"), (q2, "q2")):
        check_tensor(q, nm)
        check_last_dim(q, 4, nm)
    x1, y1, z1, w1 = q1.unbind(-1)
    x2, y2, z2, w2 = q2.unbind(-1)
    return torch.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        dim=-1,
    )


def quat_xyzw_conjugate(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """Conjugate ``(-x, -y, -z, w)`` ``(*, 4)``; the inverse rotation for unit q."""
    check_tensor(quat_xyzw, "quat_xyzw")
    check_last_dim(quat_xyzw, 4, "quat_xyzw")
    sign = torch.tensor([-1.0, -1.0, -1.0, 1.0], dtype=quat_xyzw.dtype, device=quat_xyzw.device)
    return quat_xyzw * sign


def quat_xyzw_rotate(quat_xyzw: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v`` ``(*, 3)`` by unit quaternions ``quat_xyzw`` ``(*, 4)`` -> ``(*, 3)``."""
    check_tensor(quat_xyzw, "quat_xyzw")
    check_last_dim(quat_xyzw, 4, "quat_xyzw")
    check_tensor(v, "v")
    check_last_dim(v, 3, "v")
    u, w = quat_xyzw[..., :3], quat_xyzw[..., 3:]
    t = 2.0 * torch.linalg.cross(u.expand(broadcast_shapes(u.shape, v.shape)), v)
    return v + w * t + torch.linalg.cross(u.expand(t.shape), t)


def quat_xyzw_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Angle ``(*,)`` in [0, pi] of the rotation taking q1 to q2; invariant to q -> -q.

    Inputs are normalised first. ``2 atan2(|q1 - q2|, |q1 + q2|)`` on the nearer
    representative is accurate for small and large angles alike.
    """
    _check_quat(q1, "q1")
    _check_quat(q2, "q2")
    a = q1 / torch.linalg.vector_norm(q1, dim=-1, keepdim=True)
    b = q2 / torch.linalg.vector_norm(q2, dim=-1, keepdim=True)
    dot = (a * b).sum(-1, keepdim=True)
    b = torch.where(dot < 0, -b, b)
    half = torch.atan2(
        torch.linalg.vector_norm(a - b, dim=-1), torch.linalg.vector_norm(a + b, dim=-1)
    )
    return 4.0 * half


def axis_angle_to_quat_xyzw(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation by ``angle`` ``(*,)`` radians about ``axis`` ``(*, 3)`` (any non-zero length) -> ``(*, 4)``."""
    check_tensor(axis, "axis")
    check_last_dim(axis, 3, "axis")
    check_tensor(angle, "angle")
    norm = torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
    if bool((norm == 0).any()):
        raise ValueError("axis must be non-zero")
    h = 0.5 * angle.unsqueeze(-1)
    return torch.cat([axis / norm * torch.sin(h), torch.cos(h)], dim=-1)


def yaw_to_quat_xyzw(yaw: torch.Tensor) -> torch.Tensor:
    """Rotation by ``yaw`` ``(*,)`` radians about world +z -> ``(*, 4)`` = (0, 0, sin(y/2), cos(y/2))."""
    check_tensor(yaw, "yaw")
    check_finite(yaw, "yaw")
    h = 0.5 * yaw
    zero = torch.zeros_like(h)
    return torch.stack([zero, zero, torch.sin(h), torch.cos(h)], dim=-1)


def angle_to_s1(angle: torch.Tensor) -> torch.Tensor:
    """Planar angle ``(*,)`` -> unit complex number ``(cos a, sin a)`` ``(*, 2)``."""
    check_tensor(angle, "angle")
    check_finite(angle, "angle")
    return torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)


def s1_to_angle(z: torch.Tensor) -> torch.Tensor:
    """Unit complex number ``(cos a, sin a)`` ``(*, 2)`` -> angle in (-pi, pi] ``(*,)``."""
    check_tensor(z, "z")
    check_last_dim(z, 2, "z")
    check_finite(z, "z")
    return torch.atan2(z[..., 1], z[..., 0])


def top_down_angle_to_quat_xyzw(angle: torch.Tensor) -> torch.Tensor:
    """Quaternion ``(*, 4)`` of a top-down grasp (approach along world -z) at ``angle`` ``(*,)``.

    ``R = Rz(angle) @ Rx(pi)``, i.e. q = (cos(a/2), sin(a/2), 0, 0); see the module
    docstring for the frame.
    """
    check_tensor(angle, "angle")
    check_finite(angle, "angle")
    h = 0.5 * angle
    zero = torch.zeros_like(h)
    return torch.stack([torch.cos(h), torch.sin(h), zero, zero], dim=-1)


def s1_to_top_down_quat_xyzw(z: torch.Tensor) -> torch.Tensor:
    """Top-down grasp quaternion ``(*, 4)`` from an S^1 point ``(cos a, sin a)`` ``(*, 2)``."""
    return top_down_angle_to_quat_xyzw(s1_to_angle(z))


def quat_xyzw_to_top_down_angle(
    quat_xyzw: torch.Tensor, *, max_tilt: float = 1e-3
) -> torch.Tensor:
    """Angle ``(*,)`` in (-pi, pi] of a top-down grasp quaternion ``(*, 4)``.

    The inverse of ``top_down_angle_to_quat_xyzw`` (up to q ~ -q): the angle of
    the grasp x axis in the world xy plane.

    Raises:
        ValueError: the grasp's approach axis is more than ``max_tilt`` radians
            away from world -z (not a top-down grasp).
    """
    R = quat_xyzw_to_matrix(quat_xyzw)
    tilt = torch.arccos((-R[..., 2, 2].detach()).clamp(-1.0, 1.0))
    if tilt.numel() and float(tilt.max()) > max_tilt:
        raise ValueError(
            "quat_xyzw must be a top-down grasp (approach axis along world -z within "
            f"max_tilt={max_tilt:g} rad); largest tilt is {float(tilt.max()):.3g} rad "
            f"({math.degrees(float(tilt.max())):.2f} deg)"
        )
    return torch.atan2(R[..., 1, 0], R[..., 0, 0])


def quat_xyzw_to_top_down_s1(quat_xyzw: torch.Tensor, *, max_tilt: float = 1e-3) -> torch.Tensor:
    """S^1 point ``(cos a, sin a)`` ``(*, 2)`` of a top-down grasp quaternion ``(*, 4)``."""
    return angle_to_s1(quat_xyzw_to_top_down_angle(quat_xyzw, max_tilt=max_tilt))
