"""Read generated datasets: per-scene items, a flat grasp view and a balanced sampler.

:class:`GraspDataset` opens a dataset folder through its manifest and
verifies every listed shard against its checksum on open (a corrupt or
truncated shard raises :class:`~bayesgrasp.data.storage.CorruptShardError`,
never reads silently) and refuses a folder holding a scene twice (two listed
shards covering one seed, or shards whose contents repeat a seed: ``ValueError``
naming the shards), so a damaged folder is caught, not trained on.  Grasp arrays are kept in memory (they are small);
observations (depth images, TSDFs, occupancy samples) are read from the shard
when a scene is asked for.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from bayesgrasp.data.storage import CorruptShardError, Manifest, ShardRecord, check_disjoint_shards, read_shard
from bayesgrasp.rng import torch_generator

__all__ = ["GraspDataset", "GraspView", "BalancedBatchSampler", "GRASP_KEYS", "OBSERVATION_KEYS"]

#: Per-grasp arrays (first axis = grasp).
GRASP_KEYS = ("grasp_scene", "grasp_seed", "position", "quat_xyzw", "angle", "label", "width", "reason",
              "valid", "n_steps", "log_q", "proposal")
#: Per-scene observation arrays (first axis = scene), those a configuration produced.
OBSERVATION_KEYS = ("depth", "T_world_camera", "K", "points", "normals", "proposal_points", "proposal_normals", "tsdf", "tsdf_weight", "occ_points", "occ_labels")


def _tensor(a: np.ndarray) -> Any:
    if a.dtype.kind == "O":
        return list(a)
    return torch.from_numpy(np.ascontiguousarray(a))


def _check_unique_seeds(seeds: np.ndarray, shard_of_scene: list[Path], folder: Path) -> None:
    """Raise ``ValueError`` if a scene seed occurs twice (naming the seed and the shards holding it)."""
    uniq, counts = np.unique(seeds, return_counts=True)
    if len(uniq) == len(seeds):
        return
    dup = int(uniq[counts > 1][0])
    where = sorted({shard_of_scene[i].name for i in np.nonzero(seeds == dup)[0]})
    raise ValueError(f"{folder}: scene seed {dup} is held by more than one scene ({', '.join(where)}); "
                     "a dataset folder must hold each scene once: regenerate it into a new folder")


class GraspDataset(Dataset):
    """Scenes of a dataset folder: ``ds[i]`` is scene i's observation and its grasps.

    Args:
        folder: a folder written by :func:`~bayesgrasp.data.parallel.run_generation`.
        verify: check every shard's checksums on open (default True).

    Raises:
        FileNotFoundError: no manifest in ``folder``.
        ValueError: no finished shards, or a scene seed held by two shards.
        CorruptShardError: a shard fails verification.

    Item ``i`` (scenes in seed order) is a dict: ``scene_seed`` (int),
    ``scene`` (the SceneRecord JSON, parsed), the observation tensors present
    (``depth (V, H, W)``, ``T_world_camera (V, 4, 4)``, ``K (3, 3)``, optionally
    ``points``/``normals (P, 3)``, ``tsdf``/``tsdf_weight (R, R, R)``, ``occ_points (Q, 3)``,
    ``occ_labels (Q,)``) and ``grasps``: a dict of that scene's grasp tensors
    (``position (m, 3)``, ``quat_xyzw (m, 4)``, ``label (m,)`` bool,
    ``log_q (m,)``, ``h (m, 7)`` or ``(m, 4)`` for 4-DoF, ...).
    """

    def __init__(self, folder: str | Path, *, verify: bool = True) -> None:
        self.folder = Path(folder)
        path = self.folder / Manifest.FILENAME
        if not path.is_file():
            raise FileNotFoundError(f"no dataset manifest at {path}")
        raw = json.loads(path.read_text())
        self.config: dict[str, Any] = raw["config"]
        self.version: str = raw.get("version", "")
        records = sorted(raw["shards"].values(), key=lambda r: r["seeds"][0])
        if not records:
            raise ValueError(f"{self.folder} holds no finished shards")
        check_disjoint_shards([ShardRecord(**r) for r in records], path)
        self.shards: list[Path] = []
        self._scene_loc: list[tuple[int, int]] = []  # (shard index, row in shard)
        grasp_parts: dict[str, list[np.ndarray]] = {}
        seeds: list[int] = []
        scenes_json: list[str] = []
        offset = 0
        for k, rec in enumerate(records):
            p = self.folder / rec["name"]
            shard = read_shard(p, verify=verify)
            if verify and shard.checksum != rec["checksum"]:
                raise CorruptShardError(f"{p}: checksum differs from the manifest's")
            a = shard.arrays
            self.shards.append(p)
            n_scenes = len(a["scene_seed"])
            self._scene_loc += [(k, r) for r in range(n_scenes)]
            seeds += a["scene_seed"].tolist()
            scenes_json += list(a["scene_json"])
            for key in GRASP_KEYS:
                if key in a:
                    v = a[key] + offset if key == "grasp_scene" else a[key]
                    grasp_parts.setdefault(key, []).append(v)
            offset += n_scenes
        self.scene_seeds = np.asarray(seeds, np.int64)
        _check_unique_seeds(self.scene_seeds, [self.shards[k] for k, _ in self._scene_loc], self.folder)
        self._scene_json = scenes_json
        self.grasp_arrays: dict[str, np.ndarray] = {k: np.concatenate(v) for k, v in grasp_parts.items()}
        self.dof = 4 if "angle" in self.grasp_arrays else 6
        order = np.argsort(self.grasp_arrays["grasp_scene"], kind="stable")
        starts = np.searchsorted(self.grasp_arrays["grasp_scene"][order], np.arange(len(seeds) + 1))
        self._order, self._starts = order, starts
        with h5py.File(self.shards[0], "r") as f:
            self.observation_keys = tuple(k for k in OBSERVATION_KEYS if k in f)

    def __len__(self) -> int:
        return len(self._scene_loc)

    @property
    def n_grasps(self) -> int:
        return int(len(self.grasp_arrays["label"]))

    @property
    def labels(self) -> np.ndarray:
        """(G,) bool success labels of every grasp."""
        return self.grasp_arrays["label"]

    def h(self, idx: np.ndarray | slice | None = None) -> torch.Tensor:
        """Grasps as h: (G, 7) position + quat_xyzw, or (G, 4) position + angle (4-DoF)."""
        sel = slice(None) if idx is None else idx
        pos = self.grasp_arrays["position"][sel]
        other = self.grasp_arrays["angle"][sel][:, None] if self.dof == 4 else self.grasp_arrays["quat_xyzw"][sel]
        return torch.from_numpy(np.concatenate([pos, other], axis=-1))

    def scene_grasp_indices(self, i: int) -> np.ndarray:
        """Indices (into the flat grasp arrays) of scene ``i``'s grasps."""
        return self._order[self._starts[i]:self._starts[i + 1]]

    def observation(self, i: int) -> dict[str, torch.Tensor]:
        """Scene ``i``'s observation tensors (read from its shard)."""
        if not 0 <= i < len(self):
            raise IndexError(f"scene index {i} out of range for {len(self)} scenes")
        k, row = self._scene_loc[i]
        with h5py.File(self.shards[k], "r") as f:
            return {key: torch.from_numpy(np.asarray(f[key][row])) for key in self.observation_keys}

    def __getitem__(self, i: int) -> dict[str, Any]:
        if i < 0:
            i += len(self)
        obs = self.observation(i)
        idx = self.scene_grasp_indices(i)
        grasps = {k: _tensor(v[idx]) for k, v in self.grasp_arrays.items() if k not in ("grasp_scene",)}
        grasps["h"] = self.h(idx)
        return {"scene_seed": int(self.scene_seeds[i]), "scene": json.loads(self._scene_json[i]), **obs,
                "grasps": grasps}

    def grasps(self, *, with_observation: bool = False) -> "GraspView":
        """The flat grasp-level view."""
        return GraspView(self, with_observation=with_observation)


class GraspView(Dataset):
    """One item per grasp: ``h``, ``label`` (float 0/1), ``log_q``, ``scene_index``
    (and the scene's observation with ``with_observation``)."""

    def __init__(self, dataset: GraspDataset, *, with_observation: bool = False) -> None:
        self.dataset = dataset
        self.with_observation = with_observation
        self._h = dataset.h()
        self._label = torch.from_numpy(dataset.labels.astype(np.float32))
        self._log_q = torch.from_numpy(dataset.grasp_arrays["log_q"])
        self._scene = torch.from_numpy(dataset.grasp_arrays["grasp_scene"])

    def __len__(self) -> int:
        return self.dataset.n_grasps

    def __getitem__(self, j: int) -> dict[str, Any]:
        item = {"h": self._h[j], "label": self._label[j], "log_q": self._log_q[j], "scene_index": self._scene[j]}
        if self.with_observation:
            item.update(self.dataset.observation(int(self._scene[j])))
        return item


class BalancedBatchSampler(Sampler[list[int]]):
    """Batches with equal numbers of positives and negatives, drawn with replacement.

    Args:
        labels: (G,) bool or 0/1 labels.
        batch_size: even, >= 2.
        n_batches: batches per epoch.
        seed: int seed (or torch.Generator); epoch ``e`` uses the stream
            ``(seed, e)`` (call :meth:`set_epoch`), so epochs differ and repeat.

    Raises:
        ValueError: a class is absent (no balance possible), or bad sizes.
    """

    def __init__(self, labels: Sequence[bool] | np.ndarray | torch.Tensor, batch_size: int, n_batches: int,
                 *, seed: int) -> None:
        lab = np.asarray(labels.numpy() if isinstance(labels, torch.Tensor) else labels).astype(bool).reshape(-1)
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 2 or batch_size % 2:
            raise ValueError(f"batch_size must be an even integer >= 2, got {batch_size!r}")
        if isinstance(n_batches, bool) or not isinstance(n_batches, int) or n_batches < 1:
            raise ValueError(f"n_batches must be an integer >= 1, got {n_batches!r}")
        self.pos = torch.from_numpy(np.nonzero(lab)[0])
        self.neg = torch.from_numpy(np.nonzero(~lab)[0])
        if len(self.pos) == 0 or len(self.neg) == 0:
            raise ValueError(f"labels need both classes for balanced batches (positives {len(self.pos)}, "
                             f"negatives {len(self.neg)})")
        torch_generator(seed)  # validates the seed type
        self.seed = seed
        self.batch_size, self.n_batches = batch_size, n_batches
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n_batches

    def __iter__(self) -> Iterator[list[int]]:
        g = torch.Generator()
        base = self.seed.initial_seed() if isinstance(self.seed, torch.Generator) else int(self.seed)
        g.manual_seed((base * 1_000_003 + self.epoch) % (1 << 63))
        half = self.batch_size // 2
        for _ in range(self.n_batches):
            p = self.pos[torch.randint(len(self.pos), (half,), generator=g)]
            n = self.neg[torch.randint(len(self.neg), (half,), generator=g)]
            batch = torch.cat([p, n])[torch.randperm(self.batch_size, generator=g)]
            yield batch.tolist()
