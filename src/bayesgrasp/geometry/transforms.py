"""Rigid transforms ``T_a_b`` (4x4, NumPy float64): the one check, inverse, translation, camera aim and quaternions.

``T_a_b`` maps points in frame b to frame a (docs/ARCHITECTURE.md, conventions).
Every module that takes a pose validates it with :func:`check_transform` (one
tolerance, :data:`TRANSFORM_ATOL`); cameras are aimed with :func:`look_at` (one
behaviour in the degenerate case). :func:`matrix_to_quat_xyzw_np` /
:func:`quat_xyzw_to_matrix_np` are the NumPy rotation conversions; the batched,
differentiable torch ones are :func:`bayesgrasp.geometry.rotations.matrix_to_quat_xyzw`
/ :func:`~bayesgrasp.geometry.rotations.quat_xyzw_to_matrix` (the same formulas).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "TRANSFORM_ATOL",
    "check_transform",
    "invert_transform",
    "look_at",
    "matrix_to_quat_xyzw_np",
    "quat_xyzw_to_matrix_np",
    "translation",
]

TRANSFORM_ATOL: float = 1e-4
"""Largest entry of ``|R^T R - I|`` and of the last row's difference from (0, 0, 0, 1)
that :func:`check_transform` accepts (the loosest of the checks it replaced, so
that no pose accepted before is refused)."""

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def check_transform(T: object, name: str = "T", *, batch: bool = False) -> np.ndarray:
    """``T`` as a float64 rigid transform, (4, 4) (or (B, 4, 4) with ``batch``), else an error naming it.

    A rigid transform has a rotation block with ``R^T R = I`` and ``det R = +1``
    and a last row ``(0, 0, 0, 1)``, both within :data:`TRANSFORM_ATOL`. A torch
    tensor is detached and copied to the CPU.

    Raises:
        TypeError: ``T`` is not numeric.
        ValueError: wrong shape, non-finite values, a rotation block that is not
            a rotation (a reflection included), or a wrong last row.
    """
    if hasattr(T, "detach") and hasattr(T, "cpu"):  # a torch tensor, without importing torch here
        T = T.detach().cpu().numpy()
    try:
        arr = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a (4, 4) array of floats, got {type(T).__name__}") from exc
    if arr.shape[-2:] != (4, 4) or arr.ndim not in ((2, 3) if batch else (2,)):
        shapes = "(4, 4) or (B, 4, 4)" if batch else "(4, 4)"
        raise ValueError(f"{name} must have shape {shapes}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds non-finite values")
    if arr.size == 0:
        return arr
    R = arr[..., :3, :3]
    orth = float(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max())
    if orth > TRANSFORM_ATOL or bool((np.linalg.det(R) < 0).any()):
        raise ValueError(f"{name}: the rotation block is not a rotation matrix (R^T R != I or det < 0)")
    if float(np.abs(arr[..., 3, :] - _LAST_ROW).max()) > TRANSFORM_ATOL:
        raise ValueError(f"{name}: the last row must be (0, 0, 0, 1), got {arr[..., 3, :].tolist()}")
    return arr


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform: ``R^T``, ``-R^T t``."""
    inv = np.eye(4)
    inv[:3, :3] = T[:3, :3].T
    inv[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return inv


def translation(xyz: Sequence[float]) -> np.ndarray:
    """A (4, 4) pure translation by ``xyz`` (3,)."""
    T = np.eye(4)
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return T


def look_at(
    eye: Sequence[float] | np.ndarray,
    target: Sequence[float] | np.ndarray,
    up: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """OpenCV ``T_world_camera`` (4, 4) at ``eye`` looking at ``target``.

    The camera's +z points at the target and the image's "up" (-y) leans
    towards ``up``; when the view is parallel to ``up``, world +y is used
    instead (so top-down views are defined).

    Raises:
        ValueError: an argument is not 3 finite numbers, or ``eye`` and
            ``target`` coincide.
    """
    e = np.asarray(eye, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    u = np.asarray(up, dtype=np.float64)
    for name, v in (("eye", e), ("target", t), ("up", u)):
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError(f"{name} must be 3 finite numbers, got {v.tolist()}")
    z = t - e
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, e
    return T


def matrix_to_quat_xyzw_np(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), ``w >= 0``, of a (3, 3) rotation ``R`` (Shepperd's branch choice).

    Of the four equivalent formulas, the one whose square root is largest is
    taken, so nothing is divided by a small number anywhere on SO(3).
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    diag = (R[0, 0], R[1, 1], R[2, 2])
    if tr >= max(diag):
        s = 2.0 * math.sqrt(max(tr + 1.0, 0.0))
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif diag[0] >= diag[1] and diag[0] >= diag[2]:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif diag[1] >= diag[2]:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    qa = np.asarray(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    return -qa if qa[3] < 0 else qa


def quat_xyzw_to_matrix_np(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(*, 3, 3)`` of UNIT quaternions ``(*, 4)`` (x, y, z, w); normalise first if need be."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return R.reshape(*q.shape[:-1], 3, 3)
