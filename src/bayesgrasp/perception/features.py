"""Point-wise and local grasp features from the occupancy encoder's planes (seed Ch. 9-10).

- ``pointwise_features(planes, x)``: psi(P, x), the sum of bilinear samples of
  c_xy, c_xz, c_yz at the projections of x; (B, M, C).
- ``local_features_s1(planes, x, yaw_s1)``: the 4-DoF local feature
  Psi(P, h): a k x k crop of c_xy centred at (x, y), of side ``size`` (the
  gripper's extent), rotated by the grasp's yaw; (B, M, C, k, k).  Crop row i
  and column j sample the world point
  ``(x, y) + Rz(yaw) @ (a_j, a_i)`` with ``a_j = size * ((j + 1/2) / k - 1/2)``
  (cell centres of a k x k partition of the square), i.e. columns run along the
  grasp frame's x axis and rows along its y axis, as in the planes' own layout.
  Hence rotating the grasp by +pi/2 rotates the crop by one quarter turn:
  ``crop(yaw + pi/2) == torch.rot90(crop(yaw), 1, dims=(-2, -1))``.
- ``local_features_s3(planes, x, quat_xyzw)``: the 6-DoF analogue: psi on a
  k_x x k_y x k_z grid of cell centres of a box in the gripper frame (default a
  cube of side ``size`` centred at the grasp origin), rotated by q and moved to
  x; (B, M, C, k_x, k_y, k_z), axes in the gripper frame's x, y, z order.
- ``grasp_features(planes, h)``: psi(x) and the flattened local feature side by
  side, (B, M, C + F), for h on R^3 x S^1 (D = 5) or R^3 x S^3 (D = 7).

Every function evaluates all grasps with a single ``grid_sample`` per plane
(the sample points of all crops are stacked into one grid), never copies the
planes per grasp, and is differentiable in x, the yaw and the quaternion.
Batch conventions as in :class:`~bayesgrasp.perception.feature_planes.FeaturePlanes`:
grasps are (B, M, D) for B observations, or (M, D) shared by all of them.

Equivariance: by construction of the sample points, for a rigid motion T of
the plane (translation by t and yaw rotation by phi) and planes that move with
the scene, Psi(TP, T h) = Psi(P, h) exactly where the planes are exactly
equivariant (see the occupancy module: integer-cell shifts away from the
borders); the network's planes are only approximately rotation-equivariant.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from bayesgrasp._checks import check_last_dim, check_positive, check_tensor
from bayesgrasp.geometry.manifolds import Sphere
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.perception.feature_planes import PLANE_AXES, FeaturePlanes

__all__ = [
    "DEFAULT_CROP_SIZE",
    "pointwise_features",
    "crop_offsets",
    "local_features_s1",
    "box_offsets",
    "local_features_s3",
    "grasp_features",
]

DEFAULT_CROP_SIZE: float = 0.08
"""Side of the local crop, metres: the Panda hand's maximum opening."""

_S1 = Sphere(1)
_S3 = Sphere(3)


def _check_planes(planes: object) -> FeaturePlanes:
    if not isinstance(planes, FeaturePlanes):
        raise TypeError(f"planes must be FeaturePlanes, got {type(planes).__name__}")
    return planes


def _batch(planes: FeaturePlanes, value: object, dim: int, name: str) -> torch.Tensor:
    """(M, dim) or (B, M, dim) -> (B, M, dim), with type, shape and dtype checks."""
    value = check_tensor(value, name)
    check_last_dim(value, dim, name)
    if value.dim() == 2:
        value = value.unsqueeze(0).expand(planes.batch_size, -1, -1)
    elif value.dim() != 3 or value.shape[0] != planes.batch_size:
        raise ValueError(
            f"{name} must have shape (M, {dim}) or (B={planes.batch_size}, M, {dim}), got {tuple(value.shape)}"
        )
    if value.dtype != planes.xy.dtype:
        raise TypeError(f"{name} has dtype {value.dtype}, the planes {planes.xy.dtype}")
    return value


def _cells(k: int | Sequence[int], n: int, name: str) -> tuple[int, ...]:
    ks = (k,) * n if isinstance(k, int) else tuple(k)
    if len(ks) != n or not all(isinstance(v, int) and v >= 1 for v in ks):
        raise ValueError(f"{name} must be a positive int or {n} positive ints, got {k!r}")
    return ks


def _centres(size: float, k: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(k,) cell centres of [-size/2, size/2] split into k cells."""
    return size * ((torch.arange(k, dtype=dtype, device=device) + 0.5) / k - 0.5)


def pointwise_features(planes: FeaturePlanes, x: torch.Tensor) -> torch.Tensor:
    """psi(P, x) = c_xy(x) + c_xz(x) + c_yz(x).

    Args:
        planes: (B, C, R, R) feature planes.
        x: (B, M, 3) or (M, 3) points, metres.

    Returns:
        (B, M, C), differentiable in ``x``.
    """
    return _check_planes(planes).sample(x)


def crop_offsets(
    size: float = DEFAULT_CROP_SIZE, k: int = 8, *, dtype: torch.dtype = torch.float32, device: torch.device | None = None
) -> torch.Tensor:
    """Grasp-frame (x, y) sample offsets of a k x k crop: (k, k, 2), ``[i, j] = (a_j, a_i)``."""
    check_positive(size, "size")
    (k,) = _cells(k, 1, "k")
    a = _centres(float(size), k, dtype, device or torch.device("cpu"))
    rows, cols = torch.meshgrid(a, a, indexing="ij")
    return torch.stack([cols, rows], dim=-1)


def local_features_s1(
    planes: FeaturePlanes,
    x: torch.Tensor,
    yaw_s1: torch.Tensor,
    *,
    size: float = DEFAULT_CROP_SIZE,
    k: int = 8,
) -> torch.Tensor:
    """Rotated crops of c_xy for 4-DoF grasps (x, yaw).

    Args:
        planes: (B, C, R, R) feature planes.
        x: (B, M, 3) or (M, 3) grasp positions (z is ignored by the crop).
        yaw_s1: (B, M, 2) or (M, 2) yaw as a unit complex number (cos, sin).
        size: crop side, metres.
        k: crop cells per side.

    Returns:
        (B, M, C, k, k): ``[b, m, c, i, j]`` is c_xy at
        ``x[b, m, :2] + Rz(yaw) @ (a_j, a_i)``.
    """
    planes = _check_planes(planes)
    x = planes.check_queries(x, "x")
    yaw_s1 = _batch(planes, yaw_s1, 2, "yaw_s1")
    _S1.check_point(yaw_s1, "yaw_s1")
    if x.shape[1] != yaw_s1.shape[1]:
        raise ValueError(f"x and yaw_s1 must hold the same number of grasps, got {x.shape[1]} and {yaw_s1.shape[1]}")
    offsets = crop_offsets(size, k, dtype=x.dtype, device=x.device)  # (k, k, 2)
    c, s = yaw_s1[..., 0], yaw_s1[..., 1]
    # Rz(yaw) @ (u, v) = (c u - s v, s u + c v), for every grasp and crop cell.
    u, v = offsets[..., 0], offsets[..., 1]
    px = x[..., 0, None, None] + c[..., None, None] * u - s[..., None, None] * v
    py = x[..., 1, None, None] + s[..., None, None] * u + c[..., None, None] * v
    w_axis, h_axis = PLANE_AXES["xy"]
    low, high = planes.low, planes.high
    grid = torch.stack(
        [
            2.0 * (px - low[w_axis]) / (high[w_axis] - low[w_axis]) - 1.0,
            2.0 * (py - low[h_axis]) / (high[h_axis] - low[h_axis]) - 1.0,
        ],
        dim=-1,
    )  # (B, M, k, k, 2)
    batch, m = grid.shape[:2]
    sampled = torch.nn.functional.grid_sample(
        planes.xy, grid.reshape(batch, m * k, k, 2), mode="bilinear", padding_mode="border", align_corners=False
    )  # (B, C, M k, k)
    return sampled.reshape(batch, planes.channels, m, k, k).transpose(1, 2)


def box_offsets(
    size: float | Sequence[float] = DEFAULT_CROP_SIZE,
    k: int | Sequence[int] = 4,
    *,
    centre: Sequence[float] = (0.0, 0.0, 0.0),
    dtype: torch.dtype = torch.float32,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Gripper-frame sample points of a box: (k_x, k_y, k_z, 3) cell centres.

    The box has sides ``size`` (one value or three, metres) and is centred at
    ``centre`` in the gripper frame (origin at the palm centre, +z approach,
    y closing axis; e.g. centre (0, 0, 0.025) covers the finger region).
    """
    sizes = (float(size),) * 3 if isinstance(size, (int, float)) else tuple(float(v) for v in size)
    if len(sizes) != 3:
        raise ValueError(f"size must be one value or three, got {size!r}")
    check_positive(torch.tensor(sizes), "size")
    ks = _cells(k, 3, "k")
    if len(tuple(centre)) != 3:
        raise ValueError(f"centre must have 3 entries, got {centre!r}")
    dev = device or torch.device("cpu")
    axes = [_centres(s, n, dtype, dev) + float(c0) for s, n, c0 in zip(sizes, ks, centre)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def local_features_s3(
    planes: FeaturePlanes,
    x: torch.Tensor,
    quat_xyzw: torch.Tensor,
    *,
    size: float | Sequence[float] = DEFAULT_CROP_SIZE,
    k: int | Sequence[int] = 4,
    centre: Sequence[float] = (0.0, 0.0, 0.0),
) -> torch.Tensor:
    """psi on a gripper-aligned 3-D grid for 6-DoF grasps (x, q).

    Args:
        planes: (B, C, R, R) feature planes.
        x: (B, M, 3) or (M, 3) grasp positions, metres.
        quat_xyzw: (B, M, 4) or (M, 4) unit quaternions (gripper -> workspace).
        size, k, centre: the box of :func:`box_offsets`.

    Returns:
        (B, M, C, k_x, k_y, k_z): ``[b, m, c, i, j, l]`` is psi at
        ``x + R(q) @ offsets[i, j, l]``.
    """
    planes = _check_planes(planes)
    x = planes.check_queries(x, "x")
    quat_xyzw = _batch(planes, quat_xyzw, 4, "quat_xyzw")
    _S3.check_point(quat_xyzw, "quat_xyzw")
    if x.shape[1] != quat_xyzw.shape[1]:
        raise ValueError(
            f"x and quat_xyzw must hold the same number of grasps, got {x.shape[1]} and {quat_xyzw.shape[1]}"
        )
    offsets = box_offsets(size, k, centre=centre, dtype=x.dtype, device=x.device)  # (kx, ky, kz, 3)
    rot = quat_xyzw_to_matrix(quat_xyzw)  # (B, M, 3, 3)
    points = x[:, :, None, None, None, :] + torch.einsum("bmij,xyzj->bmxyzi", rot, offsets)
    psi = planes.sample_normalized(planes.normalize(points))  # (B, M, kx, ky, kz, C)
    return psi.movedim(-1, 2)


def grasp_features(
    planes: FeaturePlanes,
    h: torch.Tensor,
    *,
    size: float = DEFAULT_CROP_SIZE,
    k: int | None = None,
) -> torch.Tensor:
    """[psi(P, x), flattened Psi(P, h)] for grasps on R^3 x S^1 or R^3 x S^3.

    Args:
        planes: (B, C, R, R) feature planes.
        h: (B, M, D) or (M, D) with D = 5 (x, cos yaw, sin yaw) or D = 7
            (x, quat_xyzw).
        size: local crop / box side, metres.
        k: cells per side (default 8 for the 2-D crop, 4 for the 3-D grid).

    Returns:
        (B, M, C + C k^2) for D = 5, (B, M, C + C k^3) for D = 7.
    """
    planes = _check_planes(planes)
    h = check_tensor(h, "h")
    if h.dim() not in (2, 3) or h.shape[-1] not in (5, 7):
        raise ValueError(f"h must have shape (M, D) or (B, M, D) with D in (5, 7), got {tuple(h.shape)}")
    x = h[..., :3]
    psi = pointwise_features(planes, x)
    if h.shape[-1] == 5:
        local = local_features_s1(planes, x, h[..., 3:], size=size, k=8 if k is None else k)
    else:
        local = local_features_s3(planes, x, h[..., 3:], size=size, k=4 if k is None else k)
    return torch.cat([psi, local.flatten(2)], dim=-1)
