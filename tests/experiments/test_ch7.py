"""The Ch. 7 study's contracts: prior, factorised ratio, CG per grasp type, resumable pipeline, table."""

import json
import math

import numpy as np
import pytest
import torch

from bayesgrasp.experiments.ch7 import Ch7Config, budget_config, run_ch7
from bayesgrasp.experiments.ch7.data import shard_ranges
from bayesgrasp.experiments.ch7.prior import PriorSupport, pose_prior, sample_hands
from bayesgrasp.experiments.ch7.report import markdown_table, summarise, wilson_interval
from bayesgrasp.experiments.ch7.strategies import STRATEGIES, Ch7Models, plan_hand, plan_hands
from bayesgrasp.experiments.ch7.training import successes, train_factor, train_success
from bayesgrasp.geometry.rotations import quat_xyzw_rotate
from bayesgrasp.models import checkpoint
from bayesgrasp.nre.multifinger import ImageRatio, StateRatio, SuccessRatio

LOW, HIGH = (0.10, 0.10, 0.10), (0.20, 0.20, 0.22)
BY_KEY = {s.key: s for s in STRATEGIES}


def test_orientation_prior_has_4_antipodal_modes_pointing_down_90_degrees_apart():
    prior = pose_prior(LOW, HIGH, 30.0)
    mix = prior.parts[1]
    assert mix.locs.shape == (4, 4) and torch.allclose(mix.scale, torch.tensor(30.0))
    down = quat_xyzw_rotate(mix.locs, torch.tensor([0.0, 0.0, 1.0]).expand(4, 3))
    assert torch.allclose(down, torch.tensor([0.0, 0.0, -1.0]).expand(4, 3), atol=1e-6)
    x_axes = quat_xyzw_rotate(mix.locs, torch.tensor([1.0, 0.0, 0.0]).expand(4, 3))
    yaw = torch.atan2(x_axes[:, 1], x_axes[:, 0])
    gaps = torch.remainder(torch.diff(torch.sort(yaw).values), 2 * math.pi)
    assert torch.allclose(gaps, torch.full((3,), math.pi / 2), atol=1e-5)
    h = sample_hands(prior, 200, 0)
    flipped = torch.cat([h[:, :3], -h[:, 3:7]], -1)
    assert torch.allclose(prior.log_prob(h[:, :7]), prior.log_prob(flipped), atol=1e-5)
    # Samples lie in the box; all three grasp types are drawn.
    assert bool(((h[:, :3] >= torch.tensor(LOW)) & (h[:, :3] <= torch.tensor(HIGH))).all())
    assert set(h[:, 7].tolist()) == {0.0, 1.0, 2.0}
    sup = PriorSupport(prior)
    outside = h[:2, :7].clone()
    outside[1, 0] = 0.5
    assert sup.log_prob(outside).tolist() == [0.0, -math.inf]


def test_wilson_interval_and_table():
    lo, hi = wilson_interval(71, 100)
    assert (round(100 * lo, 1), round(100 * hi, 1)) == (61.5, 79.0)  # p = 0.71, z = 1.96: centre 0.7021, half-width 0.0876
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    attempts = [{"set": "seen", "strategy": "map_image", "label": i < 7, "reason": "success" if i < 7 else "slipped",
                 "grasp_type": "pinch", "plan_s": 0.1} for i in range(10)]
    rows = summarise(attempts)
    assert rows == [{"strategy": "map_image", "set": "seen", "n": 10, "k": 7, "rate": 70.0,
                     "ci": [100 * v for v in wilson_interval(7, 10)], "reasons": {"success": 7, "slipped": 3},
                     "grasp_types": {"pinch": 10}, "plan_s": pytest.approx(0.1)}]
    table = markdown_table(rows)
    assert "70.0 [39.7, 89.2] (n=10)" in table and "| 71 / 75 |" in table and table.count("\n") == 2 + len(STRATEGIES)
    # Every row has the header's 5 cells (bars inside labels are escaped).
    assert all(line.replace("\\|", "").count("|") == 6 for line in table.splitlines())


def _synthetic_data(n_scenes=6, per_scene=40, seed=0):
    """Grasps of a known success law (inside a 3 cm ball of a per-scene point, type pinch), images, states."""
    g = torch.Generator().manual_seed(seed)
    prior = pose_prior(LOW, HIGH, 30.0)
    h = sample_hands(prior, n_scenes * per_scene, g).numpy()
    centre = np.array([0.15, 0.15, 0.16])
    label = (np.linalg.norm(h[:, :3] - centre, axis=1) < 0.03) & (h[:, 7] == 2)
    label[::per_scene] = True  # at least one success per scene
    return {
        "scene_seed": np.arange(n_scenes), "object_name": np.array(["o"] * n_scenes),
        "depth": torch.rand(n_scenes, 60, 80, generator=g).numpy() * 0.5 + 0.5,
        "state": torch.randn(n_scenes, 17, generator=g).numpy().astype(np.float32),
        "grasp_scene": np.repeat(np.arange(n_scenes), per_scene), "h": h.astype(np.float32), "label": label,
    }


def _weights(net):
    return {k: v.clone() for k, v in net.state_dict().items()}


def test_image_factor_is_trained_on_successful_tuples_only():
    data = _synthetic_data()
    train, val = np.arange(5), np.array([5])
    idx = successes(data, train)
    assert bool(data["label"][idx].all()) and len(idx) == int(data["label"][data["grasp_scene"] < 5].sum())
    net_a, _, info = train_factor("image", data, train, val, low=LOW, high=HIGH, epochs=2, batch=8, seed=3)
    assert info["n_train"] == len(idx)
    # Failures' hand configurations changed: the image factor must not notice.
    other = dict(data)
    other["h"] = data["h"].copy()
    fail = ~data["label"]
    other["h"][fail, :3] = np.float32(0.12)
    net_b, _, _ = train_factor("image", other, train, val, low=LOW, high=HIGH, epochs=2, batch=8, seed=3)
    wa, wb = _weights(net_a), _weights(net_b)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # ... while the success classifier, trained on every grasp, does.
    sa, _ = train_success(data, train, val, low=LOW, high=HIGH, steps=20, batch=32, seed=4)
    sb, _ = train_success(other, train, val, low=LOW, high=HIGH, steps=20, batch=32, seed=4)
    assert not all(torch.equal(a, b) for a, b in zip(_weights(sa).values(), _weights(sb).values()))
    assert float(sa.base_rate) == pytest.approx(data["label"][data["grasp_scene"] < 5].mean())


def _models(seed=0):
    st = StateRatio(list(LOW), list(HIGH), state_dim=17, seed=seed + 2)
    st.set_standardisation(torch.randn(8, 17, generator=torch.Generator().manual_seed(seed)))
    return Ch7Models(SuccessRatio(list(LOW), list(HIGH), base_rate=0.05, seed=seed),
                     ImageRatio(list(LOW), list(HIGH), seed=seed + 1), st)


def test_cg_per_grasp_type_improves_the_objective_and_batching_changes_nothing():
    prior = pose_prior(LOW, HIGH, 30.0)
    models = _models()
    image = torch.rand(60, 80, generator=torch.Generator().manual_seed(9))
    state = torch.randn(17, generator=torch.Generator().manual_seed(10))
    keys = ("map_grasp", "mle_image", "map_state")
    strategies = [BY_KEY[k] for k in keys]
    before = plan_hands(strategies, prior, models, image=image, state=state, n_prior=200, cg_steps=0,
                        generators=[1, 2, 3])
    after = plan_hands(strategies, prior, models, image=image, state=state, n_prior=200, cg_steps=10,
                       generators=[1, 2, 3])
    gained = 0.0
    for b, a in zip(before, after):
        assert all(y >= x - 1e-6 for x, y in zip(b.type_values, a.type_values))  # per grasp type
        gained += sum(y - x for x, y in zip(b.type_values, a.type_values))
        assert a.value == pytest.approx(max(a.type_values))  # the best type is kept
        assert int(a.h[7]) == int(np.argmax(a.type_values))
    assert gained > 1e-3
    for s, gen, a in zip(strategies, [1, 2, 3], after):
        single = plan_hand(s, prior, models, image=image, state=state, n_prior=200, cg_steps=10, generator=gen)
        assert torch.allclose(single.h, a.h, atol=1e-4) and single.value == pytest.approx(a.value, abs=1e-4)
    sample = plan_hand(BY_KEY["prior_sample"], prior, models, generator=0)
    assert sample.h.shape == (8,) and math.isnan(sample.type_values[0])
    with pytest.raises(ValueError, match="image"):
        plan_hand(BY_KEY["map_image"], prior, Ch7Models(models.success), generator=0)


def _without_timing(text):
    return [{k: v for k, v in json.loads(line).items() if k not in ("plan_s", "scene_cpu_s")} for line in text.splitlines()]


def _micro(**kw):
    base = dict(train_scenes=2, grasps_per_scene=4, eval_scenes_seen=1, eval_scenes_unseen=1, n_prior=20, cg_steps=2,
                success_steps=10, factor_epochs=1, shard_scenes=1)
    base.update(kw)
    return budget_config("tiny", **base)


def test_pipeline_resumes_skipping_finished_stages_and_writes_the_table(tmp_path):
    cfg = _micro()
    out = tmp_path / "study"
    calls = []
    run_ch7(cfg, out, stages=("data",), progress=lambda s, n, t: calls.append((s, n, t)))
    shards = sorted((out / "data").glob("shard_*.npz"))
    assert len(shards) == len(shard_ranges(cfg)) == 2
    stamps = [p.stat().st_mtime_ns for p in shards]
    with np.load(shards[0]) as z:
        assert z["h"].shape == (4, 8) and len(z["grasp_seed"]) == 4 and z["scene_seed"].tolist() == [0]
    # Trained models in place (random weights: the contract here is resumption, not accuracy).
    (out / "models").mkdir()
    for name, net in zip(("success", "image", "state"), (lambda m: (m.success, m.image, m.state))(_models())):
        checkpoint.save(net, out / "models" / name)
    (out / "models" / "training.json").write_text("{}")
    res = run_ch7(cfg, out, stages=("data", "train", "eval", "report"))
    assert [p.stat().st_mtime_ns for p in shards] == stamps  # data kept
    lines = (out / "eval" / "seen.jsonl").read_text().splitlines()
    assert len(lines) == len(STRATEGIES)
    first = json.loads(lines[0])
    assert {"scene_seed", "attempt_seed", "h", "label", "reason", "grasp_type"} <= set(first)
    assert len({json.loads(x)["attempt_seed"] for x in lines}) == len(STRATEGIES)
    table = (out / "table.md").read_text()
    assert "(n=1)" in table and res["rows"] and json.loads((out / "results.json").read_text())["rows"] == res["rows"]
    seen_before = (out / "eval" / "seen.jsonl").read_text()
    calls.clear()
    run_ch7(cfg, out, progress=lambda s, n, t: calls.append((s, n, t)))
    assert (out / "eval" / "seen.jsonl").read_text() == seen_before  # nothing re-evaluated
    assert [p.stat().st_mtime_ns for p in shards] == stamps
    assert ("train", 3, 3) in calls  # the models were kept, not retrained
    # A torn partial scene is dropped and redone on resume.
    (out / "eval" / "seen.jsonl").write_text("\n".join(lines[:3]) + "\n{\"torn")
    run_ch7(cfg, out, stages=("eval",))
    redone = (out / "eval" / "seen.jsonl").read_text()
    assert _without_timing(redone) == _without_timing(seen_before)  # the same attempts, bit for bit
    # Another study's settings are refused, not mixed in.
    with pytest.raises(ValueError, match="grasps_per_scene"):
        run_ch7(_micro(grasps_per_scene=5), out, stages=("report",))
    # The trained factors become one planner checkpoint that plan() takes with an Observation.
    from bayesgrasp.experiments.ch7 import export_planner
    from bayesgrasp.planning import Observation, plan
    from bayesgrasp.planning.multifinger import MultiFingerModel
    from bayesgrasp.sim.camera import CameraIntrinsics, side_view

    export_planner(cfg, out, tmp_path / "planner")
    planner = checkpoint.load(tmp_path / "planner")
    assert isinstance(planner, MultiFingerModel) and (planner.n_prior, planner.cg_steps) == (cfg.n_prior, cfg.cg_steps)
    with np.load(shards[0]) as z:
        obs = Observation(z["depth"][0], CameraIntrinsics.benchmark().scaled(cfg.camera_scale).K, side_view())
    hp = plan(obs, planner, generator=0, n_prior=20, cg_steps=2)
    assert hp.grasps[0].h.shape == (8,)
    # More evaluation scenes extend the study.
    run_ch7(_micro(eval_scenes_seen=2), out, stages=("eval",))
    assert len((out / "eval" / "seen.jsonl").read_text().splitlines()) == 2 * len(STRATEGIES)
    # Retrained models: the old attempts are set aside, not mixed with the new ones.
    checkpoint.save(_models(seed=7).success, out / "models" / "success")
    run_ch7(cfg, out, stages=("eval",))
    assert len((out / "eval" / "stale-0" / "seen.jsonl").read_text().splitlines()) == 2 * len(STRATEGIES)
    assert len((out / "eval" / "seen.jsonl").read_text().splitlines()) == len(STRATEGIES)


def test_budgets_and_bad_config():
    red, full = budget_config("reduced"), budget_config("full")
    assert full.eval_scenes_seen == full.eval_scenes_unseen == 1000  # the seed's 1,000 attempts per row
    assert red.n_prior == full.n_prior == 1000 and red.cg_steps == full.cg_steps == 20 and red.kappa == 30.0
    with pytest.raises(ValueError, match="budget"):
        budget_config("huge")
    with pytest.raises(ValueError, match="train_scenes"):
        Ch7Config(train_scenes=1)
    assert Ch7Config.from_dict(red.to_dict()) == red
