"""``bayesgrasp benchmark`` / ``benchmark-report``: real rounds, resume by round, report with published rows."""

from __future__ import annotations

import pytest

from bayesgrasp.benchmark.metrics import read_round_log
from bayesgrasp.cli import main
from bayesgrasp.cli.benchmark import parse_seeds


def test_parse_seeds():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("3") == [3]
    assert parse_seeds("0,2-3,7") == [0, 2, 3, 7]
    for bad in ("", "a", "4-2", "0,0", "-1"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad)


def test_benchmark_runs_resumes_and_reports(tmp_path, capsys):
    pytest.importorskip("pybullet")
    out = tmp_path / "occ"
    args = ["benchmark", "--scene", "packed", "--planner", "occupancy4", "--seeds", "0", "--out", str(out),
            "--image-scale", "0.5", "--no-progress"]
    assert main(args + ["--rounds", "1"]) == 0
    first = read_round_log(out / "rounds.csv")
    assert [(r.planner, r.seed, r.round_id) for r in first] == [("occupancy4", 0, 0)]
    assert first[0].n_objects >= 1 and first[0].n_attempts >= 1
    grasps_before = (out / "grasps.csv").read_text()
    assert "occupancy4" in capsys.readouterr().out
    # Rerun with more rounds: round 0 is kept as it is, round 1 is added.
    assert main(args + ["--rounds", "2"]) == 0
    second = read_round_log(out / "rounds.csv")
    assert second[0] == first[0] and [r.round_id for r in second] == [0, 1]
    assert (out / "grasps.csv").read_text().startswith(grasps_before)
    assert "| occupancy4 | 1 | 2 |" in (out / "summary.md").read_text()
    # The same command again plays nothing new.
    assert main(args + ["--rounds", "2"]) == 0
    assert read_round_log(out / "rounds.csv") == second
    capsys.readouterr()

    report = tmp_path / "report.md"
    assert main(["benchmark-report", str(out), "--out", str(report)]) == 0
    text = report.read_text()
    assert "### packed-side-none" in text and "| occupancy4 | 1 | 2 |" in text
    assert "GIGA (60^3 queries)" in text and "Seed, 6-DoF SNRE" in text
    assert text.index("This run (same scenes)") < text.index("## Published (same object sets")


@pytest.fixture(scope="module")
def tiny_grasp_model6(tmp_path_factory):
    """An untrained 6-DoF GraspModel (shipped occupancy, 2 tiny ratio members) saved as a checkpoint stem."""
    from bayesgrasp.models import load_default_occupancy
    from bayesgrasp.models.checkpoint import save
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.planning.posterior import GraspModel

    stem = tmp_path_factory.mktemp("model") / "tiny6"
    save(GraspModel(load_default_occupancy(), grasp_ratio_ensemble(6, 2, hidden=(32,)), 6), stem)
    return stem


def test_benchmark_map6_with_model_checkpoint(tmp_path, capsys, tiny_grasp_model6):
    pytest.importorskip("pybullet")
    out = tmp_path / "map"
    args = ["benchmark", "--planner", "map6", "--model", str(tiny_grasp_model6), "--seeds", "0", "--rounds", "1",
            "--n-objects", "3", "--out", str(out), "--image-scale", "0.5", "--no-progress"]
    assert main(args) == 0
    rounds = read_round_log(out / "rounds.csv")
    assert [(r.planner, r.seed, r.round_id) for r in rounds] == [("map6", 0, 0)]
    assert rounds[0].n_attempts >= 1 and rounds[0].end_reason != "no_grasp"
    assert "| map6 | 1 | 1 |" in (out / "summary.md").read_text()
    assert "map6" in capsys.readouterr().out


def test_benchmark_refuses_bad_models_and_arguments(tmp_path, capsys, tiny_grasp_model6):
    assert main(["benchmark", "--planner", "map6", "--model", str(tmp_path / "nowhere"), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "nowhere.pt" in err
    assert main(["benchmark", "--planner", "map4", "--model", str(tiny_grasp_model6), "--out", str(tmp_path / "m")]) == 2
    assert "6-DoF grasp model" in capsys.readouterr().err
    assert main(["benchmark", "--planner", "uniform", "--model", str(tiny_grasp_model6), "--out", str(tmp_path / "m")]) == 2
    assert "--model only applies to map4 / map6" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()
    assert main(["benchmark", "--planner", "uniform", "--seeds", "x", "--out", str(tmp_path / "u")]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["benchmark", "--planner", "uniform", "--rounds", "0", "--out", str(tmp_path / "u")]) == 2
    assert "--rounds" in capsys.readouterr().err
    assert main(["benchmark-report", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r.md")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["benchmark", "--planner", "gpd", "--out", str(tmp_path / "g")])


def test_plan_options_reach_the_map_planner_and_are_checked():
    from bayesgrasp.cli._common import json_object
    from bayesgrasp.cli.benchmark import make_planner_factory

    assert json_object(None, "--plan-options") == {}
    assert json_object('{"steps": 3}', "--plan-options") == {"steps": 3}
    for bad in ("[1, 2]", "{steps: 3}"):
        with pytest.raises(ValueError, match="--plan-options must be a JSON object"):
            json_object(bad, "--plan-options")
    planner = make_planner_factory("map4", None, {"steps": 3, "n_prior": 20})(0)
    assert planner.plan_options == {"steps": 3, "n_prior": 20}
    with pytest.raises(TypeError, match="unknown plan option"):
        make_planner_factory("map4", None, {"stepz": 3})
    with pytest.raises(ValueError, match="only applies to map4 / map6"):
        make_planner_factory("antipodal", None, {"steps": 3})


def test_fast_planners_are_registered_and_refuse_a_head_of_another_model(tmp_path):
    from bayesgrasp.cli.benchmark import PLANNERS, make_planner_factory
    from bayesgrasp.models import checkpoint, load_grasp_model
    from bayesgrasp.planning.amortised import AmortisedHead, AmortisedModelMismatchError, model_fingerprint

    assert {"map4-fast", "map6-fast"} <= set(PLANNERS)
    model4 = load_grasp_model(4)
    head = AmortisedHead(4, grid=(4, 4, 3), hidden=8, teacher_fingerprint=model_fingerprint(model4),
                         teacher_name="grasp4_default")
    checkpoint.save(head, tmp_path / "head4")
    planner = make_planner_factory("map4-fast", None, {"steps": 2}, tmp_path / "head4")(3)
    assert planner.name == "map4-fast" and planner.amortised is not None and planner.plan_options == {"steps": 2}
    with pytest.raises(TypeError, match="unknown plan option"):
        make_planner_factory("map4-fast", None, {"n_prior": 3}, tmp_path / "head4")
    with pytest.raises(ValueError, match="--head only applies"):
        make_planner_factory("map4", None, None, tmp_path / "head4")
    other = AmortisedHead(4, grid=(4, 4, 3), hidden=8, teacher_fingerprint="0" * 64, teacher_name="another")
    checkpoint.save(other, tmp_path / "other4")
    with pytest.raises(AmortisedModelMismatchError, match="distilled from another"):
        make_planner_factory("map4-fast", None, None, tmp_path / "other4")
