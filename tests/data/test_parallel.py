"""Resumable sharded runs: identical reruns, damaged shards regenerated, Ray equals local."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.data.generation import load_config, shard_name
from bayesgrasp.data.parallel import plan_shards, run_generation
from bayesgrasp.data.storage import Manifest, read_shard

RUN = {"n_scenes": 3, "grasps_per_scene": 4, "shard_size": 1, "seed_offset": 10}


@pytest.fixture(scope="module")
def cfg(tiny_generation_config) -> dict:
    return load_config(tiny_generation_config)


@pytest.fixture(scope="module")
def reference(cfg, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reference")
    run_generation(cfg, out, **RUN)
    return out


def assert_same_dataset(a: Path, b: Path) -> None:
    """Same shards, same checksums, and array for array the same stored values."""
    ma, mb = (json.loads((p / "manifest.json").read_text()) for p in (a, b))
    assert sorted(ma["shards"]) == sorted(mb["shards"])
    for name in ma["shards"]:
        assert ma["shards"][name]["checksum"] == mb["shards"][name]["checksum"], name
        assert ma["shards"][name]["counts"] == mb["shards"][name]["counts"], name
        sa, sb = read_shard(a / name), read_shard(b / name)
        assert sorted(sa.arrays) == sorted(sb.arrays)
        for k in sa.arrays:
            np.testing.assert_array_equal(sa.arrays[k], sb.arrays[k], err_msg=f"{name}:{k}")
            assert sa.arrays[k].dtype == sb.arrays[k].dtype


def test_plan_shards() -> None:
    assert plan_shards(5, 2, 3) == [(3, 5), (5, 7), (7, 8)]
    assert plan_shards(1, 16) == [(0, 1)]
    for bad in ({"n_scenes": 0, "shard_size": 1}, {"n_scenes": 1, "shard_size": 0},
                {"n_scenes": 1, "shard_size": 1, "seed_offset": -1}):
        with pytest.raises(ValueError):
            plan_shards(**bad)


def test_manifest_records_ranges_counts_and_rate(reference) -> None:
    m = json.loads((reference / "manifest.json").read_text())
    assert m["config"]["grasps_per_scene"] == 4 and m["config"]["seed_offset"] == 10
    assert m["version"]
    ranges = sorted(r["seeds"] for r in m["shards"].values())
    assert ranges == [[10, 11], [11, 12], [12, 13]]
    assert m["summary"]["scenes"] == 3 and m["summary"]["grasps"] == 12
    assert m["summary"]["positive_rate"] == m["summary"]["positives"] / 12
    assert not list(reference.glob("*.tmp"))
    # Each shard's seconds by stage (the dataset's CPU budget), all of them positive.
    for r in m["shards"].values():
        assert set(r["timings"]) >= {"scene", "render", "perception", "proposal", "lift", "storage"}
        assert r["timings"]["lift"] > 0 and all(v >= 0 for v in r["timings"].values())


def test_two_runs_with_the_same_seeds_are_identical(cfg, reference, tmp_path) -> None:
    summary = run_generation(cfg, tmp_path, **RUN)
    assert summary.shards_generated == 3 and summary.grasps == 12
    assert_same_dataset(reference, tmp_path)
    again = run_generation(cfg, tmp_path, **RUN)  # the same command again: nothing to do
    assert again.shards_generated == 0 and again.shards_skipped == 3


def test_an_injected_proposal_is_the_one_drawn_from(cfg, reference, tmp_path) -> None:
    """The proposal built from the spec and injected writes the dataset the spec alone does; the
    injected object is what every shard draws from; one that does not fit the config is refused."""
    from bayesgrasp.data.proposals import MixtureProposal, PriorProposal, TopDownProposal, build_proposal

    run_generation(cfg, tmp_path / "same", **RUN, proposal=build_proposal(cfg["proposal"]))
    assert_same_dataset(reference, tmp_path / "same")
    mine = MixtureProposal([PriorProposal(name="mine")])
    summary = run_generation(cfg, tmp_path / "mine", **{**RUN, "n_scenes": 2}, proposal=mine)
    assert summary.grasps == 8
    names = {str(n) for s in sorted((tmp_path / "mine").glob("*.h5")) for n in read_shard(s).arrays["proposal"]}
    assert names == {"mine"}
    with pytest.raises(ValueError, match="dof 4"):
        run_generation(cfg, tmp_path / "bad", **RUN, proposal=TopDownProposal())
    with pytest.raises(TypeError, match="Proposal"):
        run_generation(cfg, tmp_path / "bad", **RUN, proposal=object())  # type: ignore[arg-type]


def test_damaged_shards_are_detected_and_regenerated(cfg, reference, tmp_path) -> None:
    out = tmp_path / "d"
    shutil.copytree(reference, out)
    names = [shard_name(s, s + 1) for s in (10, 11, 12)]
    # 1: bit rot inside an array's stored bytes (the file still opens fine).
    with h5py.File(out / names[0], "r") as f:
        offset = f["position"].id.get_offset()
    assert offset is not None
    with open(out / names[0], "r+b") as fh:
        fh.seek(offset + 3)
        byte = fh.read(1)
        fh.seek(offset + 3)
        fh.write(bytes([byte[0] ^ 0xFF]))
    # 2: a truncated file.
    data = (out / names[1]).read_bytes()
    (out / names[1]).write_bytes(data[: len(data) // 2])
    # 3: a shard that landed but was never listed (killed between rename and manifest save).
    m = Manifest.load_or_create(out, json.loads((out / "manifest.json").read_text())["config"])
    m.shards.pop(names[2])
    m.save(out)
    summary = run_generation(cfg, out, **RUN)
    assert sorted(summary.regenerated) == sorted(names)
    assert summary.shards_generated == 3
    assert_same_dataset(reference, out)


def test_a_folder_of_another_configuration_is_refused(cfg, reference, tmp_path) -> None:
    out = tmp_path / "e"
    shutil.copytree(reference, out)
    with pytest.raises(ValueError, match="another configuration"):
        run_generation(cfg, out, **{**RUN, "grasps_per_scene": 5})
    with pytest.raises(ValueError, match="backend"):
        run_generation(cfg, out, **RUN, backend="dask")
    with pytest.raises(ValueError, match="workers"):
        run_generation(cfg, out, **RUN, workers=0)


def test_growing_a_dataset_adds_only_new_shards(cfg, reference, tmp_path) -> None:
    out = tmp_path / "g"
    shutil.copytree(reference, out)
    summary = run_generation(cfg, out, **{**RUN, "n_scenes": 4})
    assert summary.shards_skipped == 3 and summary.shards_generated == 1 and summary.scenes == 4


GROW = {"grasps_per_scene": 4, "shard_size": 4, "seed_offset": 10}


def _ranges(folder: Path) -> list[list[int]]:
    return sorted(r["seeds"] for r in json.loads((folder / "manifest.json").read_text())["shards"].values())


def test_growing_past_a_short_last_shard_adds_only_the_missing_seeds(cfg, tmp_path) -> None:
    out = tmp_path / "grow"
    run_generation(cfg, out, n_scenes=2, **GROW)  # one short shard: seeds 10, 11
    grown = run_generation(cfg, out, n_scenes=6, **GROW)
    assert grown.scenes == 6 and grown.generated_scenes == 4 and grown.grasps == 24
    assert grown.shards_generated == 2 and grown.shards_skipped == 1 and grown.shards_total == 3
    # New shards hold only seeds 12..15, cut on the shard grid (10, 14, 18, ...).
    assert _ranges(out) == [[10, 12], [12, 14], [14, 16]]
    assert sorted(p.name for p in out.glob("*.h5")) == [shard_name(10, 12), shard_name(12, 14), shard_name(14, 16)]
    ds = GraspDataset(out)
    assert ds.scene_seeds.tolist() == list(range(10, 16))
    # Scene for scene the same data as a dataset made at full size in one run (other shard cuts).
    fresh_dir = tmp_path / "fresh"
    run_generation(cfg, fresh_dir, n_scenes=6, **GROW)
    assert _ranges(fresh_dir) == [[10, 14], [14, 16]]
    fresh = GraspDataset(fresh_dir)
    assert fresh.scene_seeds.tolist() == ds.scene_seeds.tolist()
    assert sorted(fresh.grasp_arrays) == sorted(ds.grasp_arrays)
    for k, v in fresh.grasp_arrays.items():
        np.testing.assert_array_equal(ds.grasp_arrays[k], v, err_msg=k)
    for i in range(len(ds)):
        a, b = ds.observation(i), fresh.observation(i)
        assert sorted(a) == sorted(b)
        for k in a:
            assert bool((a[k] == b[k]).all()), (i, k)
    # Growing again, and re-running the grown size, stay consistent.
    again = run_generation(cfg, out, n_scenes=6, **GROW)
    assert again.shards_generated == 0 and again.scenes == 6


def test_shrinking_is_refused_and_changes_nothing(cfg, tmp_path) -> None:
    out = tmp_path / "shrink"
    run_generation(cfg, out, n_scenes=3, **GROW)  # one shard: seeds 10..12
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(ValueError, match=r"holds 3 scenes \(seeds 10\.\.12\).*n_scenes=2.*n_scenes >= 3"):
        run_generation(cfg, out, n_scenes=2, **GROW)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_debris_of_interrupted_runs_is_cleared(cfg, tmp_path) -> None:
    out = tmp_path / "debris"
    run_generation(cfg, out, n_scenes=2, **GROW)
    # A killed writer's temporary files, and a shard that landed unlisted and overlaps the dataset.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / f"{shard_name(10, 14)}.{dead.pid}.deadbeef.tmp").write_bytes(b"half")
    (out / "manifest.json.tmp").write_text("{")  # the fixed name of older versions
    live = out / f"manifest.json.{os.getpid()}.cafe.tmp"  # a live writer's (here: this process) is kept
    live.write_text("{")
    shutil.copyfile(out / shard_name(10, 12), out / shard_name(10, 14))
    summary = run_generation(cfg, out, n_scenes=4, **GROW)
    assert summary.removed == [shard_name(10, 14)]
    assert [p.name for p in out.glob("*.tmp")] == [live.name]
    assert sorted(p.name for p in out.glob("*.h5")) == [shard_name(10, 12), shard_name(12, 14)]
    assert GraspDataset(out).scene_seeds.tolist() == [10, 11, 12, 13]


def test_ray_backend_writes_the_same_shards(reference, tmp_path, tiny_generation_config) -> None:
    """The CLI as a Ray driver on an existing cluster (started here) writes the local run's shards."""
    ray = pytest.importorskip("ray")
    ctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        address = ctx.address_info["gcs_address"]
        config = tmp_path / "tiny.json"
        config.write_text(json.dumps(tiny_generation_config))
        out = tmp_path / "ray"
        cmd = [sys.executable, "-m", "bayesgrasp.cli", "generate", "--config", str(config), "--out", str(out),
               "--scenes", str(RUN["n_scenes"]), "--grasps-per-scene", str(RUN["grasps_per_scene"]),
               "--shard-size", str(RUN["shard_size"]), "--seed-offset", str(RUN["seed_offset"]),
               "--backend", "ray", "--address", address, "--no-progress"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})
    finally:
        ray.shutdown()
    assert done.returncode == 0, done.stderr[-2000:]
    assert "backend ray" in done.stdout
    assert_same_dataset(reference, out)
