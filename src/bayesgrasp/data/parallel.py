"""Run generation over many shards: resumable, locally in worker processes or on Ray.

Plan: scene seeds ``seed_offset .. seed_offset + n_scenes - 1`` are cut into
shards of ``shard_size`` consecutive seeds (the last may be shorter).  A
shard's content depends only on its seed range and the configuration
(:mod:`bayesgrasp.data.generation`), so the order shards finish in, the
worker that ran them and any interruption leave no trace in the data.

Crash safety: a shard is written by exactly one writer, to a temporary name,
then renamed (:func:`~bayesgrasp.data.storage.write_shard`); only the driver
writes the manifest, after each shard lands.  Killing the run at any moment
loses at most the shards in flight.  On resume a shard counts as done only
when the manifest lists it *and* it reads back with the recorded checksum;
anything else (missing, truncated, corrupt, or written but not yet listed) is
regenerated, which gives the same bytes as before.

Backends:

- ``"local"``: ``workers`` processes of a ``spawn`` pool (each builds its own
  PyBullet worlds; spawn never forks a process holding a PyBullet client);
  workers write their shards directly.  ``workers=1`` runs in this process.
- ``"ray"``: the same shard function as Ray tasks (``num_cpus=1``) on an
  existing cluster (``address``; None starts or joins a local instance).  Tasks
  return their arrays and the driver writes them, so workers need no shared
  file system.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bayesgrasp.data.generation import (
    ShardResult,
    generate_shard,
    positive_rate,
    reason_names,
    shard_name,
    write_generated_shard,
)
from bayesgrasp.data.storage import Manifest, ShardRecord

__all__ = ["BACKENDS", "GenerationSummary", "plan_shards", "run_generation", "dataset_config"]

BACKENDS = ("local", "ray")


def plan_shards(n_scenes: int, shard_size: int, seed_offset: int = 0) -> list[tuple[int, int]]:
    """Seed ranges ``(first, stop)`` of the shards covering ``n_scenes`` scenes."""
    for name, v, lo in (("n_scenes", n_scenes, 1), ("shard_size", shard_size, 1), ("seed_offset", seed_offset, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    stop = seed_offset + n_scenes
    return [(s, min(s + shard_size, stop)) for s in range(seed_offset, stop, shard_size)]


def dataset_config(cfg: Mapping[str, Any], grasps_per_scene: int, shard_size: int, seed_offset: int) -> dict[str, Any]:
    """What the manifest pins: everything that decides a shard's bytes (not the scene count,
    so a dataset can be grown by re-running with more scenes)."""
    return {"generation": dict(cfg), "grasps_per_scene": int(grasps_per_scene),
            "shard_size": int(shard_size), "seed_offset": int(seed_offset)}


@dataclass
class GenerationSummary:
    """The outcome of :func:`run_generation`.

    ``scenes``/``grasps``/``positives``/``reasons`` total the whole dataset
    folder; ``generated_*`` and ``timings`` only the shards made by this run.
    """

    folder: Path
    shards_total: int
    shards_generated: int
    shards_skipped: int
    scenes: int
    grasps: int
    positives: int
    reasons: dict[str, int]
    wall_s: float
    generated_scenes: int = 0
    generated_grasps: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    regenerated: list[str] = field(default_factory=list)

    @property
    def positive_rate(self) -> float:
        return positive_rate({"grasps": self.grasps, "positives": self.positives})

    @property
    def grasps_per_s(self) -> float:
        """Grasps labelled per wall-clock second by this run."""
        return self.generated_grasps / self.wall_s if self.wall_s > 0 else float("nan")


def _local_task(cfg: dict[str, Any], seeds: tuple[int, int], grasps_per_scene: int, folder: str) -> ShardResult:
    # Runs in a worker: generate, write (one writer per shard), return only the small parts.
    torch_threads()
    result = write_generated_shard(folder, generate_shard(cfg, seeds, grasps_per_scene))
    result.arrays = {}
    return result


def _ray_task(cfg: dict[str, Any], seeds: tuple[int, int], grasps_per_scene: int) -> ShardResult:
    torch_threads()
    return generate_shard(cfg, seeds, grasps_per_scene)


def torch_threads() -> None:
    """One intra-op thread per worker: workers are the parallelism."""
    import torch

    torch.set_num_threads(1)


def run_generation(
    cfg: Mapping[str, Any],
    out: str | Path,
    *,
    n_scenes: int,
    grasps_per_scene: int,
    workers: int = 1,
    seed_offset: int = 0,
    shard_size: int = 16,
    backend: str = "local",
    address: str | None = None,
    progress: Callable[[ShardResult], None] | None = None,
) -> GenerationSummary:
    """Generate (or resume) a dataset folder.

    Args:
        cfg: a configuration from :func:`~bayesgrasp.data.generation.load_config`.
        out: dataset folder (created; shards + manifest.json).
        n_scenes: scenes in the dataset.
        grasps_per_scene: grasps labelled per scene.
        workers: local worker processes (``backend="local"``).
        seed_offset: first scene seed.
        shard_size: scenes per shard.
        backend: ``"local"`` or ``"ray"``.
        address: Ray cluster address (``backend="ray"``); None = local Ray.
        progress: called with each finished :class:`ShardResult` (arrays dropped).

    Raises:
        ValueError: bad arguments, or ``out`` holds a dataset of another configuration.
    """
    t0 = time.perf_counter()
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if isinstance(grasps_per_scene, bool) or not isinstance(grasps_per_scene, int) or grasps_per_scene < 0:
        raise ValueError(f"grasps_per_scene must be an integer >= 0, got {grasps_per_scene!r}")
    plan = plan_shards(n_scenes, shard_size, seed_offset)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = dict(cfg)
    manifest = Manifest.load_or_create(folder, dataset_config(cfg, grasps_per_scene, shard_size, seed_offset))
    todo, regenerated = [], []
    for seeds in plan:
        name = shard_name(*seeds)
        if manifest.finished(folder, name, verify=True):
            continue
        if name in manifest.shards or (folder / name).exists():
            regenerated.append(name)  # listed-but-damaged, or landed after the last manifest save
            manifest.shards.pop(name, None)
        todo.append(seeds)
    timings: dict[str, float] = {}
    made = {"scenes": 0, "grasps": 0}

    def landed(result: ShardResult) -> None:
        manifest.add(ShardRecord(name=result.name, checksum=result.checksum, seeds=list(result.seeds),
                                 counts=dict(result.counts)))
        _update_summary(manifest)
        manifest.save(folder)
        for k, v in result.timings.items():
            timings[k] = timings.get(k, 0.0) + v
        made["scenes"] += result.counts["scenes"]
        made["grasps"] += result.counts["grasps"]
        if progress is not None:
            result.arrays = {}
            progress(result)

    manifest.save(folder)
    if todo:
        if backend == "ray":
            _run_ray(cfg, todo, grasps_per_scene, folder, address, landed)
        elif workers == 1:
            for seeds in todo:
                landed(write_generated_shard(folder, generate_shard(cfg, seeds, grasps_per_scene)))
        else:
            _run_local(cfg, todo, grasps_per_scene, folder, workers, landed)
    totals = manifest.totals()
    names = reason_names()
    return GenerationSummary(
        folder=folder, shards_total=len(plan), shards_generated=len(todo), shards_skipped=len(plan) - len(todo),
        scenes=totals.get("scenes", 0), grasps=totals.get("grasps", 0), positives=totals.get("positives", 0),
        reasons={r: totals.get(f"reason_{r}", 0) for r in names}, wall_s=time.perf_counter() - t0,
        generated_scenes=made["scenes"], generated_grasps=made["grasps"], timings=timings,
        regenerated=regenerated,
    )


def _update_summary(manifest: Manifest) -> None:
    totals = manifest.totals()
    manifest.summary = {
        "scenes": totals.get("scenes", 0), "grasps": totals.get("grasps", 0),
        "positives": totals.get("positives", 0),
        "positive_rate": positive_rate(totals) if totals.get("grasps") else None,
        "shards": len(manifest.shards),
        "seed_ranges": sorted(rec.seeds for rec in manifest.shards.values()),
    }


def _run_local(cfg: dict[str, Any], todo: list[tuple[int, int]], grasps_per_scene: int, folder: Path,
               workers: int, landed: Callable[[ShardResult], None]) -> None:
    ctx = multiprocessing.get_context("spawn")
    env_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the spawned workers
    try:
        with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
            futures = [pool.submit(_local_task, cfg, seeds, grasps_per_scene, str(folder)) for seeds in todo]
            for fut in cf.as_completed(futures):
                landed(fut.result())
    finally:
        if env_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env_threads


def _run_ray(cfg: dict[str, Any], todo: list[tuple[int, int]], grasps_per_scene: int, folder: Path,
             address: str | None, landed: Callable[[ShardResult], None]) -> None:
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the optional extra
        raise ValueError("backend 'ray' needs the optional extra: pip install 'bayesgrasp[ray]'") from err
    started = False
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=1)(_ray_task)
        pending = {task.remote(cfg, seeds, grasps_per_scene): seeds for seeds in todo}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                landed(write_generated_shard(folder, ray.get(ref)))
    finally:
        if started:
            ray.shutdown()
