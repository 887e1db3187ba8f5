"""Scene figures: depth / RGB images and a top-down workspace view with grasps drawn on them.

A grasp is a pose ``T_world_grasp`` (4x4) of the grasp frame: origin at the
palm centre between the fingers, +z the approach axis, +y the closing axis,
fingertips at ``z = +finger_depth`` (clutter protocol; Panda: opening 0.08 m,
finger depth 0.05 m). It is drawn as a parallel-jaw schematic - palm, two
fingers, and a line back along the approach - projected with the pinhole
camera ``K`` and ``T_world_camera`` (OpenCV: x right, y down, z forward;
``u = fx X / Z + cx``, pixel centres at integers) or orthographically onto
the workspace xy plane. Ranked grasps are coloured by score (the best is
drawn thickest and numbered); posterior samples are small markers at their
positions.

Figures are :class:`matplotlib.figure.Figure` objects built without pyplot;
functions return them and save to ``path`` when given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize, to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from bayesgrasp.perception.depth import check_intrinsics, check_transform, points_to_pixels
from bayesgrasp.viz.frames import (
    PANDA_FINGER_DEPTH,
    PANDA_MAX_OPENING,
    as_array,
    check_grasp_poses,
    gripper_segments,
    save_figure,
)

__all__ = [
    "project_points",
    "project_grasp_origins",
    "project_gripper_segments",
    "draw_grasps",
    "scene_figure",
    "workspace_figure",
]


def project_points(points_world: object, K: object, T_world_camera: object) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of world points.

    Args:
        points_world: ``(*, 3)`` points, metres.
        K: ``(3, 3)`` intrinsics.
        T_world_camera: ``(4, 4)`` OpenCV camera pose (camera -> world).

    Returns:
        ``uv`` ``(*, 2)`` (column u, row v; NaN behind the camera) and the
        camera-frame depth ``z`` ``(*,)``, float64.
    """
    p = as_array(points_world, "points_world", last_dim=3)
    uv, z = points_to_pixels(p, as_array(K, "K"), as_array(T_world_camera, "T_world_camera"))
    return np.asarray(uv, dtype=np.float64), np.asarray(z, dtype=np.float64)


def project_grasp_origins(
    T_world_grasp: object, K: object, T_world_camera: object
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(N, 2)`` and depths ``(N,)`` of the grasp-frame origins of ``(N, 4, 4)`` (or one ``(4, 4)``) poses."""
    T = check_grasp_poses(T_world_grasp)
    return project_points(T[:, :3, 3], K, T_world_camera)


def project_gripper_segments(
    T_world_grasp: object,
    K: object,
    T_world_camera: object,
    widths: object | None = None,
    *,
    max_opening: float = PANDA_MAX_OPENING,
    finger_depth: float = PANDA_FINGER_DEPTH,
) -> np.ndarray:
    """Image-plane segments ``(N, 4, 2, 2)`` of the gripper schematics (see :func:`~bayesgrasp.viz.frames.gripper_segments`).

    Segment order: palm, finger at -y, finger at +y, approach line; each as
    (start, end) pixels ``(u, v)``; NaN where an end lies behind the camera.
    """
    seg = gripper_segments(T_world_grasp, widths, max_opening=max_opening, finger_depth=finger_depth)
    uv, _ = project_points(seg, K, T_world_camera)
    return uv


def _check_scores(scores: object | None, n: int) -> np.ndarray | None:
    if scores is None:
        return None
    s = as_array(scores, "scores", ndim=1)
    if s.shape != (n,):
        raise ValueError(f"scores must have shape ({n},) (one per grasp), got {s.shape}")
    return s


def _score_norm(s: np.ndarray | None) -> Normalize:
    if s is None or (s.min() >= 0.0 and s.max() <= 1.0):
        return Normalize(0.0, 1.0)
    lo, hi = float(s.min()), float(s.max())
    return Normalize(lo, hi if hi > lo else lo + 1.0)


def draw_grasps(
    ax: Axes,
    segments_2d: np.ndarray,
    scores: np.ndarray | None = None,
    *,
    norm: Normalize | None = None,
    cmap: str = "plasma",
    color: str = "tab:red",
    linewidth: float = 1.5,
    label_top: int = 3,
) -> None:
    """Draw projected gripper schematics ``(N, 4, 2, 2)`` on ``ax``, best score on top.

    With scores the grasps are coloured by ``cmap`` under ``norm`` and drawn
    in increasing score order; the best is twice as thick and the
    ``label_top`` best are numbered at their palm centres. Fingertips get
    square markers so grasps seen along their approach axis stay visible.
    """
    seg = np.asarray(segments_2d, dtype=np.float64)
    if seg.ndim != 4 or seg.shape[1:] != (4, 2, 2):
        raise ValueError(f"segments_2d must have shape (N, 4, 2, 2), got {seg.shape}")
    n = seg.shape[0]
    if scores is None:
        order = np.arange(n)
        colors = np.tile(np.array(to_rgba(color)), (n, 1))
    else:
        order = np.argsort(scores, kind="stable")
        norm = norm or _score_norm(scores)
        colors = colormaps[cmap](norm(scores))
    best = order[-1] if n else None
    for i in order:
        lw = 2 * linewidth if (scores is not None and i == best) else linewidth
        ax.add_collection(LineCollection(seg[i], colors=[colors[i]], linewidths=lw, zorder=3))
        tips = seg[i, 1:3, 1]  # finger segments end at the fingertips
        ax.plot(tips[:, 0], tips[:, 1], "s", ms=2.5 + lw, color=colors[i], mec="k", mew=0.4, zorder=4)
    if scores is not None:
        for rank, i in enumerate(order[::-1][:label_top]):
            c = seg[i, 0].mean(axis=0)
            if np.isfinite(c).all():
                ax.annotate(f"#{rank + 1}", c, xytext=(4, -4), textcoords="offset points",
                            fontsize=7, color="k", zorder=5,
                            bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.7))


def _sample_positions(samples: object | None) -> np.ndarray | None:
    if samples is None:
        return None
    a = as_array(samples, "sample_positions")
    if a.ndim == 3 and a.shape[1:] == (4, 4):
        return check_grasp_poses(a, "sample_positions")[:, :3, 3]
    if a.ndim == 2 and a.shape[1] >= 3:
        return a[:, :3]  # (M, 3) positions, or (M, 7) / (M, 5) posterior samples: x first
    raise ValueError(f"sample_positions must have shape (M, 3), (M, D >= 3) or (M, 4, 4), got {a.shape}")


def _check_image(depth: object | None, rgb: object | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    d = None
    if depth is not None:
        if hasattr(depth, "detach"):
            depth = depth.detach().cpu().numpy()
        d = np.asarray(depth, dtype=np.float64)
        if d.ndim != 2:
            raise ValueError(f"depth must have shape (H, W), got {d.shape}")
        if np.isinf(d).any() or (d < 0).any():
            raise ValueError("depth must be >= 0 metres (0 or NaN = missing), without inf")
        d = np.where(np.isnan(d) | (d == 0), np.nan, d)
    c = None
    if rgb is not None:
        if hasattr(rgb, "detach"):
            rgb = rgb.detach().cpu().numpy()
        c = np.asarray(rgb)
        if c.ndim != 3 or c.shape[2] not in (3, 4):
            raise ValueError(f"rgb must have shape (H, W, 3) or (H, W, 4), got {c.shape}")
        if c.dtype == np.uint8:
            c = c[..., :3]
        else:
            c = c[..., :3].astype(np.float64)
            if not np.isfinite(c).all() or c.min() < 0 or c.max() > 1:
                raise ValueError("rgb as floats must lie in [0, 1] (or pass uint8 in [0, 255])")
    if d is not None and c is not None and d.shape != c.shape[:2]:
        raise ValueError(f"depth {d.shape} and rgb {c.shape[:2]} must have the same size")
    if d is None and c is None:
        raise ValueError("pass depth, rgb or both")
    return d, c


def scene_figure(
    depth: object | None = None,
    rgb: object | None = None,
    *,
    K: object,
    T_world_camera: object,
    grasps: object | None = None,
    scores: object | None = None,
    widths: object | None = None,
    sample_positions: object | None = None,
    max_opening: float = PANDA_MAX_OPENING,
    finger_depth: float = PANDA_FINGER_DEPTH,
    cmap: str = "plasma",
    title: str | None = None,
    path: str | Path | None = None,
) -> Figure:
    """Depth and/or RGB image with grasps and posterior samples drawn on it.

    Args:
        depth: ``(H, W)`` metres, 0 or NaN where missing (drawn grey), or None.
        rgb: ``(H, W, 3|4)`` uint8 or floats in [0, 1], or None.
        K: ``(3, 3)`` intrinsics of the camera that took the images.
        T_world_camera: ``(4, 4)`` its OpenCV pose (camera -> world).
        grasps: ``(N, 4, 4)`` (or one ``(4, 4)``) ``T_world_grasp`` poses.
        scores: ``(N,)`` scores (a colour bar is drawn; [0, 1] kept as is).
        widths: opening per grasp, metres, scalar or ``(N,)``; default open.
        sample_positions: ``(M, 3)`` positions (or ``(M, D >= 3)`` samples
            with x first, or ``(M, 4, 4)`` poses) drawn as markers.
        max_opening, finger_depth: gripper geometry, metres.
        cmap: colour map of the scores.
        title: figure title or None.
        path: also save there.

    Returns:
        The figure; one image axes per given image (depth first), then colour bars.

    Raises:
        ValueError: bad shapes or values, naming the argument.
    """
    d, c = _check_image(depth, rgb)
    Kt = check_intrinsics(as_array(K, "K"))
    if Kt.dim() != 2:
        raise ValueError(f"K must have shape (3, 3), got {tuple(Kt.shape)}")
    check_transform(as_array(T_world_camera, "T_world_camera"))
    seg = s = None
    if grasps is not None:
        seg = project_gripper_segments(grasps, K, T_world_camera, widths,
                                       max_opening=max_opening, finger_depth=finger_depth)
        s = _check_scores(scores, seg.shape[0])
    elif scores is not None or widths is not None:
        raise ValueError("scores and widths need grasps")
    pos = _sample_positions(sample_positions)
    uv_s = None if pos is None else project_points(pos, K, T_world_camera)[0]
    images = [(name, im) for name, im in (("depth", d), ("rgb", c)) if im is not None]
    h, w = images[0][1].shape[:2]
    fig = Figure(figsize=(5.2 * len(images) + 0.8, 4.6 * h / w + 0.8), layout="constrained")
    axes = fig.subplots(1, len(images), squeeze=False)[0]
    norm = _score_norm(s)
    for ax, (name, im) in zip(axes, images):
        if name == "depth":
            cm = colormaps["viridis"].with_extremes(bad="0.8")
            shown = ax.imshow(np.ma.masked_invalid(im), cmap=cm, interpolation="nearest")
            fig.colorbar(shown, ax=ax, shrink=0.8, label="depth [m] (grey: missing)")
            ax.set_title("depth", fontsize=10)
        else:
            ax.imshow(im, interpolation="nearest")
            ax.set_title("RGB", fontsize=10)
        if uv_s is not None:
            ax.plot(uv_s[:, 0], uv_s[:, 1], ".", ms=2.5, color="cyan", alpha=0.6, zorder=2,
                    label="posterior samples")
            ax.legend(loc="lower right", fontsize=7, markerscale=3)
        if seg is not None:
            draw_grasps(ax, seg, s, norm=norm, cmap=cmap)
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")
    if s is not None:
        fig.colorbar(ScalarMappable(norm=norm, cmap=colormaps[cmap]), ax=axes[-1], shrink=0.8,
                     label="grasp score")
    if title:
        fig.suptitle(title)
    save_figure(fig, path)
    return fig


def workspace_figure(
    points: object | None = None,
    *,
    grasps: object | None = None,
    scores: object | None = None,
    widths: object | None = None,
    sample_positions: object | None = None,
    workspace_size: float = 0.3,
    max_opening: float = PANDA_MAX_OPENING,
    finger_depth: float = PANDA_FINGER_DEPTH,
    cmap: str = "plasma",
    max_points: int = 20000,
    title: str | None = "Workspace (top-down)",
    path: str | Path | None = None,
) -> Figure:
    """Top-down (world xy) view of a point cloud with grasps and samples.

    The workspace is the cube ``[0, workspace_size]^3`` with its origin at a
    bottom corner (drawn as a square). Points are coloured by height z;
    grasps are their schematics projected orthographically onto xy (a
    top-down grasp shows as a bar between two fingertip squares along its
    closing axis).

    Args:
        points: ``(N, 3)`` world points or None.
        grasps, scores, widths, sample_positions, max_opening, finger_depth,
            cmap: as in :func:`scene_figure`.
        workspace_size: side of the workspace cube, metres.
        max_points: at most this many points are drawn (even stride, no RNG).
        title: axes title or None.
        path: also save there.

    Returns:
        The figure; ``fig.axes[0]`` is the xy view.
    """
    if not (np.isfinite(workspace_size) and workspace_size > 0):
        raise ValueError(f"workspace_size must be finite and > 0, got {workspace_size!r}")
    p = None if points is None else as_array(points, "points", last_dim=3, ndim=2)
    fig = Figure(figsize=(6.2, 5.2), layout="constrained")
    ax = fig.add_subplot()
    m = 0.1 * workspace_size
    ax.add_patch(Rectangle((0, 0), workspace_size, workspace_size, fill=False, ec="k", lw=1.0,
                           ls="--", label=f"workspace {workspace_size:g} m"))
    if p is not None:
        keep = np.unique(np.linspace(0, len(p) - 1, min(len(p), max_points)).astype(int))
        pk = p[keep][np.argsort(p[keep, 2])]  # higher points drawn on top, as seen from above
        sc = ax.scatter(pk[:, 0], pk[:, 1], c=pk[:, 2], s=3, cmap="viridis", edgecolors="none",
                        rasterized=True, zorder=1)
        fig.colorbar(sc, ax=ax, shrink=0.8, label="height z [m]")
    pos = _sample_positions(sample_positions)
    if pos is not None:
        ax.plot(pos[:, 0], pos[:, 1], ".", ms=2.5, color="cyan", mec="none", alpha=0.7, zorder=2,
                label="posterior samples")
    if grasps is not None:
        seg = gripper_segments(grasps, widths, max_opening=max_opening, finger_depth=finger_depth)
        s = _check_scores(scores, seg.shape[0])
        norm = _score_norm(s)
        draw_grasps(ax, seg[..., :2], s, norm=norm, cmap=cmap)
        if s is not None:
            fig.colorbar(ScalarMappable(norm=norm, cmap=colormaps[cmap]), ax=ax, shrink=0.8, label="grasp score")
    elif scores is not None or widths is not None:
        raise ValueError("scores and widths need grasps")
    ax.set_xlim(-m, workspace_size + m)
    ax.set_ylim(-m, workspace_size + m)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=7, markerscale=3)
    if title:
        ax.set_title(title)
    save_figure(fig, path)
    return fig
