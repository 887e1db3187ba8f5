"""Bad output paths and bad inputs give one ``error:`` line and exit 2, before any work.

Each command is given a second, later mistake (a bad flag value, a missing
model or config): the error must be about ``--out``, so the output path is
checked first, before models load or scenes simulate.
"""

from __future__ import annotations

import json

import pytest

from bayesgrasp.cli import main
from bayesgrasp.cli._common import OutputPathError, output_dir, output_file, output_stem


@pytest.fixture
def a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("not a folder\n")
    return f


def _error(capsys) -> str:
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and ": error: " in lines[0], captured.err
    return lines[0]


# (command line with OUT standing for the output path, whether OUT is the file itself or below it)
FOLDER_OUT = {
    "generate": ["generate", "--config", "no_such_config", "--out", "OUT", "--scenes", "1",
                 "--grasps-per-scene", "1"],
    "demo": ["demo", "--threads", "0", "--out", "OUT"],
    "benchmark": ["benchmark", "--planner", "uniform", "--seeds", "x", "--out", "OUT"],
    "toy": ["toy", "--threads", "0", "--out", "OUT"],
    "snre": ["snre", "--config", "no_such_config", "--data", "nowhere", "--model", "nowhere", "--scenes", "1",
             "--grasps-per-scene", "1", "--seed-offset", "0", "--rounds", "0", "--out", "OUT"],
}


@pytest.mark.parametrize("command", sorted(FOLDER_OUT))
def test_out_that_is_a_file_is_refused_first(command, a_file, capsys):
    argv = [str(a_file) if a == "OUT" else a for a in FOLDER_OUT[command]]
    assert main(argv) == 2
    line = _error(capsys)
    assert f"--out {a_file} is an existing file, not a folder" in line
    assert a_file.read_text() == "not a folder\n"


@pytest.mark.parametrize("command", sorted(FOLDER_OUT))
def test_out_below_a_file_is_refused_first(command, a_file, capsys):
    out = a_file / "sub" / "run"
    argv = [str(out) if a == "OUT" else a for a in FOLDER_OUT[command]]
    assert main(argv) == 2
    assert f"--out {out}: {a_file} is an existing file, not a folder" in _error(capsys)


STEM_OUT = {
    "train-grasp": ["train-grasp", "--data", "nowhere", "--threads", "0", "--out", "OUT"],
    "train-occupancy": ["train-occupancy", "--data", "nowhere", "--steps", "0", "--threads", "0", "--out", "OUT"],
}


@pytest.mark.parametrize("command", sorted(STEM_OUT))
def test_checkpoint_stem_below_a_file_is_refused_first(command, a_file, capsys):
    out = a_file / "model"
    argv = [str(out) if a == "OUT" else a for a in STEM_OUT[command]]
    assert main(argv) == 2
    assert f"--out {out}: {a_file} is an existing file, not a folder" in _error(capsys)


def test_benchmark_report_out_must_be_a_file(tmp_path, a_file, capsys):
    # The folders do not exist either: --out is checked first.
    assert main(["benchmark-report", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path} is an existing folder, not a file" in _error(capsys)
    assert main(["benchmark-report", str(tmp_path / "nowhere"), "--out", str(a_file / "report.md")]) == 2
    assert f"{a_file} is an existing file, not a folder" in _error(capsys)


def test_sim_save_below_a_file_is_refused_first(a_file, capsys):
    out = a_file / "scene.png"
    assert main(["sim", "--objects", "no_such_set", "--save", str(out)]) == 2
    assert f"--save {out}: {a_file} is an existing file" in _error(capsys)


def test_demo_library_refuses_an_out_file_before_loading_the_model(a_file, tmp_path):
    from bayesgrasp.cli.demo import run_demo

    # A missing model would be a FileNotFoundError: the output path is checked before it.
    with pytest.raises(OutputPathError, match="out .*is an existing file"):
        run_demo(out=a_file, model=tmp_path / "no_model")


def test_output_helpers_accept_usable_paths(tmp_path, a_file):
    assert output_dir(tmp_path / "new" / "deep") == tmp_path / "new" / "deep"
    assert output_dir(tmp_path) == tmp_path
    assert output_file(tmp_path / "new" / "report.md") == tmp_path / "new" / "report.md"
    assert output_file(a_file) == a_file  # overwritten, as asked
    assert output_stem(tmp_path / "model") == tmp_path / "model"
    (tmp_path / "m.pt").mkdir()
    with pytest.raises(OutputPathError, match=r"m\.pt is an existing folder"):
        output_stem(tmp_path / "m")
    assert not (tmp_path / "new").exists()  # checks only, nothing created


def test_generate_bad_json_config_names_the_file_and_position(tmp_path, capsys):
    config = tmp_path / "broken.json"
    config.write_text('{\n  "name": "x",\n  "scene": {"kind": "packed",}\n}\n')
    assert main(["generate", "--config", str(config), "--out", str(tmp_path / "d"), "--scenes", "1",
                 "--grasps-per-scene", "1"]) == 2
    line = _error(capsys)
    assert f"config file {config}: invalid JSON at line 3, column 30" in line
    assert not (tmp_path / "d").exists()


def test_generate_wrong_config_field_names_the_file_and_field(tmp_path, capsys):
    config = tmp_path / "typo.json"
    config.write_text(json.dumps({"name": "x", "scnee": {"kind": "packed"}}))
    assert main(["generate", "--config", str(config), "--out", str(tmp_path / "d"), "--scenes", "1",
                 "--grasps-per-scene", "1"]) == 2
    line = _error(capsys)
    assert f"config file {config}:" in line and "unknown keys ['scnee']" in line


def test_benchmark_with_a_nan_mesh_is_an_error_not_an_empty_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BAYESGRASP_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "objs"
    folder.mkdir()
    (folder / "spoiled.obj").write_text("v 0 0 0\nv 0.04 0 0\nv 0 nan 0\nv 0 0 0.04\n"
                                        "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    out = tmp_path / "run"
    assert main(["benchmark", "--planner", "uniform", "--rounds", "1", "--seeds", "0", "--objects", str(folder),
                 "--out", str(out), "--no-progress"]) == 2
    line = _error(capsys)
    assert str(folder / "spoiled.obj") in line and "NaN" in line
    assert not (out / "rounds.csv").exists()


def test_benchmark_refuses_a_scene_where_no_object_stays(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BAYESGRASP_CACHE", str(tmp_path / "cache"))
    folder = tmp_path / "towers"
    folder.mkdir()
    # A 0.7 m cube rests with its centre above the 0.3 m workspace: settling removes it.
    (folder / "tower.urdf").write_text(
        '<?xml version="1.0"?>\n<robot name="tower"><link name="tower">'
        '<inertial><mass value="0.1"/><inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/>'
        '</inertial><collision><geometry><box size="0.7 0.7 0.7"/></geometry></collision></link></robot>\n')
    out = tmp_path / "run"
    assert main(["benchmark", "--planner", "uniform", "--rounds", "1", "--seeds", "0", "--objects", str(folder),
                 "--out", str(out), "--no-progress"]) == 2
    line = _error(capsys)
    # A single unplaceable round is a 0-object round (VGN's loop plays it as an empty table); a run in
    # which no round placed anything is a broken set, refused by name.
    assert f"object set '{folder}': no object could be placed in any of the 1 rounds" in line
    rows = (out / "rounds.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].endswith(",0,0,0,nothing_placed")
