"""Labelled depth images of simulated clutter, the U-Net segmenter's training and evaluation data.

:func:`render_segmentation_data` renders packed / pile scenes with the simulator from random
views, optionally corrupts them with the ``dex`` or ``kinect`` noise models, and labels each
pixel from the renderer's body-id mask (object bodies -> 1, table / nothing -> 0);
:class:`SegmentationData` holds the images and caches them as ``.npz``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bayesgrasp.perception.unet_segmenter import _check_int
from bayesgrasp.rng import numpy_rng

__all__ = ["NOISE_MODELS", "SegmentationData", "render_segmentation_data"]

#: Noise models a rendered view may get.
NOISE_MODELS = ("none", "dex", "kinect")


@dataclass(frozen=True)
class SegmentationData:
    """Rendered training / evaluation images.

    Attributes:
        depth: ``(N, H, W)`` float32 metres, NaN = missing (after noise).
        mask: ``(N, H, W)`` bool, True where an object body is seen and the
            (noisy) depth is valid.
        scene_seed: ``(N,)`` int64 seed of the scene each image came from.
        noise: ``(N,)`` str noise model of each image (``none``/``dex``/``kinect``).
        K: ``(3, 3)`` float64 intrinsics (shared).
        T_world_camera: ``(N, 4, 4)`` float64 extrinsics.
    """

    depth: np.ndarray
    mask: np.ndarray
    scene_seed: np.ndarray
    noise: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` cache (compressed)."""
        np.savez_compressed(path, depth=self.depth, mask=self.mask, scene_seed=self.scene_seed,
                            noise=self.noise.astype("U8"), K=self.K, T_world_camera=self.T_world_camera)

    @classmethod
    def load(cls, path: str | Path) -> SegmentationData:
        """Read a cache written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            return cls(z["depth"], z["mask"], z["scene_seed"], z["noise"], z["K"], z["T_world_camera"])

    @classmethod
    def concatenate(cls, parts: Sequence[SegmentationData]) -> SegmentationData:
        """Stack several data sets rendered with the same intrinsics."""
        if not parts:
            raise ValueError("parts must not be empty")
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("depth", "mask", "scene_seed", "noise")), parts[0].K,
                   np.concatenate([p.T_world_camera for p in parts]))


def _scene_seed(seed: int, index: int) -> int:
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0]
    return int(state)


def render_segmentation_data(
    n_scenes: int,
    seed: int,
    *,
    views_per_scene: int = 4,
    kinds: Sequence[str] = ("packed", "pile"),
    object_set: str = "random_urdfs_train",
    noise: Sequence[str] = NOISE_MODELS,
    scale: float = 0.25,
    polar: tuple[float, float] = (0.0, math.pi / 3),
    renderer: str = "tiny",
    progress: Callable[[int, int], None] | None = None,
) -> SegmentationData:
    """Render labelled depth images of simulated clutter.

    Scene ``i`` is ``generate_scene(kinds[i % len(kinds)], s_i, ...)`` with
    ``s_i`` derived from ``(seed, i)``; it is seen from ``views_per_scene``
    random views (radius 0.48-0.72 m, polar angle in ``polar``) with the
    benchmark camera at ``scale`` (0.25: 160 x 120); each view gets a noise
    model cycling through ``noise``, with noise seeded from ``s_i``.

    Args:
        n_scenes: number of scenes (>= 1).
        seed: int seed; same arguments give the same images.
        progress: optional ``progress(done, total)`` per scene.

    Returns:
        :class:`SegmentationData` with ``n_scenes * views_per_scene`` images.
    """
    from bayesgrasp.sim import World, generate_scene, get_object_set, render
    from bayesgrasp.sim import noise as noise_models
    from bayesgrasp.sim.camera import CameraIntrinsics, random_views

    n_scenes = _check_int(n_scenes, "n_scenes", 1)
    views_per_scene = _check_int(views_per_scene, "views_per_scene", 1)
    seed = _check_int(seed, "seed", 0)
    for k in noise:
        if k not in NOISE_MODELS:
            raise ValueError(f"noise entries must be in {NOISE_MODELS}, got {k!r}")
    if not noise or not kinds:
        raise ValueError("noise and kinds must not be empty")
    objects = get_object_set(object_set)
    K = CameraIntrinsics.benchmark().scaled(scale)
    depths, masks, seeds, noises, Ts = [], [], [], [], []
    for i in range(n_scenes):
        s = _scene_seed(seed, i)
        rng = numpy_rng(s)
        with World(renderer=renderer) as world:
            generate_scene(kinds[i % len(kinds)], s, objects, world=world)
            bodies = world.bodies
            for j, T in enumerate(random_views(rng, views_per_scene, polar=polar)):
                frame = render(world, K, T)
                kind = noise[(i * views_per_scene + j) % len(noise)]
                d = frame.depth
                if kind == "dex":
                    d = noise_models.dex(d, rng)
                elif kind == "kinect":
                    d = noise_models.kinect(d, rng, fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy)
                d = np.where(np.isfinite(d) & (d > 0), d, np.nan).astype(np.float32)
                depths.append(d)
                masks.append(np.isin(frame.segmentation, bodies) & np.isfinite(d))
                seeds.append(s)
                noises.append(kind)
                Ts.append(np.asarray(T, dtype=np.float64))
        if progress is not None:
            progress(i + 1, n_scenes)
    return SegmentationData(np.stack(depths), np.stack(masks), np.asarray(seeds, dtype=np.int64),
                            np.asarray(noises, dtype="U8"), K.K, np.stack(Ts))
