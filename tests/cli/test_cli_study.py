"""``bayesgrasp study ch7``: options checked first, the report stage writes table and figure."""

import json

import pytest

from bayesgrasp.cli import main
from bayesgrasp.experiments.ch7 import budget_config


def test_bad_options_are_one_error_line(tmp_path, capsys):
    assert main(["study", "ch7", "--out", str(tmp_path / "s"), "--stages", "data,plot"]) == 2
    assert "--stages must name some of data,train,eval,report" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["study", "ch7", "--out", str(f), "--budget", "tiny"]) == 2
    assert "is an existing file" in capsys.readouterr().err
    assert main(["study", "ch7", "--out", str(tmp_path / "s"), "--eval-scenes", "0"]) == 2
    assert "--eval-scenes" in capsys.readouterr().err
    assert main(["study"]) == 2  # no study named: help
    assert not (tmp_path / "s").exists()  # nothing was started


def test_report_stage_writes_table_and_figure(tmp_path, capsys):
    out = tmp_path / "s"
    # A folder holding one evaluated scene's attempts of the tiny budget.
    cfg = budget_config("tiny", eval_scenes_seen=1, eval_scenes_unseen=1)
    (out / "eval").mkdir(parents=True)
    (out / "config.json").write_text(json.dumps(budget_config("tiny").to_dict()))
    rec = {"set": "seen", "scene_seed": 1_000_000, "object": "o", "strategy": "map_image", "attempt_seed": 1,
           "h": [0.0] * 8, "grasp_type": "wide", "value": 0.0, "label": True, "reason": "success", "plan_s": 0.1}
    (out / "eval" / "seen.jsonl").write_text(json.dumps(rec) + "\n")
    rc = main(["study", "ch7", "--budget", "tiny", "--eval-scenes", "1", "--out", str(out), "--stages", "report"])
    assert rc == 0
    printed = capsys.readouterr().out
    table = (out / "table.md").read_text()
    assert table in printed and "100.0 [20.7, 100.0] (n=1)" in table
    assert (out / "table1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["eval_scenes_seen"] == cfg.eval_scenes_seen == 1
    assert [r["strategy"] for r in res["rows"]] == ["map_image"]


@pytest.mark.slow
def test_tiny_budget_end_to_end_then_resumes(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["study", "ch7", "--budget", "tiny", "--out", str(out)]) == 0
    first = (out / "results.json").read_text()
    assert main(["study", "ch7", "--budget", "tiny", "--out", str(out)]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["rows"] == json.loads(first)["rows"]
    assert all(r["n"] == 2 for r in again["rows"])


def test_ch8_bad_options_are_one_error_line(tmp_path, capsys):
    assert main(["study", "ch8", "--out", str(tmp_path / "s"), "--stages", "data,plot"]) == 2
    assert "--stages must name some of data,train,eval,report" in capsys.readouterr().err
    assert main(["study", "ch8", "--out", str(tmp_path / "s"), "--eval-scenes", "0"]) == 2
    assert "--eval-scenes" in capsys.readouterr().err
    assert main(["study", "ch8", "--out", str(tmp_path / "s"), "--threads", "0"]) == 2
    assert not (tmp_path / "s").exists()  # nothing was started


def test_ch8_report_stage_writes_table_and_figure(tmp_path, capsys):
    from bayesgrasp.experiments.ch8 import budget_config as ch8_budget

    out = tmp_path / "s"
    (out / "eval").mkdir(parents=True)
    (out / "config.json").write_text(json.dumps(ch8_budget("tiny").to_dict()))
    recs = [{"set": "seen", "scene_seed": 1_000_000, "object": "o", "strategy": k, "attempt_seed": 1, "h": [0.0] * 7,
             "value": 0.0, "label": k == "map", "reason": "success" if k == "map" else "slipped", "replans": 0,
             "tried": ["success"], "in_box": True, "plan_s": 0.1} for k in ("prior_sample", "mle", "map")]
    (out / "eval" / "seen.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    rc = main(["study", "ch8", "--budget", "tiny", "--eval-scenes", "1", "--out", str(out), "--stages", "report"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "100.0 [20.7, 100.0] (n=1)" in (out / "table.md").read_text() and "only_map': 1" in printed
    assert (out / "ch8.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
