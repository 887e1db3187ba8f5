"""The table-view pipeline as it was before issue 16's speed-up (commit cfe91cf), kept verbatim as the
reference that ``test_table_identity.py`` and ``benchmarks/bench_table_speed.py`` compare the library
against bit for bit.  Not part of the library: do not import it from ``src``.

Copied functions: ``depth.validate_depth``, ``depth.depth_to_point_map``, ``pointcloud.crop_box``,
``pointcloud._lstsq_plane``, ``pointcloud.fit_plane_ransac``, ``pointcloud.voxel_downsample``,
``table.estimate_table``, ``table.detect_in_views``, ``Observation.point_cloud`` (as a function),
``table.remove_table_plane``, ``table.table_points``; the helpers they share with the library
(``check_intrinsics``, ``check_transform``, ``_pixel_rays``, ``as_points``, ``_as_vec3``, ``_unit``,
``_known`` ...) are unchanged by issue 16 and imported.
"""

# ruff: noqa

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch

from bayesgrasp.perception.depth import (
    M_SUSPECT_MEDIAN_MM,
    MM_SUSPECT_MEDIAN_M,
    ArrayLike,
    _pixel_rays,
    check_intrinsics,
    check_transform,
)
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW, TABLE_HEIGHT, PlaneFit, _as_vec3, as_points
from bayesgrasp.perception.table import DEFAULT_TABLE_SEED, TABLE_REGION_MARGIN, TableEstimate, _check_positive, _known, _unit
from bayesgrasp.perception.pointcloud import N_POINTS, resample_points
from bayesgrasp.perception.table import DETECTION_VOXEL, ObjectDetection, detect_objects
from bayesgrasp.planning import observation as _obs
from bayesgrasp.rng import NumpySeedLike, numpy_rng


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
    if bool(np.any(out < 0)) or bool(np.any(np.isneginf(out))):
        raise ValueError(f"{name} holds negative depth values; depth must be >= 0 (0/NaN = missing)")
    valid = np.isfinite(out) & (out > 0)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise ValueError(
            f"{name} has no valid pixel: all {out.size} pixels are missing (NaN, 0 or inf)"
        )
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
        out = out * 1e-3
    out = np.where(valid, out, np.nan).astype(np.float32)
    if is_torch:
        return torch.from_numpy(out).to(depth.device)
    return out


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
            pts = pts @ T[:3, :3].T + T[:3, 3]
    pts = pts.to(torch.float32)
    if is_torch:
        return pts.to(depth.device)
    return pts.numpy()


def crop_box(
    points: np.ndarray | torch.Tensor,
    low: tuple[float, float, float] | np.ndarray = CROP_LOW,
    high: tuple[float, float, float] | np.ndarray = CROP_HIGH,
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the points inside the axis-aligned box ``[low, high]`` (inclusive).

    Args:
        points: ``(N, 3)``.
        low, high: box corners (+-inf leaves an axis open); the default is
            the protocol's cropping volume.

    Returns:
        ``(M, 3)`` kept points and the ``(N,)`` boolean mask that selects them.
    """
    p = as_points(points, allow_empty=True)
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError(f"low and high must be 3 numbers each (+-inf allowed), got {low!r}, {high!r}")
    if not (lo < hi).all():
        raise ValueError(f"crop box needs low < high on every axis, got low={lo}, high={hi}")
    # Axis by axis against float64 scalars: the same comparisons as one (N, 3) test in
    # float64, without its (N, 3) float64 temporaries (~9x faster on a 640 x 480 view).
    mask = np.ones(p.shape[0], dtype=bool)
    for i in range(3):
        col = p[:, i]
        mask &= (col >= lo[i]) & (col <= hi[i])
    return p[mask], mask


def _lstsq_plane(p: np.ndarray) -> tuple[np.ndarray, float]:
    c = p.mean(axis=0)
    # The normal is the direction of least variance of the inliers.
    _, _, vt = np.linalg.svd(p - c, full_matrices=False)
    n = vt[-1]
    return n, float(-n @ c)


def fit_plane_ransac(
    points: np.ndarray | torch.Tensor,
    *,
    rng: NumpySeedLike,
    threshold: float = 0.005,
    n_iterations: int = 200,
    up: tuple[float, float, float] | None = (0.0, 0.0, 1.0),
    max_tilt: float | None = np.deg2rad(30.0),
) -> PlaneFit:
    """Fit the dominant plane by RANSAC, then refine it by least squares on its inliers.

    Args:
        points: ``(N, 3)``, N >= 3.
        rng: numpy Generator or int seed.
        threshold: inlier distance (m).
        n_iterations: number of 3-point hypotheses.
        up: the returned normal is oriented to have ``normal . up >= 0``;
            None leaves the SVD's sign.
        max_tilt: if set (and ``up`` given), hypotheses whose normal is more
            than this angle (rad) from ``up`` are skipped, so a large object
            side cannot win over the table.

    Returns:
        :class:`PlaneFit` with the refined plane and inliers within ``threshold``.

    Raises:
        ValueError: fewer than 3 points, bad parameters, or no admissible plane.
    """
    p = as_points(points).astype(np.float64)
    if p.shape[0] < 3:
        raise ValueError(f"points needs >= 3 points to fit a plane, got {p.shape[0]}")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    if n_iterations < 1:
        raise ValueError(f"n_iterations must be >= 1, got {n_iterations}")
    gen = numpy_rng(rng)
    up_v = None if up is None else _as_vec3(up, "up") / np.linalg.norm(up)
    idx = np.stack([gen.choice(p.shape[0], size=3, replace=False) for _ in range(n_iterations)])
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    n = n / np.where(ok, norm, 1.0)[:, None]
    if up_v is not None and max_tilt is not None:
        ok &= np.abs(n @ up_v) >= np.cos(max_tilt)
    if not ok.any():
        raise ValueError("fit_plane_ransac found no admissible plane (degenerate points or max_tilt too strict)")
    n, a = n[ok], a[ok]
    d = -np.einsum("ij,ij->i", n, a)
    best_count, best = -1, 0
    # Chunked so memory stays at ~chunk x N however many hypotheses are asked for.
    for start in range(0, n.shape[0], 32):
        dist = np.abs(p @ n[start : start + 32].T + d[start : start + 32])
        counts = (dist <= threshold).sum(axis=0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best = int(counts[j]), start + j
    inliers = np.abs(p @ n[best] + d[best]) <= threshold
    normal, offset = _lstsq_plane(p[inliers]) if inliers.sum() >= 3 else (n[best], float(d[best]))
    if up_v is not None and normal @ up_v < 0:
        normal, offset = -normal, -offset
    inliers = np.abs(p @ normal + offset) <= threshold
    return PlaneFit(normal=normal, offset=offset, inliers=inliers)


def estimate_table(
    depth: ArrayLike,
    K: ArrayLike,
    T_world_camera: ArrayLike,
    *,
    rng: NumpySeedLike | None = None,
    table_height: float = TABLE_HEIGHT,
    table_normal: Sequence[float] = (0.0, 0.0, 1.0),
    region_low: Sequence[float] | None = None,
    region_high: Sequence[float] | None = None,
    max_scale_error: float = 0.1,
    max_tilt: float = math.radians(10.0),
    min_inliers: int = 500,
    threshold: float = 0.005,
    n_iterations: int = 200,
    max_fit_points: int = 20_000,
    snap: float = 2e-4,
    point_map: np.ndarray | None = None,
    fit_stride: int = 1,
) -> TableEstimate:
    """Fit the table plane of one depth view and the view's depth-scale factor ``k``.

    Args:
        depth: ``(H, W)`` z-depth in metres (NaN / 0 = missing).
        K: ``(3, 3)`` intrinsics.
        T_world_camera: ``(4, 4)`` camera pose in the frame of the known table.
        rng: numpy Generator or int seed of the RANSAC fit; None uses the fixed
            seed :data:`DEFAULT_TABLE_SEED` (deterministic).
        table_height, table_normal: the known table ``normal . p = table_height``.
        region_low, region_high: ``(2,)`` xy box (m) in which table points are looked
            for; default the crop volume's xy range widened by 0.1 m.
        max_scale_error: candidates and the accepted fit satisfy ``|k - 1| <= this``.
        max_tilt: the fitted normal must be within this angle (rad) of ``table_normal``.
        min_inliers: fewer table inliers fall back to the known table.
        threshold: RANSAC inlier distance (m).
        n_iterations: RANSAC hypotheses.
        max_fit_points: RANSAC runs on at most this many candidates (random subset);
            the refinement uses all of them.
        snap: a fit within this of ``k = 1`` (and within 0.1 deg of ``table_normal``)
            is the known table itself: the estimate returns it exactly (``scale`` 1.0,
            not a fallback), so noise-free depth gives the known-height pipeline's
            points bit for bit (a z-buffer fit is ~2e-5 off; dex's k has sd 3e-2).
        point_map: ``(H, W, 3)`` the view's :func:`~bayesgrasp.perception.depth.depth_to_point_map`
            if the caller already has it (saves back-projecting the image again).
        fit_stride: the plane is fitted to every ``fit_stride``-th pixel of every
            ``fit_stride``-th row (default 1: every pixel, the planner's and the data
            generation's fit); :data:`FAST_TABLE_FIT` uses 2 (a quarter of the pixels, still
            ~25,000 table points in the benchmark's 640 x 480 view).

    Returns:
        :class:`TableEstimate` (``fallback`` set when a bound failed).
    """
    n_t = _unit(table_normal, "table_normal")
    if not math.isfinite(table_height):
        raise ValueError(f"table_height must be finite, got {table_height!r}")
    if not (math.isfinite(max_scale_error) and 0 < max_scale_error < 1):
        raise ValueError(f"max_scale_error must be in (0, 1), got {max_scale_error!r}")
    if not (math.isfinite(snap) and 0 <= snap < max_scale_error):
        raise ValueError(f"snap must be in [0, max_scale_error), got {snap!r}")
    if not (math.isfinite(max_tilt) and 0 < max_tilt < math.pi / 2):
        raise ValueError(f"max_tilt must be in (0, pi/2) rad, got {max_tilt!r}")
    if isinstance(min_inliers, bool) or not isinstance(min_inliers, (int, np.integer)) or min_inliers < 3:
        raise ValueError(f"min_inliers must be an int >= 3, got {min_inliers!r}")
    if isinstance(max_fit_points, bool) or not isinstance(max_fit_points, (int, np.integer)) or max_fit_points < 3:
        raise ValueError(f"max_fit_points must be an int >= 3, got {max_fit_points!r}")
    if isinstance(fit_stride, bool) or not isinstance(fit_stride, (int, np.integer)) or fit_stride < 1:
        raise ValueError(f"fit_stride must be an int >= 1, got {fit_stride!r}")
    _check_positive(threshold, "threshold")
    T = check_transform(T_world_camera).numpy()
    if T.ndim != 2:
        raise ValueError(f"T_world_camera must be one (4, 4) transform, got {T.shape}")
    if check_intrinsics(K).dim() != 2:
        raise ValueError("K must be one (3, 3) matrix")
    lo = np.asarray(CROP_LOW[:2], float) - TABLE_REGION_MARGIN if region_low is None else np.asarray(region_low, float)
    hi = np.asarray(CROP_HIGH[:2], float) + TABLE_REGION_MARGIN if region_high is None else np.asarray(region_high, float)
    if lo.shape != (2,) or hi.shape != (2,) or not (lo < hi).all():
        raise ValueError(f"region_low / region_high must be (2,) with low < high, got {lo}, {hi}")
    c = T[:3, 3].astype(np.float64)
    s = float(n_t @ c - table_height)  # the camera's height above the known table
    if s <= 1e-6:
        return _known(n_t, table_height, c, 0, "camera_not_above_table")
    gen = numpy_rng(DEFAULT_TABLE_SEED if rng is None else rng)

    d = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    if not (np.isfinite(d) & (d > 0)).any():
        return _known(n_t, table_height, c, 0, "no_valid_pixel")
    pmap = depth_to_point_map(d, K, T) if point_map is None else point_map
    if fit_stride > 1:
        pmap = pmap[::fit_stride, ::fit_stride]
    p = pmap.reshape(-1, 3)
    p = p[np.isfinite(p[:, 2])].astype(np.float64)
    # Each point's implied scale if it lay on the known table; the table's points share one k.
    k_pt = (n_t @ c - p @ n_t) / s
    band = max_scale_error + threshold / s
    cand = p[(np.abs(k_pt - 1.0) <= band) & np.all((p[:, :2] >= lo) & (p[:, :2] <= hi), axis=1)]
    if cand.shape[0] < min_inliers:
        return _known(n_t, table_height, c, int(cand.shape[0]), "too_few_table_points")
    fit_pts = cand if cand.shape[0] <= max_fit_points else cand[gen.choice(cand.shape[0], max_fit_points, replace=False)]
    try:
        plane = fit_plane_ransac(fit_pts, rng=gen, threshold=threshold, n_iterations=n_iterations,
                                 up=tuple(n_t), max_tilt=max_tilt)
    except ValueError:
        return _known(n_t, table_height, c, 0, "no_plane_found")
    normal, offset = plane.normal, plane.offset
    # Refine by least squares on every candidate within the threshold (twice: the subset's plane
    # is a hair off), keeping the normal on the table's side.
    inl = np.zeros(cand.shape[0], dtype=bool)
    for _ in range(2):
        inl = np.abs(cand @ normal + offset) <= threshold
        if inl.sum() < 3:
            break
        pts = cand[inl]
        m = pts.mean(axis=0)
        # The plane's normal is the scatter matrix's eigenvector of the smallest eigenvalue (what
        # the SVD of the centred points gives, from a 3 x 3 matrix instead of an N x 3 one).
        centred = pts - m
        _, vecs = np.linalg.eigh(centred.T @ centred)
        nrm = vecs[:, 0]
        normal = nrm if nrm @ n_t >= 0 else -nrm
        offset = float(-normal @ m)
    inl = np.abs(cand @ normal + offset) <= threshold
    n_inl = int(inl.sum())
    residual = float(np.sqrt(np.mean((cand[inl] @ normal + offset) ** 2))) if n_inl else float("nan")
    fitted = (normal.copy(), float(offset))
    if n_inl < min_inliers:
        return _known(n_t, table_height, c, n_inl, "too_few_inliers", fitted, residual)
    tilt = math.acos(min(1.0, float(normal @ n_t)))
    if tilt > max_tilt:
        return _known(n_t, table_height, c, n_inl, f"tilt_{math.degrees(tilt):.1f}deg", fitted, residual)
    m = cand[inl].mean(axis=0)  # a point of the fitted plane
    denom = float(n_t @ (c - m))
    if denom <= 1e-9:
        return _known(n_t, table_height, c, n_inl, "plane_behind_camera", fitted, residual)
    # The ray c + t (m - c) meets the known table at t = s / n.(c - m); the image was scaled by 1 / t.
    k = denom / s
    if not abs(k - 1.0) <= max_scale_error:
        return _known(n_t, table_height, c, n_inl, f"scale_{k:.3f}_out_of_bounds", fitted, residual)
    if abs(k - 1.0) <= snap and tilt <= math.radians(0.1):
        return TableEstimate(
            scale=1.0, normal=n_t.copy(), offset=-float(table_height), fitted_normal=fitted[0],
            fitted_offset=fitted[1], n_inliers=n_inl, residual=residual, fallback=False, reason="", camera=c,
        )
    # The fitted plane in the corrected frame p_c = c + (p - c) / k.
    off_c = float((normal @ c * (1.0 - k) + offset) / k)
    return TableEstimate(
        scale=float(k), normal=normal, offset=off_c, fitted_normal=fitted[0], fitted_offset=fitted[1],
        n_inliers=n_inl, residual=residual, fallback=False, reason="", camera=c,
    )


def remove_table_plane(
    points: np.ndarray | torch.Tensor, table: TableEstimate, eps: float = 0.005
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the points more than ``eps`` above the (corrected) table plane of ``table``.

    Returns:
        ``(M, 3)`` kept points and their ``(N,)`` mask.
    """
    p = as_points(points, allow_empty=True)
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps!r}")
    mask = table.distance(p) > eps
    return p[mask], mask


def table_points(
    depth: ArrayLike,
    K: ArrayLike,
    T_world_camera: ArrayLike,
    *,
    rng: NumpySeedLike | None = None,
    low: Sequence[float] = CROP_LOW,
    high: Sequence[float] = CROP_HIGH,
    table_height: float = TABLE_HEIGHT,
    eps: float = 0.005,
    estimate: bool = True,
    **fit_options: object,
) -> tuple[np.ndarray, TableEstimate]:
    """One view's points above the table: estimate the table, correct the depth, crop, remove the table.

    Args:
        depth: ``(H, W)`` metres; K ``(3, 3)``; T_world_camera ``(4, 4)``.
        rng: RANSAC seed (None: the fixed :data:`DEFAULT_TABLE_SEED`).
        low, high: crop volume.
        table_height: the known (horizontal) table height.
        eps: points within this height above the table plane are removed.
        estimate: False skips the fit and uses the known table (the old pipeline).
        **fit_options: passed to :func:`estimate_table`.

    Returns:
        ``(M, 3)`` float32 points (corrected depth) and the view's :class:`TableEstimate`.
    """
    T = check_transform(T_world_camera).numpy()
    d0 = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    pmap = depth_to_point_map(d0, K, T)
    if estimate:
        table = estimate_table(d0, K, T, rng=rng, table_height=table_height, point_map=pmap,
                               **fit_options)  # type: ignore[arg-type]
    else:
        table = _known(np.array([0.0, 0.0, 1.0]), table_height, T[:3, 3].astype(np.float64), 0, "disabled")
    p = pmap.reshape(-1, 3)
    p = p[np.isfinite(p[:, 2])]
    if table.scale != 1.0:
        # depth / k moves every point along its ray towards the camera centre c: c + (p - c) / k.
        c = T[:3, 3].astype(np.float32)
        p = c + (p - c) / np.float32(table.scale)
    p, _ = crop_box(p, low, high)
    p, _ = remove_table_plane(p, table, eps)
    return p, table


def voxel_downsample(
    points: np.ndarray | torch.Tensor,
    voxel_size: float,
    *,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """Replace the points of each occupied voxel by their centroid.

    Args:
        points: ``(N, 3)``.
        voxel_size: cube side (m), > 0.
        origin: a voxel corner; voxels are ``origin + voxel_size * [i, i + 1)``.

    Returns:
        ``(M, 3)`` centroids, one per occupied voxel, sorted by voxel index
        (deterministic).
    """
    p = as_points(points, allow_empty=True)
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be finite and > 0, got {voxel_size}")
    if p.shape[0] == 0:
        return p.copy()
    keys = np.floor((p - _as_vec3(origin, "origin")) / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.shape[0], 3), dtype=np.float64)
    np.add.at(sums, inverse, p.astype(np.float64))
    return (sums / counts[:, None]).astype(p.dtype)


def detect_in_views(
    view_points: Sequence[np.ndarray],
    tables: Sequence[TableEstimate],
    *,
    voxel_size: float = DETECTION_VOXEL,
    **detect_options: object,
) -> ObjectDetection:
    """:func:`detect_objects` on the views' points above the table, each voxel-downsampled.

    The one decision "is there anything to grasp?" of both observations (planning
    and benchmark), independent of the caller's own voxel size.

    Args:
        view_points: per view, ``(N_i, 3)`` points above that view's table (from :func:`table_points`).
        tables: the views' :class:`TableEstimate` (heights are taken above each view's plane).
        voxel_size: voxel (m) applied per view before clustering.
        **detect_options: ``cluster_radius``, ``min_points``, ``min_height``, ``min_size``.
    """
    if len(view_points) != len(tables):
        raise ValueError(f"{len(view_points)} point sets for {len(tables)} table estimates")
    pts, hts = [], []
    for p, table in zip(view_points, tables):
        p = as_points(p, allow_empty=True)
        if p.shape[0] == 0:
            continue
        v = voxel_downsample(p, voxel_size).astype(np.float64)
        pts.append(v)
        hts.append(table.distance(v))
    if not pts:
        return detect_objects(np.zeros((0, 3)), **detect_options)  # type: ignore[arg-type]
    return detect_objects(np.concatenate(pts), height=np.concatenate(hts), **detect_options)  # type: ignore[arg-type]


# Observation.point_cloud (a method there: call it as point_cloud(observation, ...)).
def point_cloud(
    self: Any,
    n_points: int = N_POINTS,
    *,
    rng: NumpySeedLike,
    voxel_size: float = 0.003,
    low: Sequence[float] = CROP_LOW,
    high: Sequence[float] = CROP_HIGH,
    table_height: float = TABLE_HEIGHT,
    estimate_table: bool | None = None,
    table_seed: int | None = None,
    require_object: bool = True,
) -> np.ndarray:
    """The network input P: (n_points, 3) float32 in the workspace frame.

    Args:
        n_points: output size.
        rng: the resampling seed (the table fit has its own ``table_seed``).
        voxel_size: per-view voxel downsampling (m).
        low, high, table_height, estimate_table, table_seed: see :meth:`table_views`.
        require_object: raise :class:`EmptyObservationError` when
            :func:`~bayesgrasp.perception.table.detect_objects` finds no object
            (default); False only refuses an empty cloud.

    Raises:
        EmptyObservationError: nothing to grasp (``reason`` says which case).
    """
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be finite and > 0, got {voxel_size!r}")
    views, tables = self.table_views(low=low, high=high, table_height=table_height,
                                     estimate_table=estimate_table, table_seed=table_seed)
    where = f"(low={tuple(low)}, high={tuple(high)}, table z={table_height}, table scale per view " \
            f"{[round(t.scale, 4) for t in tables]})"
    if not any(p.shape[0] for p in views):
        raise _obs.EmptyObservationError(
            f"nothing to grasp: no observed point lies inside the workspace crop above the table {where}",
            reason="no_points",
        )
    if require_object:
        found = detect_in_views(views, tables)
        if not found.found:
            raise _obs.EmptyObservationError(
                f"nothing to grasp: no object stands above the table {where}: {found.describe()}",
                reason="nothing_to_grasp", detection=found,
            )
    parts = []
    for p in views:
        if p.shape[0] == 0:
            continue
        if voxel_size is not None:
            p = voxel_downsample(p, float(voxel_size))
        parts.append(np.asarray(p, dtype=np.float64))
    points = np.concatenate(parts)
    return resample_points(points, n_points, rng=numpy_rng(rng)).astype(np.float32)
