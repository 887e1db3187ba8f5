"""Pictures of each arm with its frames, beside the workspace; and frames of an arm executing a motion.

:func:`draw` renders an arm (PyBullet's TinyRenderer) at home and at a top-down grasp in the
middle of the workspace (solved by IK), and draws with the same camera matrices: the world
(workspace) frame at its corner, the 0.3 m workspace cube, the base frame, every joint frame
(z = the joint axis), the flange frame and the mounted hand's grasp (TCP) frame; x red, y
green, z blue.

Run ``python -m bayesgrasp.viz.arm_frames docs/img`` to (re)write ``docs/img/arm_panda.png``
and ``docs/img/arm_ur5.png``.

:class:`FrameRecorder` renders a world every ``every`` simulation steps from a fixed camera
(small RGB frames for an animated GIF, :func:`save_gif`).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pybullet
import torch

from bayesgrasp.geometry.kinematics import solve_ik
from bayesgrasp.sim.arm import Arm, ArmSpec, PandaArm, UR5Arm
from bayesgrasp.sim.gripper import PandaHand, pose_to_matrix
from bayesgrasp.sim.world import WORKSPACE_SIZE, World

__all__ = ["FrameRecorder", "draw", "render_arm", "save_gif"]


def _camera(eye: np.ndarray, target: np.ndarray, width: int, height: int, fov: float = 40.0):
    view = pybullet.computeViewMatrix(eye.tolist(), target.tolist(), [0.0, 0.0, 1.0])
    proj = pybullet.computeProjectionMatrixFOV(fov, width / height, 0.02, 6.0)
    M = np.asarray(proj).reshape(4, 4).T @ np.asarray(view).reshape(4, 4).T
    return view, proj, M


def _project(M: np.ndarray, pts: np.ndarray, width: int, height: int) -> np.ndarray:
    h = np.c_[pts, np.ones(len(pts))] @ M.T
    ndc = h[:, :3] / h[:, 3:4]
    return np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]


def _snapshot(world: World, view, proj, width: int, height: int) -> np.ndarray:
    img = pybullet.getCameraImage(width, height, view, proj, renderer=pybullet.ER_TINY_RENDERER,
                                  lightDirection=[1.0, -1.0, 2.0], shadow=0, physicsClientId=world.client)
    return np.asarray(img[2], dtype=np.uint8).reshape(height, width, 4)[:, :, :3]


def _eye(target: np.ndarray, azimuth: float, elevation: float, distance: float) -> np.ndarray:
    az, el = math.radians(azimuth), math.radians(min(elevation, 89.0))
    return target + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def render_arm(
    spec: ArmSpec, q: np.ndarray | None = None, *, width: int = 420, height: int = 380,
    azimuth: float = -60.0, elevation: float = 22.0, distance: float = 1.75,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Render ``spec`` (Panda hand mounted) at ``q`` (n,) (None: home) with its frames.

    Returns:
        rgb (H, W, 3) uint8 and a dict name -> (4, 4) frame in the world for ``"world"``,
        ``"base"``, ``"joint 1"``..``"joint n"``, ``"flange"``, ``"tcp"``, plus ``"_M"`` (4, 4),
        the camera's world -> clip matrix.
    """
    with World() as world:
        arm = Arm(world, spec, PandaHand())
        if q is not None:
            arm.set_joints(np.asarray(q, dtype=np.float64))
        target = np.array([0.0, 0.15, 0.36])
        view, proj, M = _camera(_eye(target, azimuth, elevation, distance), target, width, height)
        rgb = _snapshot(world, view, proj, width, height)
        frames = {"world": np.eye(4), "base": spec.T_world_base.copy()}
        for k, j in enumerate(arm.joints):
            st = pybullet.getLinkState(arm.body, j, computeForwardKinematics=True, physicsClientId=world.client)
            frames[f"joint {k + 1}"] = pose_to_matrix(st[4], st[5])
        frames["flange"] = arm.flange_pose()
        frames["tcp"] = arm.tcp_pose()
    frames["_M"] = M
    return rgb, frames


def _grasp_configuration(spec: ArmSpec) -> np.ndarray:
    """IK for a top-down grasp at the workspace's centre, 5 cm above the table."""
    chain = spec.tcp_chain(PandaHand())
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (0.15, 0.15, 0.10)
    Tb = torch.tensor(np.linalg.inv(spec.T_world_base) @ T)
    res = solve_ik(chain, Tb, generator=0, q_init=torch.tensor(spec.home))
    if not bool(res.success[0]):
        raise RuntimeError(f"{spec.name}: no IK solution for the picture's grasp")
    return res.q[0].numpy()


def draw(spec: ArmSpec, path: str | Path) -> Path:
    """Write a PNG of ``spec`` at home and at a grasp in the workspace, with its frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(9.0, 4.4))
    for ax, (title, q) in zip(axs, (("home", None), ("top-down grasp at (0.15, 0.15, 0.10)", _grasp_configuration(spec)))):
        rgb, frames = render_arm(spec, q)
        H, W = rgb.shape[:2]
        M = frames.pop("_M")
        ax.imshow(rgb)
        s = WORKSPACE_SIZE
        cube = np.array([[x, y, z] for x in (0, s) for y in (0, s) for z in (0, s)])
        px = _project(M, cube, W, H)
        for a in range(8):
            for b in range(a + 1, 8):
                if bin(a ^ b).count("1") == 1:
                    ax.plot(*px[[a, b]].T, color="0.3", lw=0.7, ls=":")
        for name, T in frames.items():
            L = 0.10 if not name.startswith("joint") else 0.06
            pts = _project(M, np.array([T[:3, 3], *(T[:3, 3] + L * T[:3, i] for i in range(3))]), W, H)
            for i, color in enumerate(("red", "green", "blue")):
                ax.annotate("", xy=pts[i + 1], xytext=pts[0], arrowprops=dict(arrowstyle="-", color=color, lw=1.6))
            ax.plot(*pts[0], "ko", ms=2.5)
            if not name.startswith("joint") or q is None:
                label = name.replace("joint ", "") if name.startswith("joint") else name
                ax.text(*(pts[0] + (4, -4)), label, fontsize=7 if name.startswith("joint") else 8)
        ax.set_title(f"{spec.name}: {title}", fontsize=9)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_axis_off()
    fig.text(0.5, 0.01, "x red, y green, z blue (joint frames: z = joint axis); dotted: the 0.3 m workspace; "
             "world = workspace frame at its corner", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


class FrameRecorder:
    """Renders ``world`` every ``every`` calls (pass :meth:`__call__` as a step hook).

    Args:
        world: the world to film.
        width, height: frame size in pixels.
        every: render one frame per this many calls (simulation steps).
        azimuth, elevation, distance: camera around the point (0.1, 0.15, 0.16), degrees / metres.
    """

    def __init__(self, world: World, *, width: int = 320, height: int = 240, every: int = 12,
                 azimuth: float = -50.0, elevation: float = 35.0, distance: float = 0.9) -> None:
        if int(every) != every or every < 1:
            raise ValueError(f"every must be an int >= 1, got {every!r}")
        self.world, self.width, self.height, self.every = world, int(width), int(height), int(every)
        target = np.array([0.1, 0.15, 0.16])
        self.view, self.proj, _ = _camera(_eye(target, azimuth, elevation, distance), target, self.width, self.height)
        self.frames: list[np.ndarray] = []
        self._calls = 0

    def snapshot(self) -> None:
        """Render one frame now."""
        self.frames.append(_snapshot(self.world, self.view, self.proj, self.width, self.height))

    def __call__(self) -> None:
        if self._calls % self.every == 0:
            self.snapshot()
        self._calls += 1


def save_gif(frames: list[np.ndarray], path: str | Path, *, fps: float = 20.0) -> Path:
    """Write RGB ``frames`` (each (H, W, 3) uint8) as an animated GIF at ``fps`` frames per second (Pillow)."""
    from PIL import Image

    if not frames:
        raise ValueError("frames is empty: nothing to write")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be finite and > 0, got {fps!r}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    imgs = [Image.fromarray(np.asarray(f, dtype=np.uint8)).convert("P", palette=Image.Palette.ADAPTIVE, colors=128)
            for f in frames]
    imgs[0].save(out, save_all=True, append_images=imgs[1:], duration=int(round(1000 / fps)), loop=0,
                 optimize=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Render the arms' frame pictures.")
    ap.add_argument("outdir", nargs="?", default="docs/img")
    args = ap.parse_args(argv)
    out = Path(args.outdir)
    draw(PandaArm(), out / "arm_panda.png")
    draw(UR5Arm(), out / "arm_ur5.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
