"""Reading datasets: per-scene grouping, flat grasp view, verification, balanced batches."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from bayesgrasp.data.dataset import BalancedBatchSampler, GraspDataset
from bayesgrasp.data.generation import load_config, shard_name
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.data.storage import CorruptShardError, read_shard



@pytest.fixture(scope="module")
def folder(tmp_path_factory, tiny_generation_config):
    out = tmp_path_factory.mktemp("ds")
    run_generation(load_config(tiny_generation_config), out, n_scenes=3, grasps_per_scene=5, shard_size=2,
                   seed_offset=7)
    return out


def test_scenes_group_one_observation_with_its_grasps(folder) -> None:
    ds = GraspDataset(folder)
    assert len(ds) == 3 and ds.n_grasps == 15 and ds.dof == 6
    assert ds.scene_seeds.tolist() == [7, 8, 9]
    raw = read_shard(folder / shard_name(9, 10)).arrays
    item = ds[2]
    assert item["scene_seed"] == 9 and item["scene"]["seed"] == 9
    assert item["depth"].shape == (1, 48, 64) and item["K"].shape == (3, 3)
    assert item["points"].shape == (64, 3)
    torch.testing.assert_close(item["depth"], torch.from_numpy(raw["depth"][0]))
    g = item["grasps"]
    assert g["h"].shape == (5, 7)
    torch.testing.assert_close(g["h"][:, :3], torch.from_numpy(raw["position"]))
    torch.testing.assert_close(g["log_q"], torch.from_numpy(raw["log_q"]))
    # A mixture records which component drew each grasp.
    assert g["label"].dtype == torch.bool and len(g["proposal"]) == 5 and set(g["proposal"]) <= {"uniform", "surface"}
    assert (g["grasp_seed"] == 9).all()
    with pytest.raises(IndexError):
        ds.observation(3)


def test_flat_grasp_view_and_loader(folder) -> None:
    ds = GraspDataset(folder)
    view = ds.grasps()
    assert len(view) == 15
    item = view[6]
    assert set(item) == {"h", "label", "log_q", "scene_index"}
    assert int(item["scene_index"]) == 1  # grasps 5..9 belong to the second scene
    batch = next(iter(DataLoader(view, batch_size=15)))
    assert batch["h"].shape == (15, 7) and batch["label"].shape == (15,)
    torch.testing.assert_close(batch["label"], torch.from_numpy(ds.labels.astype(np.float32)))
    with_obs = ds.grasps(with_observation=True)[0]
    assert with_obs["depth"].shape == (1, 48, 64)


def test_damaged_shard_is_never_silently_read(folder, tmp_path) -> None:
    out = tmp_path / "bad"
    shutil.copytree(folder, out)
    p = out / shard_name(7, 9)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) - 200])
    with pytest.raises(CorruptShardError):
        GraspDataset(out)
    shutil.rmtree(out)
    with pytest.raises(FileNotFoundError):
        GraspDataset(out)


def test_balanced_sampler_balances_and_repeats() -> None:
    labels = np.zeros(100, bool)
    labels[[3, 50, 77]] = True
    s = BalancedBatchSampler(labels, 8, 20, seed=0)
    batches = list(s)
    assert len(batches) == 20 and all(len(b) == 8 for b in batches)
    assert all(int(labels[b].sum()) == 4 for b in batches)
    assert batches == list(BalancedBatchSampler(labels, 8, 20, seed=0))
    s.set_epoch(1)
    assert list(s) != batches
    with pytest.raises(ValueError, match="both classes"):
        BalancedBatchSampler(np.zeros(10, bool), 4, 1, seed=0)
    with pytest.raises(ValueError, match="even"):
        BalancedBatchSampler(labels, 3, 1, seed=0)
    with pytest.raises(TypeError):
        BalancedBatchSampler(labels, 4, 1, seed=None)  # type: ignore[arg-type]


def test_balanced_sampler_drives_a_dataloader(folder) -> None:
    ds = GraspDataset(folder)
    labels = ds.labels.copy()
    if labels.all() or not labels.any():  # tiny data may hold one class only; make both exist
        labels[0] = not labels[0]
    sampler = BalancedBatchSampler(labels, 4, 3, seed=1)
    loader = DataLoader(ds.grasps(), batch_sampler=sampler)
    got = [b["scene_index"].shape for b in loader]
    assert got == [torch.Size([4])] * 3
    assert json.loads((folder / "manifest.json").read_text())["summary"]["grasps"] == 15


def _add_record(out, source: str, name: str, seeds: list[int]) -> None:
    """Copy shard ``source`` to ``name`` and list it in the manifest as covering ``seeds``."""
    shutil.copyfile(out / source, out / name)
    m = json.loads((out / "manifest.json").read_text())
    rec = dict(m["shards"][source], name=name, seeds=seeds)
    m["shards"][name] = rec
    (out / "manifest.json").write_text(json.dumps(m))


def test_a_folder_listing_two_shards_for_one_seed_is_refused(folder, tmp_path) -> None:
    # What growing a folder with a short last shard used to leave: shard 7-9 beside a shard 8-10.
    out = tmp_path / "overlap"
    shutil.copytree(folder, out)
    _add_record(out, shard_name(9, 10), shard_name(8, 10), [8, 10])
    with pytest.raises(ValueError, match=rf"{shard_name(7, 9)}.*{shard_name(8, 10)}.*seed 8"):
        GraspDataset(out)


def test_shards_whose_contents_repeat_a_seed_are_refused(folder, tmp_path) -> None:
    # The manifest's ranges look disjoint, but the copied shard holds scene seed 9 again.
    out = tmp_path / "dup"
    shutil.copytree(folder, out)
    _add_record(out, shard_name(9, 10), shard_name(11, 12), [11, 12])
    with pytest.raises(ValueError, match=rf"scene seed 9.*{shard_name(9, 10)}.*{shard_name(11, 12)}"):
        GraspDataset(out)
