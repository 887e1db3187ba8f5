"""Shard storage: atomic writes, checksums, corruption detection, manifest resume rules."""

import json

import numpy as np
import pytest

from bayesgrasp.data.storage import (
    CorruptShardError,
    Manifest,
    ShardRecord,
    read_shard,
    verify_shard,
    write_shard,
)


def _arrays(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "h": rng.normal(size=(500, 7)).astype(np.float32),
        "label": rng.random(500) < 0.1,
        "depth": rng.random((2, 48, 64)).astype(np.float32),
        "scene_json": [json.dumps({"seed": s}) for s in range(2)],
    }


def test_round_trip_is_exact(tmp_path):
    arrays = _arrays()
    checksum = write_shard(tmp_path / "s0.h5", arrays, meta={"seeds": [0, 1]})
    shard = read_shard(tmp_path / "s0.h5")
    assert shard.checksum == checksum
    assert shard.meta == {"seeds": [0, 1]}
    for k, v in arrays.items():
        np.testing.assert_array_equal(shard.arrays[k], np.asarray(v, dtype=object if k == "scene_json" else None))
    assert shard.arrays["h"].dtype == np.float32
    assert not (tmp_path / "s0.h5.tmp").exists()


def test_same_data_same_checksum_different_data_different(tmp_path):
    a = write_shard(tmp_path / "a.h5", _arrays(0))
    b = write_shard(tmp_path / "b.h5", _arrays(0))
    c = write_shard(tmp_path / "c.h5", _arrays(1))
    assert a == b != c


def test_truncated_shard_is_detected(tmp_path):
    path = tmp_path / "s.h5"
    write_shard(path, _arrays())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptShardError):
        read_shard(path)
    assert not verify_shard(path)


def test_flipped_bytes_fail_the_checksum(tmp_path):
    path = tmp_path / "s.h5"
    arrays = _arrays()
    arrays["h"] = np.zeros((500, 7), np.float32)
    write_shard(path, arrays, compression=None)
    raw = bytearray(path.read_bytes())
    # Flip bytes inside the (uncompressed, all-zero) h payload: find a long zero run.
    start = raw.find(bytes(4000))
    assert start > 0
    raw[start + 100] = 0x7F
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptShardError, match="checksum|unreadable"):
        read_shard(path)


def test_not_a_shard_is_rejected(tmp_path):
    import h5py

    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["a"] = np.arange(3)
    with pytest.raises(CorruptShardError, match="not a bayesgrasp shard"):
        read_shard(tmp_path / "x.h5")


def test_manifest_resume_rules(tmp_path):
    cfg = {"scene": "packed", "grasps_per_scene": 10}
    m = Manifest.load_or_create(tmp_path, cfg)
    checksum = write_shard(tmp_path / "shard-000.h5", _arrays())
    m.add(ShardRecord(name="shard-000.h5", checksum=checksum, seeds=[0, 1], counts={"grasps": 500}))
    m.save(tmp_path)
    m2 = Manifest.load_or_create(tmp_path, cfg)
    assert m2.finished(tmp_path, "shard-000.h5")
    assert not m2.finished(tmp_path, "shard-001.h5")
    assert m2.totals() == {"grasps": 500}
    # A shard replaced by other content no longer counts as finished.
    write_shard(tmp_path / "shard-000.h5", _arrays(5))
    assert not m2.finished(tmp_path, "shard-000.h5")
    with pytest.raises(ValueError, match="another configuration"):
        Manifest.load_or_create(tmp_path, {"scene": "pile", "grasps_per_scene": 10})


def test_a_pinned_model_is_the_same_wherever_it_lies(tmp_path):
    # A posterior proposal names its model by path and pins it by sha256: another checkout resumes the dataset.
    prop = lambda path, sha: {"type": "mixture", "components": [{"type": "antipodal"},  # noqa: E731
                                                                 {"type": "posterior", "model": path, "sha256": sha}]}
    Manifest(config={"proposal": prop("/a/grasp6_r5", "ab12")}).save(tmp_path)
    assert Manifest.load_or_create(tmp_path, {"proposal": prop("/elsewhere/grasp6_r5", "ab12")}).config["proposal"] \
        == prop("/a/grasp6_r5", "ab12")
    with pytest.raises(ValueError, match="differs in: proposal"):
        Manifest.load_or_create(tmp_path, {"proposal": prop("/a/grasp6_r5", "cd34")})
    # without a pin the path is all there is, and it counts
    Manifest(config={"proposal": {"type": "posterior", "model": "/a/m"}}).save(tmp_path)
    with pytest.raises(ValueError, match="another configuration"):
        Manifest.load_or_create(tmp_path, {"proposal": {"type": "posterior", "model": "/b/m"}})


def test_object_arrays_must_hold_strings(tmp_path):
    with pytest.raises(TypeError, match="strings"):
        write_shard(tmp_path / "s.h5", {"bad": np.array([1, "a"], dtype=object)})


def test_a_manifest_listing_overlapping_shards_is_refused(tmp_path):
    cfg = {"scene": "packed", "grasps_per_scene": 10}
    Manifest.load_or_create(tmp_path, cfg).save(tmp_path)
    raw = json.loads((tmp_path / "manifest.json").read_text())
    raw["shards"] = {n: {"name": n, "checksum": "x", "seeds": s, "counts": {"scenes": s[1] - s[0]}}
                     for n, s in (("shard-a.h5", [0, 4]), ("shard-b.h5", [0, 8]), ("shard-c.h5", [8, 9]))}
    (tmp_path / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=r"shard-a\.h5.*shard-b\.h5.*seeds 0\.\.3"):
        Manifest.load_or_create(tmp_path, cfg)
    # Adding an overlapping record to a manifest in memory is refused the same way.
    m = Manifest(config=cfg)
    m.add(ShardRecord(name="shard-a.h5", checksum="x", seeds=[0, 4]))
    m.add(ShardRecord(name="shard-a.h5", checksum="y", seeds=[0, 4]))  # replacing a record is fine
    with pytest.raises(ValueError, match=r"shard-a\.h5.*shard-d\.h5"):
        m.add(ShardRecord(name="shard-d.h5", checksum="z", seeds=[3, 5]))


def test_temporary_files_of_another_writer_are_never_touched(tmp_path):
    # Fixed temporary names made two writers clobber (and then fail to rename) each other's files.
    other_shard_tmp = tmp_path / "s.h5.tmp"
    other_manifest_tmp = tmp_path / "manifest.json.tmp"
    other_shard_tmp.write_bytes(b"another writer's half-written shard")
    other_manifest_tmp.write_text("another writer's manifest")
    write_shard(tmp_path / "s.h5", _arrays())
    Manifest(config={"a": 1}).save(tmp_path)
    assert other_shard_tmp.read_bytes() == b"another writer's half-written shard"
    assert other_manifest_tmp.read_text() == "another writer's manifest"
    assert read_shard(tmp_path / "s.h5").arrays["h"].shape == (500, 7)
    assert json.loads((tmp_path / "manifest.json").read_text())["config"] == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json", "manifest.json.tmp", "s.h5", "s.h5.tmp"]
