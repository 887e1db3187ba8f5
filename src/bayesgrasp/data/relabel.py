"""Relabel a dataset for the benchmark's execution: a contact on the approach stops the hand there.

Data generation has labelled grasps as VGN's data did: a hand that touches anything
on its approach fails (``lift.abort_on_contact=True``).  The clutter benchmark,
as VGN's and GIGA's protocol, executes every grasp with the approach allowed to
stop at a contact and close there (``abort_on_contact=False``).  The two labels
differ on exactly the grasps labelled ``contact_on_approach``: every other trial
runs the same steps under both settings (the check only ends a trial early), so
only those rows need simulating again.  On the standard training objects about
half of them then succeed (``benchmarks/relabel_report.py``), a label the
benchmark gives and the data withheld.

:func:`relabel_dataset` writes a new dataset folder, shard for shard: the
observations, grasps, proposal densities and seeds are the source's, the
``label``, ``width``, ``reason``, ``valid`` and ``n_steps`` of its
contact-on-approach rows come from replaying them in the scene rebuilt from its
seed (a fresh world per scene, the recorded finger force), and the manifest's
configuration is the source's with ``lift.abort_on_contact=false`` plus
``relabelled_from`` (the source folder's name and its shards' checksums), so
``bayesgrasp generate`` refuses to grow it as if it were a generated folder.
Relabelling gives, array for array, what generating the same seeds with
``abort_on_contact=false`` gives (the scene, the hand and the lift test are
deterministic; tested).

Resumable like generation: shards already written (listed in the manifest and
intact) are skipped; one run per output folder (its :class:`FolderLock`).

Why this one change and not any lift setting: other changes (force, closing, the
fast lift) can alter every simulated row, so they cost a whole generation again;
this one can only alter the rows that touched on the approach (a quarter to
three eighths of round 7's).  Generate with the strict labels and relabel: the
reverse is impossible, since a grasp that touched and then held is not marked.
"""

from __future__ import annotations

import concurrent.futures as cf
import copy
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bayesgrasp.data.generation import _gripper_spec, reason_names
from bayesgrasp.data.lock import FolderLock
from bayesgrasp.data.parallel import _update_summary, spawn_pool
from bayesgrasp.data.storage import Manifest, ShardRecord, read_shard, write_shard

__all__ = ["RelabelSummary", "relabel_config", "relabel_dataset", "relabel_shard_arrays"]

#: Grasp columns a replay rewrites.
_OUTCOME_KEYS = ("label", "width", "reason", "valid", "n_steps")


def relabel_config(source: dict[str, Any], checksums: dict[str, str], source_name: str) -> dict[str, Any]:
    """The relabelled folder's manifest configuration from its source's.

    Args:
        source: the source manifest's ``config`` (``generation``, ``grasps_per_scene``, ...).
        checksums: the source shards' checksums by name (the relabelled folder's provenance).
        source_name: the source folder's name.

    Raises:
        ValueError: the source was not labelled with ``abort_on_contact=True`` (nothing to
            relabel), is itself relabelled, or is not a Panda-hand dataset.
    """
    gen = source.get("generation")
    if not isinstance(gen, dict) or "lift" not in gen:
        raise ValueError("the source manifest has no generation configuration")
    if "relabelled_from" in source:
        raise ValueError("the source folder is already relabelled")
    if gen["lift"].get("abort_on_contact", True) is not True:
        raise ValueError("the source was labelled with abort_on_contact=false already: nothing to relabel")
    if gen.get("gripper") != "panda":
        raise ValueError(f"only Panda-hand datasets are relabelled, this one is {gen.get('gripper')!r}")
    out = copy.deepcopy(source)
    out["generation"]["lift"]["abort_on_contact"] = False
    out["relabelled_from"] = {"folder": source_name, "shards": dict(sorted(checksums.items()))}
    return out


def relabel_shard_arrays(arrays: dict[str, np.ndarray], generation: dict[str, Any],
                         progress: Callable[[int, int], None] | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Replay a shard's contact-on-approach rows with ``abort_on_contact=False``.

    Args:
        arrays: a generated shard's arrays (``scene_seed (S,)``, ``finger_force (S,)``,
            ``grasp_scene (G,)``, ``position (G, 3)``, ``quat_xyzw (G, 4)``, the outcome
            columns ``label``/``width``/``reason``/``valid``/``n_steps`` (G,)).
        generation: the source's generation configuration (scene kind, objects, mode,
            renderer, gripper closing).
        progress: called ``progress(scenes_done, scenes)`` after each scene.

    Returns:
        ``(arrays, stats)``: a copy with the replayed rows' outcomes replaced, and
        ``{"replayed", "flipped", "seconds"}``.
    """
    from bayesgrasp.sim import World, generate_scene, get_object_set
    from bayesgrasp.sim.gripper import Gripper, pose_to_matrix
    from bayesgrasp.sim.lift import FAST_LIFT, LiftConfig, lift_test

    t0 = time.perf_counter()
    reasons = reason_names()
    touch = reasons.index("contact_on_approach")
    out = {k: (v.copy() if k in _OUTCOME_KEYS else v) for k, v in arrays.items()}
    sc = generation["scene"]
    objects = get_object_set(sc["objects"])
    closing = generation["lift"].get("closing", "position")
    lift_config = FAST_LIFT if generation["lift"].get("fast", False) else LiftConfig()
    rows_of = [np.nonzero((arrays["grasp_scene"] == s) & (arrays["reason"] == touch))[0]
               for s in range(len(arrays["scene_seed"]))]
    replayed = flipped = 0
    for s, rows in enumerate(rows_of):
        if len(rows):
            with World(renderer=generation.get("renderer", "tiny")) as world:
                generate_scene(sc["kind"], int(arrays["scene_seed"][s]), objects, mode=sc["mode"],
                               n_objects=sc.get("n_objects"), world=world)
                hand = Gripper(world, _gripper_spec(generation["gripper"], closing))
                force = float(arrays["finger_force"][s])
                for i in rows:
                    q = arrays["quat_xyzw"][i]
                    T = pose_to_matrix(arrays["position"][i], q / np.linalg.norm(q))
                    r = lift_test(world, hand, T, finger_force=force,
                                  early_exit=bool(generation["lift"].get("early_exit", True)),
                                  abort_on_contact=False, config=lift_config)
                    out["label"][i], out["width"][i] = r.label, r.width
                    out["reason"][i], out["valid"][i], out["n_steps"][i] = reasons.index(r.reason), r.valid, r.n_steps
                    replayed += 1
                    flipped += int(bool(r.label))
        if progress is not None:
            progress(s + 1, len(rows_of))
    return out, {"replayed": replayed, "flipped": flipped, "seconds": time.perf_counter() - t0}


@dataclass
class RelabelSummary:
    """What :func:`relabel_dataset` did."""

    folder: Path
    shards_total: int
    shards_relabelled: int
    replayed: int = 0
    flipped: int = 0
    grasps: int = 0
    positives: int = 0
    wall_s: float = 0.0
    reasons: dict[str, int] = field(default_factory=dict)

    @property
    def positive_rate(self) -> float:
        return self.positives / self.grasps if self.grasps else float("nan")


def _relabel_shard_file(source: str, out: str, name: str, source_checksum: str,
                        generation: dict[str, Any]) -> tuple[str, str, dict[str, int], dict[str, Any]]:
    """Relabel one shard file into ``out``: (name, written checksum, its new counts, the replay's stats).

    Runs in the calling process or in a worker (one writer per shard file); returns only small parts.
    """
    shard = read_shard(Path(source) / name, verify=True)
    if shard.checksum != source_checksum:
        raise ValueError(f"{Path(source) / name}: checksum differs from its manifest's")
    arrays, st = relabel_shard_arrays(shard.arrays, generation)
    meta = dict(shard.meta)
    meta["relabelled"] = {"source_checksum": source_checksum, "replayed": st["replayed"], "flipped": st["flipped"]}
    checksum = write_shard(Path(out) / name, arrays, meta)
    counts = {"positives": int(arrays["label"].sum()),
              "physics_steps": int(arrays["n_steps"].sum())}  # the replays' steps replace the aborted ones
    for i, r in enumerate(reason_names()):
        counts[f"reason_{r}"] = int((arrays["reason"] == i).sum())
    counts["relabel_replayed"], counts["relabel_flipped"] = st["replayed"], st["flipped"]
    return name, checksum, counts, st


def relabel_dataset(source: str | Path, out: str | Path, *, workers: int = 1,
                    progress: Callable[[str, int, int], None] | None = None) -> RelabelSummary:
    """Write ``out``: the dataset ``source`` labelled with the benchmark's execution.

    Args:
        source: a generated dataset folder labelled with ``abort_on_contact=True``.
        out: the relabelled folder (created; resumed if it holds a run of the same source).
        workers: processes relabelling shards at once (default 1: this process).  Each worker
            rebuilds its shards' scenes and writes its shard files, the calling process keeps the
            manifest; the output is the same for any number of workers (each shard is replayed
            alone, from its scenes' seeds).
        progress: ``callback(shard_name, shards_done, shards)`` for each shard already done, then after
            each shard relabelled (in the order they finish with ``workers > 1``).

    Raises:
        FileNotFoundError: no manifest in ``source``.
        ValueError: nothing to relabel (see :func:`relabel_config`), ``out`` is ``source``,
            ``out`` holds another dataset, or ``workers`` is not an int >= 1.
        CorruptShardError: a source shard fails its checksum.
        FolderLockedError: another run holds ``out``.
    """
    t0 = time.perf_counter()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    source, out = Path(source), Path(out)
    path = source / Manifest.FILENAME
    if not path.is_file():
        raise FileNotFoundError(f"no dataset manifest at {path}")
    if out.resolve() == source.resolve():
        raise ValueError("out must be a new folder, not the source")
    raw = json.loads(path.read_text())
    records = {k: ShardRecord(**v) for k, v in raw["shards"].items()}
    if not records:
        raise ValueError(f"{source} holds no finished shards")
    cfg = relabel_config(raw["config"], {k: r.checksum for k, r in records.items()}, source.name)
    out.mkdir(parents=True, exist_ok=True)
    with FolderLock(out):
        manifest = Manifest.load_or_create(out, cfg)
        ordered = sorted(records.items(), key=lambda kv: kv[1].seeds)
        todo: list[str] = []
        seen = 0
        for name, _ in ordered:
            if manifest.finished(out, name, verify=True):
                seen += 1
                if progress is not None:
                    progress(name, seen, len(records))
            else:
                todo.append(name)

        def landed(name: str, checksum: str, new_counts: dict[str, int], st: dict[str, Any]) -> None:
            nonlocal seen
            rec = records[name]
            timings = dict(rec.timings)
            timings["relabel"] = round(st["seconds"], 3)
            manifest.add(ShardRecord(name=name, checksum=checksum, seeds=list(rec.seeds),
                                     counts={**rec.counts, **new_counts}, timings=timings))
            _update_summary(manifest)
            manifest.summary["of_source_shards"] = len(records)
            manifest.save(out)
            seen += 1
            if progress is not None:
                progress(name, seen, len(records))

        generation = cfg["generation"]
        if workers == 1 or len(todo) <= 1:
            for name in todo:
                landed(*_relabel_shard_file(str(source), str(out), name, records[name].checksum, generation))
        else:
            with spawn_pool(min(workers, len(todo))) as pool:
                futures = [pool.submit(_relabel_shard_file, str(source), str(out), name, records[name].checksum,
                                       generation) for name in todo]
                # a worker's error is raised here; a rerun redoes the shards not landed yet
                for fut in cf.as_completed(futures):
                    landed(*fut.result())
        manifest.save(out)
        totals = manifest.totals()
    done = len(todo)
    names = reason_names()
    return RelabelSummary(folder=out, shards_total=len(manifest.shards), shards_relabelled=done,
                          replayed=totals.get("relabel_replayed", 0), flipped=totals.get("relabel_flipped", 0),
                          grasps=totals.get("grasps", 0), positives=totals.get("positives", 0),
                          wall_s=time.perf_counter() - t0,
                          reasons={r: totals.get(f"reason_{r}", 0) for r in names})

