"""benchmarks/bench_grasp_planning.py: Wilson interval, grasp <-> h, one held-out scene end to end and resumed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("bench_grasp_planning")


def test_wilson_interval_known_values(bench):
    lo, hi = bench.wilson_interval(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-5) and hi == pytest.approx(0.76341, abs=1e-5)
    lo, hi = bench.wilson_interval(0, 3)
    assert lo == 0.0 and hi == pytest.approx(0.56150, abs=1e-5)
    for k, n in ((3, 17), (0, 1), (40, 200)):  # mirror symmetry: the interval of failures is 1 - that of successes
        a, b = bench.wilson_interval(k, n)
        c, d = bench.wilson_interval(n - k, n)
        assert a == pytest.approx(1 - d) and b == pytest.approx(1 - c) and a <= k / n <= b
    assert all(math.isnan(v) for v in bench.wilson_interval(0, 0))
    with pytest.raises(ValueError):
        bench.wilson_interval(4, 3)


def test_grasp_h_inverts_the_prior_planners_grasps(bench):
    from bayesgrasp.benchmark.prior_planner import grasps_from_h

    a = torch.tensor([0.3, -2.0, 3.0])
    h4 = torch.cat([torch.rand(3, 3, generator=torch.Generator().manual_seed(0)), torch.stack([a.cos(), a.sin()], -1)], -1)
    for i, g in enumerate(grasps_from_h(h4, [0.5] * 3)):
        assert torch.allclose(bench.grasp_h(g, 4)[0], h4[i].double(), atol=1e-9)
    q = torch.nn.functional.normalize(torch.randn(2, 4, generator=torch.Generator().manual_seed(1)), dim=-1)
    h6 = torch.cat([torch.rand(2, 3, generator=torch.Generator().manual_seed(2)), q], -1)
    for i, g in enumerate(grasps_from_h(h6, [0.5] * 2)):
        assert torch.allclose(bench.grasp_h(g, 6)[0], h6[i].double(), atol=1e-6)


def test_one_held_out_scene_end_to_end_and_resume(bench, tmp_path, capsys):
    pytest.importorskip("pybullet")
    from bayesgrasp.benchmark.rounds import scene_seed
    from bayesgrasp.models import load_default_occupancy
    from bayesgrasp.models.checkpoint import save
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.planning.posterior import GraspModel

    stem = tmp_path / "tiny4"
    save(GraspModel(load_default_occupancy(), grasp_ratio_ensemble(4, 2, hidden=(32,)), 4), stem)
    out = tmp_path / "run"
    argv = ["--out", str(out), "--scenes", "1", "--dofs", "4", "--model4", str(stem), "--n-prior", "100",
            "--k", "4", "--steps", "5", "--n-success-samples", "200", "--no-progress"]
    result = bench.main(argv)
    rows = bench.read_rows(out / "rows.csv")
    assert [r.method for r in rows] == ["uniform4", "occupancy4", "mle4", "map4"]
    assert {r.scene_seed for r in rows} == {scene_seed(900, 0)} and len({r.planner_seed for r in rows}) == 4
    assert all(r.n_objects >= 1 and r.success in (0, 1) and r.reason for r in rows)
    executed = [r for r in rows if r.reason not in ("no_grasp", "empty_observation")]
    assert executed and all(0.0 <= r.p_success <= 1.0 and r.cpu_s > 0 for r in executed)
    for r in rows:
        assert (r.reason == "success") == bool(r.success)
    by = {s["method"]: s for s in result["summary"]}
    assert [by[r.method]["successes"] for r in rows] == [r.success for r in rows]
    assert result["budget"]["scenes"] == 1 and result["seed_rule"].startswith("scene i: bayesgrasp.benchmark.rounds")
    assert "--model4" in result["command"] and result["cpu"]
    md = (out / "results.md").read_text()
    assert "| map4 | 1 |" in md and "95% Wilson" in md
    assert json.loads((out / "results.json").read_text())["summary"] == json.loads(json.dumps(result["summary"]))
    # Rerun: the scene is done, nothing is recomputed, the table is the same.
    text = (out / "rows.csv").read_text()
    again = bench.main(argv)
    assert (out / "rows.csv").read_text() == text and again["summary"] == result["summary"]
    # Other plan settings in the same folder are refused.
    with pytest.raises(SystemExit, match="plan_options"):
        bench.main([*argv, "--steps", "6"])
    capsys.readouterr()
    assert np.isfinite(result["budget"]["cpu_s_total"])
