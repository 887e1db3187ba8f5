"""The table from the observation: per-view plane fit, depth-scale correction, object detection.

Why: the benchmark's "dex" depth noise (GIGA) multiplies a whole depth image by
one Gamma(1000, 0.001) draw ``k`` (sd ~3 %). Scaling depth by ``k`` moves every
point along its camera ray, ``p' = c + k (p - c)`` (``c`` the camera centre),
so the table plane ``n . p = h`` is seen as the parallel plane at distance
``k (n . c - h)`` from the camera: at the side view's 0.35 m height above the
table that is ~1 cm off. A fixed table height then either keeps table points or
deletes low objects.

:func:`estimate_table` fits the table plane of one view by RANSAC
(:func:`~bayesgrasp.perception.pointcloud.fit_plane_ransac`) on the points whose
implied scale is near 1, and reads ``k`` off the fit along the camera geometry:
the ray from ``c`` through the inliers' centroid ``m`` (a point of the fitted
plane) meets the known table plane at ``c + t (m - c)``, so

    ``k = 1 / t = n . (c - m) / (n . c - h)``

(horizontal table: ``k = (c_z - z_fit) / (c_z - z_table)``); this is exact for
a pure scale error and any table normal ``n``. ``depth / k``
(:func:`correct_depth`) undoes it. Sanity bounds (``|k - 1|``, the fitted
normal's tilt from ``n``, the inlier count) else fall back to the known table
(``k = 1``, :attr:`TableEstimate.fallback` set, :attr:`TableEstimate.reason`
says why).

:func:`table_points` runs the whole per-view pipeline (estimate, correct,
back-project, crop, remove the points within ``eps`` of the corrected fitted
plane), and :func:`detect_objects` decides whether anything graspable is left:
Euclidean clusters (:func:`~bayesgrasp.perception.segmentation.euclidean_clusters`)
with enough points standing clearly above the table (a stray pixel or the
smooth additive part of dex noise is not an object; a 2 cm high box is).

Points and planes are in the frame of ``T_world_camera`` (the workspace frame
when it is ``T_workspace_camera``). Planes are ``normal . p + offset = 0`` with
unit normals pointing up (towards the camera side of the table).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import torch

from bayesgrasp.perception.depth import ArrayLike, check_intrinsics, check_transform, depth_to_point_map
from bayesgrasp.perception.pointcloud import (
    CROP_HIGH,
    CROP_LOW,
    TABLE_HEIGHT,
    _box_mask,
    _check_box,
    as_points,
    fit_plane_ransac,
)
from bayesgrasp.rng import NumpySeedLike, numpy_rng

__all__ = [
    "FAST_TABLE_FIT",
    "ObjectDetection",
    "TableEstimate",
    "correct_depth",
    "detect_in_views",
    "detect_objects",
    "estimate_table",
    "remove_table_plane",
    "table_points",
]

#: xy margin (m) around the crop volume in which table points are looked for.
TABLE_REGION_MARGIN = 0.10
#: Fixed seed of the RANSAC fit when the caller gives none (keeps results deterministic
#: without consuming the caller's resampling stream).
DEFAULT_TABLE_SEED = 0


@dataclass(frozen=True)
class TableEstimate:
    """The table of one depth view and the view's depth-scale factor.

    Attributes:
        scale: ``k``, the factor the depth image was multiplied by (1.0 on fallback);
            the corrected depth is ``depth / scale``.
        normal: ``(3,)`` unit normal of the table plane after correction (points up).
        offset: the corrected plane's offset: ``normal . p + offset = 0``.
        fitted_normal, fitted_offset: the plane fitted to the *uncorrected* points
            (None when no fit was possible).
        n_inliers: table inliers of the fit (0 when no fit was possible).
        residual: RMS distance (m) of the inliers to the fitted plane (nan without a fit).
        fallback: True when the known table was used instead of the fit.
        reason: why it fell back ("" when it did not).
        camera: ``(3,)`` camera centre.
    """

    scale: float
    normal: np.ndarray
    offset: float
    fitted_normal: np.ndarray | None
    fitted_offset: float | None
    n_inliers: int
    residual: float
    fallback: bool
    reason: str
    camera: np.ndarray

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed height ``(N,)`` of ``(N, 3)`` corrected points above the table plane."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset

    def summary(self) -> dict[str, object]:
        """A JSON-friendly record (for an observation's metadata)."""
        return {
            "scale": float(self.scale),
            "fallback": bool(self.fallback),
            "reason": self.reason,
            "n_inliers": int(self.n_inliers),
            "residual": float(self.residual),
            "normal": [float(x) for x in self.normal],
            "offset": float(self.offset),
        }


def _unit(v: object, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all() or np.linalg.norm(a) < 1e-12:
        raise ValueError(f"{name} must be 3 finite numbers, not all 0, got {v!r}")
    return a / np.linalg.norm(a)


def _check_positive(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) or not (
        math.isfinite(value) and value > 0
    ):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _known(normal: np.ndarray, height: float, camera: np.ndarray, n_inl: int, reason: str,
           fitted: tuple[np.ndarray, float] | None = None, residual: float = float("nan")) -> TableEstimate:
    return TableEstimate(
        scale=1.0, normal=normal.copy(), offset=-float(height), fitted_normal=None if fitted is None else fitted[0],
        fitted_offset=None if fitted is None else fitted[1], n_inliers=n_inl, residual=residual, fallback=True,
        reason=reason, camera=camera.copy(),
    )


# Rows are gathered with ``np.compress`` / ``np.take`` (the same copy as ``a[mask]`` / ``a[idx]``,
# 3-4x faster for (N, 3) rows: numpy's boolean and integer row indexing is not specialised for them).


def _table_candidates(pmap: np.ndarray, n_t: np.ndarray, c: np.ndarray, s: float, band: float,
                      lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The candidate table points of a point map: ``(M, 3)`` float64, in pixel order.

    The points with finite z inside the xy box ``[lo, hi]`` whose implied scale
    ``k = (n_t . c - n_t . p) / s`` (their scale if they lay on the known table) is within
    ``band`` of 1: bit for bit ``p[(|k - 1| <= band) & in_box]`` of the float64 finite points
    ``p``, computed cheaply.

    Why it is the same: the box test runs first, on the stored (float32) columns against float64
    bounds, which numpy promotes to float64 (exact), and a NaN / inf coordinate fails it or the
    band test (NaN / inf k) as the finite filter removed it; only the box's survivors (~40 % of a
    side view) are converted to float64. For the default table normal (0, 0, 1) ``p @ n_t`` is
    exactly ``p[:, 2]`` (``0 * x + 0 * y + 1 * z`` rounds to z whatever the summation order), so
    k is read off z. Another normal keeps the full product on every finite point, as before.

    Args:
        pmap: ``(H, W, 3)`` (or ``(N, 3)``) points, any float dtype.
        n_t: ``(3,)`` unit table normal; c: ``(3,)`` camera centre; s: camera height above the table.
        band: admitted ``|k - 1|``; lo, hi: ``(2,)`` float64 xy box.
    """
    p = pmap.reshape(-1, 3)
    if n_t[0] == 0.0 and n_t[1] == 0.0 and n_t[2] == 1.0:
        q = np.compress(_box_mask(p, lo, hi), p, axis=0).astype(np.float64)
        k_pt = (n_t @ c - q[:, 2]) / s
    else:
        q = np.compress(np.isfinite(p[:, 2]), p, axis=0).astype(np.float64)
        k_pt = (n_t @ c - q @ n_t) / s
        k_pt[~_box_mask(q, lo, hi)] = np.nan  # fails the band test below
    k_pt -= 1.0
    np.abs(k_pt, out=k_pt)
    return np.compress(k_pt <= band, q, axis=0)


def _inlier_rows(points: np.ndarray, normal: np.ndarray, offset: float, threshold: float) -> np.ndarray:
    """``(N,)`` mask ``|points @ normal + offset| <= threshold`` of ``(N, 3)`` float64 points (one temporary)."""
    dist = points @ normal
    dist += offset
    np.abs(dist, out=dist)
    return dist <= threshold


#: :func:`estimate_table` options for a faster fit: the plane fitted to every second pixel of every
#: second row and RANSAC on at most 5,000 of the candidates (the refinement still fits all of
#: them), e.g. ``table_points(depth, K, T, **FAST_TABLE_FIT)``.  On the benchmark's side view it
#: costs a third of the full fit, with the same height error (median 0.01 mm) and the same
#: "anything to grasp?" judgments; it is not the planner's default because the map6 benchmark
#: lost 0.15 +- 0.06 successes per round with it over 300 paired rounds (no mechanism found, the
#: 4-DoF planner and two placebo runs showed nothing: docs/BENCHMARKS.md section 12.8).
FAST_TABLE_FIT: Mapping[str, int] = MappingProxyType({"fit_stride": 2, "max_fit_points": 5_000})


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
    cand = _table_candidates(pmap, n_t, c, s, max_scale_error + threshold / s, lo, hi)
    if cand.shape[0] < min_inliers:
        return _known(n_t, table_height, c, int(cand.shape[0]), "too_few_table_points")
    fit_pts = cand if cand.shape[0] <= max_fit_points else \
        np.take(cand, gen.choice(cand.shape[0], max_fit_points, replace=False), axis=0)
    try:
        plane = fit_plane_ransac(fit_pts, rng=gen, threshold=threshold, n_iterations=n_iterations,
                                 up=tuple(n_t), max_tilt=max_tilt)
    except ValueError:
        return _known(n_t, table_height, c, 0, "no_plane_found")
    normal, offset = plane.normal, plane.offset
    # Refine by least squares on every candidate within the threshold (twice: the subset's plane
    # is a hair off), keeping the normal on the table's side.
    for _ in range(2):
        pts = np.compress(_inlier_rows(cand, normal, offset, threshold), cand, axis=0)
        if pts.shape[0] < 3:
            break
        m = pts.mean(axis=0)
        # The plane's normal is the scatter matrix's eigenvector of the smallest eigenvalue (what
        # the SVD of the centred points gives, from a 3 x 3 matrix instead of an N x 3 one).
        centred = pts - m
        _, vecs = np.linalg.eigh(centred.T @ centred)
        nrm = vecs[:, 0]
        normal = nrm if nrm @ n_t >= 0 else -nrm
        offset = float(-normal @ m)
    # The final inliers, gathered once for the count, the residual and their centroid below.
    pts = np.compress(_inlier_rows(cand, normal, offset, threshold), cand, axis=0)
    n_inl = int(pts.shape[0])
    residual = float(np.sqrt(np.mean((pts @ normal + offset) ** 2))) if n_inl else float("nan")
    fitted = (normal.copy(), float(offset))
    if n_inl < min_inliers:
        return _known(n_t, table_height, c, n_inl, "too_few_inliers", fitted, residual)
    tilt = math.acos(min(1.0, float(normal @ n_t)))
    if tilt > max_tilt:
        return _known(n_t, table_height, c, n_inl, f"tilt_{math.degrees(tilt):.1f}deg", fitted, residual)
    m = pts.mean(axis=0)  # a point of the fitted plane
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


def correct_depth(depth: ArrayLike, scale: float | TableEstimate) -> np.ndarray:
    """``depth / k``: undo one view's depth-scale error.  ``(H, W)`` -> ``(H, W)`` float32 (missing stays missing)."""
    k = scale.scale if isinstance(scale, TableEstimate) else scale
    _check_positive(k, "scale")
    d = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else np.asarray(depth)
    if not np.issubdtype(d.dtype, np.floating):
        raise TypeError(f"depth must be floating point metres, got dtype {d.dtype}")
    return (d.astype(np.float64) / float(k)).astype(np.float32)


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
    return np.compress(mask, p, axis=0), mask  # (p[mask], 3-4x faster for (N, 3) rows)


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
    # The whole map, missing pixels included: their NaN rows fail the crop test below, which
    # drops them as the finite filter did, without a copy of every valid point first (and the
    # point map needs no validation: every row is finite or NaN).
    p = pmap.reshape(-1, 3)
    if table.scale != 1.0:
        # depth / k moves every point along its ray towards the camera centre c: c + (p - c) / k,
        # elementwise in float32, made column by column (a (N, 3) op broadcast against a (3,)
        # vector runs numpy's loop 3 elements at a time) in one buffer (IEEE addition commutes).
        c = T[:3, 3].astype(np.float32)
        k = np.float32(table.scale)
        q = np.empty_like(p)
        for i in range(3):
            col = q[:, i]
            np.subtract(p[:, i], c[i], out=col)
            col /= k
            col += c[i]
        p = q
    lo, hi = _check_box(low, high)
    p = np.compress(_box_mask(p, lo, hi), p, axis=0)
    if not (math.isfinite(eps) and eps >= 0):
        raise ValueError(f"eps must be finite and >= 0, got {eps!r}")
    return np.compress(table.distance(p) > eps, p, axis=0), table


@dataclass(frozen=True)
class ObjectDetection:
    """Is there anything to grasp? The result of :func:`detect_objects`.

    Attributes:
        found: True when at least one cluster is an object.
        n_objects: clusters accepted as objects.
        n_clusters: clusters of any size.
        n_points: points examined.
        largest_cluster: points of the largest cluster (0 if none).
        max_height: largest height (m) above the table among the examined points (0 if none).
        reason: "" when found, else why not ("no_points", "speckle_only").
    """

    found: bool
    n_objects: int
    n_clusters: int
    n_points: int
    largest_cluster: int
    max_height: float
    reason: str

    def describe(self) -> str:
        """One line for error messages."""
        return (
            f"{self.n_points} point(s) above the table in {self.n_clusters} cluster(s), largest "
            f"{self.largest_cluster} point(s), highest {100 * self.max_height:.1f} cm above the table"
        )


def detect_objects(
    points: np.ndarray | torch.Tensor,
    *,
    height: np.ndarray | None = None,
    table_height: float = TABLE_HEIGHT,
    cluster_radius: float = 0.01,
    min_points: int = 10,
    min_height: float = 0.01,
    min_size: float = 0.01,
    min_flat_points: int = 60,
    min_flat_height: float = 0.005,
    min_flat_size: float = 0.02,
) -> ObjectDetection:
    """Decide whether ``points`` (table removed) hold an object.

    A cluster (single linkage at ``cluster_radius``) is an object when at least
    ``min_points`` of its points stand ``min_height`` or more above the table and
    those points span at least ``min_size`` (largest side of their axis-aligned
    box). A stray pixel, or the millimetre-high bumps that dex's smooth additive
    noise leaves on a table (about 1 cm at most, a few points each), is not; a
    2 cm high box is. Counts assume roughly 3 mm point spacing (the pipeline's
    voxel size).

    Args:
        points: ``(N, 3)`` points above the table (e.g. voxel-downsampled).
        height: ``(N,)`` their heights above the table plane; default ``z - table_height``.
        table_height: used when ``height`` is None.
        cluster_radius: clustering link distance (m).
        min_points: points above ``min_height`` an object needs.
        min_height: height (m) above the table that counts as standing on it.
        min_size: physical extent (m) of those points.
        min_flat_points, min_flat_height, min_flat_size: a cluster is an object too when at least
            ``min_flat_points`` of its points stand ``min_flat_height`` or more above the table and
            span ``min_flat_size``: a flat object lying on the table (its top under ``min_height``)
            shows hundreds of such points (264-410 at 3 mm voxels for the flat pile objects that
            ended four map6 pile rounds as "empty", docs/BENCHMARKS.md 12.8), the bumps dex noise
            leaves on an empty table at most 21 (40 noisy empty side views).

    Returns:
        :class:`ObjectDetection`.
    """
    from bayesgrasp.perception.segmentation import euclidean_clusters

    p = as_points(points, allow_empty=True).astype(np.float64)
    for name, n in (("min_points", min_points), ("min_flat_points", min_flat_points)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{name} must be an int >= 1, got {n!r}")
    for name, v in (("cluster_radius", cluster_radius), ("min_height", min_height), ("min_size", min_size),
                    ("min_flat_height", min_flat_height), ("min_flat_size", min_flat_size)):
        if not (math.isfinite(v) and v >= 0) or (name == "cluster_radius" and v == 0):
            raise ValueError(f"{name} must be finite and >= 0 (cluster_radius > 0), got {v!r}")
    h = p[:, 2] - float(table_height) if height is None else np.asarray(height, dtype=np.float64).reshape(-1)
    if h.shape[0] != p.shape[0]:
        raise ValueError(f"height must have one value per point ({p.shape[0]}), got {h.shape[0]}")
    if p.shape[0] == 0:
        return ObjectDetection(False, 0, 0, 0, 0, 0.0, "no_points")
    labels = euclidean_clusters(p, cluster_radius, min_size=1)
    n_clusters = int(labels.max()) + 1
    n_objects = 0
    high = h >= min_height
    raised = h >= min_flat_height

    def spans(sel: np.ndarray, size: float) -> bool:
        q = p[sel]
        return float((q.max(axis=0) - q.min(axis=0)).max()) >= size

    for i in range(n_clusters):
        member = labels == i
        sel = member & high
        # (clusters are ranked by size, but the high points need not follow that order)
        if int(sel.sum()) >= min_points and spans(sel, min_size):
            n_objects += 1
            continue
        flat = member & raised
        if int(flat.sum()) >= min_flat_points and spans(flat, min_flat_size):
            n_objects += 1  # a flat object lying on the table
    largest = int((labels == 0).sum())
    return ObjectDetection(
        n_objects > 0, n_objects, n_clusters, int(p.shape[0]), largest, float(max(h.max(), 0.0)),
        "" if n_objects else "speckle_only",
    )


#: Voxel size (m) of the cloud :func:`detect_in_views` decides on (the pipeline's network-input voxel).
DETECTION_VOXEL = 0.003


def _voxel_views(view_points: Sequence[np.ndarray], voxel_size: float) -> list[np.ndarray]:
    """Per view, ``(N_i, 3)`` points -> their ``(M_i, 3)`` voxel centroids (input dtype; an empty view stays empty)."""
    from bayesgrasp.perception.pointcloud import voxel_downsample

    out = []
    for p in view_points:
        p = as_points(p, allow_empty=True)
        out.append(voxel_downsample(p, voxel_size) if p.shape[0] else p)
    return out


def _detect_in_voxel_views(
    voxels: Sequence[np.ndarray], tables: Sequence[TableEstimate], **detect_options: object
) -> ObjectDetection:
    """:func:`detect_in_views` on views already voxel-downsampled (``(M_i, 3)`` each, from :func:`_voxel_views`)."""
    pts, hts = [], []
    for v, table in zip(voxels, tables):
        if v.shape[0] == 0:
            continue
        v = v.astype(np.float64)
        pts.append(v)
        hts.append(table.distance(v))
    if not pts:
        return detect_objects(np.zeros((0, 3)), **detect_options)  # type: ignore[arg-type]
    return detect_objects(np.concatenate(pts), height=np.concatenate(hts), **detect_options)  # type: ignore[arg-type]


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
    return _detect_in_voxel_views(_voxel_views(view_points, voxel_size), tables, **detect_options)
