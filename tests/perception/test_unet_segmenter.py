"""U-Net depth segmenter: shapes, probabilities, input checks, a short training run on
rendered scenes, and the shipped checkpoint on fresh held-out simulated scenes."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from bayesgrasp.models import checkpoint
from bayesgrasp.perception import unet_segmenter
from bayesgrasp.perception.segmenter_data import SegmentationData, render_segmentation_data
from bayesgrasp.perception.segmenter_evaluation import evaluate_segmenters, mask_iou, plane_cluster_mask
from bayesgrasp.perception.segmenter_training import train_segmenter
from bayesgrasp.perception.unet_segmenter import UNetSegmenter, _encode, default_checkpoint_path, load_default_segmenter

#: Held-out IoU floors of the shipped checkpoint (measured means on 100 held-out images:
#: 0.973 clean, 0.952 dex, smallest 0.76; see docs/BENCHMARKS.md (section 4)), less a margin.
SHIPPED_MEAN_IOU_FLOOR = {"none": 0.9, "dex": 0.85}
SHIPPED_MIN_IOU_FLOOR = 0.7


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def train_data() -> SegmentationData:
    # Three scenes of the training object set, four views each, all noise models.
    return render_segmentation_data(3, 7, views_per_scene=4)


@pytest.fixture(scope="module")
def heldout_dex() -> SegmentationData:
    # Two fresh scenes: unseen object set and seeds, dex noise, one view each.
    return render_segmentation_data(2, 12345, views_per_scene=1, object_set="random_urdfs_test",
                                    noise=("dex",))


def test_forward_and_probability_shapes() -> None:
    net = UNetSegmenter(seed=0)
    x = torch.randn(2, 3, 120, 160)
    assert net(x).shape == (2, 120, 160)
    depth = np.full((480, 640), 0.6, dtype=np.float32)
    depth[100:200, 300:400] = 0.55  # a box on the table
    depth[:5] = np.nan  # missing rows
    prob = net.predict_proba(depth)
    assert prob.shape == (480, 640) and prob.dtype == torch.float32
    assert bool(((prob >= 0) & (prob <= 1)).all())
    mask = net.segment(depth)
    assert mask.shape == (480, 640) and mask.dtype == np.bool_
    assert not mask[:5].any(), "missing pixels have no point: never object"
    batch = net.predict_proba(np.stack([depth, depth]))
    assert batch.shape == (2, 480, 640)
    torch.testing.assert_close(batch[1], prob)


def test_float64_model_runs_in_float64() -> None:
    net = UNetSegmenter(seed=0).double()
    depth = np.full((60, 80), 0.6, dtype=np.float32)
    depth[20:40, 30:50] = 0.55
    x = net.encode(depth)
    assert x.dtype == torch.float64
    prob = net.predict_proba(depth)
    torch.testing.assert_close(prob, UNetSegmenter(seed=0).predict_proba(depth), atol=1e-4, rtol=0)


def test_weights_are_seeded() -> None:
    a, b, c = UNetSegmenter(seed=0), UNetSegmenter(seed=0), UNetSegmenter(seed=1)
    x = torch.randn(1, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a(x), b(x))
    assert not torch.allclose(a(x), c(x))


def test_bad_input_is_refused() -> None:
    net = UNetSegmenter()
    depth = np.full((120, 160), 0.6, dtype=np.float32)
    with pytest.raises(ValueError, match="millimetres"):
        net.segment(depth * 1000.0)  # mm passed as metres
    with pytest.raises(ValueError, match="no valid pixel"):
        net.segment(np.full((120, 160), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="empty"):
        net.segment(np.zeros((0, 160), dtype=np.float32))
    with pytest.raises(TypeError, match="integer"):
        net.segment((depth * 1000).astype(np.uint16))
    with pytest.raises(ValueError, match="threshold"):
        net.segment(depth, threshold=1.5)
    with pytest.raises(ValueError, match="x must be"):
        net(torch.zeros(1, 2, 32, 32))
    with pytest.raises(ValueError, match="divisible"):
        UNetSegmenter(input_size=(100, 150))
    with pytest.raises(ValueError, match="depth_range"):
        UNetSegmenter(depth_range=(1.0, 0.5))


def test_encoding_ignores_missing_pixels_when_resampling() -> None:
    d = torch.full((1, 240, 320), 0.7)
    d[0, ::2, ::2] = float("nan")  # a quarter of the pixels missing, spread out
    x = _encode(d, (120, 160), (0.2, 1.2))
    assert x.shape == (1, 3, 120, 160)
    # Missing pixels must not pull the averaged depth towards 0.
    torch.testing.assert_close(x[0, 0], torch.full((120, 160), 0.5))
    torch.testing.assert_close(x[0, 1], torch.zeros(120, 160))
    assert bool((x[0, 2] == 1).all())


def test_mask_iou_known_answers() -> None:
    a = np.zeros((4, 4), bool)
    b = a.copy()
    assert mask_iou(a, b) == 1.0
    a[0, :2] = True
    b[0, 1:3] = True
    assert mask_iou(a, b) == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="same shape"):
        mask_iou(a, np.zeros((3, 4), bool))


def test_rendered_labels_come_from_the_object_mask(train_data: SegmentationData) -> None:
    assert train_data.depth.shape == (12, 120, 160) and train_data.depth.dtype == np.float32
    assert set(train_data.noise) == {"none", "dex", "kinect"}
    # Labels mark only observed pixels, and every image sees some object.
    assert not (train_data.mask & ~np.isfinite(train_data.depth)).any()
    assert (train_data.mask.reshape(12, -1).sum(1) > 0).all()
    # Object pixels stand above the table: nearer than the table around them.
    clean = train_data.noise == "none"
    d, m = train_data.depth[clean], train_data.mask[clean]
    assert np.nanmedian(d[m]) < np.nanmedian(d[~m])
    again = render_segmentation_data(1, 7, views_per_scene=4)
    np.testing.assert_array_equal(again.depth, train_data.depth[:4])
    np.testing.assert_array_equal(again.mask, train_data.mask[:4])


def test_short_training_beats_trivial_baselines(train_data: SegmentationData) -> None:
    # A narrow net keeps this under ~15 s of CPU; the shipped one is wider.
    net0 = UNetSegmenter(base_channels=4, levels=2, seed=0)
    before = evaluate_segmenters(net0, train_data, plane_rng=None)["unet_iou"].mean()
    net, log = train_segmenter(train_data, steps=40, batch_size=6, lr=5e-3, seed=0,
                               model=UNetSegmenter(base_channels=4, levels=2, seed=0), crop=None)
    assert log.steps == 40 and np.isfinite(log.loss).all()
    assert np.mean(log.loss[-10:]) < np.mean(log.loss[:10])
    after = evaluate_segmenters(net, train_data, plane_rng=None)["unet_iou"].mean()
    # All-background scores IoU 0; all-observed-pixels scores the object fraction.
    all_valid = np.mean([mask_iou(np.isfinite(d), m) for d, m in zip(train_data.depth, train_data.mask)])
    assert after > max(all_valid, before) + 0.05, (after, before, all_valid)


def test_checkpoint_roundtrip_and_tamper_detection(tmp_path, train_data: SegmentationData) -> None:
    net = UNetSegmenter(seed=3)
    checkpoint.save(net, tmp_path / "seg")
    back = checkpoint.load(tmp_path / "seg")
    assert isinstance(back, UNetSegmenter) and back.get_config() == net.get_config()
    torch.testing.assert_close(back.predict_proba(train_data.depth[0]), net.predict_proba(train_data.depth[0]))
    raw = bytearray((tmp_path / "seg.pt").read_bytes())
    raw[-20] ^= 0xFF
    (tmp_path / "seg.pt").write_bytes(bytes(raw))
    with pytest.raises(checkpoint.CheckpointError, match="checksum"):
        checkpoint.load(tmp_path / "seg")


def test_shipped_checkpoint_segments_heldout_dex_scenes(tmp_path, heldout_dex: SegmentationData) -> None:
    stem = default_checkpoint_path()
    pt, meta_path = stem.with_name(stem.name + ".pt"), stem.with_name(stem.name + ".json")
    assert pt.stat().st_size < 1_000_000
    meta = json.loads(meta_path.read_text())
    assert meta["class"] == "UNetSegmenter"
    model = load_default_segmenter()
    assert all(p.dtype == torch.float32 for p in model.parameters())
    res = evaluate_segmenters(model, heldout_dex, plane_rng=0)
    assert res["unet_iou"].mean() > SHIPPED_MEAN_IOU_FLOOR["dex"], res
    assert res["unet_iou"].min() > SHIPPED_MIN_IOU_FLOOR, res
    # ... and beats the geometric segmenter on the same images.
    assert res["unet_iou"].mean() > res["plane_iou"].mean(), res
    # The loader verifies the recorded checksum: a modified copy is refused.
    shutil.copy(pt, tmp_path / "c.pt")
    shutil.copy(meta_path, tmp_path / "c.json")
    with open(tmp_path / "c.pt", "ab") as f:
        f.write(b"\0")
    with pytest.raises(checkpoint.CheckpointError, match="checksum"):
        checkpoint.load(tmp_path / "c")


def test_plane_cluster_baseline_finds_objects(train_data: SegmentationData) -> None:
    i = int(np.flatnonzero(train_data.noise == "none")[0])
    base = plane_cluster_mask(train_data.depth[i], train_data.K, train_data.T_world_camera[i], rng=0)
    assert base.shape == train_data.mask[i].shape
    assert mask_iou(base, train_data.mask[i]) > 0.5


@pytest.mark.slow
def test_shipped_checkpoint_on_many_heldout_scenes() -> None:
    model = load_default_segmenter()
    for noise, floor in SHIPPED_MEAN_IOU_FLOOR.items():
        data = render_segmentation_data(10, 999, views_per_scene=2, object_set="random_urdfs_test",
                                        noise=(noise,))
        res = evaluate_segmenters(model, data, plane_rng=None)
        assert res["unet_iou"].mean() > floor, (noise, res["unet_iou"].mean())


def test_moved_names_keep_their_old_import_path():
    """The split kept ``bayesgrasp.perception.unet_segmenter.<name>`` working: the same objects."""
    assert unet_segmenter.train_segmenter is train_segmenter
    assert unet_segmenter.render_segmentation_data is render_segmentation_data
    assert unet_segmenter.SegmentationData is SegmentationData
    assert unet_segmenter.evaluate_segmenters is evaluate_segmenters
    with pytest.raises(AttributeError):
        unet_segmenter.no_such_name  # noqa: B018
