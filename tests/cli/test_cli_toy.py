import json

from bayesgrasp.cli import main


def test_toy_cli_tiny_budget_writes_results(tmp_path, capsys):
    rc = main(["toy", "--sphere", "1", "--budget", "tiny", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "MMD" in out and "Expected coverage" in out
    data = json.loads((tmp_path / "result.json").read_text())
    assert data["config"]["problem"] == "s1"
    assert (tmp_path / "coverage.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_toy_cli_rejects_unknown_sphere(capsys):
    import pytest

    with pytest.raises(SystemExit):
        main(["toy", "--sphere", "2"])
