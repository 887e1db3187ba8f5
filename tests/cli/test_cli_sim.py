"""``bayesgrasp sim``: builds a scene, writes a valid PNG and a rebuildable record."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bayesgrasp.cli import main
from bayesgrasp.sim.scenes import SceneRecord


def test_sim_save_writes_png_and_record(tmp_path, capsys):
    png, rec = tmp_path / "scene.png", tmp_path / "scene.json"
    rc = main(["sim", "--scene", "single", "--seed", "0", "--objects", "random_urdfs_test",
               "--save", str(png), "--record", str(rec), "--renderer", "tiny"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "1 of 1 objects placed" in out and str(png) in out
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 200
    assert np.ptp(img[..., :3]) > 0.3  # a picture, not a blank canvas
    record = SceneRecord.from_json(rec.read_text())
    assert record.kind == "single" and record.seed == 0 and len(record.objects) == 1
    assert json.loads(rec.read_text())["object_set"] == "random_urdfs_test"


def test_sim_rejects_bad_arguments(tmp_path, capsys):
    assert main(["sim", "--save", str(tmp_path / "scene.jpg")]) == 2
    assert "--save" in capsys.readouterr().err
    assert main(["sim", "--objects", str(tmp_path / "nowhere")]) == 2
    assert "objects must be" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["sim", "--scene", "heap"])


def test_sim_is_listed_in_help(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "sim" in capsys.readouterr().out
