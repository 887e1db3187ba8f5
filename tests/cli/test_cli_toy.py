import json
import re

import pytest
import torch

from bayesgrasp.cli import main


def test_toy_cli_tiny_budget_writes_results(tmp_path, capsys):
    rc = main(["toy", "--sphere", "1", "--budget", "tiny", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    data = json.loads((tmp_path / "result.json").read_text())
    assert data["config"]["problem"] == "s1"
    # What is printed is what was measured and saved: the MMD summary, the floor, every coverage level.
    median = lambda v: float(torch.tensor(v).median())  # noqa: E731  (the summary's median)
    m = re.search(r"median (\d+\.\d+)  mean (\d+\.\d+)", out)
    assert m, out
    assert float(m.group(1)) == pytest.approx(median(data["mmd_linear"]), abs=5e-6)
    assert float(m.group(2)) == pytest.approx(sum(data["mmd_linear"]) / len(data["mmd_linear"]), abs=5e-6)
    floor = re.search(r"exact-vs-exact floor (\d+\.\d+)", out)
    assert floor and float(floor.group(1)) == pytest.approx(median(data["mmd_linear_exact"]), abs=5e-6)
    rows = re.findall(r"^  (\d\.\d\d) -> +(\d\.\d{3}) (#*)$", out, flags=re.M)
    assert len(rows) == len(data["coverage_levels"]) == len(data["coverage"])
    for (lv, c, bar), want_lv, want_c in zip(rows, data["coverage_levels"], data["coverage"]):
        assert float(lv) == pytest.approx(want_lv, abs=5e-3) and float(c) == pytest.approx(want_c, abs=5e-4)
        assert len(bar) == int(round(40 * want_c))
    assert (tmp_path / "coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_toy_cli_rejects_unknown_sphere(capsys):
    with pytest.raises(SystemExit):
        main(["toy", "--sphere", "2"])
