"""Pinhole cameras, view sets and rendering of a :class:`~bayesgrasp.sim.world.World`.

Conventions: OpenCV camera frame (x right, y down, z forward); extrinsics are
``T_world_camera`` (4, 4), mapping camera-frame points to the world; pixel
``(u, v)`` = (column, row) with integer coordinates at pixel centres, so a
camera-frame point ``p`` lands at ``K @ p / p_z``.  Depth is z-depth in metres
(float32), linearised from the z-buffer as
``d = far * near / (far - (far - near) * z)``; pixels that see nothing (or lie
beyond ``far``) hold 0, as real sensors report no return.

Rendering uses the renderer the world loaded (``World(renderer="auto")``
loads the EGL plugin when it can, before any body, else TinyRenderer);
:attr:`Frame.renderer` says which one drew the frame.

Presets (documented choices):

- :func:`CameraIntrinsics.benchmark` - the clutter benchmark's camera: 640x480,
  fx = fy = 540, principal point (320, 240), near 0.1 m, far 2.0 m.
- :func:`CameraIntrinsics.kinect` - Kinect v1 depth-like: 640x480,
  fx = fy = 525, principal point (319.5, 239.5) (the commonly used nominal
  calibration), near 0.1 m, far 4.0 m.  Its 0.5-4 m working range belongs to
  the noise model (:func:`bayesgrasp.sim.noise.kinect`), not to the clipping.
- :func:`CameraIntrinsics.realsense_d435` - RealSense D435 depth aligned to its
  colour stream at 848x480: fx = fy = 615 (about 69 x 43 deg field of view),
  principal point (424, 240), near 0.1 m, far 4.0 m.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet

from bayesgrasp.geometry.transforms import check_transform, look_at
from bayesgrasp.rng import NumpySeedLike, numpy_rng
from bayesgrasp.sim.world import World

#: Point the benchmark's views look at: workspace centre on the floor plane z = 0.
BENCHMARK_TARGET = (0.15, 0.15, 0.0)
#: Point GIGA's single side view looks at.
SIDE_VIEW_TARGET = (0.15, 0.15, 0.10)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics: image size (pixels), focal lengths and principal point
    (pixels), and the near / far clipping distances (metres)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        for name in ("fx", "fy", "near", "far"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.far <= self.near:
            raise ValueError(f"far ({self.far}) must exceed near ({self.near})")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(height, width)``."""
        return (int(self.height), int(self.width))

    def scaled(self, factor: float) -> CameraIntrinsics:
        """The same camera at ``factor`` times the resolution (e.g. 0.5: 320x240)."""
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"factor must be finite and > 0, got {factor!r}")
        w, h = round(self.width * factor), round(self.height * factor)
        # Pixel centres sit at integers: (c + 0.5) scales, c does not.
        return CameraIntrinsics(
            w, h, self.fx * factor, self.fy * factor,
            (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5, self.near, self.far,
        )

    def projection_matrix(self, pixel_offset: tuple[float, float] = (0.5, 0.5)) -> np.ndarray:
        """OpenGL projection (4, 4) for this camera (GL eye frame: y up, -z forward).

        Built from K directly (off-centre principal points allowed) without a
        y flip, so triangle winding, hence back-face culling, is unchanged.
        ``pixel_offset`` is added to (cx, cy): OpenGL samples pixel centres at
        +0.5 where OpenCV puts them at integers (the default, exact for EGL);
        TinyRenderer samples elsewhere, see :func:`render`.
        """
        w, h, n, f = float(self.width), float(self.height), self.near, self.far
        cx, cy = self.cx + pixel_offset[0], self.cy + pixel_offset[1]
        return np.array(
            [
                [2 * self.fx / w, 0.0, 1.0 - 2 * cx / w, 0.0],
                [0.0, 2 * self.fy / h, 2 * cy / h - 1.0, 0.0],
                [0.0, 0.0, -(f + n) / (f - n), -2 * f * n / (f - n)],
                [0.0, 0.0, -1.0, 0.0],
            ]
        )

    @classmethod
    def benchmark(cls) -> CameraIntrinsics:
        """The clutter benchmark's camera (640x480, f 540, near 0.1, far 2.0)."""
        return cls(640, 480, 540.0, 540.0, 320.0, 240.0, 0.1, 2.0)

    @classmethod
    def kinect(cls) -> CameraIntrinsics:
        """Kinect v1 depth-like camera (640x480, f 525)."""
        return cls(640, 480, 525.0, 525.0, 319.5, 239.5, 0.1, 4.0)

    @classmethod
    def realsense_d435(cls) -> CameraIntrinsics:
        """RealSense D435-like camera, depth aligned to colour (848x480, f 615)."""
        return cls(848, 480, 615.0, 615.0, 424.0, 240.0, 0.1, 4.0)


@dataclass
class Frame:
    """One rendered view.

    Attributes:
        depth: (H, W) float32 z-depth, metres; 0 where nothing is seen.
        rgb: (H, W, 3) uint8.
        segmentation: (H, W) int32 PyBullet body ids; -1 where nothing is seen.
        intrinsics: the camera.
        T_world_camera: (4, 4) float64 OpenCV extrinsics.
        renderer: ``"egl"``, ``"tiny"`` or ``"gui"``.
    """

    depth: np.ndarray
    rgb: np.ndarray
    segmentation: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray
    renderer: str


def view_matrix(T_world_camera: np.ndarray) -> np.ndarray:
    """OpenGL view matrix (4, 4): world -> GL eye frame for OpenCV extrinsics."""
    T = check_transform(T_world_camera, "T_world_camera")
    T_camera_world = np.linalg.inv(T)
    # OpenCV (y down, z forward) -> OpenGL (y up, z backward).
    return np.diag([1.0, -1.0, -1.0, 1.0]) @ T_camera_world


def spherical_view(
    target: Sequence[float], radius: float, polar: float, azimuth: float
) -> np.ndarray:
    """``T_world_camera`` on a sphere around ``target`` (polar from +z, azimuth from +x), aimed at it."""
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be finite and > 0, got {radius!r}")
    t = np.asarray(target, dtype=np.float64)
    eye = t + radius * np.array(
        [math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth), math.cos(polar)]
    )
    return look_at(eye, t)


def benchmark_views() -> list[np.ndarray]:
    """The benchmark's 6 views: radius 0.6 m, polar 30 deg, azimuth 2 pi k / 6, at (0.15, 0.15, 0)."""
    return [spherical_view(BENCHMARK_TARGET, 0.6, math.radians(30.0), 2 * math.pi * k / 6) for k in range(6)]


def side_view() -> np.ndarray:
    """GIGA's single side view: at (0.15, 0.15, 0.10), radius 0.6, polar 60 deg, azimuth -pi/2."""
    return spherical_view(SIDE_VIEW_TARGET, 0.6, math.radians(60.0), -math.pi / 2)


def random_views(
    rng: NumpySeedLike,
    n: int,
    *,
    target: Sequence[float] = BENCHMARK_TARGET,
    radius: tuple[float, float] = (0.48, 0.72),
    polar: tuple[float, float] = (0.0, math.pi / 4),
) -> list[np.ndarray]:
    """``n`` independent views: radius and polar uniform in their ranges, azimuth U[0, 2 pi)."""
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    g = numpy_rng(rng)
    out = []
    for _ in range(int(n)):
        r, th, ph = g.uniform(*radius), g.uniform(*polar), g.uniform(0.0, 2 * math.pi)
        out.append(spherical_view(target, float(r), float(th), float(ph)))
    return out


def random_view_trajectory(
    rng: NumpySeedLike,
    n: int,
    *,
    target: Sequence[float] = BENCHMARK_TARGET,
    radius: tuple[float, float] = (0.48, 0.72),
    polar: tuple[float, float] = (0.0, math.pi / 4),
    arc: float = math.pi / 2,
) -> list[np.ndarray]:
    """``n`` views along an arc of ``arc`` rad in azimuth at one random radius and polar
    angle, from a random start azimuth (a camera sweeping past the scene)."""
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    g = numpy_rng(rng)
    r, th, ph0 = g.uniform(*radius), g.uniform(*polar), g.uniform(0.0, 2 * math.pi)
    steps = np.linspace(0.0, arc, int(n)) if n > 1 else np.zeros(1)
    return [spherical_view(target, float(r), float(th), float(ph0 + s)) for s in steps]


def linearize_depth(zbuffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Z-buffer values in [0, 1] -> z-depth in metres (float32); at the far plane
    (nothing seen) -> 0."""
    z = np.asarray(zbuffer, dtype=np.float64)
    depth = far * near / (far - (far - near) * z)
    # TinyRenderer leaves empty pixels a hair short of z = 1 (far - 2e-6 m).
    depth[(z >= 1.0) | (depth >= far * (1.0 - 1e-5))] = 0.0
    return depth.astype(np.float32)


def render(world: World, intrinsics: CameraIntrinsics, T_world_camera: np.ndarray) -> Frame:
    """Render depth, RGB and segmentation of ``world`` from ``T_world_camera`` (OpenCV)."""
    if not isinstance(world, World):
        raise TypeError(f"world must be a World, got {type(world).__name__}")
    if not isinstance(intrinsics, CameraIntrinsics):
        raise TypeError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
    T = check_transform(T_world_camera, "T_world_camera")
    view = view_matrix(T)
    hardware = world.renderer in ("egl", "gui")
    # Measured against ray-plane intersections: TinyRenderer's pixel (u, v)
    # samples the OpenGL ray of (u - 0.5, v + 0.5); this offset cancels that,
    # so both renderers agree with K to well under a pixel.
    proj = intrinsics.projection_matrix((0.5, 0.5) if hardware else (0.0, 1.0))
    renderer = pybullet.ER_BULLET_HARDWARE_OPENGL if hardware else pybullet.ER_TINY_RENDERER
    _, _, rgba, zbuf, seg = pybullet.getCameraImage(
        intrinsics.width,
        intrinsics.height,
        viewMatrix=view.T.reshape(-1).tolist(),  # PyBullet wants column-major
        projectionMatrix=proj.T.reshape(-1).tolist(),
        renderer=renderer,
        shadow=0,
        physicsClientId=world.client,
    )
    h, w = intrinsics.shape
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(h, w)
    seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
    depth = linearize_depth(zbuf, intrinsics.near, intrinsics.far)
    seg = np.where(depth == 0.0, -1, seg).astype(np.int32)
    return Frame(depth, np.ascontiguousarray(rgba[..., :3]), seg, intrinsics, T.copy(), world.renderer)
