"""``bayesgrasp study coverage``: options checked first; the tiny budget end to end, then resumed."""

import json

import pytest

from bayesgrasp.cli import main


def test_bad_options_are_one_error_line(tmp_path, capsys):
    assert main(["study", "coverage", "--out", str(tmp_path / "s"), "--stages", "grid,plot"]) == 2
    assert "--stages must name some of fidelity,grid,train,evaluate" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["study", "coverage", "--out", str(f), "--budget", "tiny"]) == 2
    assert "is an existing file" in capsys.readouterr().err
    assert main(["study", "coverage", "--out", str(tmp_path / "s"), "--repeats", "0"]) == 2
    assert "--repeats" in capsys.readouterr().err
    assert main(["study", "coverage", "--out", str(tmp_path / "s"), "--hidden", "64,x"]) == 2
    assert "--hidden" in capsys.readouterr().err
    assert main(["study", "coverage", "--out", str(tmp_path / "s"), "--train-seeds", "0"]) == 2
    assert "--train-seeds" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@pytest.mark.slow  # about 12 s on a quiet core, twice that on a loaded one
def test_tiny_budget_end_to_end_and_resumed(tmp_path, capsys):
    out = tmp_path / "cov"
    assert main(["study", "coverage", "--out", str(out), "--budget", "tiny"]) == 0
    printed = capsys.readouterr().out
    report = (out / "report.md").read_text()
    assert report in printed and "| nre |" in report and "| bnre |" in report
    for png in ("coverage.png", "posterior_xy.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((out / "results.json").read_text())
    ev = res["evaluation"]
    assert ev["n_pairs"] + ev["n_invalid"] == 16 and len(ev["levels"]) == 21
    curves = ev["coverage"]["all"]["curves"]
    assert set(curves) == {"nre", "bnre"}
    for c in curves.values():
        assert c[0] == 0.0 and c[-1] == 1.0 and all(b >= a for a, b in zip(c, c[1:]))
    assert res["fidelity"]["n"] == 4
    chunks = sorted((out / "grid").glob("chunk_*.npz"))
    stamps = [p.stat().st_mtime_ns for p in chunks]
    # Resumed: nothing is simulated or trained again, and the numbers are the same.
    assert main(["study", "coverage", "--out", str(out), "--budget", "tiny"]) == 0
    assert [p.stat().st_mtime_ns for p in chunks] == stamps
    again = json.loads((out / "results.json").read_text())
    assert again["evaluation"]["coverage"] == ev["coverage"] and again["evaluation"]["tv"] == ev["tv"]
    # More training seeds in the kept folder: replicate 0 is kept, one more per loss is trained.
    assert main(["study", "coverage", "--out", str(out), "--budget", "tiny", "--train-seeds", "2"]) == 0
    grown = json.loads((out / "results.json").read_text())["evaluation"]
    assert set(grown["coverage"]["all"]["curves"]) == {"nre", "bnre", "nre_r1", "bnre_r1"}
    assert grown["coverage"]["all"]["curves"]["nre"] == ev["coverage"]["all"]["curves"]["nre"]
    # Other simulation settings are refused.
    assert main(["study", "coverage", "--out", str(out), "--budget", "tiny", "--repeats", "3"]) == 2
    assert "other settings (repeats)" in capsys.readouterr().err
