"""Object / background segmentation of depth images and point clouds.

Two routes:

- simulation: the simulator's body-id image (e.g. PyBullet's segmentation
  mask) gives each pixel's body; :func:`points_by_body` turns a depth image and
  that image into one point set per object;
- real data: :func:`segment_objects` removes the table (a known plane or a
  RANSAC fit), then splits the rest into objects by Euclidean clustering
  (:func:`euclidean_clusters`: connected components of the graph linking
  points closer than a radius, clusters below a minimum size are noise).

The seed's learned U-Net segmenter, trained on simulated depth, lives in
:mod:`bayesgrasp.perception.unet_segmenter` (shipped weights: ``load_default_segmenter``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from bayesgrasp.perception.depth import ArrayLike, depth_to_points
from bayesgrasp.perception.pointcloud import (
    CROP_HIGH,
    CROP_LOW,
    PlaneFit,
    as_points,
    crop_box,
    remove_plane,
    remove_table,
)
from bayesgrasp.rng import NumpySeedLike

__all__ = ["Segmentation", "euclidean_clusters", "points_by_body", "segment_objects"]


def points_by_body(
    depth: ArrayLike,
    body_ids: ArrayLike,
    K: ArrayLike,
    T_world_camera: ArrayLike | None = None,
    *,
    exclude: Iterable[int] = (),
    min_points: int = 1,
    units: Literal["m", "mm"] = "m",
) -> dict[int, np.ndarray]:
    """Back-project each body's pixels separately.

    Args:
        depth: ``(H, W)`` depth in metres.
        body_ids: ``(H, W)`` integer body id per pixel; negative ids are
            background. (With PyBullet's
            ``ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX`` flag pass
            ``seg & ((1 << 24) - 1)``, the body part.)
        K: ``(3, 3)`` intrinsics.
        T_world_camera: ``(4, 4)`` camera-to-world, None for the camera frame.
        exclude: ids to drop as background (e.g. the table's and plane's).
        min_points: bodies with fewer valid points are dropped.
        units: depth units.

    Returns:
        ``{body_id: (N_i, 3) float32 points}``, sorted by id.
    """
    ids = body_ids.detach().cpu().numpy() if isinstance(body_ids, torch.Tensor) else np.asarray(body_ids)
    if not np.issubdtype(ids.dtype, np.integer):
        raise TypeError(f"body_ids must be an integer image, got dtype {ids.dtype}")
    d_shape = tuple(depth.shape)
    if ids.shape != d_shape or ids.ndim != 2:
        raise ValueError(f"body_ids must have the depth's shape (H, W) = {d_shape}, got {ids.shape}")
    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    d = depth.detach().cpu().numpy() if isinstance(depth, torch.Tensor) else depth
    pmap_points = depth_to_points(d, K, T_world_camera, units=units)  # validates depth
    # Row-major order of depth_to_points lets the ids of valid pixels be gathered the same way.
    valid = np.isfinite(np.asarray(d, dtype=np.float64)) & (np.asarray(d, dtype=np.float64) > 0)
    valid_ids = ids[valid]
    dropped = set(int(e) for e in exclude)
    out: dict[int, np.ndarray] = {}
    for body in np.unique(valid_ids):
        b = int(body)
        if b < 0 or b in dropped:
            continue
        pts = pmap_points[valid_ids == body]
        if pts.shape[0] >= min_points:
            out[b] = pts
    return out


def euclidean_clusters(
    points: np.ndarray | torch.Tensor,
    radius: float,
    *,
    min_size: int = 1,
    max_size: int | None = None,
) -> np.ndarray:
    """Label connected components of the ``radius`` neighbourhood graph.

    Two points are linked when closer than ``radius``; each connected
    component is a cluster (single linkage, like DBSCAN with one neighbour).

    Args:
        points: ``(N, 3)``.
        radius: link distance (m), > 0; pick it above the sampling spacing and
            below the gap between objects.
        min_size: smaller clusters are labelled -1 (noise).
        max_size: larger clusters are labelled -1 too (e.g. a leftover table).

    Returns:
        ``(N,)`` int64 labels, ``0`` the largest cluster, ``1`` the next, ...,
        ``-1`` noise.
    """
    p = as_points(points, allow_empty=True).astype(np.float64)
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be finite and > 0, got {radius}")
    if min_size < 1:
        raise ValueError(f"min_size must be >= 1, got {min_size}")
    n = p.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(pairs.shape[0], dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    sizes = np.bincount(comp)
    keep = sizes >= min_size
    if max_size is not None:
        keep &= sizes <= max_size
    # Rank kept components by size (ties by first index) for deterministic labels.
    order = [c for c in np.lexsort((np.arange(sizes.size), -sizes)) if keep[c]]
    remap = np.full(sizes.size, -1, dtype=np.int64)
    remap[order] = np.arange(len(order))
    return remap[comp]


@dataclass(frozen=True)
class Segmentation:
    """Result of :func:`segment_objects`.

    Attributes:
        objects: list of ``(N_i, 3)`` point sets, largest first.
        points: ``(M, 3)`` the points that were clustered (after crop and table removal).
        labels: ``(M,)`` cluster label of each of ``points`` (-1 = noise).
        plane: the fitted table plane, or None when a known table height was used.
    """

    objects: list[np.ndarray]
    points: np.ndarray
    labels: np.ndarray
    plane: PlaneFit | None


def segment_objects(
    points: np.ndarray | torch.Tensor,
    *,
    rng: NumpySeedLike | None = None,
    table_height: float | None = None,
    table_eps: float = 0.005,
    plane_threshold: float = 0.005,
    crop: tuple[tuple[float, float, float], tuple[float, float, float]] | None = (CROP_LOW, CROP_HIGH),
    cluster_radius: float = 0.01,
    min_cluster_size: int = 50,
) -> Segmentation:
    """Split a scene cloud into objects: crop, remove the table, cluster.

    Args:
        points: ``(N, 3)`` scene points in the workspace frame.
        rng: numpy Generator or int seed for the RANSAC plane fit; required
            unless ``table_height`` is given.
        table_height: known table z; points with ``z <= table_height + table_eps``
            are removed. None fits the table plane by RANSAC instead
            (real data, unknown or tilted table).
        plane_threshold: RANSAC inlier distance (m).
        crop: ``(low, high)`` box the objects must lie in (default: the
            protocol's cropping volume, which starts above the table); None
            skips cropping. The RANSAC route fits the table on the points in
            the box's xy range at any height, then crops.
        cluster_radius: Euclidean clustering link distance (m).
        min_cluster_size: clusters with fewer points are noise.

    Returns:
        :class:`Segmentation`.
    """
    p = as_points(points)
    plane = None
    if table_height is not None:
        if crop is not None:
            p, _ = crop_box(p, crop[0], crop[1])
        p, _ = remove_table(p, table_height, table_eps)
    else:
        if rng is None:
            raise TypeError(
                "segment_objects needs rng (numpy Generator or int seed) to fit the table plane; "
                "or pass table_height for a known table"
            )
        if crop is not None:
            # The cropping volume starts above the table: fit the plane on the xy crop
            # (any z) first, or RANSAC would find an object's top face instead.
            lo, hi = np.asarray(crop[0], float), np.asarray(crop[1], float)
            p, _ = crop_box(p, (lo[0], lo[1], -np.inf), (hi[0], hi[1], np.inf))
        if p.shape[0] < 3:
            raise ValueError(f"only {p.shape[0]} points left after cropping: cannot fit a table plane")
        p, plane = remove_plane(p, rng=rng, threshold=plane_threshold)
        if crop is not None:
            p, _ = crop_box(p, crop[0], crop[1])
    labels = euclidean_clusters(p, cluster_radius, min_size=min_cluster_size)
    n_obj = int(labels.max()) + 1 if labels.size else 0
    objects = [p[labels == i] for i in range(n_obj)]
    return Segmentation(objects=objects, points=p, labels=labels, plane=plane)
