"""``bayesgrasp relabel``: a new folder with the benchmark's execution labels; bad sources are one error line."""

from __future__ import annotations

import json

from bayesgrasp.cli import main
from bayesgrasp.data.generation import load_config
from bayesgrasp.data.parallel import run_generation


def test_relabel_writes_a_folder_and_refuses_a_relabelled_source(tiny_generation_config, tmp_path, capsys):
    cfg = json.loads(json.dumps(tiny_generation_config))
    cfg["scene"]["n_objects"] = 4
    cfg["proposal"] = {"type": "surface"}
    src, out = tmp_path / "src", tmp_path / "out"
    run_generation(load_config(cfg), src, n_scenes=1, grasps_per_scene=12, shard_size=1, seed_offset=40)
    assert main(["relabel", str(src), "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "1 shards (1 relabelled by this run)" in text and "contact-on-approach grasps replayed" in text
    assert json.loads((out / "manifest.json").read_text())["config"]["generation"]["lift"]["abort_on_contact"] is False
    assert main(["relabel", str(out), "--out", str(tmp_path / "again"), "--no-progress"]) == 2
    assert "already relabelled" in capsys.readouterr().err
    assert main(["relabel", str(tmp_path / "none"), "--out", str(tmp_path / "x"), "--no-progress"]) == 2
    assert "no dataset manifest" in capsys.readouterr().err
