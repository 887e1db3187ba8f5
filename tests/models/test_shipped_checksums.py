"""The shipped checkpoints: their JSONs' checksums are pinned, and an edited planning parameter is refused."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch

from bayesgrasp import models
from bayesgrasp.models import checkpoint
from bayesgrasp.models.checkpoint import CheckpointError


def _copy(name: str, folder: Path) -> Path:
    for ext in (".pt", ".json"):
        shutil.copy(models.MODELS_DIR / f"{name}{ext}", folder / f"{name}{ext}")
    return folder / name


def _forge(js: Path, **config: object) -> None:
    """Edit ``config`` and write a checksum matching the edit (a self-consistent replacement)."""
    meta = json.loads(js.read_text())
    meta["config"].update(config)
    meta = {k: v for k, v in meta.items() if k not in ("checksum", "checksum_parts")}
    meta["checksum"] = checkpoint.content_checksum(meta)
    js.write_text(json.dumps(meta, indent=2, sort_keys=True))


def test_every_shipped_json_carries_its_pinned_checksum() -> None:
    shipped = {p.stem for p in models.MODELS_DIR.glob("*.pt")}
    assert shipped == set(models.SHIPPED_CHECKSUMS)
    for name, pin in models.SHIPPED_CHECKSUMS.items():
        meta = checkpoint.read_metadata(models.MODELS_DIR / name)  # verifies its content against its checksum
        assert meta["format_version"] == checkpoint.FORMAT_VERSION
        assert meta["checksum"] == pin == models.pinned_checksum(models.MODELS_DIR / f"{name}.json")
        assert meta["sha256"] == hashlib.sha256((models.MODELS_DIR / f"{name}.pt").read_bytes()).hexdigest()
    assert models.DEFAULT_GRASP_NAME == {4: "grasp4_r9", 6: "grasp6_r7p"}
    assert models.DEFAULT_GRASP_CHECKSUM == {dof: models.SHIPPED_CHECKSUMS[name]
                                             for dof, name in models.DEFAULT_GRASP_NAME.items()}
    assert models.DEFAULT_OCCUPANCY_CHECKSUM == models.SHIPPED_CHECKSUMS["occupancy_default"]
    for dof in (4, 6):
        assert checkpoint.read_metadata(models.default_grasp_stem(dof))["sha256"] == models.DEFAULT_GRASP_SHA256[dof]


def test_an_edited_copy_of_a_shipped_grasp_model_is_refused(tmp_path) -> None:
    # The reproduction: a copy with a 0.5 m opening and a 20 cm fingertip offset.
    stem = _copy("grasp4_r0", tmp_path)
    js = stem.with_suffix(".json")
    meta = json.loads(js.read_text())
    assert (meta["config"]["max_opening"], meta["config"]["fingertip_offset"]) == (0.08, 0.05)
    meta["config"].update(max_opening=0.5, fingertip_offset=0.2)
    js.write_text(json.dumps(meta, indent=2, sort_keys=True))
    with pytest.raises(CheckpointError, match="changed: config.fingertip_offset, config.max_opening") as err:
        models.load_grasp_model(4, stem)
    assert str(js) in str(err.value)
    # An untouched copy loads, with the shipped values.
    stem = _copy("grasp4_r0", tmp_path)
    assert models.load_grasp_model(4, stem).max_opening == 0.08


def test_a_consistently_reforged_shipped_json_fails_the_pin(tmp_path, monkeypatch) -> None:
    # A JSON edited and re-checksummed (so it passes its own check) is still not the shipped file.
    stem = _copy("grasp4_r9", tmp_path)  # the 4-DoF default
    _forge(stem.with_suffix(".json"), max_opening=0.5)
    assert checkpoint.load(stem).max_opening == 0.5  # outside the models folder: only its own checksum
    monkeypatch.setattr(models, "MODELS_DIR", tmp_path)
    monkeypatch.setattr(models, "default_grasp_stem", lambda dof: tmp_path / models.DEFAULT_GRASP_NAME[dof])
    with pytest.raises(CheckpointError, match=r"grasp4_r9\.json has checksum .*bayesgrasp pins"):
        models.load_default_grasp_model(4)
    # checkpoint.load itself holds a checkpoint in the models folder to its pin (e.g. the segmenter's loader)
    with pytest.raises(CheckpointError, match=r"grasp4_r9\.json records checksum .*pins"):
        checkpoint.load(stem)


def test_an_edited_shipped_occupancy_json_is_refused(tmp_path, monkeypatch) -> None:
    stem = _copy("occupancy_default", tmp_path)
    monkeypatch.setattr(models, "DEFAULT_OCCUPANCY_STEM", stem)
    assert not models.load_default_occupancy().training
    js = stem.with_suffix(".json")
    meta = json.loads(js.read_text())
    meta["config"]["high"] = [0.6, 0.6, 0.6]  # same weights, a workspace twice as large
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"occupancy_default\.json was changed .*changed: config\.high\)"):
        models.load_default_occupancy()
    _forge(js, high=[0.6, 0.6, 0.6])
    with pytest.raises(CheckpointError, match="bayesgrasp pins"):
        models.load_default_occupancy()


def test_shipped_6dof_models_load_by_name_and_are_pinned() -> None:
    m = models.load_grasp_model(6, "grasp6_r7p")
    assert int(m.dof) == 6
    # the 6-DoF default is the product of round 7's two classifiers (docs/BENCHMARKS.md 11.20); the earlier
    # defaults stay loadable by name, and the generic name grasp6_default (the first model's old file name)
    # means the default
    assert models.default_grasp_stem(6) == models.MODELS_DIR / "grasp6_r7p"
    for earlier in ("grasp6_r0", "grasp6_r1", "grasp6_r3", "grasp6_r5", "grasp6_r7", "grasp6_r7c"):
        assert checkpoint.read_metadata(models.MODELS_DIR / earlier)["sha256"] != models.DEFAULT_GRASP_SHA256[6]
    r0, r1, r3, r5, r7, r7c = (models.load_grasp_model(6, name) for name in
                               ("grasp6_r0", "grasp6_r1", "grasp6_r3", "grasp6_r5", "grasp6_r7", "grasp6_r7c"))
    default = models.load_grasp_model(6, "grasp6_default")
    same = lambda a, b: a.state_dict().keys() == b.state_dict().keys() and all(  # noqa: E731
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert same(default, m) and not any(same(earlier, m) for earlier in (r0, r1, r3, r5, r7, r7c))
    assert same(models.load_default_grasp_model(6), m)
    assert default.approach_kappa == 2.0 and default.ratio.combine == "mean_log" and r1.approach_kappa == 0.0
    assert len(m.ratio.members) == 10 and m.optimum_calibrator is not None
    assert r3.ratio.combine == "mean_ratio" and r5.ratio.combine == "min" == r7.ratio.combine == r7c.ratio.combine
    # The product holds the two models' members, in order, and reads the scene through their (one) encoder.
    pairs = zip(m.ratio.members, [*r7.ratio.members, *r7c.ratio.members], strict=True)
    assert all(same(a, b) for a, b in pairs) and same(m.occupancy, r7.occupancy) and same(r7.occupancy, r7c.occupancy)
    # round 7 reads the scene through its own encoder (retrained on the standard training objects), the
    # earlier models through the shipped occupancy network
    occ = models.load_default_occupancy()
    assert same(r5.occupancy, occ) and not same(m.occupancy, occ)
    with pytest.raises(ValueError, match="6-DoF grasp model, 4-DoF needed"):
        models.load_grasp_model(4, "grasp6_r1")
    with pytest.raises(FileNotFoundError):
        models.load_grasp_model(6, "grasp6_r2")  # not shipped, no such path


def test_shipped_classifier_model_carries_its_approach_prior_and_calibrators() -> None:
    m = models.load_grasp_model(6, "grasp6_r3")
    assert int(m.dof) == 6 and m.approach_kappa == 2.0
    assert m.ratio.member_output == "logit" and m.ratio.log_base_rate < 0
    assert m.optimum_calibrator is not None
    meta = json.loads((models.MODELS_DIR / "grasp6_r3.json").read_text())
    assert meta["checksum"] == models.SHIPPED_CHECKSUMS["grasp6_r3"]
    assert meta["config"]["approach_kappa"] == 2.0


def test_shipped_4dof_models_load_by_name_and_the_generic_name_means_the_default() -> None:
    # grasp4_r9 is the 4-DoF default since docs/BENCHMARKS.md 11.22; the first model's file was grasp4_default,
    # a name that now means the default, as grasp6_default does; the first model stays loadable as grasp4_r0
    m = models.load_grasp_model(4, "grasp4_r9")
    old = models.load_grasp_model(4, "grasp4_r0")
    generic = models.load_grasp_model(4, "grasp4_default")
    assert models.default_grasp_stem(4) == models.MODELS_DIR / "grasp4_r9"
    assert not (models.MODELS_DIR / "grasp4_default.json").exists()
    same = lambda a, b: a.state_dict().keys() == b.state_dict().keys() and all(  # noqa: E731
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert same(generic, m) and not same(old, m)
    # the new default plans its optimised grasps through its own optimum calibrator; the first one had a general map
    assert m.optimum_calibrator is not None and old.calibrator is not None
    assert models.SHIPPED_AMORTISED_HEADS["amortised4_r9"] == "grasp4_r9"
    assert models.SHIPPED_AMORTISED_HEADS["amortised4_r0"] == "grasp4_r0"
