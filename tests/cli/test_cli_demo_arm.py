"""``bayesgrasp demo --arm ... --gif``: the planned grasp executed through an arm and filmed (slow: the full demo)."""

from __future__ import annotations

import json

import pytest

from bayesgrasp.cli import main

pytest.importorskip("ompl")

FAST = {"n_prior": 200, "k": 4, "steps": 10, "n_success_samples": 200}


@pytest.mark.slow
def test_demo_with_an_arm_writes_a_gif(tmp_path, capsys):
    out = tmp_path / "d"
    rc = main(["demo", "--arm", "ur5", "--gif", "--samples", "0", "--out", str(out),
               "--plan-options", json.dumps(FAST)])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    assert r["arm"]["name"] == "ur5" and r["arm"]["motion_planning_s"] > 0
    assert r["pose"] is not None  # the shipped model's grasp on seed 0 is reachable: executed and filmed
    assert (out / "arm.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")
    assert "arm ur5: motion planning" in capsys.readouterr().out


def test_gif_needs_an_arm(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--arm", "kuka", "--out", str(tmp_path / "x")])
    from bayesgrasp.cli.demo import run_demo

    with pytest.raises(ValueError, match="gif needs an arm"):
        run_demo(out=tmp_path / "y", gif=True)
