"""Depth images: validation, back-projection, projection and analytic rendering.

Conventions (see docs/ARCHITECTURE.md):

- depth is z-depth in metres, float32, shape ``(H, W)`` or ``(B, H, W)``;
  a pixel is *missing* when it is NaN, 0 or +inf;
- OpenCV pinhole camera (x right, y down, z forward), intrinsics ``K`` (3x3),
  pixel ``(u, v)`` = (column, row) with integer coordinates at pixel centres;
- extrinsics ``T_world_camera`` (4x4) map camera-frame points to the world
  (the clutter benchmark's workspace frame).

The wrong depth scale (millimetres passed as metres) is the field's most common
silent failure, so :func:`validate_depth` refuses depth whose median looks like
millimetres and only converts uint16 millimetres through ``units="mm"``.

:func:`raycast_depth` renders exact depth images of planes, boxes and spheres
(no simulator needed); tests and benchmarks use it as ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, overload

import numpy as np
import torch

from bayesgrasp.geometry.transforms import check_transform as check_rigid
from bayesgrasp.geometry.transforms import look_at

ArrayLike = np.ndarray | torch.Tensor

#: A median valid depth above this (in metres) is taken to be millimetres.
MM_SUSPECT_MEDIAN_M = 20.0
#: With ``units="mm"``, a median below this (in millimetres) looks like metres.
M_SUSPECT_MEDIAN_MM = 20.0

__all__ = [
    "Box",
    "Plane",
    "Sphere",
    "check_intrinsics",
    "check_transform",
    "depth_to_point_map",
    "depth_to_points",
    "look_at",
    "points_to_pixels",
    "raycast_depth",
    "validate_depth",
    "valid_depth_mask",
]


# --------------------------------------------------------------------------- checks


def _to_torch(value: object, name: str, dtype: torch.dtype | None = None) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        t = value
    elif isinstance(value, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(value))
    elif isinstance(value, (list, tuple)):
        t = torch.as_tensor(np.asarray(value, dtype=np.float64))
    else:
        raise TypeError(
            f"{name} must be a numpy array or torch.Tensor, got {type(value).__name__}"
        )
    if t.is_complex() or t.dtype == torch.bool:
        raise TypeError(f"{name} must hold real numbers, got dtype {t.dtype}")
    if dtype is not None:
        t = t.to(dtype)
    return t


def check_intrinsics(K: ArrayLike, name: str = "K") -> torch.Tensor:
    """Validate pinhole intrinsics; return them as a float64 tensor.

    Args:
        K: ``(3, 3)`` or ``(B, 3, 3)``, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.

    Raises:
        ValueError: wrong shape, non-finite, ``fx``/``fy`` not > 0 or a last row
            other than ``(0, 0, 1)``.
    """
    t = _to_torch(K, name, torch.float64)
    if t.dim() not in (2, 3) or tuple(t.shape[-2:]) != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (B, 3, 3), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} holds non-finite values")
    if not bool((t[..., 0, 0] > 0).all() and (t[..., 1, 1] > 0).all()):
        raise ValueError(f"{name}: focal lengths fx = K[0, 0] and fy = K[1, 1] must be > 0")
    last = t[..., 2, :]
    if not bool(torch.allclose(last, torch.tensor([0.0, 0.0, 1.0], dtype=t.dtype).expand_as(last))):
        raise ValueError(f"{name}: last row must be (0, 0, 1), got {last.tolist()}")
    if bool((t[..., 1, 0] != 0).any()):
        raise ValueError(f"{name}: K[1, 0] must be 0 (pinhole intrinsics)")
    return t


def check_transform(T: ArrayLike, name: str = "T_world_camera") -> torch.Tensor:
    """Validate ``(4, 4)`` or ``(B, 4, 4)`` rigid transforms; return them as a float64 tensor.

    The check is :func:`bayesgrasp.geometry.transforms.check_transform` (one
    tolerance for every pose the package takes).

    Raises:
        TypeError: not a numpy array or torch.Tensor.
        ValueError: wrong shape, non-finite, last row not ``(0, 0, 0, 1)`` or a
            rotation block that is not orthonormal with determinant +1.
    """
    t = _to_torch(T, name, torch.float64)
    return torch.from_numpy(check_rigid(t, name, batch=True)).to(t.device)


def valid_depth_mask(depth: ArrayLike) -> ArrayLike:
    """Boolean mask of observed pixels (finite and > 0); same type and shape as ``depth``."""
    if isinstance(depth, torch.Tensor):
        return torch.isfinite(depth) & (depth > 0)
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


@overload
def validate_depth(depth: np.ndarray, *, units: Literal["m", "mm"] = "m", name: str = "depth") -> np.ndarray: ...
@overload
def validate_depth(depth: torch.Tensor, *, units: Literal["m", "mm"] = "m", name: str = "depth") -> torch.Tensor: ...


def validate_depth(depth: ArrayLike, *, units: Literal["m", "mm"] = "m", name: str = "depth") -> ArrayLike:
    """Check a depth image and return it as float32 metres, missing pixels NaN.

    Args:
        depth: ``(H, W)`` or ``(B, H, W)`` numpy array or torch tensor. With
            ``units="m"`` (default) it must be floating point, in metres. With
            ``units="mm"`` integer (e.g. uint16) or float millimetres are
            accepted and divided by 1000.
        units: ``"m"`` or ``"mm"``.
        name: argument name used in error messages.

    Returns:
        float32 depth in metres, same shape and array type as ``depth``
        (a copy); NaN, 0 and +inf pixels become NaN.

    Raises:
        TypeError: not an array; integer depth passed with ``units="m"``.
        ValueError: wrong shape, empty image, no valid pixel, negative or -inf
            depth, or a median valid depth that looks like the other unit.
    """
    if units not in ("m", "mm"):
        raise ValueError(f"units must be 'm' or 'mm', got {units!r}")
    is_torch = isinstance(depth, torch.Tensor)
    if not is_torch and not isinstance(depth, np.ndarray):
        raise TypeError(f"{name} must be a numpy array or torch.Tensor, got {type(depth).__name__}")
    arr = depth.detach().cpu().numpy() if is_torch else np.asarray(depth)
    if arr.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (H, W) or (B, H, W), got {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty (shape {arr.shape})")
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must hold numbers, got dtype {arr.dtype}")
    if units == "m" and not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(
            f"{name} has integer dtype {arr.dtype}: integer depth is usually uint16 millimetres; "
            "pass units='mm' to convert it, or pass float32 metres"
        )
    out = arr.astype(np.float64 if units == "mm" else np.float32, copy=True)
    if bool(np.any(out < 0)):  # (-inf < 0 too)
        raise ValueError(f"{name} holds negative depth values; depth must be >= 0 (0/NaN = missing)")
    valid = np.isfinite(out) & (out > 0)
    n_valid = int(np.count_nonzero(valid))
    if n_valid == 0:
        raise ValueError(
            f"{name} has no valid pixel: all {out.size} pixels are missing (NaN, 0 or inf)"
        )
    if units == "m" and 2 * int(np.count_nonzero(out > MM_SUSPECT_MEDIAN_M)) < n_valid:
        # Fewer than half of the valid values exceed the bound, so their median cannot: a count
        # instead of the median's partial sort of every valid pixel (the common, metric case).
        median = 0.0
    else:
        median = float(np.median(out[valid]))
    if units == "m" and median > MM_SUSPECT_MEDIAN_M:
        raise ValueError(
            f"{name} looks like millimetres, not metres: median valid depth is {median:.1f} "
            f"(> {MM_SUSPECT_MEDIAN_M:g} m). Pass units='mm' to convert, or divide by 1000."
        )
    if units == "mm":
        if median < M_SUSPECT_MEDIAN_MM:
            raise ValueError(
                f"{name} passed with units='mm' looks like metres: median valid depth is "
                f"{median:.4g} (< {M_SUSPECT_MEDIAN_MM:g} mm). Pass units='m' for metres."
            )
        out = (out * 1e-3).astype(np.float32)
    # ``out`` is this function's own float32 copy: mark the missing pixels in place.
    out[~valid] = np.nan
    if is_torch:
        return torch.from_numpy(out).to(depth.device)
    return out


# --------------------------------------------------------------------- projection


#: Rays of the last few (K, H, W) seen: a camera's rays are the same for every frame it takes.
_RAYS_CACHE: dict[tuple[bytes, int, int], torch.Tensor] = {}
_RAYS_CACHE_SIZE = 8


def _pixel_rays(K: torch.Tensor, height: int, width: int, dtype: torch.dtype) -> torch.Tensor:
    """Camera-frame rays with z = 1 through every pixel centre: ``(*, H, W, 3)``.

    Computed in float64 and cached per (K, H, W) (a fresh copy is never needed: callers
    only read the rays), then cast to ``dtype``.
    """
    Kd = K.detach().to(torch.float64).cpu().contiguous()
    key = (Kd.numpy().tobytes() + bytes(str(tuple(Kd.shape)), "ascii"), int(height), int(width))
    rays = _RAYS_CACHE.get(key)
    if rays is None:
        v, u = torch.meshgrid(
            torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
        )
        Kb = Kd.reshape(-1, 3, 3) if Kd.dim() == 3 else Kd[None]
        fx, fy = Kb[:, 0, 0, None, None], Kb[:, 1, 1, None, None]
        cx, cy, s = Kb[:, 0, 2, None, None], Kb[:, 1, 2, None, None], Kb[:, 0, 1, None, None]
        y = (v - cy) / fy
        x = (u - cx - s * y) / fx
        rays = torch.stack([x, y, torch.ones_like(x)], dim=-1)
        if Kd.dim() == 2:
            rays = rays[0]
        if len(_RAYS_CACHE) >= _RAYS_CACHE_SIZE:
            _RAYS_CACHE.pop(next(iter(_RAYS_CACHE)))
        _RAYS_CACHE[key] = rays
    return rays.to(dtype)


def depth_to_point_map(
    depth: ArrayLike,
    K: ArrayLike,
    T_world_camera: ArrayLike | None = None,
    *,
    units: Literal["m", "mm"] = "m",
) -> ArrayLike:
    """Back-project every pixel: a dense point map, NaN where depth is missing.

    Args:
        depth: ``(H, W)`` or ``(B, H, W)`` z-depth (see :func:`validate_depth`).
        K: ``(3, 3)`` or ``(B, 3, 3)`` intrinsics.
        T_world_camera: ``(4, 4)`` or ``(B, 4, 4)`` camera-to-world transforms;
            None keeps points in the camera frame.
        units: depth units, forwarded to :func:`validate_depth`.

    Returns:
        ``(H, W, 3)`` or ``(B, H, W, 3)`` float32 points, numpy or torch like ``depth``.
    """
    is_torch = isinstance(depth, torch.Tensor)
    d = validate_depth(depth, units=units)
    dt = d if is_torch else torch.from_numpy(d)
    Kt = check_intrinsics(K)
    batched = dt.dim() == 3
    if Kt.dim() == 3 and not batched:
        raise ValueError(f"K has a batch dimension {tuple(Kt.shape)} but depth is one image")
    if batched and Kt.dim() == 3 and Kt.shape[0] != dt.shape[0]:
        raise ValueError(f"K batch size {Kt.shape[0]} != depth batch size {dt.shape[0]}")
    H, W = dt.shape[-2:]
    rays = _pixel_rays(Kt, H, W, torch.float64)  # (H, W, 3) or (B, H, W, 3)
    if batched and rays.dim() == 3:
        rays = rays.expand(dt.shape[0], H, W, 3)
    pts = rays * dt.to(torch.float64, copy=False).cpu()[..., None]
    if T_world_camera is not None:
        T = check_transform(T_world_camera)
        if T.dim() == 3:
            if not batched or T.shape[0] != dt.shape[0]:
                raise ValueError(
                    f"T_world_camera batch shape {tuple(T.shape)} does not match depth {tuple(dt.shape)}"
                )
            pts = torch.einsum("bij,bhwj->bhwi", T[:, :3, :3], pts) + T[:, None, None, :3, 3]
        else:
            pts = pts @ T[:3, :3].T
            pts += T[:3, 3]  # in the product's buffer (the same elementwise sums)
    pts = pts.to(torch.float32)
    if is_torch:
        return pts.to(depth.device)
    return pts.numpy()


def depth_to_points(
    depth: ArrayLike,
    K: ArrayLike,
    T_world_camera: ArrayLike | None = None,
    *,
    mask: ArrayLike | None = None,
    units: Literal["m", "mm"] = "m",
) -> ArrayLike | list[ArrayLike]:
    """Back-project the valid pixels of a depth image to 3-D points.

    Args:
        depth: ``(H, W)`` or ``(B, H, W)`` z-depth in metres (see :func:`validate_depth`).
        K: ``(3, 3)`` or ``(B, 3, 3)`` OpenCV intrinsics.
        T_world_camera: ``(4, 4)`` or ``(B, 4, 4)`` camera-to-world; None = camera frame.
        mask: optional boolean ``(H, W)`` / ``(B, H, W)``; only pixels where it is
            True are kept (e.g. one object's segmentation mask).
        units: ``"m"`` or ``"mm"`` (uint16 millimetres).

    Returns:
        ``(N, 3)`` float32 points (numpy or torch like ``depth``) in row-major
        pixel order; for a batch, a list of B such arrays (N varies per image).
    """
    pmap = depth_to_point_map(depth, K, T_world_camera, units=units)
    is_torch = isinstance(pmap, torch.Tensor)
    finite = torch.isfinite(pmap[..., 2]) if is_torch else np.isfinite(pmap[..., 2])
    if mask is not None:
        m = mask if is_torch and isinstance(mask, torch.Tensor) else None
        if m is None:
            m_np = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
            m = torch.from_numpy(m_np).to(pmap.device) if is_torch else m_np
        if tuple(m.shape) != tuple(finite.shape):
            raise ValueError(f"mask must have shape {tuple(finite.shape)} (like depth), got {tuple(m.shape)}")
        if m.dtype not in (torch.bool, np.bool_):
            raise TypeError(f"mask must be boolean, got dtype {m.dtype}")
        finite = finite & m
    if pmap.ndim == 3:
        return pmap[finite]
    return [pmap[b][finite[b]] for b in range(pmap.shape[0])]


def points_to_pixels(
    points: ArrayLike,
    K: ArrayLike,
    T_world_camera: ArrayLike | None = None,
) -> tuple[ArrayLike, ArrayLike]:
    """Project points into the image.

    Args:
        points: ``(*, 3)`` points in the world frame (camera frame if
            ``T_world_camera`` is None).
        K: ``(3, 3)`` intrinsics.
        T_world_camera: ``(4, 4)`` camera-to-world transform or None.

    Returns:
        ``uv`` ``(*, 2)`` pixel coordinates (column, row; integers at pixel
        centres) and ``z`` ``(*,)`` camera-frame depth; points with ``z <= 0``
        get NaN ``uv``. numpy or torch like ``points``, float64 for numpy input,
        the input dtype for torch.
    """
    is_torch = isinstance(points, torch.Tensor)
    p = _to_torch(points, "points")
    if not p.is_floating_point():
        raise TypeError(f"points must be floating point, got dtype {p.dtype}")
    if p.dim() == 0 or p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(p.shape)}")
    if not bool(torch.isfinite(p).all()):
        raise ValueError("points holds non-finite values")
    out_dtype = p.dtype if is_torch else torch.float64
    p = p.to(torch.float64)
    Kt = check_intrinsics(K)
    if Kt.dim() != 2:
        raise ValueError("points_to_pixels takes one camera: K must be (3, 3)")
    if T_world_camera is not None:
        T = check_transform(T_world_camera)
        if T.dim() != 2:
            raise ValueError("points_to_pixels takes one camera: T_world_camera must be (4, 4)")
        R, t = T[:3, :3], T[:3, 3]
        p = (p - t) @ R  # R^T (p - t): world -> camera
    z = p[..., 2]
    zs = torch.where(z > 0, z, torch.full_like(z, float("nan")))
    x, y = p[..., 0] / zs, p[..., 1] / zs
    u = Kt[0, 0] * x + Kt[0, 1] * y + Kt[0, 2]
    v = Kt[1, 1] * y + Kt[1, 2]
    uv = torch.stack([u, v], dim=-1).to(out_dtype)
    z = z.to(out_dtype)
    if is_torch:
        return uv.to(points.device), z.to(points.device)
    return uv.numpy(), z.numpy()


# ---------------------------------------------------------------- analytic rendering


@dataclass(frozen=True)
class Plane:
    """The plane ``normal . p = offset`` (world frame); normal need not be unit."""

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.05


@dataclass(frozen=True)
class Box:
    """A box with centre ``center`` (m), full side lengths ``extent`` (m) and a yaw (rad) about world z."""

    center: tuple[float, float, float]
    extent: tuple[float, float, float]
    yaw: float = 0.0

    def rotation(self) -> np.ndarray:
        """``R_world_box`` (3x3)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of ``(N, 3)`` world points to the box surface, ``(N,)``."""
        q = (np.asarray(points, dtype=np.float64) - np.asarray(self.center)) @ self.rotation()
        d = np.abs(q) - 0.5 * np.asarray(self.extent)
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
        inside = np.minimum(d.max(axis=-1), 0.0)
        return np.abs(outside + inside)


@dataclass(frozen=True)
class Sphere:
    """A sphere with centre ``center`` (m) and radius ``radius`` (m)."""

    center: tuple[float, float, float]
    radius: float


Shape = Plane | Box | Sphere


def _ray_hits(shape: Shape, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit, ``(N,)``; inf where the ray misses (rays o + t d, t > 0)."""
    inf = np.full(d.shape[0], np.inf)
    if isinstance(shape, Plane):
        n = np.asarray(shape.normal, dtype=np.float64)
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (shape.offset - o @ n) / denom
        return np.where((np.abs(denom) > 1e-12) & (t > 0), t, inf)
    if isinstance(shape, Sphere):
        c = np.asarray(shape.center, dtype=np.float64)
        oc = o - c
        a = np.einsum("ij,ij->i", d, d)
        b = 2.0 * np.einsum("ij,ij->i", d, oc)
        cc = np.einsum("ij,ij->i", oc, oc) - shape.radius**2
        disc = b * b - 4 * a * cc
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0, t1 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
        t = np.where(t0 > 0, t0, t1)
        return np.where((disc >= 0) & (t > 0), t, inf)
    if isinstance(shape, Box):
        R = shape.rotation()
        ol = (o - np.asarray(shape.center)) @ R
        dl = d @ R
        half = 0.5 * np.asarray(shape.extent, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            t1 = (-half - ol) * inv
            t2 = (half - ol) * inv
        # A ray parallel to a slab gives inf/-inf (or NaN at the exact boundary: treat as a miss).
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        t = np.where(tmin > 0, tmin, tmax)
        return np.where((tmax >= tmin) & (t > 0), t, inf)
    raise TypeError(f"shapes must be Plane, Box or Sphere, got {type(shape).__name__}")


def raycast_depth(
    shapes: Sequence[Shape],
    K: ArrayLike,
    T_world_camera: ArrayLike,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact z-depth image of analytic shapes seen by a pinhole camera.

    Args:
        shapes: planes, boxes and spheres in the world frame.
        K: ``(3, 3)`` intrinsics.
        T_world_camera: ``(4, 4)`` camera-to-world.
        width, height: image size in pixels.

    Returns:
        ``depth`` ``(H, W)`` float32 metres (NaN where no shape is hit) and
        ``ids`` ``(H, W)`` int32: the index in ``shapes`` of the visible shape,
        -1 for none (a body-id image like a simulator's segmentation mask).
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"width and height must be > 0, got {width}x{height}")
    Kt = check_intrinsics(K)
    T = check_transform(T_world_camera).numpy()
    if Kt.dim() != 2:
        raise ValueError("raycast_depth renders one camera: K must be (3, 3)")
    rays_c = _pixel_rays(Kt, height, width, torch.float64).numpy().reshape(-1, 3)
    d = rays_c @ T[:3, :3].T  # world direction; t along it equals camera z-depth
    o = np.broadcast_to(T[:3, 3], d.shape)
    best = np.full(d.shape[0], np.inf)
    ids = np.full(d.shape[0], -1, dtype=np.int32)
    for i, shape in enumerate(shapes):
        t = _ray_hits(shape, o, d)
        closer = t < best
        best = np.where(closer, t, best)
        ids[closer] = i
    depth = np.where(np.isfinite(best), best, np.nan).astype(np.float32)
    return depth.reshape(height, width), ids.reshape(height, width)
