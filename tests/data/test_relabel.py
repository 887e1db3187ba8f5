"""Relabelling for the benchmark's execution equals generating with it; resumable; refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bayesgrasp.data.generation import load_config, reason_names
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.data.relabel import relabel_dataset
from bayesgrasp.data.storage import read_shard

# Surface proposals on packed blocks: many approaches touch a neighbour (contact_on_approach).
RUN = {"n_scenes": 2, "grasps_per_scene": 24, "shard_size": 1, "seed_offset": 40}
_OUTCOMES = ("label", "width", "reason", "valid", "n_steps")


def _config(tiny_generation_config: dict, abort: bool) -> dict:
    cfg = json.loads(json.dumps(tiny_generation_config))
    cfg["scene"]["n_objects"] = 4
    cfg["proposal"] = {"type": "surface"}
    cfg["lift"] = {"abort_on_contact": abort}
    return load_config(cfg)


@pytest.fixture(scope="module")
def strict(tiny_generation_config, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("strict")
    run_generation(_config(tiny_generation_config, True), out, **RUN)
    return out


@pytest.fixture(scope="module")
def relabelled(strict, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("relabelled") / "c"
    relabel_dataset(strict, out)
    return out


def test_relabelling_equals_generating_with_contact_allowed(tiny_generation_config, strict, relabelled,
                                                            tmp_path) -> None:
    lenient = tmp_path / "lenient"
    run_generation(_config(tiny_generation_config, False), lenient, **RUN)
    touch = reason_names().index("contact_on_approach")
    n_touch = 0
    for name in json.loads((strict / "manifest.json").read_text())["shards"]:
        a, b, c = (read_shard(p / name).arrays for p in (strict, relabelled, lenient))
        n_touch += int((a["reason"] == touch).sum())
        assert sorted(b) == sorted(a)
        for k in a:
            # Every outcome as generation with the benchmark's execution gives it...
            np.testing.assert_array_equal(b[k], c[k] if k in _OUTCOMES else a[k], err_msg=f"{name}:{k}")
        # ... which differs from the source exactly on the rows that touched on the approach.
        changed = (a["reason"] != b["reason"]) | (a["label"] != b["label"])
        assert not changed[a["reason"] != touch].any()
        assert not (b["reason"] == touch).any()
    assert n_touch >= 3, "the fixture must have contact-on-approach rows to replay"


def test_manifest_records_the_source_and_the_new_lift(strict, relabelled) -> None:
    src = json.loads((strict / "manifest.json").read_text())
    out = json.loads((relabelled / "manifest.json").read_text())
    assert out["config"]["generation"]["lift"]["abort_on_contact"] is False
    assert out["config"]["relabelled_from"]["shards"] == {k: v["checksum"] for k, v in src["shards"].items()}
    assert out["summary"]["grasps"] == src["summary"]["grasps"]
    assert out["summary"]["positives"] >= src["summary"]["positives"]  # a contact never turns a success to a failure
    touch = reason_names().index("contact_on_approach")
    for name, rec in out["shards"].items():
        a, b = read_shard(strict / name).arrays, read_shard(relabelled / name).arrays
        # every touching row replayed, the new successes counted, the steps those of the replays
        assert rec["counts"]["relabel_replayed"] == int((a["reason"] == touch).sum())
        assert rec["counts"]["relabel_flipped"] == int(b["label"].sum() - a["label"].sum())
        assert rec["counts"]["physics_steps"] == int(b["n_steps"].sum())
        assert "relabel" in rec["timings"] and rec["seeds"] == src["shards"][name]["seeds"]
    assert out["summary"]["of_source_shards"] == len(src["shards"])


def test_a_rerun_resumes_and_a_damaged_shard_is_redone(strict, relabelled, tmp_path) -> None:
    again = relabel_dataset(strict, relabelled)
    assert again.shards_relabelled == 0 and again.shards_total == RUN["n_scenes"]
    out = tmp_path / "c"
    first = relabel_dataset(strict, out)
    name = sorted(json.loads((out / "manifest.json").read_text())["shards"])[0]
    (out / name).write_bytes(b"damaged")
    redo = relabel_dataset(strict, out)
    assert redo.shards_relabelled == 1 and redo.positives == first.positives


def test_refusals(strict, relabelled, tiny_generation_config, tmp_path) -> None:
    with pytest.raises(ValueError, match="already relabelled"):
        relabel_dataset(relabelled, tmp_path / "twice")
    with pytest.raises(ValueError, match="new folder"):
        relabel_dataset(strict, strict)
    with pytest.raises(FileNotFoundError):
        relabel_dataset(tmp_path / "nothing", tmp_path / "out")
    lenient = tmp_path / "lenient"
    run_generation(_config(tiny_generation_config, False), lenient, **{**RUN, "n_scenes": 1})
    with pytest.raises(ValueError, match="nothing to relabel"):
        relabel_dataset(lenient, tmp_path / "out2")
    # generate does not grow a relabelled folder as if it were its own
    with pytest.raises(ValueError, match="another configuration"):
        run_generation(_config(tiny_generation_config, False), relabelled, **RUN)


def test_workers_write_what_one_process_writes(strict, relabelled, tmp_path) -> None:
    seen: list[tuple[str, int, int]] = []
    two = relabel_dataset(strict, tmp_path / "two", workers=2, progress=lambda *a: seen.append(a))
    assert two.shards_relabelled == two.shards_total == RUN["n_scenes"]
    assert sorted(n for n, _, _ in seen) == sorted(json.loads((relabelled / "manifest.json").read_text())["shards"])
    assert [d for _, d, _ in seen] == [1, 2] and all(t == RUN["n_scenes"] for _, _, t in seen)
    for name in json.loads((relabelled / "manifest.json").read_text())["shards"]:
        a, b = read_shard(relabelled / name).arrays, read_shard(tmp_path / "two" / name).arrays
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    m1 = json.loads((relabelled / "manifest.json").read_text())
    m2 = json.loads((tmp_path / "two" / "manifest.json").read_text())
    assert {k: v["counts"] for k, v in m1["shards"].items()} == {k: v["counts"] for k, v in m2["shards"].items()}
    with pytest.raises(ValueError, match="workers"):
        relabel_dataset(strict, tmp_path / "zero", workers=0)
