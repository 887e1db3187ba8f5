"""Numeric helpers behind the figures: input checks, sphere coordinates, gripper geometry.

Everything here is plain numpy (float64) and draws nothing, so the geometry a
figure shows can be tested without looking at pixels.

Conventions (see ``bayesgrasp.geometry.rotations`` and the clutter protocol):
quaternions are ``(x, y, z, w)``; the grasp frame has its origin at the palm
centre between the fingers, +z the approach axis, +y the closing axis, and the
fingertips at ``z = +finger_depth``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from bayesgrasp.geometry import transforms
from bayesgrasp.geometry.hand import PANDA_FINGER_DEPTH, PANDA_MAX_OPENING

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "as_array",
    "check_unit_rows",
    "canonicalize_quat_xyzw",
    "approach_directions",
    "direction_to_lonlat",
    "spherical_kde",
    "gripper_segments",
    "check_grasp_poses",
    "save_figure",
    "PANDA_MAX_OPENING",
    "PANDA_FINGER_DEPTH",
]

# PANDA_MAX_OPENING (distance between the open fingers) and PANDA_FINGER_DEPTH
# (fingertip z in the grasp frame): the hand's numbers from bayesgrasp.geometry.hand.

_AXES = {"x": 0, "y": 1, "z": 2}


def as_array(value: object, name: str, last_dim: int | None = None, ndim: int | None = None) -> np.ndarray:
    """``value`` (numpy, torch or nested sequence) as a finite float64 array.

    Raises:
        TypeError: not numeric.
        ValueError: wrong number of dimensions, wrong last size, empty, or
            non-finite entries; the message names ``name``.
    """
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numeric array or tensor, got {type(value).__name__}") from exc
    if ndim is not None and arr.ndim != ndim:
        want = "(" + ", ".join(["N"] * (ndim - 1) + [str(last_dim) if last_dim else "*"]) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if last_dim is not None and (arr.ndim == 0 or arr.shape[-1] != last_dim):
        raise ValueError(f"{name} must have shape (..., {last_dim}), got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty (shape {arr.shape})")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds {int((~np.isfinite(arr)).sum())} non-finite value(s)")
    return arr


def check_unit_rows(arr: np.ndarray, name: str, atol: float = 1e-3) -> np.ndarray:
    """Raise ValueError unless every row of ``arr`` ``(*, d)`` has unit norm within ``atol``."""
    n = np.linalg.norm(arr, axis=-1)
    bad = np.abs(n - 1.0) > atol
    if bad.any():
        raise ValueError(
            f"{name} must hold unit vectors (points on the sphere); {int(bad.sum())} row(s) have "
            f"norms in [{n.min():.4g}, {n.max():.4g}]"
        )
    return arr


def canonicalize_quat_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Representative with ``w >= 0`` of each quaternion ``(*, 4)`` (q and -q are one rotation).

    Rows with ``w == 0`` exactly keep the sign that makes their first non-zero
    component positive, so the choice is deterministic.
    """
    q = np.array(quat_xyzw, dtype=np.float64, copy=True)
    w = q[..., 3]
    # First non-zero of (w, x, y, z) decides the sign.
    order = np.stack([q[..., 3], q[..., 0], q[..., 1], q[..., 2]], axis=-1)
    first = np.take_along_axis(order, np.argmax(order != 0, axis=-1)[..., None], axis=-1)[..., 0]
    sign = np.where(w != 0, np.sign(w), np.sign(first))
    sign = np.where(sign == 0, 1.0, sign)
    return q * sign[..., None]


def approach_directions(quat_xyzw: object, approach_axis: str = "z") -> np.ndarray:
    """World direction ``(N, 3)`` of the grasp frame's ``approach_axis`` rotated by ``quat_xyzw`` ``(N, 4)``.

    The direction is column ``approach_axis`` of ``R(q)``; it is the same for q
    and -q, so the picture is well defined on the antipodal sphere.

    Raises:
        ValueError: wrong shape, non-finite or non-unit quaternions, or an
            ``approach_axis`` other than ``"x"``, ``"y"``, ``"z"``.
    """
    if approach_axis not in _AXES:
        raise ValueError(f"approach_axis must be 'x', 'y' or 'z', got {approach_axis!r}")
    q = check_unit_rows(as_array(quat_xyzw, "quat_xyzw", last_dim=4, ndim=2), "quat_xyzw")
    R = transforms.quat_xyzw_to_matrix_np(q / np.linalg.norm(q, axis=-1, keepdims=True))
    return R[..., :, _AXES[approach_axis]]


def direction_to_lonlat(directions: object) -> tuple[np.ndarray, np.ndarray]:
    """Longitude and latitude (radians) of directions ``(*, 3)`` (need not be unit).

    ``lon = atan2(y, x)`` in ``(-pi, pi]`` (0 along +x, +pi/2 along +y) and
    ``lat = asin(z / |d|)`` in ``[-pi/2, pi/2]`` (-pi/2 straight down, which is a
    top-down approach); the axes matplotlib's Mollweide projection expects.

    Returns:
        ``lon`` ``(*,)`` and ``lat`` ``(*,)``.

    Raises:
        ValueError: wrong shape, non-finite or (near) zero vectors.
    """
    d = as_array(directions, "directions", last_dim=3)
    n = np.linalg.norm(d, axis=-1)
    if (n < 1e-12).any():
        raise ValueError("directions holds (near) zero vectors, which have no longitude/latitude")
    lon = np.arctan2(d[..., 1], d[..., 0])
    lat = np.arcsin(np.clip(d[..., 2] / n, -1.0, 1.0))
    return lon, lat


def spherical_kde(
    directions: object,
    at: object | None = None,
    *,
    bandwidth: float = math.radians(8.0),
    max_reference: int = 2000,
) -> np.ndarray:
    """Kernel density estimate on S^2 with a von Mises-Fisher kernel, in 1/steradian.

    ``p(u) = mean_i C(k) exp(k (d_i . u - 1))`` with concentration
    ``k = 1 / bandwidth^2`` and ``C(k) = k / (2 pi (1 - exp(-2 k)))``, so each
    kernel, and hence the estimate, integrates to one over the sphere. (Cells
    of a lon/lat histogram shrink to slivers at the poles, exactly where
    top-down approaches sit; a kernel estimate has no such artefact.)

    Args:
        directions: ``(N, 3)`` sample directions (normalised here).
        at: ``(M, 3)`` evaluation directions; default ``directions``.
        bandwidth: kernel width, radians (> 0).
        max_reference: at most this many samples (evenly strided, no RNG)
            serve as kernel centres, bounding the cost at ``M * max_reference``.

    Returns:
        ``(M,)`` density values.
    """
    d = as_array(directions, "directions", last_dim=3, ndim=2)
    u = d if at is None else as_array(at, "at", last_dim=3, ndim=2)
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise ValueError(f"bandwidth must be finite and > 0, got {bandwidth!r}")
    if max_reference < 1:
        raise ValueError(f"max_reference must be >= 1, got {max_reference!r}")
    for nm, v in (("directions", d), ("at", u)):
        if (np.linalg.norm(v, axis=-1) < 1e-12).any():
            raise ValueError(f"{nm} holds (near) zero vectors")
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    ref = d[np.unique(np.linspace(0, len(d) - 1, min(len(d), max_reference)).astype(int))]
    k = 1.0 / bandwidth**2
    c = k / (2.0 * math.pi * -math.expm1(-2.0 * k))
    out = np.empty(len(u))
    for s in range(0, len(u), 4096):  # chunks bound the (M, ref) work array
        out[s : s + 4096] = c * np.exp(k * (u[s : s + 4096] @ ref.T - 1.0)).mean(axis=1)
    return out


def check_grasp_poses(T_world_grasp: object, name: str = "T_world_grasp") -> np.ndarray:
    """``T_world_grasp`` ``(4, 4)`` or ``(N, 4, 4)`` as a float64 ``(N, 4, 4)`` array of rigid transforms.

    Raises:
        ValueError: wrong shape, non-finite, last row not (0, 0, 0, 1), or a
            rotation block that is not a proper rotation.
    """
    T = as_array(T_world_grasp, name)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4) or (N, 4, 4), got {T.shape}")
    if not np.allclose(T[:, 3, :], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: last row must be (0, 0, 0, 1)")
    R = T[:, :3, :3]
    orth = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()
    if orth > 1e-4 or (np.linalg.det(R) <= 0).any():
        raise ValueError(f"{name}: rotation block is not a proper rotation (R R^T != I or det <= 0)")
    return T


def gripper_segments(
    T_world_grasp: object,
    widths: object | None = None,
    *,
    max_opening: float = PANDA_MAX_OPENING,
    finger_depth: float = PANDA_FINGER_DEPTH,
    approach_length: float | None = None,
) -> np.ndarray:
    """World-frame line segments of a parallel-jaw gripper schematic.

    In the grasp frame the schematic is: the palm from ``(0, -w/2, 0)`` to
    ``(0, +w/2, 0)``; two fingers from ``(0, +-w/2, 0)`` to the fingertips
    ``(0, +-w/2, finger_depth)`` (the closing axis is grasp y); and the
    approach line from the palm centre back along -z by ``approach_length``
    (default ``finger_depth``), the side the hand comes from.

    Args:
        T_world_grasp: ``(4, 4)`` or ``(N, 4, 4)`` grasp poses.
        widths: opening per grasp, metres, scalar or ``(N,)``, each in
            ``(0, max_opening]``; default ``max_opening`` (open hand).
        max_opening: largest opening, metres (Panda: 0.08).
        finger_depth: fingertip z in the grasp frame, metres (Panda: 0.05).
        approach_length: length of the approach line, metres.

    Returns:
        ``(N, 4, 2, 3)``: segments palm, finger at -y, finger at +y, approach
        line, each as (start, end) world points.

    Raises:
        ValueError: bad poses, non-positive geometry, or widths outside
            ``(0, max_opening]``.
    """
    for nm, v in (("max_opening", max_opening), ("finger_depth", finger_depth)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{nm} must be finite and > 0, got {v!r}")
    if approach_length is None:
        approach_length = finger_depth
    if not (math.isfinite(approach_length) and approach_length >= 0):
        raise ValueError(f"approach_length must be finite and >= 0, got {approach_length!r}")
    T = check_grasp_poses(T_world_grasp)
    n = T.shape[0]
    if widths is None:
        w = np.full(n, float(max_opening))
    else:
        w = as_array(widths, "widths")
        if w.ndim == 0:
            w = np.full(n, float(w))
        if w.shape != (n,):
            raise ValueError(f"widths must be a scalar or have shape ({n},), got {w.shape}")
        if (w <= 0).any() or (w > max_opening + 1e-9).any():
            raise ValueError(f"widths must lie in (0, max_opening={max_opening}], got [{w.min():.4g}, {w.max():.4g}]")
    h = 0.5 * w
    z0 = np.zeros(n)
    zt = np.full(n, float(finger_depth))
    za = np.full(n, -float(approach_length))
    pts = np.stack(
        [
            np.stack([np.stack([z0, -h, z0], -1), np.stack([z0, h, z0], -1)], 1),
            np.stack([np.stack([z0, -h, z0], -1), np.stack([z0, -h, zt], -1)], 1),
            np.stack([np.stack([z0, h, z0], -1), np.stack([z0, h, zt], -1)], 1),
            np.stack([np.stack([z0, z0, z0], -1), np.stack([z0, z0, za], -1)], 1),
        ],
        axis=1,
    )  # (N, 4, 2, 3) grasp frame
    R, t = T[:, :3, :3], T[:, :3, 3]
    return np.einsum("nij,nsej->nsei", R, pts) + t[:, None, None, :]


def save_figure(fig: Figure, path: str | Path | None, dpi: int = 120) -> None:
    """Write ``fig`` to ``path`` (format from the suffix) when a path is given."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
