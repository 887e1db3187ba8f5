"""Training data of the Ch. 8 study: prior grasps lift-tested on one-object scenes, in shards.

Scene ``i`` of the training set has seed ``cfg.seed * 10**7 + i``; its grasps are
h ~ p(h | box) (the scene's own prior: x uniform in the TSDF's object box, q the
20-mode orientation prior) drawn from the generator ``derive_seed(scene_seed, 4)``
and lift-tested with the fast lift test.  A shard holds scenes ``[first, stop)``,
is a pure function of ``(cfg, first, stop)``, is written atomically
(``shard_<first>_<stop>.npz``) and is kept by a resumed run when it loads and
holds what its name says.

Shard arrays (S scenes, G grasps): ``scene_seed (S,) int64``, ``object_name (S,) str``,
``grid (S, 40, 40, 40) float16`` (the TSDF's ``vgn_grid``), ``pose (S, 4) float32`` (x, y, z,
yaw from the TSDF), ``box_low / box_high (S, 3) float32`` (the prior's box), ``true_low /
true_high (S, 3) float32`` (the object's true AABB), ``skipped (k,) int64`` (seeds whose scene
placed or showed nothing); per grasp ``grasp_scene (G,) int64`` (row in the shard),
``grasp_seed (G,) int64``, ``grasp_index (G,) int64``, ``h (G, 7) float32`` (grasp centre,
quat_xyzw), ``label (G,) bool``, ``reason (G,) str``; ``cost_s (2,)``: CPU and wall seconds.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bayesgrasp.data.generation import derive_seed
from bayesgrasp.experiments.ch8.config import Ch8Config
from bayesgrasp.experiments.ch8.scene import lift_grasp, open_scene
from bayesgrasp.planning.scene6 import scene_prior
from bayesgrasp.experiments import shards as _shards
from bayesgrasp.experiments.shards import shard_path

__all__ = ["TRAIN_OFFSET", "EVAL_OFFSETS", "scene_seed", "generate_shard", "shard_ranges", "generate_data",
           "load_data", "data_cost", "shard_path", "RESOLUTION"]

#: Scene-seed offsets: training scenes, then the evaluation sets (disjoint seeds).
TRAIN_OFFSET = 0
EVAL_OFFSETS = {"seen": 1_000_000, "unseen": 2_000_000}
#: The TSDF's voxels per side.
RESOLUTION = 40
_STREAM_GRASPS = 4
_KEYS = ("scene_seed", "object_name", "grid", "pose", "box_low", "box_high", "true_low", "true_high", "skipped",
         "grasp_scene", "grasp_seed", "grasp_index", "h", "label", "reason", "cost_s")


def scene_seed(cfg: Ch8Config, offset: int, i: int) -> int:
    """Seed of scene ``i`` of the set starting at ``offset``."""
    return int(cfg.seed) * 10**7 + int(offset) + int(i)


def shard_ranges(cfg: Ch8Config) -> list[tuple[int, int]]:
    """The shards' scene ranges ``[(first, stop), ...]`` covering ``cfg.train_scenes``."""
    return _shards.shard_ranges(cfg.train_scenes, cfg.shard_scenes)


def generate_shard(cfg: Ch8Config, first: int, stop: int,
                   progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Generate training scenes ``[first, stop)`` (see the module docstring for the arrays)."""
    import torch

    from bayesgrasp.planning.observation import EmptyObservationError
    from bayesgrasp.sim import get_object_set
    from bayesgrasp.sim.scenes import EmptySceneError

    if not 0 <= first < stop:
        raise ValueError(f"need 0 <= first < stop, got {first}, {stop}")
    objects = get_object_set(cfg.objects_seen)
    cols: dict[str, list] = {k: [] for k in _KEYS}
    r = RESOLUTION
    for i in range(first, stop):
        seed = scene_seed(cfg, TRAIN_OFFSET, i)
        try:
            with open_scene(seed, objects, cfg.n_views, cfg.camera_scale) as scene:
                gseed = derive_seed(seed, _STREAM_GRASPS)
                prior = scene_prior(scene.box_low, scene.box_high, cfg.kappa)
                hands = prior.sample((cfg.grasps_per_scene,), generator=torch.Generator().manual_seed(gseed)).numpy()
                row = len(cols["scene_seed"])
                cols["scene_seed"].append(seed)
                cols["object_name"].append(scene.object_name)
                cols["grid"].append(scene.x[:-4].numpy().reshape(r, r, r).astype(np.float16))
                cols["pose"].append(scene.x[-4:].numpy())
                cols["box_low"].append(scene.box_low)
                cols["box_high"].append(scene.box_high)
                cols["true_low"].append(scene.true_low)
                cols["true_high"].append(scene.true_high)
                for j, h in enumerate(hands):
                    label, reason = lift_grasp(scene, h, fast=True)
                    cols["grasp_scene"].append(row)
                    cols["grasp_seed"].append(gseed)
                    cols["grasp_index"].append(j)
                    cols["h"].append(h)
                    cols["label"].append(label)
                    cols["reason"].append(reason)
        except (EmptySceneError, EmptyObservationError):
            cols["skipped"].append(seed)
        if progress is not None:
            progress(1)
    f32 = {k: np.asarray(cols[k], np.float32).reshape(-1, 3) for k in ("box_low", "box_high", "true_low", "true_high")}
    return {
        "scene_seed": np.asarray(cols["scene_seed"], np.int64),
        "object_name": np.asarray(cols["object_name"], dtype=str),
        "grid": np.asarray(cols["grid"], np.float16).reshape(-1, r, r, r),
        "pose": np.asarray(cols["pose"], np.float32).reshape(-1, 4),
        **f32,
        "skipped": np.asarray(cols["skipped"], np.int64),
        "grasp_scene": np.asarray(cols["grasp_scene"], np.int64),
        "grasp_seed": np.asarray(cols["grasp_seed"], np.int64),
        "grasp_index": np.asarray(cols["grasp_index"], np.int64),
        "h": np.asarray(cols["h"], np.float32).reshape(-1, 7),
        "label": np.asarray(cols["label"], bool),
        "reason": np.asarray(cols["reason"], dtype=str),
    }


def _read_shard(path: Path, cfg: Ch8Config, first: int, stop: int) -> dict[str, np.ndarray] | None:
    """The shard's arrays, or None when it is missing, unreadable or not the scenes its name says."""
    expected = {scene_seed(cfg, TRAIN_OFFSET, i) for i in range(first, stop)}
    return _shards.read_shard(path, _KEYS, expected, cfg.grasps_per_scene)


def generate_data(cfg: Ch8Config, folder: str | os.PathLike[str],
                  progress: Callable[[int], None] | None = None) -> int:
    """Write every missing or invalid shard of the training set into ``folder``; returns how many were made."""
    return _shards.generate_shards(shard_ranges(cfg), folder, lambda p, a, b: _read_shard(p, cfg, a, b),
                                   lambda a, b: generate_shard(cfg, a, b, progress), progress)


def data_cost(cfg: Ch8Config, folder: str | os.PathLike[str]) -> dict[str, float]:
    """CPU and wall seconds the shards of ``folder`` took to generate (summed), and their count."""
    return _shards.shards_cost(shard_ranges(cfg), folder, lambda p, a, b: _read_shard(p, cfg, a, b))


def load_data(cfg: Ch8Config, folder: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All shards of ``folder`` concatenated (``grasp_scene`` re-indexed to the global scene row).

    Raises:
        FileNotFoundError: a shard is missing or invalid (run :func:`generate_data`).
        ValueError: no scene at all.
    """
    return _shards.load_shards(shard_ranges(cfg), folder, lambda p, a, b: _read_shard(p, cfg, a, b))
