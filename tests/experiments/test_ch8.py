"""The Ch. 8 study's contracts: settings, a tiny resumable pipeline, paired attempts with replans, the table."""

import json
import os

import pytest

from bayesgrasp.experiments.ch8 import Ch8Config, budget_config, export_planner, run_ch8
from bayesgrasp.experiments.ch8.data import EVAL_OFFSETS, TRAIN_OFFSET, load_data, scene_seed, shard_ranges
from bayesgrasp.experiments.ch8.evaluate import STRATEGY_KEYS
from bayesgrasp.experiments.ch8.report import markdown_table, paired, summarise
from bayesgrasp.models import checkpoint
from bayesgrasp.planning.scene6 import Scene6Model


def test_config_checks_and_budgets():
    with pytest.raises(ValueError, match="budget"):
        Ch8Config(budget="huge")
    with pytest.raises(ValueError, match="train_scenes"):
        budget_config("tiny", train_scenes=1)
    with pytest.raises(ValueError, match="max_replans"):
        budget_config("tiny", max_replans=-1)
    with pytest.raises(ValueError, match="unknown"):
        Ch8Config.from_dict({"nope": 1})
    red, full = budget_config("reduced"), budget_config("full")
    # The seed's settings in every budget that reports numbers.
    for c in (red, full):
        assert (c.kappa, c.n_prior, c.map_steps, c.max_replans, c.ensemble, c.normalize) == (8.0, 1000, 300, 3, 4, False)
    assert red.eval_scenes_seen == red.eval_scenes_unseen == full.eval_scenes_seen == 1000
    assert full.train_scenes > red.train_scenes
    assert Ch8Config.from_dict(red.to_dict()) == red
    assert shard_ranges(budget_config("tiny"))[-1][1] == budget_config("tiny").train_scenes


def test_paired_summary_and_table():
    recs = [{"set": "seen", "scene_seed": s, "strategy": k, "label": lab, "reason": "success" if lab else "slipped",
             "replans": 0, "plan_s": 0.1}
            for s, (a, b) in enumerate([(True, True), (True, False), (False, False), (True, False)])
            for k, lab in (("map", a), ("mle", b))]
    assert paired(recs) == {"seen": {"both": 1, "only_map": 2, "only_mle": 0, "neither": 1}}
    rows = {(r["strategy"], r["set"]): r for r in summarise(recs)}
    assert rows[("map", "seen")]["k"] == 3 and rows[("mle", "seen")]["n"] == 4
    table = markdown_table(summarise(recs))
    assert "75.0 [30.1, 95.4] (n=4)" in table and "| 91 |" in table and "| 87.3 |" in table


def test_tiny_study_runs_resumes_and_ships_a_planner(tmp_path):
    cfg = budget_config("tiny")
    out = tmp_path / "s"
    res = run_ch8(cfg, out)
    # Data: every training scene accounted for, grasps from the scene's own box prior.
    data = load_data(cfg, out / "data")
    seeds = set(data["scene_seed"].tolist()) | set(data["skipped"].tolist())
    assert seeds == {scene_seed(cfg, TRAIN_OFFSET, i) for i in range(cfg.train_scenes)}
    assert data["grid"].shape[1:] == (40, 40, 40) and data["h"].shape == (len(data["label"]), 7)
    inside = (data["h"][:, :3] >= data["box_low"][data["grasp_scene"]] - 1e-6) & \
             (data["h"][:, :3] <= data["box_high"][data["grasp_scene"]] + 1e-6)
    assert inside.all()
    # Evaluation: every strategy once per scene (paired), seeds disjoint from training, replans only after a
    # collision at spawn and at most max_replans.
    lines = [json.loads(x) for x in (out / "eval" / "seen.jsonl").read_text().splitlines()]
    done = [r for r in lines if r.get("strategy")]
    by_scene = {}
    for r in done:
        by_scene.setdefault(r["scene_seed"], []).append(r["strategy"])
        assert r["scene_seed"] >= EVAL_OFFSETS["seen"] and r["in_box"]
        assert 0 <= r["replans"] <= cfg.max_replans and len(r["tried"]) == r["replans"] + 1
        assert all(t == "collision_at_spawn" for t in r["tried"][:-1])
    assert all(sorted(v) == sorted(STRATEGY_KEYS) for v in by_scene.values())
    assert {r["set"] for r in res["rows"]} <= {"seen", "unseen"} and res["cost"]["eval_scenes"] == 3
    assert set(res["cost"]) == {"data", "train_cpu_s", "eval_cpu_s", "eval_scenes"}
    # Resume: nothing is redone.
    stamps = {p: os.stat(p).st_mtime_ns for p in (out / "data").glob("*.npz")}
    model_stamp = os.stat(out / "models" / "ensemble.pt").st_mtime_ns
    before = (out / "eval" / "seen.jsonl").read_text()
    again = run_ch8(cfg, out)
    assert {p: os.stat(p).st_mtime_ns for p in (out / "data").glob("*.npz")} == stamps
    assert os.stat(out / "models" / "ensemble.pt").st_mtime_ns == model_stamp
    assert (out / "eval" / "seen.jsonl").read_text() == before and again["rows"] == res["rows"]
    # A folder made with other settings is refused.
    with pytest.raises(ValueError, match="other settings"):
        run_ch8(budget_config("tiny", kappa=4.0), out, stages=("report",))
    # The planner checkpoint holds the ensemble and the study's planning settings.
    export_planner(cfg, out, tmp_path / "planner")
    model = checkpoint.load(tmp_path / "planner")
    assert isinstance(model, Scene6Model) and (model.n_prior, model.steps, model.n_starts) == (cfg.n_prior, cfg.map_steps, 4)
    assert len(model.ensemble.members) == cfg.ensemble
