"""Rigid transforms ``T_a_b`` and rotation conversions: the one source (NumPy and torch).

``T_a_b`` maps points in frame b to frame a (docs/ARCHITECTURE.md, conventions).
Every module that takes a pose validates it with :func:`check_transform` (one
tolerance, :data:`TRANSFORM_ATOL`); rigid inverses are :func:`invert_transform`;
cameras are aimed with :func:`look_at` (one behaviour in the degenerate case).
Quaternions are (x, y, z, w). Rotation conversions, one implementation each:

- NumPy, float64: :func:`matrix_to_quat_xyzw_np` (Shepperd's method; with
  ``canonical=False`` the branch rule and sign the simulator has always been
  fed, :func:`bayesgrasp.sim.gripper.matrix_to_pose`) and :func:`quat_xyzw_to_matrix_np`;
- torch, batched and differentiable: :func:`matrix_to_quat_xyzw` and
  :func:`quat_xyzw_to_matrix` (re-exported by :mod:`bayesgrasp.geometry.rotations`).

PyBullet's own quaternion-to-matrix (``pybullet.getMatrixFromQuaternion``, in
:func:`bayesgrasp.sim.gripper.pose_to_matrix`) stays the simulator's: the poses it
reads back must round-trip through its arithmetic. The networks' quaternion
embedding (:func:`bayesgrasp.nre.embeddings.quat_xyzw_to_matrix_flat`) is a layer
of the shipped models (homogeneous in q, any scale), not a frame conversion.

This is the lowest layer: it imports nothing of bayesgrasp but :mod:`bayesgrasp._checks`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from bayesgrasp._checks import check_finite, check_last_dim, check_tensor, values_trusted

__all__ = [
    "TRANSFORM_ATOL",
    "check_transform",
    "invert_transform",
    "look_at",
    "matrix_to_quat_xyzw",
    "matrix_to_quat_xyzw_np",
    "quat_xyzw_to_matrix",
    "quat_xyzw_to_matrix_backward",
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
    """Inverse ``T_b_a`` (4, 4) of a rigid transform ``T_a_b`` (4, 4): ``R^T``, ``-R^T t`` (not checked)."""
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
    towards ``up``. Degenerate case: when the view is parallel to ``up``
    (``|z x up| < 1e-6``), world +y takes the place of ``up``, so a camera
    straight above the target is defined: its image x axis is ``z x (0, 1, 0)``
    (world +x for a camera looking straight down). It is never an error.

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


def matrix_to_quat_xyzw_np(R: np.ndarray, *, canonical: bool = True) -> np.ndarray:
    """Unit quaternion (4,) (x, y, z, w) of a (3, 3) rotation ``R`` (Shepperd's method).

    Of the four equivalent formulas, one whose square root is large is taken, so
    nothing is divided by a small number anywhere on SO(3) (180-degree turns included).

    Args:
        R: (3, 3) rotation matrix (not checked; see :func:`check_transform`).
        canonical: True (default): the largest root's formula (ties: w, x, y, z
            first) and the representative with ``w >= 0``, as the torch
            :func:`matrix_to_quat_xyzw`. False: the form the simulator has always
            been fed (:func:`bayesgrasp.sim.gripper.matrix_to_pose`): the trace
            formula whenever ``tr > 0``, else the largest diagonal entry (strict
            comparisons), and the sign as it comes. Both are the same rotation; the
            simulator's poses keep their bits so that lift outcomes stay identical
            (handing PyBullet the canonical one changes 1 lift in 500 by 0.1 mm).
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if canonical:
        diag = (R[0, 0], R[1, 1], R[2, 2])
        branch = 0 if tr >= max(diag) else 1 if diag[0] >= diag[1] and diag[0] >= diag[2] else \
            2 if diag[1] >= diag[2] else 3
    else:
        branch = 0 if tr > 0 else 1 if R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2] else 2 if R[1, 1] > R[2, 2] else 3
    if branch == 0:
        s = 2.0 * math.sqrt(max(tr + 1.0, 0.0))
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif branch == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif branch == 2:
        s = 2.0 * math.sqrt(max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    qa = np.asarray(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    return -qa if canonical and qa[3] < 0 else qa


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


# --------------------------------------------------------------- torch (batched)
def _check_quat(q: torch.Tensor, name: str) -> torch.Tensor:
    check_tensor(q, name)
    check_last_dim(q, 4, name)
    if values_trusted():  # the planner's own iterates (bayesgrasp._checks.trusted_values)
        return q
    check_finite(q, name)
    n = torch.linalg.vector_norm(q.detach(), dim=-1)
    if n.numel() and float(n.min()) < 1e-6:
        raise ValueError(f"{name} holds a (near) zero quaternion; cannot normalise it")
    return q


def _quat_products_to_matrix(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(16, 9): vec(q q^T) @ this + vec(I) = vec(R(q)) for a unit q = (x, y, z, w) (cached per dtype/device)."""
    key = (dtype, device)
    table = _QUAT_TABLE.get(key)
    if table is None:
        a = torch.zeros(16, 9, dtype=torch.float64)
        x, y, z, w = range(4)
        for r, terms in enumerate((
            ((y, y, -2), (z, z, -2)), ((x, y, 2), (w, z, -2)), ((x, z, 2), (w, y, 2)),
            ((x, y, 2), (w, z, 2)), ((x, x, -2), (z, z, -2)), ((y, z, 2), (w, x, -2)),
            ((x, z, 2), (w, y, -2)), ((y, z, 2), (w, x, 2)), ((x, x, -2), (y, y, -2)),
        )):
            for i, j, c in terms:
                a[4 * i + j, r] = c
        table = _QUAT_TABLE[key] = a.to(dtype=dtype, device=device)
    return table


_QUAT_TABLE: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}


def quat_xyzw_to_matrix(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``(*, 3, 3)`` of ``quat_xyzw`` ``(*, 4)`` (normalised first).

    Entry by entry ``1 - 2 (y^2 + z^2)``, ``2 (x y - w z)``, ...: computed as one product of the
    16 pairwise products q_i q_j with a constant (16, 9) table of 0 / +-2, plus the identity.
    Scaling by 2 and adding zeros are exact, so the values are bit for bit those of the
    entry-by-entry formula (checked on 10^6 quaternions in float32 and float64), with a
    handful of autograd nodes instead of ~30 (the MAP optimiser's gradient passes, issue 16).
    """
    _check_quat(quat_xyzw, "quat_xyzw")
    q = quat_xyzw / torch.linalg.vector_norm(quat_xyzw, dim=-1, keepdim=True)
    lead = q.shape[:-1]
    qq = (q.unsqueeze(-1) * q.unsqueeze(-2)).reshape(-1, 16)
    eye = torch.eye(3, dtype=q.dtype, device=q.device).reshape(9)
    # mm, then the identity: added after the sum (addmm may start its sum at the identity).
    return (qq @ _quat_products_to_matrix(q.dtype, q.device) + eye).reshape(*lead, 3, 3)


def quat_xyzw_to_matrix_backward(quat_xyzw: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """The gradient of ``(grad * quat_xyzw_to_matrix(q)).sum()`` with respect to q, written out.

    For inference paths with a hand-written backward (:mod:`bayesgrasp.nre.stacked_inference`):
    ``R = vec(n n^T) A + I`` with ``n = q / |q|``, so ``d n = (G + G^T) n`` with
    ``vec G = A grad`` and ``d q = (d n - n (n . d n)) / |q|`` (radial part removed, as the
    normalisation implies).  No checks.

    Args:
        quat_xyzw: (*, 4), not necessarily unit.
        grad: (*, 3, 3).

    Returns:
        (*, 4).
    """
    norm = torch.linalg.vector_norm(quat_xyzw, dim=-1, keepdim=True)
    n = quat_xyzw / norm
    table = _quat_products_to_matrix(n.dtype, n.device)  # (16, 9)
    g_qq = (grad.reshape(-1, 9) @ table.T).reshape(*n.shape[:-1], 4, 4)
    g_n = ((g_qq + g_qq.transpose(-1, -2)) @ n.unsqueeze(-1)).squeeze(-1)
    return (g_n - n * (n * g_n).sum(-1, keepdim=True)) / norm


def matrix_to_quat_xyzw(matrix: torch.Tensor, *, atol: float = 1e-3) -> torch.Tensor:
    """Unit quaternion ``(*, 4)`` (with ``w >= 0``) of a rotation ``matrix`` ``(*, 3, 3)``.

    Uses Shepperd's method: of the four algebraically equivalent formulas the one
    with the largest square root is taken per element, so no division by a small
    number happens anywhere on SO(3) (also at 180 degree rotations).

    Raises:
        ValueError: wrong shape, non-finite entries, or a matrix that is not a
            proper rotation within ``atol`` (``|R^T R - I|_max`` or ``det`` off 1).
    """
    check_tensor(matrix, "matrix")
    if matrix.dim() < 2 or tuple(matrix.shape[-2:]) != (3, 3):
        raise ValueError(f"matrix must have shape (..., 3, 3), got {tuple(matrix.shape)}")
    check_finite(matrix, "matrix")
    eye = torch.eye(3, dtype=matrix.dtype, device=matrix.device)
    md = matrix.detach()
    orth = (md.transpose(-1, -2) @ md - eye).abs().amax(dim=(-2, -1))
    det = torch.linalg.det(md)
    if matrix.numel() and (float(orth.max()) > atol or float((det - 1).abs().max()) > atol):
        raise ValueError(
            "matrix must be a rotation (orthonormal, det +1) within atol="
            f"{atol:g}; got max |R^T R - I| = {float(orth.max()):.3g}, "
            f"det in [{float(det.min()):.4g}, {float(det.max()):.4g}]"
        )
    m = matrix
    r00, r01, r02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    r10, r11, r12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    r20, r21, r22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    sq4 = torch.stack(
        [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22],
        dim=-1,
    )
    # The chosen candidate has sq4 >= 1, so clamping others keeps sqrt/divide finite
    # (and their gradients too) without changing the selected value.
    root = torch.sqrt(sq4.clamp_min(0.25))  # 2|w|, 2|x|, 2|y|, 2|z|
    cand = torch.stack(
        [
            torch.stack([r21 - r12, r02 - r20, r10 - r01, root[..., 0] ** 2], dim=-1),
            torch.stack([root[..., 1] ** 2, r01 + r10, r02 + r20, r21 - r12], dim=-1),
            torch.stack([r01 + r10, root[..., 2] ** 2, r12 + r21, r02 - r20], dim=-1),
            torch.stack([r02 + r20, r12 + r21, root[..., 3] ** 2, r10 - r01], dim=-1),
        ],
        dim=-2,
    ) / (2.0 * root.unsqueeze(-1))  # (*, 4 candidates, 4 components x y z w)
    best = sq4.argmax(dim=-1)
    idx = best[..., None, None].expand(*best.shape, 1, 4)
    q = torch.gather(cand, -2, idx).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:4] < 0, -q, q)
