"""A GraspModel may carry a fitted calibrator in its checkpoint: plan() reports calibrated p(S = 1 | h, obs).

Without one (a model of your own) nothing changes: the config has no ``calibrator``
key (so the pinned checksums hold) and the posterior returns the raw estimate itself.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from bayesgrasp.inference.calibration import IsotonicCalibrator, TemperatureCalibrator, calibrator_from_dict
from bayesgrasp.models import checkpoint
from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
from bayesgrasp.planning import GraspModel, GraspPosterior, plan

SMALL_RATIO = dict(feature_dim=8, resolution=16, reduced_dim=4, hidden=(16,))
OPTIONS = dict(n_prior=200, k=5, steps=5, n_alternatives=5)
MODELS = Path(checkpoint.__file__).parent  # the shipped models


def tiny_model(calibrator=None, *, labelled: bool = True) -> GraspModel:
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    ratio = grasp_ratio_ensemble(4, 2, seed=3, labelled=labelled, **SMALL_RATIO)
    return GraspModel(occ, ratio, 4, n_points=256, labelled=labelled, success_rate=None if labelled else 0.05,
                      calibrator=calibrator)


def cloud(seed: int = 0) -> np.ndarray:
    """A box of points standing on the table in the middle of the workspace."""
    g = np.random.default_rng(seed)
    c, h = np.array([0.15, 0.15, 0.04]), np.array([0.03, 0.02, 0.035])
    return (c + g.uniform(-1, 1, size=(512, 3)) * h).astype(np.float32)


def temperature(t: float, b: float) -> TemperatureCalibrator:
    return calibrator_from_dict({"kind": "temperature", "format_version": 1, "n_fit": 100, "temperature": t,
                                 "bias": b, "fit_bias": True, "eps": 1e-6})


@pytest.mark.parametrize("labelled", [True, False])
def test_plan_applies_the_stored_calibrator(tmp_path, labelled):
    raw_model = tiny_model(labelled=labelled)
    cal = temperature(2.5, -1.0)
    checkpoint.save(tiny_model(cal, labelled=labelled), tmp_path / "cal")
    model = checkpoint.load(tmp_path / "cal")
    assert isinstance(model.calibrator, TemperatureCalibrator)
    assert model.calibrator.to_dict() == cal.to_dict()
    raw = plan(cloud(), raw_model, generator=0, **OPTIONS)
    out = plan(cloud(), model, generator=0, **OPTIONS)
    # the calibrator changes the reported probability only, not the plan
    assert len(out.grasps) == len(raw.grasps) >= 1
    for a, b in zip(raw.grasps, out.grasps):
        assert np.array_equal(a.T_world_grasp, b.T_world_grasp) and a.log_posterior == b.log_posterior
    p_raw = np.array([g.success_probability for g in raw.grasps])
    p_cal = np.array([g.success_probability for g in out.grasps])
    assert np.allclose(p_cal, cal(p_raw), rtol=0, atol=1e-12)
    assert np.abs(p_cal - p_raw).max() > 1e-3


def test_without_a_calibrator_nothing_changes():
    model = tiny_model()
    assert model.calibrator is None and "calibrator" not in model.get_config()
    post = GraspPosterior.from_model(model, cloud(), rng=0)
    assert post.calibrator is None
    h = post.prior.sample((16,), generator=1)
    p = torch.rand(16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert post._calibrated(p) is p
    # the shipped models carry an isotonic map each, fitted on held-out simulated grasps
    # (models/README.md), under their pinned checksums
    for name in ("grasp4_r0", "grasp6_r0", "grasp6_r1"):
        meta = checkpoint.read_metadata(MODELS / name)
        assert meta["class"] == "GraspModel"
        assert meta["config"]["calibrator"]["kind"] == "isotonic" and meta["config"]["calibrator"]["n_fit"] >= 500
    # grasp6_r1 (the 6-DoF default until docs/BENCHMARKS.md 11.13) also maps the grasps plan() optimised
    # (issue 15, docs/BENCHMARKS.md 11.10):
    # fitted on >= 500 executed MAP grasps, it reports a raw 0.99 well below the general map's number
    meta = checkpoint.read_metadata(MODELS / "grasp6_r1")
    general = calibrator_from_dict(meta["config"]["calibrator"])
    optimum = calibrator_from_dict(meta["config"]["optimum_calibrator"])
    assert meta["config"]["optimum_calibrator"]["kind"] == "isotonic" and optimum.n_fit >= 500
    top = np.array([0.99])
    assert float(optimum(top)[0]) < float(general(top)[0]) - 0.05
    assert 0.5 < float(optimum(top)[0]) < 0.8
    # and a model given one reports g(raw) at the same h
    post.calibrator = IsotonicCalibrator().fit(np.linspace(0, 1, 40), np.arange(40) >= 20)
    rate = 0.3
    raw = GraspPosterior.from_model(model, cloud(), rng=0).success_probability(h, rate)
    assert torch.allclose(post.success_probability(h, rate), post.calibrator(raw), atol=0)


def test_the_checksum_covers_the_calibrator(tmp_path):
    checkpoint.save(tiny_model(temperature(2.0, 0.0)), tmp_path / "m")
    path = tmp_path / "m.json"
    meta = json.loads(path.read_text())
    assert meta["config"]["calibrator"]["temperature"] == 2.0
    meta["config"]["calibrator"]["temperature"] = 1.0
    path.write_text(json.dumps(meta))
    with pytest.raises(checkpoint.CheckpointError, match="config.calibrator"):
        checkpoint.load(tmp_path / "m")


def test_bad_calibrators_are_refused():
    with pytest.raises(TypeError, match="calibrator must be"):
        tiny_model(calibrator=0.5)
    with pytest.raises(ValueError, match="not fitted"):
        tiny_model(calibrator=TemperatureCalibrator())
    with pytest.raises(ValueError, match="unknown calibrator kind"):
        tiny_model(calibrator={"kind": "beta"})


@pytest.mark.parametrize("labelled", [True, False])
def test_scene_probability_is_the_prior_mean_of_the_calibrated_grasp_probabilities(labelled):
    # p(S = 1 | obs) reported beside the grasps must be the prior expectation of the per-grasp
    # numbers the user sees: with a calibrator, of the calibrated ones.
    model = tiny_model(temperature(2.5, -1.0), labelled=labelled)
    post = GraspPosterior.from_model(model, cloud(), rng=0)
    h = post.prior.sample((256,), generator=2)
    est = post.estimate_success_rate(samples=h)
    per_grasp = post.success_probability(h, est.success_rate)
    assert est.prior_mean == pytest.approx(float(per_grasp.mean()), abs=1e-12)
    post.calibrator = None
    raw = post.estimate_success_rate(samples=h)
    assert abs(raw.prior_mean - est.prior_mean) > 1e-3  # the calibrator moved both together


@pytest.mark.parametrize("labelled", [True, False])
def test_ensemble_spread_is_the_members_calibrated_probabilities(labelled):
    # Each member's p(S = 1 | h, obs) is formed like the ensemble's (same success rate, same
    # calibrator); plan() reports their standard deviation beside the ensemble's number.
    cal = temperature(2.5, -1.0)
    model = tiny_model(cal, labelled=labelled)
    post = GraspPosterior.from_model(model, cloud(), rng=0)
    h = post.prior.sample((32,), generator=4)
    members = post.member_success_probabilities(h, 0.2)
    assert members.shape == (2, 32) and bool(((members >= 0) & (members <= 1)).all())
    for k, m in enumerate(model.ratio.members):
        single = GraspModel(model.occupancy, m, 4, n_points=256, labelled=labelled,
                            success_rate=None if labelled else 0.05, calibrator=cal)
        one = GraspPosterior.from_model(single, cloud(), rng=0)
        assert one.member_success_probabilities(h, 0.2) is None  # a single ratio has no spread
        torch.testing.assert_close(members[k], one.success_probability(h, 0.2), rtol=1e-5, atol=1e-7)
    result = plan(cloud(), model, generator=0, **OPTIONS)
    hs = torch.stack([g.h for g in result.grasps])
    want = result.posterior.member_success_probabilities(hs, result.success_rate.success_rate).std(dim=0, unbiased=False)
    got = torch.tensor([g.success_probability_spread for g in result.grasps], dtype=want.dtype)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    assert bool((got >= 0).all())


def test_plan_reports_its_optimised_grasps_through_the_optimum_calibrator(tmp_path):
    # A model may carry a second map for the grasps an optimiser returned (the MAP's winner's
    # curse): plan()'s grasps go through it, every other probability through the general one.
    general, optimum = temperature(2.5, -1.0), temperature(0.5, 1.5)
    checkpoint.save(GraspModel(**{**_parts(), "calibrator": general, "optimum_calibrator": optimum}), tmp_path / "m")
    model = checkpoint.load(tmp_path / "m")
    assert model.optimum_calibrator.to_dict() == optimum.to_dict()
    raw = plan(cloud(), tiny_model(), generator=0, **OPTIONS)
    out = plan(cloud(), model, generator=0, **OPTIONS)
    p_raw = np.array([g.success_probability for g in raw.grasps])
    p_out = np.array([g.success_probability for g in out.grasps])
    assert np.allclose(p_out, optimum(p_raw), rtol=0, atol=1e-12)
    assert np.abs(p_out - general(p_raw)).max() > 1e-3
    # posterior samples and the scene's rate keep the general map
    hs = torch.stack([g.h for g in out.grasps])
    rate = out.success_rate.success_rate
    assert torch.allclose(out.posterior.success_probability(hs, rate),
                          torch.as_tensor(general(p_raw), dtype=torch.float64), atol=1e-12)
    assert torch.allclose(out.posterior.success_probability(hs, rate, optimised=True),
                          torch.as_tensor(p_out, dtype=torch.float64), atol=1e-12)
    # the checksum covers it
    meta = json.loads((tmp_path / "m.json").read_text())
    meta["config"]["optimum_calibrator"]["temperature"] = 1.0
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(checkpoint.CheckpointError, match="config.optimum_calibrator"):
        checkpoint.load(tmp_path / "m")


def test_a_model_without_an_optimum_calibrator_uses_its_general_one_for_plans():
    model = tiny_model(temperature(2.5, -1.0))
    assert model.optimum_calibrator is None and "optimum_calibrator" not in model.get_config()
    post = GraspPosterior.from_model(model, cloud(), rng=0)
    h = post.prior.sample((16,), generator=1)
    torch.testing.assert_close(post.success_probability(h, 0.3, optimised=True), post.success_probability(h, 0.3),
                               rtol=0, atol=0)


def _parts() -> dict:
    """The constructor arguments of :func:`tiny_model` (labelled), to add calibrators to."""
    m = tiny_model()
    return dict(occupancy=m.occupancy, ratio=m.ratio, dof=4, n_points=256, labelled=True, success_rate=None)
