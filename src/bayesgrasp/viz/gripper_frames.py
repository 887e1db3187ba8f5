"""Pictures of each gripper with its grasp frame (x red, y green, z blue).

The hand is rendered by PyBullet's TinyRenderer at a known grasp pose; the
grasp-frame axes, the fingertip plane and the closing box are projected with
the same camera matrices and drawn over the image with matplotlib, so the
picture shows exactly the frames the code uses.

Run ``python -m bayesgrasp.viz.gripper_frames docs/img`` to (re)write
``docs/img/gripper_panda.png`` and ``docs/img/gripper_three_finger.png``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pybullet

from bayesgrasp.geometry.transforms import translation
from bayesgrasp.sim.gripper import Gripper, GripperSpec, PandaHand, ThreeFingerHand
from bayesgrasp.sim.world import World


def _look(eye: np.ndarray, target: np.ndarray, width: int, height: int, fov: float = 35.0):
    view = pybullet.computeViewMatrix(eye.tolist(), target.tolist(), [0.0, 0.0, 1.0])
    proj = pybullet.computeProjectionMatrixFOV(fov, width / height, 0.01, 5.0)
    # PyBullet returns column-major 4x4 matrices as flat tuples.
    M = np.asarray(proj).reshape(4, 4).T @ np.asarray(view).reshape(4, 4).T
    return view, proj, M


def _project(M: np.ndarray, pts: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (N, 2) of world points ``pts`` (N, 3)."""
    h = np.c_[pts, np.ones(len(pts))] @ M.T
    ndc = h[:, :3] / h[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]


def render_frames(
    spec: GripperSpec, grasp_type: str | None = None, *, width: int = 480, height: int = 400,
    azimuth: float = 35.0, elevation: float = 25.0, distance: float = 0.36,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Render the open hand with its grasp frame at the identity (approach +z up).

    Returns:
        rgb (H, W, 3) uint8 and a dict of pixel coordinates: ``"origin"``
        (2,), ``"x"``, ``"y"``, ``"z"`` (2,) axis tips (5 cm), ``"tips"``
        (4, 2) corners of the fingertip plane, ``"box"`` (8, 2) corners of
        the closing box.
    """
    gt = spec.check_grasp_type(grasp_type)
    with World() as world:
        # The table would hide the hand from below: move it far away.
        world.set_table_pose((0.0, 0.0, -10.0), 0.0)
        hand = Gripper(world, spec)
        T = translation((0.0, 0.0, 1.0))
        hand.reset(T, gt)
        target = T[:3, 3] + np.array([0.0, 0.0, 0.5 * spec.finger_depth])
        az, el = math.radians(azimuth), math.radians(elevation)
        # The up vector is world z: keep the eye off the vertical.
        el = min(el, math.radians(89.0))
        eye = target + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        view, proj, M = _look(eye, target, width, height)
        img = pybullet.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER,
                                      lightDirection=[1.0, 1.0, 2.0], shadow=0, physicsClientId=world.client)
        rgb = np.asarray(img[2], dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
    o = T[:3, 3]
    L = 0.05
    axes = np.array([o, o + (L, 0, 0), o + (0, L, 0), o + (0, 0, L)])
    px = _project(M, axes, width, height)
    half = 0.5 * spec.max_opening
    d = spec.finger_depth
    tips = o + np.array([(-0.03, -half, d), (0.03, -half, d), (0.03, half, d), (-0.03, half, d)])
    box = spec.closing_boxes[gt]
    c, h = np.asarray(box.center), np.asarray(box.half_extents)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h + c + o
    return rgb, {
        "origin": px[0], "x": px[1], "y": px[2], "z": px[3],
        "tips": _project(M, tips, width, height), "box": _project(M, corners, width, height),
    }


def draw(spec: GripperSpec, path: str | Path,
         views: tuple[tuple[str | None, float, float], ...] | None = None) -> Path:
    """Write a PNG of ``spec`` with its grasp frame: one panel per ``(grasp_type, azimuth, elevation)``.

    By default: an oblique view and a view along -x for a one-type gripper;
    an oblique and a top view of every grasp type otherwise.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if views is None:
        if len(spec.grasp_types) == 1:
            views = ((None, 35.0, 25.0), (None, 0.0, 0.0))
        else:
            views = tuple((gt, 35.0, 25.0) for gt in spec.grasp_types) + tuple(
                (gt, 0.0, 89.0) for gt in spec.grasp_types)
    cols = 2 if len(spec.grasp_types) == 1 else len(spec.grasp_types)
    rows = math.ceil(len(views) / cols)
    fig, axs = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.8 * rows + 0.4), squeeze=False)
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    for ax, (gt, az, el) in zip(axs.flat, views):
        rgb, px = render_frames(spec, gt, azimuth=az, elevation=el)
        ax.imshow(rgb)
        for a, b in edges:
            ax.plot(*px["box"][[a, b]].T, color="0.35", lw=0.8, ls=":")
        ax.fill(*px["tips"].T, color="orange", alpha=0.25, lw=0)
        for name, color in (("x", "red"), ("y", "green"), ("z", "blue")):
            ax.annotate("", xy=px[name], xytext=px["origin"],
                        arrowprops=dict(arrowstyle="-|>", color=color, lw=2.2))
            ax.text(*px[name], f" {name}", color=color, fontsize=12, fontweight="bold")
        ax.plot(*px["origin"], "ko", ms=4)
        label = spec.name if gt is None else f"{spec.name}: {gt}"
        ax.set_title(f"{label} (azimuth {az:.0f}, elevation {el:.0f} deg)", fontsize=10)
        ax.set_axis_off()
    for ax in list(axs.flat)[len(views):]:
        ax.set_axis_off()
    fig.text(0.5, 0.01, "grasp frame (black dot = origin): x red, y green = closing axis, z blue = approach\n"
             "orange: fingertip plane z = finger depth; dotted: closing box (early-exit test)",
             ha="center", fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Render the grippers' frame pictures.")
    ap.add_argument("outdir", nargs="?", default="docs/img")
    args = ap.parse_args(argv)
    out = Path(args.outdir)
    draw(PandaHand(), out / "gripper_panda.png")
    draw(ThreeFingerHand(), out / "gripper_three_finger.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
