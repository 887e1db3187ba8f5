"""How well a segmenter finds the objects: mask IoU, against the geometric baseline.

:func:`plane_cluster_mask` is the baseline (RANSAC table plane + Euclidean clusters);
:func:`evaluate_segmenters` scores a :class:`~bayesgrasp.perception.unet_segmenter.UNetSegmenter`
and the baseline on :class:`~bayesgrasp.perception.segmenter_data.SegmentationData`.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from bayesgrasp.perception.depth import depth_to_point_map, validate_depth
from bayesgrasp.perception.segmentation import segment_objects
from bayesgrasp.rng import NumpySeedLike, numpy_rng

if TYPE_CHECKING:  # annotations only
    from bayesgrasp.perception.segmenter_data import SegmentationData
    from bayesgrasp.perception.unet_segmenter import UNetSegmenter

__all__ = ["evaluate_segmenters", "mask_iou", "plane_cluster_mask"]


def mask_iou(pred: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor) -> float:
    """Intersection over union of two bool masks of equal shape (1.0 when both are empty)."""
    p = np.asarray(pred.cpu() if isinstance(pred, torch.Tensor) else pred).astype(bool)
    t = np.asarray(target.cpu() if isinstance(target, torch.Tensor) else target).astype(bool)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} must have the same shape")
    union = int((p | t).sum())
    return 1.0 if union == 0 else float((p & t).sum()) / union


def plane_cluster_mask(
    depth: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    *,
    rng: NumpySeedLike,
    **segment_kwargs: Any,
) -> np.ndarray:
    """Pixel mask of the geometric (RANSAC table plane + Euclidean clusters) segmenter.

    The baseline the U-Net is compared with: back-projects ``depth`` ``(H, W)``
    with ``K`` ``(3, 3)`` and ``T_world_camera`` ``(4, 4)``, runs
    :func:`bayesgrasp.perception.segmentation.segment_objects` (``rng`` for
    RANSAC, other keywords forwarded) and marks the pixels whose points landed
    in an object cluster.  Returns ``(H, W)`` bool.
    """
    d = validate_depth(np.asarray(depth), units="m")
    pmap = depth_to_point_map(d, K, T_world_camera)
    flat = pmap.reshape(-1, 3)
    valid = np.isfinite(flat).all(axis=1)
    mask = np.zeros(flat.shape[0], dtype=bool)
    seg = segment_objects(flat[valid], rng=rng, **segment_kwargs)
    if seg.objects:
        kept = np.concatenate(seg.objects)
        # Object points are copies of point-map rows: match them back exactly.
        dist, _ = cKDTree(kept).query(flat[valid], k=1)
        mask[np.flatnonzero(valid)] = dist < 1e-7
    return mask.reshape(d.shape)


def evaluate_segmenters(
    model: UNetSegmenter,
    data: SegmentationData,
    *,
    plane_rng: NumpySeedLike | None = 0,
) -> dict[str, Any]:
    """Object-mask IoU of the U-Net (and, unless ``plane_rng`` is None, of
    :func:`plane_cluster_mask`) on every image of ``data``.

    An image on which the baseline cannot fit a table plane counts as "no
    object found" for it; images without any valid depth pixel are skipped.

    Returns ``{"skipped": int, "unet_iou": (N',), "plane_iou": (N',) | None, "unet_s_per_image",
    "plane_s_per_image"}`` with per-image IoUs as numpy arrays and mean wall
    times per image (s).
    """
    unet, plane = [], []
    t_unet = t_plane = 0.0
    g = None if plane_rng is None else numpy_rng(plane_rng)
    skipped = 0
    for i in range(len(data)):
        if not np.isfinite(data.depth[i]).any():
            # validate_depth refuses an image with no depth at all (Kinect noise
            # can drop every pixel of a close view): nothing to segment.
            skipped += 1
            continue
        t = time.perf_counter()
        pred = model.segment(data.depth[i])
        t_unet += time.perf_counter() - t
        unet.append(mask_iou(pred, data.mask[i]))
        if g is not None:
            t = time.perf_counter()
            try:
                base = plane_cluster_mask(data.depth[i], data.K, data.T_world_camera[i], rng=g)
            except ValueError:
                # Too few points in the workspace crop to fit a table (e.g. Kinect
                # noise dropped them): the baseline finds no object.
                base = np.zeros(data.mask[i].shape, dtype=bool)
            t_plane += time.perf_counter() - t
            plane.append(mask_iou(base, data.mask[i]))
    n = max(len(data) - skipped, 1)
    return {
        "skipped": skipped,
        "unet_iou": np.asarray(unet),
        "plane_iou": np.asarray(plane) if g is not None else None,
        "unet_s_per_image": t_unet / n,
        "plane_s_per_image": t_plane / n if g is not None else None,
    }
