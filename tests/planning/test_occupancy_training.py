"""Occupancy training on dataset-engine scenes: adapter, training, evaluation, shipped checkpoint."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from bayesgrasp.cli import main
from bayesgrasp.data.generation import load_config
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.models.checkpoint import CheckpointError, load
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
from bayesgrasp.perception.occupancy_fit import occupancy_iou
from bayesgrasp.perception.occupancy_synthetic import SyntheticOccupancyData
from bayesgrasp.planning.occupancy_training import (
    EngineOccupancyData,
    evaluate_occupancy,
    train_occupancy_on_engine,
)

# Seeds of fresh scenes: disjoint from the shipped checkpoint's training (0..255) and
# held-out (1000000..1000031) seeds, see src/bayesgrasp/models/README.md.
FRESH_TRAIN_SEED = 7_000_000
FRESH_HELDOUT_SEED = 8_000_000
SMALL_NET = {"feature_dim": 16, "resolution": 32, "hidden": 16, "unet_channels": [16, 32], "decoder_hidden": 16}
# Small enough to fit a few scenes in seconds; absolute positions (not the default, translation-
# equivariant local inputs) let it leave the all-free optimum within a few dozen steps.
FAST_NET = {"feature_dim": 16, "resolution": 32, "hidden": 32, "unet_channels": [16, 32], "decoder_hidden": 32,
            "decoder_blocks": 2, "point_input": "global", "use_position": True}


@pytest.fixture(scope="module")
def train_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("occ_train")
    run_generation(load_config("occupancy"), out, n_scenes=4, grasps_per_scene=0, shard_size=2,
                   seed_offset=FRESH_TRAIN_SEED)
    return out


@pytest.fixture(scope="module")
def heldout_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("occ_heldout")
    run_generation(load_config("occupancy"), out, n_scenes=2, grasps_per_scene=0, shard_size=2,
                   seed_offset=FRESH_HELDOUT_SEED)
    return out


def test_adapter_items_are_points_queries_labels(train_folder) -> None:
    data = EngineOccupancyData(train_folder)
    assert len(data) == 4
    assert data.scene_seeds.tolist() == list(range(FRESH_TRAIN_SEED, FRESH_TRAIN_SEED + 4))
    points, queries, labels = data[3]
    assert points.shape == (2048, 3) and queries.shape == (4096, 3) and labels.shape == (4096,)
    assert points.dtype == queries.dtype == labels.dtype == torch.float32
    assert set(labels.unique().tolist()) <= {0.0, 1.0}
    # The observation lives in the 0.3 m workspace cube, above the table top.
    assert float(data.points.min()) >= 0.0 and float(data.points.max()) <= 0.3
    assert float(data.points[..., 2].min()) > 0.045
    # Occupied samples exist in every scene but are a minority (half the queries are uniform).
    frac = data.labels.mean(-1)
    assert bool((frac > 0.0).all()) and bool((frac < 0.5).all())
    assert data.occupied_fraction == pytest.approx(float(frac.mean()))


def test_adapter_rejects_duplicate_scenes_and_missing_arrays(train_folder, tmp_path) -> None:
    with pytest.raises(ValueError, match="share scene seeds"):
        EngineOccupancyData([train_folder, train_folder])
    no_occ = {"name": "no_occ", "scene": {"kind": "packed", "objects": "blocks", "n_objects": 1},
              "camera": {"preset": "benchmark", "scale": 0.1}, "point_cloud": {"n_points": 32},
              "proposal": {"type": "uniform"}}
    run_generation(load_config(no_occ), tmp_path, n_scenes=1, grasps_per_scene=0, seed_offset=3)
    with pytest.raises(ValueError, match="occ_points"):
        EngineOccupancyData(tmp_path)
    with pytest.raises(FileNotFoundError):
        EngineOccupancyData(tmp_path / "nothing")


def test_evaluation_matches_definitions_and_baselines() -> None:
    gen = torch.Generator().manual_seed(0)
    labels = (torch.rand(3, 50, generator=gen) < 0.3).float()
    labels[2] = 0.0  # a scene without occupied samples: all-free scores IoU 1 there
    data = SyntheticOccupancyData(torch.rand(3, 64, 3, generator=gen) * 0.3,
                                  torch.rand(3, 50, 3, generator=gen) * 0.3, labels, [[], [], []])
    net = ConvOccupancyNetwork(**SMALL_NET, init_seed=1)
    ev = evaluate_occupancy(net, data, batch_size=2)
    with torch.no_grad():
        prob = net.occupancy(net.encode(data.points), data.queries)
    assert ev.per_scene_iou == pytest.approx(occupancy_iou(prob, labels).tolist())
    assert ev.accuracy == pytest.approx(float(((prob > 0.5) == (labels > 0.5)).float().mean()))
    frac = float(labels.mean())
    assert ev.occupied_fraction == pytest.approx(frac) and ev.accuracy_all_free == pytest.approx(1 - frac)
    assert ev.accuracy_all_occupied == pytest.approx(frac)
    # All-occupied IoU of a scene is its occupied share (0 for the scene without occupied samples).
    per_scene = labels.mean(-1)
    assert ev.iou_all_occupied == pytest.approx(float(per_scene.mean()))
    assert ev.iou_all_free == pytest.approx(1 / 3)
    # The batch size only splits the work.
    assert evaluate_occupancy(net, data, batch_size=3).per_scene_iou == pytest.approx(ev.per_scene_iou)
    with pytest.raises(ValueError, match="threshold"):
        evaluate_occupancy(net, data, threshold=1.5)


def _constant_bce(frac: float) -> float:
    """BCE of the best constant prediction (the occupied share): the entropy of the labels."""
    return -(frac * math.log(frac) + (1 - frac) * math.log(1 - frac))


def test_short_training_learns_beyond_a_constant_and_checkpoints(train_folder, heldout_folder, tmp_path) -> None:
    train, heldout = EngineOccupancyData(train_folder), EngineOccupancyData(heldout_folder)
    before = evaluate_occupancy(ConvOccupancyNetwork(**FAST_NET, init_seed=0), train)
    result = train_occupancy_on_engine(train, steps=60, seed=0, validation=heldout, out=tmp_path / "net",
                                       net_config=FAST_NET, batch_size=2, lr=5e-3, eval_every=30)
    assert [s for s, _ in result.validation] == [30, 60]
    # 60 steps fit the 4 training scenes better than any constant occupancy probability can;
    # thresholded IoU above the baselines takes longer (the slow tests; the shipped model).
    after = evaluate_occupancy(result.net, train)
    assert np.mean(result.losses[-10:]) < np.mean(result.losses[:5])
    assert after.bce < _constant_bce(after.occupied_fraction) - 0.03 < before.bce
    # The checkpoint rebuilds the same network; the report names the data and the checksum.
    loaded = load(tmp_path / "net")
    p, q, _ = heldout[0]
    with torch.no_grad():
        assert torch.equal(loaded(p[None], q[None]), result.net(p[None], q[None]))
    report = json.loads((tmp_path / "net.train.json").read_text())
    meta = json.loads((tmp_path / "net.json").read_text())
    assert report["sha256"] == meta["sha256"] and report["train_scenes"] == 4 and report["steps"] == 60
    assert report["validation"][-1]["iou"] == pytest.approx(result.validation[-1][1].iou)


def test_same_seed_gives_identical_weights(train_folder) -> None:
    train = EngineOccupancyData(train_folder)
    runs = [train_occupancy_on_engine(train, steps=3, seed=s, net_config=SMALL_NET, batch_size=2).net
            for s in (5, 5, 6)]
    a, b, c = (r.state_dict() for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_validation_must_not_share_training_seeds(train_folder) -> None:
    data = EngineOccupancyData(train_folder)
    with pytest.raises(ValueError, match="never used for training"):
        train_occupancy_on_engine(data, steps=1, seed=0, validation=data, net_config=SMALL_NET)
    with pytest.raises(TypeError, match="seed"):
        train_occupancy_on_engine(data, steps=1, seed=0.5, net_config=SMALL_NET)  # type: ignore[arg-type]


def test_cli_trains_and_writes_a_checkpoint(train_folder, heldout_folder, tmp_path, capsys) -> None:
    out = tmp_path / "cli_net"
    rc = main(["train-occupancy", "--data", str(train_folder), "--val", str(heldout_folder), "--out", str(out),
               "--steps", "1", "--batch-size", "1", "--seed", "0", "--no-progress"])
    assert rc == 0
    assert (tmp_path / "cli_net.pt").is_file() and (tmp_path / "cli_net.train.json").is_file()
    assert "held-out IoU" in capsys.readouterr().out
    rc = main(["train-occupancy", "--data", str(train_folder), "--val", str(train_folder), "--out", str(out),
               "--steps", "1"])
    assert rc == 2 and "never used for training" in capsys.readouterr().err


# ---------------------------------------------------------------- the shipped checkpoint


def test_shipped_checkpoint_is_small_float32_and_pinned() -> None:
    import hashlib

    from bayesgrasp import models

    pt = models.DEFAULT_OCCUPANCY_STEM.with_name("occupancy_default.pt")
    assert pt.stat().st_size < 2 * 1024 * 1024
    assert hashlib.sha256(pt.read_bytes()).hexdigest() == models.DEFAULT_OCCUPANCY_SHA256
    net = models.load_default_occupancy()
    assert isinstance(net, ConvOccupancyNetwork) and not net.training
    assert {p.dtype for p in net.parameters()} == {torch.float32}


def test_shipped_checkpoint_rejects_a_tampered_file(tmp_path, monkeypatch) -> None:
    from bayesgrasp import models

    for suffix in (".pt", ".json"):
        shutil.copy(models.DEFAULT_OCCUPANCY_STEM.with_name("occupancy_default" + suffix), tmp_path)
    raw = bytearray((tmp_path / "occupancy_default.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "occupancy_default.pt").write_bytes(bytes(raw))
    monkeypatch.setattr(models, "DEFAULT_OCCUPANCY_STEM", tmp_path / "occupancy_default")
    with pytest.raises(CheckpointError, match="sha256"):
        models.load_default_occupancy()


def test_shipped_checkpoint_beats_trivial_baselines_on_fresh_scenes(heldout_folder) -> None:
    from bayesgrasp.models import load_default_occupancy

    ev = evaluate_occupancy(load_default_occupancy(), EngineOccupancyData(heldout_folder))
    # Held-out IoU of the shipped model is 0.46 over 32 scenes (docs/BENCHMARKS.md (section 4)), per scene
    # 0.18-0.72; the all-occupied prediction scores ~0.12, the all-free one 0.
    assert ev.iou > ev.iou_all_occupied + 0.15
    assert ev.iou > ev.iou_all_free + 0.25
    assert ev.accuracy > ev.accuracy_all_free + 0.01


@pytest.mark.slow
def test_shipped_checkpoint_on_more_fresh_scenes(tmp_path) -> None:
    from bayesgrasp.models import load_default_occupancy

    run_generation(load_config("occupancy"), tmp_path, n_scenes=16, grasps_per_scene=0,
                   seed_offset=FRESH_HELDOUT_SEED + 100)
    ev = evaluate_occupancy(load_default_occupancy(), EngineOccupancyData(tmp_path))
    assert ev.iou > 0.35 and ev.iou > ev.iou_all_occupied + 0.2
    assert ev.accuracy > ev.accuracy_all_free + 0.02
    # No fresh scene is missed altogether.
    assert min(ev.per_scene_iou) > 0.05


@pytest.mark.slow
def test_longer_training_generalises_to_held_out_scenes(tmp_path) -> None:
    train_dir, held_dir = tmp_path / "train", tmp_path / "held"
    run_generation(load_config("occupancy"), train_dir, n_scenes=24, grasps_per_scene=0,
                   seed_offset=FRESH_TRAIN_SEED + 100)
    run_generation(load_config("occupancy"), held_dir, n_scenes=8, grasps_per_scene=0,
                   seed_offset=FRESH_HELDOUT_SEED + 200)
    train = EngineOccupancyData(train_dir)
    # The shipped recipe (default network, lr 1e-3) at 1/6 of its budget (400 steps of 4 scenes).
    result = train_occupancy_on_engine(train, steps=400, seed=1, validation=EngineOccupancyData(held_dir),
                                       batch_size=4, lr=1e-3, eval_every=200)
    ev = result.validation[-1][1]
    assert ev.iou > ev.iou_all_occupied + 0.1 and ev.accuracy > ev.accuracy_all_free
    fit = evaluate_occupancy(result.net, train)
    assert fit.iou > fit.iou_all_occupied + 0.15
