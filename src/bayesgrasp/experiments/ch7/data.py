"""Training data of the Ch. 7 study: prior grasps lift-tested on single-object scenes, in shards.

Scene ``i`` of the training set has seed ``cfg.seed * 10**7 + i``; its grasps are
h ~ p(h) drawn from the generator ``derive_seed(scene_seed, 4)``.  A shard holds
scenes ``[first, stop)`` and is a pure function of ``(cfg, first, stop)``; it is
written atomically (``shard_<first>_<stop>.npz``) and a resumed run keeps every
shard that loads and holds what its name says.

Shard arrays (S scenes, G grasps): ``scene_seed (S,) int64``, ``object_name (S,) str``,
``depth (S, H, W) float32`` (metres, 0 = missing), ``state (S, 17) float32``,
``skipped (k,) int64`` (seeds whose scene placed nothing); per grasp
``grasp_scene (G,) int64`` (row in the shard), ``grasp_seed (G,) int64`` (the
generator seed its scene's grasps came from), ``grasp_index (G,) int64``,
``h (G, 8) float32`` (x, quat_xyzw, grasp-type index), ``label (G,) bool``,
``reason (G,) str``; ``cost_s (2,)``: the CPU and wall seconds the shard took.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bayesgrasp.data.generation import derive_seed
from bayesgrasp.experiments.ch7.config import Ch7Config
from bayesgrasp.experiments.ch7.prior import pose_prior, sample_hands
from bayesgrasp.experiments.ch7.scene import open_scene, lift_hand
from bayesgrasp.experiments import shards as _shards
from bayesgrasp.experiments.shards import shard_path

__all__ = ["TRAIN_OFFSET", "EVAL_OFFSETS", "scene_seed", "generate_shard", "shard_ranges", "generate_data",
           "load_data", "data_cost", "shard_path"]

#: Scene-seed offsets: training scenes, then the evaluation sets (disjoint seeds).
TRAIN_OFFSET = 0
EVAL_OFFSETS = {"seen": 1_000_000, "unseen": 2_000_000}
_STREAM_GRASPS = 4
_KEYS = ("scene_seed", "object_name", "depth", "state", "skipped", "grasp_scene", "grasp_seed", "grasp_index",
         "h", "label", "reason", "cost_s")


def scene_seed(cfg: Ch7Config, offset: int, i: int) -> int:
    """Seed of scene ``i`` of the set starting at ``offset``."""
    return int(cfg.seed) * 10**7 + int(offset) + int(i)


def shard_ranges(cfg: Ch7Config) -> list[tuple[int, int]]:
    """The shards' scene ranges ``[(first, stop), ...]`` covering ``cfg.train_scenes``."""
    return _shards.shard_ranges(cfg.train_scenes, cfg.shard_scenes)


def generate_shard(cfg: Ch7Config, first: int, stop: int,
                   progress: Callable[[int], None] | None = None) -> dict[str, np.ndarray]:
    """Generate training scenes ``[first, stop)`` (see the module docstring for the arrays)."""
    from bayesgrasp.sim import get_object_set
    from bayesgrasp.sim.scenes import EmptySceneError

    if not 0 <= first < stop:
        raise ValueError(f"need 0 <= first < stop, got {first}, {stop}")
    objects = get_object_set(cfg.objects_seen)
    prior = pose_prior(cfg.box_low, cfg.box_high, cfg.kappa)
    cols: dict[str, list] = {k: [] for k in _KEYS}
    for i in range(first, stop):
        seed = scene_seed(cfg, TRAIN_OFFSET, i)
        try:
            with open_scene(seed, objects, cfg.camera_scale) as scene:
                gseed = derive_seed(seed, _STREAM_GRASPS)
                hands = sample_hands(prior, cfg.grasps_per_scene, gseed).numpy()
                row = len(cols["scene_seed"])
                cols["scene_seed"].append(seed)
                cols["object_name"].append(scene.object_name)
                cols["depth"].append(scene.depth)
                cols["state"].append(scene.state)
                for j, h in enumerate(hands):
                    label, reason = lift_hand(scene, h)
                    cols["grasp_scene"].append(row)
                    cols["grasp_seed"].append(gseed)
                    cols["grasp_index"].append(j)
                    cols["h"].append(h)
                    cols["label"].append(label)
                    cols["reason"].append(reason)
        except EmptySceneError:
            cols["skipped"].append(seed)
        if progress is not None:
            progress(1)
    h, w = (round(480 * cfg.camera_scale), round(640 * cfg.camera_scale))
    return {
        "scene_seed": np.asarray(cols["scene_seed"], np.int64),
        "object_name": np.asarray(cols["object_name"], dtype=str),
        "depth": np.asarray(cols["depth"], np.float32).reshape(-1, h, w),
        "state": np.asarray(cols["state"], np.float32).reshape(-1, 17),
        "skipped": np.asarray(cols["skipped"], np.int64),
        "grasp_scene": np.asarray(cols["grasp_scene"], np.int64),
        "grasp_seed": np.asarray(cols["grasp_seed"], np.int64),
        "grasp_index": np.asarray(cols["grasp_index"], np.int64),
        "h": np.asarray(cols["h"], np.float32).reshape(-1, 8),
        "label": np.asarray(cols["label"], bool),
        "reason": np.asarray(cols["reason"], dtype=str),
    }


def _read_shard(path: Path, cfg: Ch7Config, first: int, stop: int) -> dict[str, np.ndarray] | None:
    """The shard's arrays, or None when it is missing, unreadable or not the scenes its name says."""
    expected = {scene_seed(cfg, TRAIN_OFFSET, i) for i in range(first, stop)}
    return _shards.read_shard(path, _KEYS, expected, cfg.grasps_per_scene)


def generate_data(cfg: Ch7Config, folder: str | os.PathLike[str],
                  progress: Callable[[int], None] | None = None) -> int:
    """Write every missing or invalid shard of the training set into ``folder``.

    Returns:
        The number of shards generated now (0 when all were kept).
    """
    return _shards.generate_shards(shard_ranges(cfg), folder, lambda p, a, b: _read_shard(p, cfg, a, b),
                                   lambda a, b: generate_shard(cfg, a, b, progress), progress)


def data_cost(cfg: Ch7Config, folder: str | os.PathLike[str]) -> dict[str, float]:
    """CPU and wall seconds the shards of ``folder`` took to generate (summed), and their counts."""
    return _shards.shards_cost(shard_ranges(cfg), folder, lambda p, a, b: _read_shard(p, cfg, a, b))


def load_data(cfg: Ch7Config, folder: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All shards of ``folder`` concatenated (``grasp_scene`` re-indexed to the global scene row).

    Raises:
        FileNotFoundError: a shard is missing or invalid (run :func:`generate_data`).
    """
    return _shards.load_shards(shard_ranges(cfg), folder, lambda p, a, b: _read_shard(p, cfg, a, b))
