"""Run generation over many shards: resumable, locally in worker processes or on Ray.

Plan: scene seeds ``seed_offset .. seed_offset + n_scenes - 1`` are cut into
shards of ``shard_size`` consecutive seeds (the last may be shorter).  A
shard's content depends only on its seed range and the configuration
(:mod:`bayesgrasp.data.generation`), so the order shards finish in, the
worker that ran them and any interruption leave no trace in the data.

Growing: the scene count is not part of the pinned configuration, so a folder
is grown by re-running with more scenes.  Only the seeds no listed shard covers
are generated, in new shards cut on the grid ``seed_offset + k * shard_size``
(:func:`plan_missing`); a short last shard is kept, never regenerated into a
longer one, so no seed is ever held twice.  A grown folder reads back
(:class:`~bayesgrasp.data.dataset.GraspDataset`) scene for scene as one made
at full size in one run.  Shrinking (fewer scenes than the folder holds) is
refused with a ``ValueError``: nothing is deleted.

One run per folder: the run holds the folder's lock
(:class:`~bayesgrasp.data.lock.FolderLock`) from before it reads the manifest
until it returns; a second run into the same folder is refused
(:class:`~bayesgrasp.data.lock.FolderLockedError`, naming the holder's PID),
a lock left by a dead process on this host is taken over.  Under the lock,
debris of interrupted runs is cleared first: ``*.tmp`` files and unlisted
shard files that overlap the dataset's seeds.

Crash safety: a shard is written by exactly one writer, to a temporary name
of its own (``<shard>.<pid>.<random>.tmp``), then renamed (:func:`~bayesgrasp.data.storage.write_shard`); only the driver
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
  return their arrays and the driver (the lock holder) writes them, so workers
  need no shared file system.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bayesgrasp.data.generation import (
    ShardResult,
    check_proposal,
    generate_shard,
    positive_rate,
    reason_names,
    shard_name,
    write_generated_shard,
)
from bayesgrasp.data.lock import LOCK_FILENAME, FolderLock, lock_summary, pid_alive
from bayesgrasp.data.proposals import Proposal, build_proposal
from bayesgrasp.data.storage import Manifest, ShardRecord

__all__ = ["BACKENDS", "GenerationSummary", "plan_missing", "plan_shards", "run_generation", "dataset_config"]

BACKENDS = ("local", "ray")


def plan_shards(n_scenes: int, shard_size: int, seed_offset: int = 0) -> list[tuple[int, int]]:
    """Seed ranges ``(first, stop)`` of the shards covering ``n_scenes`` scenes."""
    for name, v, lo in (("n_scenes", n_scenes, 1), ("shard_size", shard_size, 1), ("seed_offset", seed_offset, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    stop = seed_offset + n_scenes
    return [(s, min(s + shard_size, stop)) for s in range(seed_offset, stop, shard_size)]


def plan_missing(n_scenes: int, shard_size: int, seed_offset: int = 0,
                 covered: Iterable[tuple[int, int]] = ()) -> list[tuple[int, int]]:
    """Seed ranges ``(first, stop)`` of new shards for the seeds of ``seed_offset .. seed_offset +
    n_scenes - 1`` that no range in ``covered`` holds.

    Each gap is cut at the shard grid ``seed_offset + k * shard_size``, so with
    nothing covered this is :func:`plan_shards`, and growing a folder whose last
    shard is short (e.g. ``(0, 4)`` with ``shard_size=16``) adds ``(4, 16), (16, 32), ...``.
    """
    plan_shards(n_scenes, shard_size, seed_offset)  # validates the arguments
    stop = seed_offset + n_scenes
    out: list[tuple[int, int]] = []

    def fill(a: int, b: int) -> None:
        while a < b:
            grid = seed_offset + ((a - seed_offset) // shard_size + 1) * shard_size
            out.append((a, min(grid, b)))
            a = out[-1][1]

    cur = seed_offset
    for first, last in sorted((int(a), int(b)) for a, b in covered):
        if cur >= stop:
            break
        if first > cur:
            fill(cur, min(first, stop))
        cur = max(cur, last)
    fill(cur, stop)
    return out


def dataset_config(cfg: Mapping[str, Any], grasps_per_scene: int, shard_size: int, seed_offset: int) -> dict[str, Any]:
    """What the manifest pins: everything that decides a shard's bytes (not the scene count,
    so a dataset can be grown by re-running with more scenes)."""
    return {"generation": dict(cfg), "grasps_per_scene": int(grasps_per_scene),
            "shard_size": int(shard_size), "seed_offset": int(seed_offset)}


@dataclass
class GenerationSummary:
    """The outcome of :func:`run_generation`.

    ``scenes``/``grasps``/``positives``/``reasons`` total the whole dataset
    folder and ``shards_total`` counts its shards; ``generated_*`` and
    ``timings`` only the shards made by this run.  ``regenerated`` names shards
    made again after damage, ``removed`` unlisted shard files (debris of an
    interrupted run) deleted because they overlapped the dataset's seeds, and
    ``stale_lock`` the dead run whose lock this run took over (None if none).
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
    removed: list[str] = field(default_factory=list)
    stale_lock: dict[str, Any] | None = None

    @property
    def positive_rate(self) -> float:
        return positive_rate({"grasps": self.grasps, "positives": self.positives})

    @property
    def grasps_per_s(self) -> float:
        """Grasps labelled per wall-clock second by this run."""
        return self.generated_grasps / self.wall_s if self.wall_s > 0 else float("nan")


def _local_task(cfg: dict[str, Any], seeds: tuple[int, int], grasps_per_scene: int, folder: str,
                proposal: Proposal) -> ShardResult:
    # Runs in a worker: generate, write (one writer per shard), return only the small parts.
    torch_threads()
    result = write_generated_shard(folder, generate_shard(cfg, seeds, grasps_per_scene, proposal))
    result.arrays = {}
    return result


def _ray_task(cfg: dict[str, Any], seeds: tuple[int, int], grasps_per_scene: int, proposal: Proposal) -> ShardResult:
    torch_threads()
    return generate_shard(cfg, seeds, grasps_per_scene, proposal)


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
    proposal: Proposal | None = None,
) -> GenerationSummary:
    """Generate, resume or grow a dataset folder (holding its lock while it runs).

    Args:
        cfg: a configuration from :func:`~bayesgrasp.data.generation.load_config`.
        out: dataset folder (created; shards + manifest.json).
        n_scenes: scenes in the dataset (seeds ``seed_offset .. seed_offset + n_scenes - 1``);
            more than the folder holds grows it, fewer is refused.
        grasps_per_scene: grasps labelled per scene.
        workers: local worker processes (``backend="local"``).
        seed_offset: first scene seed.
        shard_size: scenes per shard.
        backend: ``"local"`` or ``"ray"``.
        address: Ray cluster address (``backend="ray"``); None = local Ray.
        progress: called with each finished :class:`ShardResult` (arrays dropped).
        proposal: the :class:`~bayesgrasp.data.proposals.Proposal` ``cfg["proposal"]``
            describes (the manifest records the spec), built by the caller: needed when the
            spec holds types above the data layer (``bayesgrasp.planning.proposals.build_proposal``
            builds any spec); None builds it from the spec here.  It is sent to every worker
            (pickled: proposals load their networks there, on first use).

    Raises:
        ValueError: bad arguments; ``out`` holds a dataset of another configuration, more
            scenes than ``n_scenes`` (shrinking), or two shards covering one seed.
        FolderLockedError: another live run holds ``out``
            (:class:`~bayesgrasp.data.lock.FolderLockedError`).
    """
    t0 = time.perf_counter()
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if isinstance(grasps_per_scene, bool) or not isinstance(grasps_per_scene, int) or grasps_per_scene < 0:
        raise ValueError(f"grasps_per_scene must be an integer >= 0, got {grasps_per_scene!r}")
    plan_shards(n_scenes, shard_size, seed_offset)  # validates the arguments
    prop = check_proposal(cfg, build_proposal(cfg["proposal"]) if proposal is None else proposal)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = dict(cfg)
    with FolderLock(folder) as lock:
        return _run_locked(cfg, folder, lock, t0, n_scenes=n_scenes, grasps_per_scene=grasps_per_scene,
                           workers=workers, seed_offset=seed_offset, shard_size=shard_size, backend=backend,
                           address=address, progress=progress, proposal=prop)


_SHARD_NAME = re.compile(r"shard-(\d{10})-(\d{10})\.h5")


def _parse_shard_name(name: str) -> tuple[int, int] | None:
    """The seed range ``(first, stop)`` a :func:`~bayesgrasp.data.generation.shard_name` encodes; None
    for other names."""
    m = _SHARD_NAME.fullmatch(name)
    return (int(m.group(1)), int(m.group(2))) if m else None


#: Temporary files of this package's writers (old fixed names and ``<name>.<pid>.<hex>.tmp``).
_TMP_DEBRIS = re.compile(r"(?:shard-\d{10}-\d{10}\.h5|manifest\.json|" + re.escape(LOCK_FILENAME)
                         + r")(?:\.(\d+)\.[0-9a-f]+)?\.tmp")


def _check_not_shrinking(manifest: Manifest, folder: Path, n_scenes: int, seed_offset: int) -> None:
    stop = seed_offset + n_scenes
    if not manifest.shards or max(r.seeds[1] for r in manifest.shards.values()) <= stop:
        return
    lo = min(r.seeds[0] for r in manifest.shards.values())
    hi = max(r.seeds[1] for r in manifest.shards.values())
    held = sum(r.seeds[1] - r.seeds[0] for r in manifest.shards.values())
    beyond = sorted(r.name for r in manifest.shards.values() if r.seeds[1] > stop)
    raise ValueError(
        f"{folder} already holds {held} scenes (seeds {lo}..{hi - 1}) but n_scenes={n_scenes} (--scenes) asks "
        f"for seeds {seed_offset}..{stop - 1} only: a dataset folder is never shrunk and nothing was changed "
        f"(shards reaching past seed {stop - 1}: {', '.join(beyond[:3])}{', ...' if len(beyond) > 3 else ''}); "
        f"pass n_scenes >= {hi - seed_offset} to resume or grow it, or write the smaller dataset to a new folder")


def _clear_debris(folder: Path, manifest: Manifest, planned: list[tuple[int, int]]) -> list[str]:
    """Under the lock: delete temporary files of dead writers (a live writer's, e.g. another run
    trying the lock, are left alone) and unlisted shard files overlapping the dataset's seeds (except
    those about to be rewritten under the same name); return the shard files removed."""
    for p in folder.iterdir():
        m = _TMP_DEBRIS.fullmatch(p.name)
        if m is None or not p.is_file():
            continue
        pid = int(m.group(1)) if m.group(1) else None
        if pid is None or not pid_alive(pid):
            p.unlink(missing_ok=True)
    ranges = [tuple(r.seeds) for r in manifest.shards.values()] + planned
    keep = set(manifest.shards) | {shard_name(*s) for s in planned}
    removed = []
    for p in sorted(folder.glob("shard-*.h5")):
        seeds = _parse_shard_name(p.name)
        if seeds is None or p.name in keep or not p.is_file():
            continue
        if any(seeds[0] < b and a < seeds[1] for a, b in ranges):
            p.unlink()
            removed.append(p.name)
    return removed


def _run_locked(cfg: dict[str, Any], folder: Path, lock: FolderLock, t0: float, *, n_scenes: int,
                grasps_per_scene: int, workers: int, seed_offset: int, shard_size: int, backend: str,
                address: str | None, progress: Callable[[ShardResult], None] | None,
                proposal: Proposal) -> GenerationSummary:
    manifest = Manifest.load_or_create(folder, dataset_config(cfg, grasps_per_scene, shard_size, seed_offset))
    _check_not_shrinking(manifest, folder, n_scenes, seed_offset)
    todo: list[tuple[int, int]] = []
    regenerated: list[str] = []
    for name, rec in sorted(manifest.shards.items(), key=lambda kv: kv[1].seeds):
        if not manifest.finished(folder, name, verify=True):
            regenerated.append(name)  # listed but missing or damaged: the same range again
            todo.append((rec.seeds[0], rec.seeds[1]))
    new = plan_missing(n_scenes, shard_size, seed_offset, [tuple(r.seeds) for r in manifest.shards.values()])
    for name in regenerated:
        manifest.shards.pop(name)
    removed = _clear_debris(folder, manifest, todo + new)
    for seeds in new:
        if (folder / shard_name(*seeds)).exists():
            regenerated.append(shard_name(*seeds))  # landed after the last manifest save of a killed run
    todo = sorted(todo + new)
    timings: dict[str, float] = {}
    made = {"scenes": 0, "grasps": 0}

    def landed(result: ShardResult) -> None:
        manifest.add(ShardRecord(name=result.name, checksum=result.checksum, seeds=list(result.seeds),
                                 counts=dict(result.counts),
                                 timings={k: round(float(v), 3) for k, v in result.timings.items()}))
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
            _run_ray(cfg, todo, grasps_per_scene, folder, address, landed, proposal)
        elif workers == 1:
            for seeds in todo:
                landed(write_generated_shard(folder, generate_shard(cfg, seeds, grasps_per_scene, proposal)))
        else:
            _run_local(cfg, todo, grasps_per_scene, folder, workers, landed, proposal)
    totals = manifest.totals()
    names = reason_names()
    return GenerationSummary(
        folder=folder, shards_total=len(manifest.shards), shards_generated=len(todo),
        shards_skipped=len(manifest.shards) - len(todo),
        scenes=totals.get("scenes", 0), grasps=totals.get("grasps", 0), positives=totals.get("positives", 0),
        reasons={r: totals.get(f"reason_{r}", 0) for r in names}, wall_s=time.perf_counter() - t0,
        generated_scenes=made["scenes"], generated_grasps=made["grasps"], timings=timings,
        regenerated=sorted(regenerated), removed=removed, stale_lock=lock_summary(lock.took_over),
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


@contextlib.contextmanager
def spawn_pool(workers: int) -> Iterator[cf.ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes, each with one OpenMP / torch thread.

    Spawned rather than forked (PyBullet and torch state are not fork-safe); ``OMP_NUM_THREADS=1``
    is set while the workers start (they inherit it) and restored after.  Used by generation and
    by :func:`bayesgrasp.data.relabel.relabel_dataset`.
    """
    ctx = multiprocessing.get_context("spawn")
    env_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"  # inherited by the spawned workers
    try:
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            yield pool
    finally:
        if env_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env_threads


def _run_local(cfg: dict[str, Any], todo: list[tuple[int, int]], grasps_per_scene: int, folder: Path,
               workers: int, landed: Callable[[ShardResult], None], proposal: Proposal) -> None:
    with spawn_pool(min(workers, len(todo))) as pool:
        futures = [pool.submit(_local_task, cfg, seeds, grasps_per_scene, str(folder), proposal) for seeds in todo]
        for fut in cf.as_completed(futures):
            landed(fut.result())


def _run_ray(cfg: dict[str, Any], todo: list[tuple[int, int]], grasps_per_scene: int, folder: Path,
             address: str | None, landed: Callable[[ShardResult], None], proposal: Proposal) -> None:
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
        pending = {task.remote(cfg, seeds, grasps_per_scene, proposal): seeds for seeds in todo}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                landed(write_generated_shard(folder, ray.get(ref)))
    finally:
        if started:
            ray.shutdown()
