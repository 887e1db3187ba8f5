"""Sharded, checksummed, crash-safe dataset storage in HDF5.

Why HDF5 (h5py) rather than Zarr: a shard is one file, so "complete" is one
atomic ``os.replace`` of a finished temporary file -- a killed writer leaves
only ``*.tmp`` debris, never a half-written shard under the final name; h5py
is already a dependency and reads anywhere without a store abstraction; shards
are written once and read many times, which suits HDF5's chunked datasets.
Zarr's directory-of-chunks layout has no single atomic commit point.

Layout of a shard (one writer per shard):
    /<name>          one dataset per array (any dtype h5py stores; strings as UTF-8)
    attrs["bayesgrasp_shard"] = format version
    attrs["checksums"] = JSON {name: sha256 of the array's C-order bytes}
    attrs["meta"] = JSON of caller metadata (seed range, counts, ...)

Reading verifies the checksums by default, so a corrupt or truncated shard is
detected (``CorruptShardError``) and never silently read.

A ``Manifest`` (manifest.json beside the shards, also written atomically)
records the configuration, the package version and every finished shard with
its checksum and seed range; ``Manifest.finished(name)`` is how a resumed run
skips work.  No two listed shards may cover one scene seed: loading or adding
to a manifest that breaks this raises ``ValueError`` naming the shards.

Temporary files are named ``<final name>.<pid>.<random>.tmp``
(:func:`unique_tmp_path`), so writers never clobber each other's unfinished
files; one *run* per folder is still the rule (:mod:`bayesgrasp.data.lock`).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from bayesgrasp import __version__

SHARD_FORMAT = 1
MANIFEST_FORMAT = 1


class CorruptShardError(RuntimeError):
    """A shard file is unreadable, truncated, or its arrays fail their checksums."""


def array_checksum(a: np.ndarray) -> str:
    """sha256 of an array's dtype, shape and C-order bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    if a.dtype.kind in "OUS":
        for item in a.reshape(-1):
            h.update(str(item).encode())
            h.update(b"\0")
    else:
        h.update(a.tobytes())
    return h.hexdigest()


#: Suffix of every temporary file this module writes (``<name>.<pid>.<hex>.tmp``).
TMP_SUFFIX = ".tmp"


def unique_tmp_path(path: str | Path) -> Path:
    """A temporary name beside ``path`` that no other writer uses: ``<name>.<pid>.<8 hex>.tmp``."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TMP_SUFFIX}")


def _publish(tmp: Path, path: Path) -> None:
    """Make the fully written ``tmp`` durable and rename it to ``path`` (atomic), syncing the folder."""
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _as_storable(name: str, value: Any) -> np.ndarray:
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], str):
        return np.asarray(value, dtype=object)
    a = np.asarray(value)
    if a.dtype.kind == "U":
        a = a.astype(object)
    if a.dtype.kind == "O" and not all(isinstance(v, str) for v in a.reshape(-1)):
        raise TypeError(f"array {name!r}: object arrays must hold strings only")
    return a


def write_shard(path: str | Path, arrays: Mapping[str, Any], meta: Mapping[str, Any] | None = None,
                *, compression: str | None = "gzip") -> str:
    """Write ``arrays`` to ``path`` atomically; return the shard's checksum.

    The file is written under a temporary name of its own (:func:`unique_tmp_path`),
    flushed and fsynced, then renamed.  A crash at any moment leaves either no
    shard or a complete one (plus, after a kill, a ``*.tmp`` file); writers never
    touch each other's temporary files.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = unique_tmp_path(path)
    stored = {k: _as_storable(k, v) for k, v in arrays.items()}
    checksums = {k: array_checksum(v) for k, v in stored.items()}
    try:
        with h5py.File(tmp, "w") as f:
            for k, a in stored.items():
                if a.dtype.kind == "O":
                    f.create_dataset(k, data=a, dtype=h5py.string_dtype("utf-8"))
                else:
                    kw = {"compression": compression} if (compression and a.size > 1024) else {}
                    f.create_dataset(k, data=a, **kw)
            f.attrs["bayesgrasp_shard"] = SHARD_FORMAT
            f.attrs["checksums"] = json.dumps(checksums, sort_keys=True)
            f.attrs["meta"] = json.dumps(dict(meta or {}), sort_keys=True, default=_json_default)
            f.flush()
        _publish(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return shard_checksum(checksums)


def shard_checksum(checksums: Mapping[str, str]) -> str:
    """One checksum for a shard from its per-array checksums."""
    return hashlib.sha256(json.dumps(dict(checksums), sort_keys=True).encode()).hexdigest()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


@dataclass
class Shard:
    """A shard read back: its arrays, metadata and checksum."""

    path: Path
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any]
    checksum: str


def read_shard(path: str | Path, *, verify: bool = True, names: Iterable[str] | None = None) -> Shard:
    """Read a shard; with ``verify`` every array is checked against its checksum.

    Raises:
        FileNotFoundError: no such shard.
        CorruptShardError: unreadable/truncated file, missing attributes or a checksum mismatch.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no shard at {path}")
    try:
        with h5py.File(path, "r") as f:
            if int(f.attrs.get("bayesgrasp_shard", -1)) != SHARD_FORMAT:
                raise CorruptShardError(f"{path}: not a bayesgrasp shard of format {SHARD_FORMAT}")
            checksums = json.loads(f.attrs["checksums"])
            meta = json.loads(f.attrs["meta"])
            wanted = list(checksums) if names is None else list(names)
            arrays = {}
            for k in wanted:
                if k not in f:
                    raise CorruptShardError(f"{path}: array {k!r} missing")
                ds = f[k]
                if h5py.check_string_dtype(ds.dtype) is not None:
                    arrays[k] = np.asarray(ds.asstr()[()], dtype=object)
                else:
                    arrays[k] = ds[()]
    except CorruptShardError:
        raise
    except Exception as err:  # h5py raises OSError/KeyError/ValueError on damaged files
        raise CorruptShardError(f"{path}: unreadable shard ({type(err).__name__}: {err})") from err
    if verify:
        for k, a in arrays.items():
            if array_checksum(a) != checksums[k]:
                raise CorruptShardError(f"{path}: array {k!r} fails its checksum")
    return Shard(path=path, arrays=arrays, meta=meta, checksum=shard_checksum(checksums))


def verify_shard(path: str | Path, expected_checksum: str | None = None) -> bool:
    """True if the shard reads back intact (and matches ``expected_checksum`` when given)."""
    try:
        shard = read_shard(path, verify=True)
    except (CorruptShardError, FileNotFoundError):
        return False
    return expected_checksum is None or shard.checksum == expected_checksum


@dataclass
class ShardRecord:
    """One finished shard as the manifest lists it."""

    name: str
    checksum: str
    seeds: list[int]
    counts: dict[str, int] = field(default_factory=dict)
    finished_at: float = 0.0
    #: Seconds by stage (scene, render, perception, proposal, lift, storage) in the
    #: worker that made it: a dataset's CPU budget is the sum (absent in older manifests).
    timings: dict[str, float] = field(default_factory=dict)


def _seed_span(first: int, stop: int) -> str:
    return f"seed {first}" if stop - first == 1 else f"seeds {first}..{stop - 1}"


def overlapping_shards(records: Iterable[ShardRecord]) -> list[tuple[ShardRecord, ShardRecord]]:
    """Pairs of records whose seed ranges ``[first, stop)`` share a seed (each overlap reported once,
    against the earlier-starting record reaching furthest), in seed order."""
    pairs: list[tuple[ShardRecord, ShardRecord]] = []
    reach: ShardRecord | None = None
    for rec in sorted(records, key=lambda r: (int(r.seeds[0]), int(r.seeds[1]), r.name)):
        if reach is not None and int(rec.seeds[0]) < int(reach.seeds[1]):
            pairs.append((reach, rec))
        if reach is None or int(rec.seeds[1]) > int(reach.seeds[1]):
            reach = rec
    return pairs


def check_disjoint_shards(records: Iterable[ShardRecord], where: str | Path) -> None:
    """Raise ``ValueError`` if two of ``records`` cover one scene seed (naming both and the seeds).

    Args:
        records: shard records (``seeds`` = ``[first, stop]``).
        where: the folder or manifest the records come from (for the message).
    """
    records = list(records)
    for rec in records:
        seeds = rec.seeds
        if (not isinstance(seeds, (list, tuple)) or len(seeds) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in seeds)
                or not 0 <= seeds[0] < seeds[1]):
            raise ValueError(f"{where}: shard {rec.name} has seed range {seeds!r}, "
                             "expected [first, stop] with 0 <= first < stop")
    pairs = overlapping_shards(records)
    if pairs:
        a, b = pairs[0]
        lo, hi = max(a.seeds[0], b.seeds[0]), min(a.seeds[1], b.seeds[1])
        more = f" (and {len(pairs) - 1} more overlap(s))" if len(pairs) > 1 else ""
        raise ValueError(
            f"{where}: shards {a.name} ({_seed_span(*a.seeds)}) and {b.name} ({_seed_span(*b.seeds)}) "
            f"both cover scene {_seed_span(lo, hi)}{more}; a dataset folder must hold each scene once "
            "(older bayesgrasp versions made such folders when growing a dataset): remove one of the "
            "overlapping shards from manifest.json and the folder, or regenerate into a new folder")


def _identity(value: Any) -> Any:
    """``value`` as compared on resume: a file named by a path and pinned by its ``sha256`` (a
    proposal's model) is the same file wherever it lies, so its ``model`` path is left out (a
    dataset grown from another checkout, or on another machine, still resumes)."""
    if isinstance(value, dict):
        drop = {"model"} if isinstance(value.get("sha256"), str) and "model" in value else set()
        return {k: _identity(v) for k, v in value.items() if k not in drop}
    if isinstance(value, list):
        return [_identity(v) for v in value]
    return value


@dataclass
class Manifest:
    """manifest.json: configuration, version and the finished shards of a dataset folder."""

    config: dict[str, Any]
    shards: dict[str, ShardRecord] = field(default_factory=dict)
    version: str = __version__
    format: int = MANIFEST_FORMAT
    #: Dataset-level statistics a writer may record (e.g. positive rate); not compared on resume.
    summary: dict[str, Any] = field(default_factory=dict)

    FILENAME = "manifest.json"

    @classmethod
    def load_or_create(cls, folder: str | Path, config: Mapping[str, Any]) -> "Manifest":
        """Open the folder's manifest, or start one.

        Raises:
            ValueError: the folder holds a dataset made with a different configuration
                (resuming it would mix two datasets), or its manifest lists two shards
                covering one scene seed.
        """
        folder = Path(folder)
        path = folder / cls.FILENAME
        config = json.loads(json.dumps(dict(config), sort_keys=True, default=_json_default))
        if not path.exists():
            return cls(config=config)
        raw = json.loads(path.read_text())
        if raw.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"{path}: manifest format {raw.get('format')} is not {MANIFEST_FORMAT}")
        if _identity(raw["config"]) != _identity(config):
            diff = sorted(k for k in set(raw["config"]) | set(config)
                          if _identity(raw["config"].get(k)) != _identity(config.get(k)))
            raise ValueError(f"{folder} holds a dataset with another configuration "
                             f"(differs in: {', '.join(diff)}); use a new --out folder")
        shards = {k: ShardRecord(**v) for k, v in raw["shards"].items()}
        check_disjoint_shards(shards.values(), path)
        return cls(config=raw["config"], shards=shards, version=raw["version"], format=raw["format"],
                   summary=raw.get("summary", {}))

    def finished(self, folder: str | Path, name: str, *, verify: bool = True) -> bool:
        """Is shard ``name`` recorded and (with ``verify``) intact on disk with the recorded checksum?"""
        rec = self.shards.get(name)
        if rec is None:
            return False
        return verify_shard(Path(folder) / name, rec.checksum) if verify else (Path(folder) / name).exists()

    def add(self, record: ShardRecord) -> None:
        """List a finished shard (replacing a record of the same name).

        Raises:
            ValueError: the record's seeds overlap another listed shard's.
        """
        check_disjoint_shards([record], self.FILENAME)  # a valid range
        first, stop = record.seeds
        for other in self.shards.values():  # linear: a run adds many records
            if other.name != record.name and first < other.seeds[1] and other.seeds[0] < stop:
                check_disjoint_shards([other, record], self.FILENAME)  # raises, naming both
        record.finished_at = record.finished_at or time.time()
        self.shards[record.name] = record

    def save(self, folder: str | Path) -> Path:
        """Write manifest.json atomically (under a temporary name of its own, then renamed)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / self.FILENAME
        tmp = unique_tmp_path(path)
        data = {"format": self.format, "version": self.version, "config": self.config,
                "shards": {k: asdict(v) for k, v in sorted(self.shards.items())}, "summary": self.summary}
        try:
            tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_json_default))
            _publish(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return path

    def totals(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for rec in self.shards.values():
            for k, v in rec.counts.items():
                out[k] = out.get(k, 0) + int(v)
        return out
