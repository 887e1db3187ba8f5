"""Grasp ratio training on engine data: importance weights, the batch loss, determinism, SNRE rounds."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.data.generation import load_config
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.models import load_default_occupancy
from bayesgrasp.models import checkpoint
from bayesgrasp.planning.posterior import GraspModel
from bayesgrasp.planning.proposals import PROPOSAL_BUILDERS, build_proposal
from bayesgrasp.planning.sequential import component_rates, round_config
from bayesgrasp.planning.training import (
    GraspTrainingConfig,
    _sample_batch,
    _sample_positive_batch,
    classifier_loss,
    grasp_loss,
    positive_loss,
    prepare_scenes,
    train_grasp_model,
)

TINY = dict(n_members=1, steps=4, scenes_per_batch=2, grasps_per_scene=8, eval_every=2, val_batches=2, hidden=(16,))


@pytest.fixture(scope="module")
def occupancy():
    return load_default_occupancy()


@pytest.fixture(scope="module")
def data6(tmp_path_factory):
    root = tmp_path_factory.mktemp("g6")
    cfg = load_config("grasp6_packed", builders=PROPOSAL_BUILDERS)
    proposal = build_proposal(cfg["proposal"])
    run_generation(cfg, root / "train", n_scenes=3, grasps_per_scene=24, seed_offset=700, shard_size=3,
                   proposal=proposal)
    run_generation(cfg, root / "val", n_scenes=2, grasps_per_scene=24, seed_offset=800, shard_size=2,
                   proposal=proposal)
    return root


def test_prior_drawn_rows_have_weights_at_most_one_over_the_prior_weight(data6, occupancy):
    data = prepare_scenes(data6 / "train", occupancy)
    ds = GraspDataset(data6 / "train")
    assert data.dof == 6 and data.planes.shape[1:] == (3, 32, 40, 40)
    assert data.h.shape == (data.n_grasps, 7)
    assert torch.allclose(data.h[:, 3:].norm(dim=-1), torch.ones(data.n_grasps), atol=1e-5)
    assert bool(torch.isfinite(data.log_w).all())
    # Rows keep their dataset order within a scene; match them to the recorded component names.
    names = np.asarray(ds.grasp_arrays["proposal"]).astype(str)
    assert set(names) <= {"occupancy_prior", "surface"}
    # q = 0.5 p + 0.5 q_surface, so w = p / q <= 2 on every row.
    assert float(data.log_w.max()) <= math.log(2.0) + 1e-6
    assert 0.0 < data.effective_sample_size() <= data.n_grasps
    # An unweighted preparation has the same rows' h but zero log-weights (and keeps rows outside the support).
    flat = prepare_scenes(data6 / "train", occupancy, weighting="none")
    assert flat.n_grasps >= data.n_grasps and bool((flat.log_w == 0).all())


def test_labelled_loss_is_two_log_two_for_a_constant_classifier_and_responds_to_it(data6, occupancy):
    data = prepare_scenes(data6 / "train", occupancy)
    model, _ = train_grasp_model(data, occupancy, GraspTrainingConfig(**{**TINY, "steps": 1, "formulation": "labelled"}))
    assert model.labelled and model.success_rate is None
    est = model.ratio.members[0]
    with torch.no_grad():
        for p in est.mlp[-1].parameters():
            p.zero_()  # log r = 0 everywhere
    scenes = torch.arange(data.n_scenes)
    rows = torch.stack([data.starts[s] + torch.arange(4) for s in scenes])
    with torch.no_grad():
        assert float(grasp_loss(est, data, scenes, rows)) == pytest.approx(2 * math.log(2.0), abs=1e-6)
        est.mlp[-1].bias.fill_(3.0)  # log r = 3: joint terms cheaper, negative terms dearer
        assert float(grasp_loss(est, data, scenes, rows)) > 2 * math.log(2.0)


def test_training_is_deterministic_and_checkpoints_round_trip(data6, occupancy, tmp_path):
    train = prepare_scenes(data6 / "train", occupancy)
    val = prepare_scenes(data6 / "val", occupancy)
    cfg = GraspTrainingConfig(**TINY)
    m1, hist = train_grasp_model(train, occupancy, cfg, val=val)
    m2, _ = train_grasp_model(train, occupancy, cfg, val=val)
    for (k, a), (_, b) in zip(m1.ratio.state_dict().items(), m2.ratio.state_dict().items()):
        assert torch.equal(a, b), k
    assert isinstance(m1, GraspModel) and m1.dof == 6
    assert hist["train"]["scenes"] == 3 and hist["val"]["scenes"] == 2
    assert len(hist["members"][0]["curve"]) == 2
    json.dumps(hist)
    checkpoint.save(m1, tmp_path / "m")
    m3 = checkpoint.load(tmp_path / "m")
    theta = train.h[:5]  # the default formulation: theta = h
    x = train.planes[:1]
    assert torch.allclose(m3.ratio(theta, x), m1.ratio(theta, x))
    with pytest.raises(ValueError, match="overlap"):
        train_grasp_model(train, occupancy, cfg, val=train)
    with pytest.raises(ValueError, match="grasps_per_scene"):
        GraspTrainingConfig(grasps_per_scene=1)


def test_posterior_round_records_components_and_a_normalised_density(data6, occupancy, tmp_path):
    train = prepare_scenes(data6 / "train", occupancy)
    model, _ = train_grasp_model(train, occupancy, GraspTrainingConfig(**TINY))
    checkpoint.save(model, tmp_path / "m0")
    base = load_config("grasp6_packed", builders=PROPOSAL_BUILDERS)
    cfg = round_config(base, tmp_path / "m0", 6, n_candidates=512)
    summary = run_generation(cfg, tmp_path / "r1", n_scenes=2, grasps_per_scene=16, seed_offset=900, shard_size=2,
                             proposal=build_proposal(cfg["proposal"]))
    assert summary.grasps == 32
    rates = component_rates(tmp_path / "r1")
    assert set(rates) <= {"occupancy_prior", "posterior"} and sum(r["grasps"] for r in rates.values()) <= 32
    # Pooled with round 0, every weight is still bounded: w = p / (0.5 p + 0.5 q) <= 2 for the new rows.
    pooled = prepare_scenes([data6 / "train", tmp_path / "r1"], occupancy)
    assert pooled.n_scenes == 5 and float(pooled.log_w.max()) <= math.log(2.0) + 1e-6
    with pytest.raises(ValueError, match="dof"):
        round_config(base, tmp_path / "m0", 4)
    with pytest.raises(FileNotFoundError):
        round_config(base, tmp_path / "missing", 6)
    with pytest.raises(ValueError, match="PROPOSAL_BUILDERS"):  # the data layer does not build it alone
        run_generation(cfg, tmp_path / "r2", n_scenes=1, grasps_per_scene=1, seed_offset=990)


def test_cli_train_grasp_and_snre(data6, tmp_path):
    from bayesgrasp.cli import main

    stem = tmp_path / "model"
    rc = main(["train-grasp", "--data", str(data6 / "train"), "--val", str(data6 / "val"), "--out", str(stem),
               "--steps", "2", "--members", "1", "--scenes-per-batch", "2", "--grasps-per-scene", "4",
               "--hidden", "16", "--no-progress"])
    assert rc == 0 and (tmp_path / "model.pt").is_file()
    hist = json.loads((tmp_path / "model.train.json").read_text())
    assert hist["sha256"] == checkpoint.read_metadata(stem)["sha256"]
    rc = main(["snre", "--config", "grasp6_packed", "--data", str(data6 / "train"), "--model", str(stem),
               "--rounds", "1", "--scenes", "1", "--grasps-per-scene", "8", "--seed-offset", "950",
               "--out", str(tmp_path / "snre"), "--steps", "2", "--members", "1", "--n-candidates", "256",
               "--no-progress"])
    assert rc == 0
    res = json.loads((tmp_path / "snre" / "snre.json").read_text())
    assert res["rounds"][0]["name"] == "p_1" and (tmp_path / "snre" / "round1" / "model.pt").is_file()
    # The round's grasps were drawn from the mixture, some by the round-0 model's posterior itself.
    from bayesgrasp.planning.sequential import component_rates

    round_data = tmp_path / "snre" / "round1" / "data"
    drawn = component_rates(round_data)
    assert set(drawn) == {"occupancy_prior", "posterior"}, drawn
    assert drawn["posterior"]["grasps"] >= 1 and drawn["occupancy_prior"]["grasps"] >= 1, drawn
    manifest = (round_data / "manifest.json").read_text()
    assert checkpoint.read_metadata(stem)["sha256"] in manifest  # the posterior named is that model's
    assert main(["train-grasp", "--data", str(tmp_path / "nope"), "--out", str(stem), "--no-progress"]) == 2


def test_positive_formulation_contrasts_successes_with_any_grasp_of_the_scene(data6, occupancy):
    data = prepare_scenes(data6 / "train", occupancy)
    assert len(data.positive_scenes) >= 1, "the fixture scenes should hold a success"
    model, _ = train_grasp_model(data, occupancy, GraspTrainingConfig(**{**TINY, "steps": 1}))
    # theta = h, and p(S = 1 | obs) is the training scenes' positive rate under the prior.
    assert not model.labelled and model.success_rate == pytest.approx(data.weighted_positive_rate())
    est = model.ratio.members[0]
    g = torch.Generator().manual_seed(0)
    s, pos, rows = _sample_positive_batch(data, 4, 8, g)
    assert bool((data.success[pos] == 1).all())
    for i in range(4):  # both sides come from the scene they are paired with
        lo, hi = int(data.starts[s[i]]), int(data.starts[s[i] + 1])
        assert bool(((pos[i] >= lo) & (pos[i] < hi) & (rows[i] >= lo) & (rows[i] < hi)).all())
    with torch.no_grad():
        for p in est.mlp[-1].parameters():
            p.zero_()
        assert float(positive_loss(est, data, s, pos, rows)) == pytest.approx(2 * math.log(2.0), abs=1e-6)
        est.mlp[-1].bias.fill_(2.0)
        assert float(positive_loss(est, data, s, pos, rows)) > 2 * math.log(2.0)


@pytest.mark.parametrize("dof", [4, 6])
def test_turns_rotate_cloud_and_grasps_together(dof):
    from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix, top_down_angle_to_quat_xyzw
    from bayesgrasp.planning.training import _turn

    g = torch.Generator().manual_seed(0)
    pts = torch.rand(50, 3, generator=g, dtype=torch.float64) * 0.26 + 0.02
    pos = torch.rand(6, 3, generator=g, dtype=torch.float64) * 0.26 + 0.02
    if dof == 4:
        h = torch.cat([pos, (torch.rand(6, 1, generator=g, dtype=torch.float64) * 2 - 1) * math.pi], -1)
        q = top_down_angle_to_quat_xyzw(h[:, 3])
    else:
        q = torch.randn(6, 4, generator=g, dtype=torch.float64)
        q = q / q.norm(dim=-1, keepdim=True)
        h = torch.cat([pos, q], -1)
    p1, h1 = _turn(pts, h, dof, math.pi / 2)
    Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    c = torch.tensor([0.15, 0.15, 0.0], dtype=torch.float64)
    torch.testing.assert_close(p1, (pts - c) @ Rz.T + c)
    q1 = top_down_angle_to_quat_xyzw(h1[:, 3]) if dof == 4 else h1[:, 3:]
    torch.testing.assert_close(quat_xyzw_to_matrix(q1), Rz @ quat_xyzw_to_matrix(q))
    # The crop box is square about the centre: a turned cloud stays inside it; four turns are the identity.
    assert bool(((p1 >= 0.02 - 1e-12) & (p1 <= 0.28 + 1e-12)).all())
    p4, h4 = pts, h
    for _ in range(4):
        p4, h4 = _turn(p4, h4, dof, math.pi / 2)
    torch.testing.assert_close(p4, pts)
    if dof == 4:
        torch.testing.assert_close(torch.cos(h4[:, 3]), torch.cos(h[:, 3]))
    else:  # q and -q are the same rotation
        torch.testing.assert_close(quat_xyzw_to_matrix(h4[:, 3:]), quat_xyzw_to_matrix(h[:, 3:]))


def test_turned_copies_keep_labels_and_proposal_densities(data6, occupancy):
    one = prepare_scenes(data6 / "train", occupancy, max_scenes=1, weighting="none")
    four = prepare_scenes(data6 / "train", occupancy, max_scenes=1, weighting="none", turns=4)
    assert four.n_scenes == 4 * one.n_scenes and four.n_grasps == 4 * one.n_grasps
    assert torch.equal(four.success, one.success.repeat(4))
    assert not torch.equal(four.planes[0], four.planes[1])  # each turn is encoded on its own
    with pytest.raises(ValueError, match="turns"):
        prepare_scenes(data6 / "train", occupancy, turns=3)


def test_classifier_formulation_is_unweighted_bce_and_plans_with_log_sigmoid_ratios(data6, occupancy, tmp_path):
    data = prepare_scenes(data6 / "train", occupancy)
    model, _ = train_grasp_model(data, occupancy, GraspTrainingConfig(**{**TINY, "steps": 1, "formulation": "classifier"}))
    rate = data.weighted_positive_rate()
    assert not model.labelled and model.success_rate == pytest.approx(rate)
    assert model.ratio.member_output == "logit" and model.ratio.log_base_rate == pytest.approx(math.log(rate))
    est = model.ratio.members[0]
    g = torch.Generator().manual_seed(1)
    s, rows = _sample_batch(data, 3, 8, g)
    labels = data.success[rows].double()
    with torch.no_grad():
        for p in est.mlp[-1].parameters():
            p.zero_()  # logit 0: p = 1/2 for every row, so the loss is log 2 whatever the labels
        assert float(classifier_loss(est, data, s, rows)) == pytest.approx(math.log(2.0), abs=1e-6)
        est.mlp[-1].bias.fill_(-2.0)  # p = sigmoid(-2) everywhere: the mean BCE of those labels, no weights
        expected = float(torch.nn.functional.binary_cross_entropy(torch.full_like(labels, 1 / (1 + math.e ** 2)), labels))
        assert float(classifier_loss(est, data, s, rows)) == pytest.approx(expected, rel=1e-5)
        # The model's log ratio is log sigmoid(logit) - log p(S = 1 | obs): here log sigmoid(-2) - log rate.
        h, x = data.h[:4], data.planes[:1]
        log_r = model.ratio(h, x)
        assert torch.allclose(log_r, torch.full_like(log_r, math.log(1 / (1 + math.e ** 2)) - math.log(rate)), atol=1e-5)
        # p(S = 1 | h, obs) = r * rate = sigmoid(logit), as the theta = h models report it.
        assert torch.allclose(torch.exp(log_r) * rate, torch.full_like(log_r, 1 / (1 + math.e ** 2)), atol=1e-6)
    checkpoint.save(model, tmp_path / "c")
    back = checkpoint.load(tmp_path / "c")
    assert back.ratio.member_output == "logit"
    assert torch.allclose(back.ratio(data.h[:4], data.planes[:1]), model.ratio(data.h[:4], data.planes[:1]))
    with pytest.raises(ValueError, match="formulation"):
        GraspTrainingConfig(formulation="unweighted")
