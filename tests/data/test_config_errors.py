"""A bad generation configuration file is named, with the line and column or the entry at fault."""

from __future__ import annotations

import json

import pytest

from bayesgrasp.data.generation import load_config


def test_json_syntax_error_names_the_file_line_and_column(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{\n  "name": "x",\n  "dof": 6\n  "gripper": "panda"\n}\n')
    with pytest.raises(ValueError, match=rf"config file {path}: invalid JSON at line 4, column 3: "
                                         r"Expecting ',' delimiter"):
        load_config(path)


@pytest.mark.parametrize("raw, message", [
    ({"scnee": {"kind": "packed"}}, r"config has unknown keys \['scnee'\]"),
    ({"scene": "packed"}, r"config scene must be a JSON object, got 'packed'"),
    ({"occupancy": 5}, r"config occupancy must be a JSON object or null, got 5"),
    ({"dof": "six"}, r"config dof must be 4 or 6, got 'six'"),
    ({"scene": {"kind": "heap"}}, r"config scene\.kind must be one of"),
    ([1, 2], r"config must be a JSON object, got list"),
])
def test_wrong_field_names_the_file_and_the_field(tmp_path, raw, message):
    path = tmp_path / "wrong.json"
    path.write_text(json.dumps(raw))
    with pytest.raises(ValueError, match=rf"^config file {path}: {message}"):
        load_config(path)


def test_mapping_configs_keep_their_messages():
    with pytest.raises(ValueError, match=r"^config dof must be 4 or 6"):
        load_config({"dof": 5})
    assert load_config("single_depth")["name"] == "single_depth"
