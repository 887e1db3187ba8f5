"""Point-cloud operations: crop, table removal, resampling, voxel grid, normals, object boxes.

Points are ``(N, 3)`` arrays in metres, in the clutter benchmark's workspace
frame (a 0.30 m cube with its origin at a bottom corner, table top at
z = 0.05, see docs of the clutter protocol). Functions take numpy arrays or
torch tensors and return numpy arrays (float dtype preserved); neighbour
searches use ``scipy.spatial.cKDTree``.

Object boxes (:func:`object_box`) give the seed's Chapter 8 prior its
inputs: the axis-aligned box bounds the uniform position prior and the 4-D
pose ``(x, y, z, yaw)`` is a feature of the ratio estimator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError, cKDTree

from bayesgrasp.rng import NumpySeedLike, numpy_rng

#: The protocol's sampling / cropping volume (x, y in [0.02, 0.28], z in [0.055, 0.30]).
CROP_LOW: tuple[float, float, float] = (0.02, 0.02, 0.055)
CROP_HIGH: tuple[float, float, float] = (0.28, 0.28, 0.30)
#: Table top height in the workspace frame (m).
TABLE_HEIGHT = 0.05
#: Side of the workspace cube (m).
WORKSPACE_SIZE = 0.30
#: The seed's point-cloud size (Ch. 9/10).
N_POINTS = 2048

__all__ = [
    "CROP_HIGH",
    "CROP_LOW",
    "N_POINTS",
    "TABLE_HEIGHT",
    "WORKSPACE_SIZE",
    "ObjectBox",
    "PlaneFit",
    "as_points",
    "axis_aligned_box",
    "crop_box",
    "estimate_normals",
    "fit_plane_ransac",
    "min_area_rectangle",
    "object_box",
    "remove_plane",
    "remove_table",
    "resample_points",
    "validate_cloud",
    "voxel_downsample",
]

#: A cloud whose median |coordinate| or extent exceeds this (in "metres") is taken to be millimetres.
MM_SUSPECT_CLOUD_M = 20.0
#: How far (m) outside the workspace cube a given cloud may reach.
WORKSPACE_MARGIN = 0.10


def as_points(points: object, name: str = "points", allow_empty: bool = False) -> np.ndarray:
    """Validate an ``(N, 3)`` point array; return it as a floating numpy array.

    Raises:
        TypeError: not an array / not floating point.
        ValueError: wrong shape, non-finite values, or empty (unless allowed).
    """
    if isinstance(points, torch.Tensor):
        arr = points.detach().cpu().numpy()
    elif isinstance(points, np.ndarray):
        arr = points
    else:
        raise TypeError(f"{name} must be a numpy array or torch.Tensor, got {type(points).__name__}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(f"{name} must be floating point, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty (0 points)")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds {int((~np.isfinite(arr)).sum())} non-finite value(s)")
    return arr


def validate_cloud(
    points: object,
    name: str = "points",
    *,
    low: tuple[float, float, float] = (0.0, 0.0, 0.0),
    high: tuple[float, float, float] = (WORKSPACE_SIZE, WORKSPACE_SIZE, WORKSPACE_SIZE),
    margin: float = WORKSPACE_MARGIN,
    min_inside: float = 0.5,
) -> np.ndarray:
    """Check a point cloud given in place of an observation; return it as a float numpy array.

    Beyond :func:`as_points` (type, floating dtype, ``(N, 3)`` shape, finite,
    non-empty) it refuses the two silent failures of hand-made clouds: the wrong
    unit (millimetres: a median |coordinate| or an extent above
    :data:`MM_SUSPECT_CLOUD_M`) and the wrong frame (fewer than ``min_inside`` of
    the points within ``margin`` of the workspace box ``[low, high]``).

    Args:
        points: ``(N, 3)`` numpy array or torch tensor, metres, workspace frame.
        name: argument name used in error messages.
        low, high: the workspace box (default the protocol's 0.3 m cube).
        margin: how far (m) outside the box points may lie.
        min_inside: fraction of the points that must lie within the widened box.

    Raises:
        TypeError: not an array / not floating point.
        ValueError: wrong shape, empty, non-finite, millimetres, or outside the workspace.
    """
    arr = as_points(points, name)
    p = arr.astype(np.float64)
    median = float(np.median(np.abs(p)))
    extent = float((p.max(axis=0) - p.min(axis=0)).max())
    if median > MM_SUSPECT_CLOUD_M or extent > MM_SUSPECT_CLOUD_M:
        raise ValueError(
            f"{name} looks like millimetres, not metres: median |coordinate| is {median:.1f} and the "
            f"extent {extent:.1f} (> {MM_SUSPECT_CLOUD_M:g} m). Divide by 1000 to pass metres."
        )
    lo, hi = _as_vec3(low, "low") - margin, _as_vec3(high, "high") + margin
    inside = float(np.mean(np.all((p >= lo) & (p <= hi), axis=1)))
    if inside < min_inside:
        c = np.median(p, axis=0)
        raise ValueError(
            f"{name} lies outside the workspace: {100 * inside:.0f} % of its {p.shape[0]} points are in the box "
            f"low={tuple(round(float(x), 3) for x in lo)}, high={tuple(round(float(x), 3) for x in hi)} m "
            f"(the workspace [{tuple(low)}, {tuple(high)}] plus {margin:g} m), its median point is "
            f"({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) m. Points must be in the workspace frame "
            "(apply T_workspace_world), in metres."
        )
    return arr


def _as_vec3(value: object, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.isfinite(v).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return v


# --------------------------------------------------------------------- cropping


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
    lo, hi = _check_box(low, high)
    mask = _box_mask(p, lo, hi)
    return np.compress(mask, p, axis=0), mask  # (p[mask], 3-4x faster for (N, 3) rows)


def _check_box(low: object, high: object) -> tuple[np.ndarray, np.ndarray]:
    """:func:`crop_box`'s corners as ``(3,)`` float64 arrays (ValueError unless low < high, no NaN)."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError(f"low and high must be 3 numbers each (+-inf allowed), got {low!r}, {high!r}")
    if not (lo < hi).all():
        raise ValueError(f"crop box needs low < high on every axis, got low={lo}, high={hi}")
    return lo, hi


def _box_mask(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``(N,)`` mask of the rows of ``(N, k)`` ``p`` (k >= len(lo)) inside ``[lo, hi]`` on the first len(lo) axes.

    Axis by axis against float64 scalars (``lo[i]`` is a numpy float64, so a float32 column is
    promoted: the same comparisons as one (N, 3) test in float64, without its (N, 3) float64
    temporaries, ~9x faster on a 640 x 480 view). A NaN coordinate fails the test.
    """
    col = p[:, 0]
    mask = col >= lo[0]
    mask &= col <= hi[0]
    for i in range(1, lo.shape[0]):
        col = p[:, i]
        mask &= col >= lo[i]
        mask &= col <= hi[i]
    return mask


def remove_table(
    points: np.ndarray | torch.Tensor, table_height: float = TABLE_HEIGHT, eps: float = 0.005
) -> tuple[np.ndarray, np.ndarray]:
    """Remove a known horizontal table: keep points with ``z > table_height + eps``.

    Returns:
        ``(M, 3)`` kept points and their ``(N,)`` mask.
    """
    p = as_points(points, allow_empty=True)
    if not np.isfinite(table_height):
        raise ValueError(f"table_height must be finite, got {table_height}")
    if not eps >= 0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    mask = p[:, 2] > table_height + eps
    return p[mask], mask


@dataclass(frozen=True)
class PlaneFit:
    """A plane ``normal . p + offset = 0`` with unit ``normal`` (3,), and its inlier mask (N,)."""

    normal: np.ndarray
    offset: float
    inliers: np.ndarray

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of ``(N, 3)`` points to the plane, ``(N,)`` (positive on the normal's side)."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.offset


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
    # Chunked so memory stays at ~chunk x N however many hypotheses are asked for; the
    # distances are made in place in the product's buffer and the inliers counted into a
    # reused boolean buffer (the same numbers as ``(abs(p @ n.T + d) <= threshold).sum(0)``).
    near = np.empty((p.shape[0], min(32, n.shape[0])), dtype=bool)
    for start in range(0, n.shape[0], 32):
        dist = p @ n[start : start + 32].T
        dist += d[start : start + 32]
        np.abs(dist, out=dist)
        hit = near[:, : dist.shape[1]]
        np.less_equal(dist, threshold, out=hit)
        counts = np.count_nonzero(hit, axis=0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best = int(counts[j]), start + j
    inliers = np.abs(p @ n[best] + d[best]) <= threshold
    normal, offset = _lstsq_plane(np.compress(inliers, p, axis=0)) if inliers.sum() >= 3 else (n[best], float(d[best]))
    if up_v is not None and normal @ up_v < 0:
        normal, offset = -normal, -offset
    inliers = np.abs(p @ normal + offset) <= threshold
    return PlaneFit(normal=normal, offset=offset, inliers=inliers)


def remove_plane(
    points: np.ndarray | torch.Tensor,
    *,
    rng: NumpySeedLike,
    threshold: float = 0.005,
    n_iterations: int = 200,
    keep: Literal["above", "off"] = "above",
) -> tuple[np.ndarray, PlaneFit]:
    """Remove the dominant (table) plane found by :func:`fit_plane_ransac`.

    Args:
        points: ``(N, 3)``.
        rng: numpy Generator or int seed.
        threshold: inlier distance (m); the kept points are farther than it.
        keep: ``"above"`` keeps points farther than ``threshold`` on the side
            of the (upward) normal; ``"off"`` keeps every non-inlier.

    Returns:
        ``(M, 3)`` kept points and the plane.
    """
    p = as_points(points)
    plane = fit_plane_ransac(p, rng=rng, threshold=threshold, n_iterations=n_iterations)
    dist = plane.distance(p)
    if keep == "above":
        mask = dist > threshold
    elif keep == "off":
        mask = np.abs(dist) > threshold
    else:
        raise ValueError(f"keep must be 'above' or 'off', got {keep!r}")
    return p[mask], plane


# ------------------------------------------------------------ resampling, voxels


def resample_points(
    points: np.ndarray | torch.Tensor,
    n_points: int = N_POINTS,
    *,
    rng: NumpySeedLike,
    return_indices: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Draw exactly ``n_points`` points: without replacement if there are enough.

    With fewer than ``n_points`` points every point is kept once and the rest
    are drawn with replacement, so no input point is lost.

    Args:
        points: ``(N, 3)``, N >= 1.
        n_points: output size (the seed uses 2048).
        rng: numpy Generator or int seed.
        return_indices: also return the ``(n_points,)`` indices into ``points``.

    Returns:
        ``(n_points, 3)`` points (and indices), in random order.
    """
    p = as_points(points)
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 1:
        raise ValueError(f"n_points must be a positive int, got {n_points!r}")
    gen = numpy_rng(rng)
    n = p.shape[0]
    if n >= n_points:
        idx = gen.choice(n, size=n_points, replace=False)
    else:
        idx = np.concatenate([np.arange(n), gen.integers(0, n, size=n_points - n)])
        idx = gen.permutation(idx)
    out = p[idx]
    return (out, idx) if return_indices else out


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
    low, high = keys.min(axis=0), keys.max(axis=0)
    span = [int(h) - int(lo) + 1 for lo, h in zip(low, high)]  # Python ints: no overflow
    if span[0] * span[1] * span[2] < 2**62:
        # One int64 per voxel, its mixed-radix index (i, j, k) -> (i * span_j + j) * span_k + k, which
        # orders voxels as np.unique(axis=0) does (lexicographically): the same unique voxels,
        # inverse and counts from a 1-D sort, ~10x faster than the sort of (N, 3) rows.
        k = keys - low
        flat = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    # Per voxel and axis, bincount adds the float64 coordinates in input order from 0.0: the same
    # sums as np.add.at(zeros, inverse, p) (~3x faster).
    sums = np.empty((counts.shape[0], 3), dtype=np.float64)
    for j in range(3):
        sums[:, j] = np.bincount(inverse, weights=p[:, j], minlength=counts.shape[0])
    return (sums / counts[:, None]).astype(p.dtype)


def estimate_normals(
    points: np.ndarray | torch.Tensor,
    *,
    camera_position: tuple[float, float, float] | np.ndarray | None,
    k: int = 16,
) -> np.ndarray:
    """Unit normals by PCA of each point's ``k`` nearest neighbours.

    Args:
        points: ``(N, 3)``, N >= 3.
        camera_position: ``(3,)`` viewpoint (e.g. ``T_world_camera[:3, 3]``);
            each normal is flipped to face it, which makes normals of a single
            view point out of the objects. None leaves the sign arbitrary.
        k: neighbours per point, including the point itself (3 <= k).

    Returns:
        ``(N, 3)`` float64 unit normals.
    """
    p = as_points(points).astype(np.float64)
    if p.shape[0] < 3:
        raise ValueError(f"points needs >= 3 points for normals, got {p.shape[0]}")
    if k < 3:
        raise ValueError(f"k must be >= 3, got {k}")
    k = min(k, p.shape[0])
    _, nbr = cKDTree(p).query(p, k=k)
    q = p[nbr]  # (N, k, 3)
    q = q - q.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", q, q)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vecs[:, :, 0]
    if camera_position is not None:
        cam = _as_vec3(camera_position, "camera_position")
        flip = np.einsum("ij,ij->i", normals, cam - p) < 0
        normals[flip] *= -1.0
    return normals


# ------------------------------------------------------------------- object boxes


def axis_aligned_box(points: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds ``(low (3,), high (3,))`` of ``(N, 3)`` points."""
    p = as_points(points)
    return p.min(axis=0).astype(np.float64), p.max(axis=0).astype(np.float64)


def _wrap_half_pi(angle: float) -> float:
    return float(np.mod(angle, np.pi / 2))


def min_area_rectangle(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Minimum-area enclosing rectangle of 2-D points (rotating calipers on the hull).

    Args:
        xy: ``(N, 2)`` points, N >= 1.

    Returns:
        ``center`` (2,), ``extent`` (2,) full side lengths along the rectangle's
        axes ``(cos yaw, sin yaw)`` and ``(-sin yaw, cos yaw)``, and ``yaw`` in
        ``[0, pi/2)`` (a rectangle is the same under yaw + pi/2 with its sides
        swapped, so yaw is defined modulo pi/2).
    """
    pts = np.asarray(xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] == 0:
        raise ValueError(f"xy must have shape (N, 2) with N >= 1, got {pts.shape}")
    try:
        hull = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        hull = pts  # collinear or too few points: the candidate angles below still work
    if hull.shape[0] >= 2:
        edges = np.diff(np.vstack([hull, hull[:1]]), axis=0)
        angles = np.unique(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2))
    else:
        angles = np.array([0.0])
    c, s = np.cos(angles), np.sin(angles)
    # Coordinates of every hull point along each candidate's two axes: (A, M).
    a1 = c[:, None] * hull[None, :, 0] + s[:, None] * hull[None, :, 1]
    a2 = -s[:, None] * hull[None, :, 0] + c[:, None] * hull[None, :, 1]
    e1, e2 = a1.max(1) - a1.min(1), a2.max(1) - a2.min(1)
    best = int(np.argmin(e1 * e2))
    yaw = float(angles[best])
    m1 = 0.5 * (a1[best].max() + a1[best].min())
    m2 = 0.5 * (a2[best].max() + a2[best].min())
    center = np.array([np.cos(yaw) * m1 - np.sin(yaw) * m2, np.sin(yaw) * m1 + np.cos(yaw) * m2])
    return center, np.array([e1[best], e2[best]]), _wrap_half_pi(yaw)


@dataclass(frozen=True)
class ObjectBox:
    """An object's boxes in the workspace frame.

    Attributes:
        aabb_low, aabb_high: ``(3,)`` axis-aligned bounds of the object's points;
            with a ``table_height`` the lower z bound is extended down to the
            table (a single view never sees an object's bottom).
        center: ``(3,)`` oriented box centre; z is half way between the base
            (the table, if given) and the top face.
        extent: ``(3,)`` full side lengths along the box axes (x', y', z).
        yaw: rotation about world z in ``[0, pi/2)`` for ``method="min_area"``
            (box symmetry: yaw is defined modulo pi/2; ``extent[0]`` is the side
            along ``(cos yaw, sin yaw)``) or in ``[0, pi)`` for ``method="pca"``
            (yaw of the footprint's major axis, defined modulo pi).
    """

    aabb_low: np.ndarray
    aabb_high: np.ndarray
    center: np.ndarray
    extent: np.ndarray
    yaw: float

    @property
    def pose_4d(self) -> np.ndarray:
        """``(4,)`` = ``(x, y, z, yaw)``, the seed's Ch. 8 object pose feature."""
        return np.array([*self.center, self.yaw])


def object_box(
    points: np.ndarray | torch.Tensor,
    *,
    table_height: float | None = TABLE_HEIGHT,
    method: Literal["min_area", "pca"] = "min_area",
    top_quantile: float = 1.0,
) -> ObjectBox:
    """Axis-aligned box and table-plane oriented box of one object's points.

    Args:
        points: ``(N, 3)`` points of one object (table removed, e.g. the largest
            cluster of :func:`bayesgrasp.perception.segmentation.euclidean_clusters`
            or the points under a mask), N >= 1.
        table_height: the object stands on the table at this z: the box spans
            ``[table_height, top]``, which covers the unseen bottom of a single
            view. None uses the lowest point instead.
        method: ``"min_area"`` (minimum-area rectangle of the xy footprint;
            yaw modulo pi/2) or ``"pca"`` (principal axis of the footprint;
            yaw modulo pi, extent from the points' spread along that axis).
        top_quantile: quantile of z taken as the top face (1.0 = highest point;
            lower it, e.g. 0.99, for noisy clouds).

    Returns:
        :class:`ObjectBox`.
    """
    p = as_points(points).astype(np.float64)
    if method not in ("min_area", "pca"):
        raise ValueError(f"method must be 'min_area' or 'pca', got {method!r}")
    if not 0.0 < top_quantile <= 1.0:
        raise ValueError(f"top_quantile must be in (0, 1], got {top_quantile}")
    low, high = axis_aligned_box(p)
    top = float(np.quantile(p[:, 2], top_quantile))
    bottom = float(low[2]) if table_height is None else float(table_height)
    if table_height is not None and not np.isfinite(table_height):
        raise ValueError(f"table_height must be finite or None, got {table_height}")
    if top < bottom:
        raise ValueError(f"the object's top (z = {top:.4f}) is below table_height = {bottom:.4f}")
    xy = p[:, :2]
    if method == "min_area":
        center_xy, ext_xy, yaw = min_area_rectangle(xy)
    else:
        mean = xy.mean(axis=0)
        q = xy - mean
        _, vecs = np.linalg.eigh(q.T @ q)
        major = vecs[:, 1]
        yaw = float(np.mod(np.arctan2(major[1], major[0]), np.pi))
        axes = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        local = q @ axes.T
        lo, hi = local.min(axis=0), local.max(axis=0)
        center_xy = mean + 0.5 * (lo + hi) @ axes
        ext_xy = hi - lo
    center = np.array([center_xy[0], center_xy[1], 0.5 * (top + bottom)])
    extent = np.array([ext_xy[0], ext_xy[1], top - bottom])
    if table_height is not None:
        low = low.copy()
        low[2] = min(low[2], bottom)
    return ObjectBox(aabb_low=low, aabb_high=high, center=center, extent=extent, yaw=yaw)
