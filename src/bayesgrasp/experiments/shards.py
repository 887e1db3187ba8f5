"""Resumable sharded training sets of the single-object studies (Ch. 7, Ch. 8).

A study's training set is ``train_scenes`` scenes cut into shards of ``shard_scenes``; a
shard ``shard_<first>_<stop>.npz`` holds scenes ``[first, stop)``, is a pure function of the
study's config and its range, is written atomically and is kept by a resumed run when it
loads and holds the scenes its name says. Every shard carries ``scene_seed`` and ``skipped``
(the seeds of its scenes, placed or not), ``grasp_scene`` (each grasp's row in the shard), ``h``
(one row per grasp) and ``cost_s`` (CPU and wall seconds); the rest is the study's.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["shard_path", "shard_ranges", "write_npz", "read_shard", "generate_shards", "shards_cost", "load_shards"]

Ranges = Sequence[tuple[int, int]]
#: ``(path, first, stop) -> arrays or None``: a study's shard reader.
Reader = Callable[[Path, int, int], "dict[str, np.ndarray] | None"]


def shard_path(folder: Path, first: int, stop: int) -> Path:
    return Path(folder) / f"shard_{first:06d}_{stop:06d}.npz"


def shard_ranges(n_scenes: int, shard_scenes: int) -> list[tuple[int, int]]:
    """``[(first, stop), ...]`` covering ``n_scenes`` in shards of ``shard_scenes``."""
    return [(a, min(a + shard_scenes, n_scenes)) for a in range(0, n_scenes, shard_scenes)]


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` atomically (a temporary file in the same folder, fsync, rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_shard(path: Path, keys: Iterable[str], expected_seeds: set[int],
               grasps_per_scene: int) -> dict[str, np.ndarray] | None:
    """The shard's ``keys``, or None when it is missing, unreadable, or not the scenes (and grasps) it should hold."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in keys}
    except (OSError, ValueError, KeyError):
        return None
    seeds = set(arrays["scene_seed"].tolist()) | set(arrays["skipped"].tolist())
    if seeds != expected_seeds or len(arrays["h"]) != len(arrays["scene_seed"]) * grasps_per_scene:
        return None
    return arrays


def generate_shards(ranges: Ranges, folder: str | os.PathLike[str], read: Reader,
                    generate: Callable[[int, int], dict[str, np.ndarray]],
                    progress: Callable[[int], None] | None = None) -> int:
    """Write every missing or invalid shard (``generate(first, stop)``, timed into ``cost_s``); returns how many."""
    folder = Path(folder)
    made = 0
    for first, stop in ranges:
        path = shard_path(folder, first, stop)
        if read(path, first, stop) is not None:
            if progress is not None:
                progress(stop - first)
            continue
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        arrays = generate(first, stop)
        arrays["cost_s"] = np.asarray([time.process_time() - t_cpu, time.perf_counter() - t_wall])
        write_npz(path, arrays)
        made += 1
    return made


def shards_cost(ranges: Ranges, folder: str | os.PathLike[str], read: Reader) -> dict[str, float]:
    """CPU and wall seconds the valid shards of ``folder`` took to generate (summed), and their count."""
    cpu = wall = 0.0
    n = 0
    for first, stop in ranges:
        arrays = read(shard_path(Path(folder), first, stop), first, stop)
        if arrays is not None:
            cpu, wall, n = cpu + float(arrays["cost_s"][0]), wall + float(arrays["cost_s"][1]), n + 1
    return {"cpu_s": round(cpu, 1), "wall_s": round(wall, 1), "shards": n}


def load_shards(ranges: Ranges, folder: str | os.PathLike[str], read: Reader) -> dict[str, np.ndarray]:
    """All shards concatenated (``grasp_scene`` re-indexed to the global scene row, ``cost_s`` dropped).

    Raises:
        FileNotFoundError: a shard is missing or invalid (generate the data first).
        ValueError: no scene at all.
    """
    parts = []
    for first, stop in ranges:
        path = shard_path(Path(folder), first, stop)
        arrays = read(path, first, stop)
        if arrays is None:
            raise FileNotFoundError(f"shard {path} is missing or invalid: generate the data first")
        parts.append(arrays)
    out: dict[str, list] = {}
    offset = 0
    for p in parts:
        p = dict(p)
        p.pop("cost_s")
        p["grasp_scene"] = p["grasp_scene"] + offset
        offset += len(p["scene_seed"])
        for k, v in p.items():
            out.setdefault(k, []).append(v)
    merged = {k: np.concatenate(v) for k, v in out.items()}
    if len(merged["scene_seed"]) == 0:
        raise ValueError("the training set holds no scene (every scene placed or showed nothing)")
    return merged
