"""benchmarks/bench_scene6_calibration.py end to end on a tiny fake Ch. 8 run (3 seen and 2 unseen scenes, no lift test)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bayesgrasp.experiments.ch8.config import budget_config
from bayesgrasp.inference.calibration import calibrator_from_dict
from bayesgrasp.models import checkpoint


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("bench_scene6_calibration")


def _fake_run(folder: Path) -> Path:
    """config.json and eval/{seen,unseen}.jsonl: 8 attempts per strategy per scene, random h and labels."""
    cfg = budget_config("reduced")
    (folder / "eval").mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(cfg.to_dict()))
    rng = np.random.default_rng(0)
    for set_name, offset, n in (("seen", 1_000_000, 3), ("unseen", 2_000_000, 2)):
        lines = []
        for i in range(n):
            for strategy in ("prior_sample", "map", "mle"):
                for _ in range(8):
                    q = rng.normal(size=4)
                    h = [*rng.uniform(0.1, 0.2, 2), rng.uniform(0.03, 0.1), *(q / np.linalg.norm(q))]
                    lines.append({"set": set_name, "scene_seed": offset + i, "strategy": strategy, "h": h,
                                  "value": 0.0, "label": bool(rng.random() < 0.4)})
        lines.append({"set": set_name, "scene_seed": offset + 50, "strategy": None, "skipped": "EmptySceneError"})
        (folder / "eval" / f"{set_name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return folder


def test_bench_scene6_calibration_fits_on_seen_scenes_measures_the_rest_and_saves_the_model(bench, tmp_path):
    run = _fake_run(tmp_path / "run")
    out = tmp_path / "out"
    assert bench.main(["--run", str(run), "--out", str(out), "--fit-scenes", "2", "--min-fit", "20",
                       "--save-model", str(out / "cal"), "--no-progress"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["n_attempts"] == 5 * 24 and res["n_fit"] == 48
    assert res["scenes"] == {"seen_held_out": 1, "unseen": 2, "fit": 2}
    assert set(res["unseen"]) == {"all", "prior_sample", "map", "mle"}
    assert res["unseen"]["all"]["raw"]["n"] == 48 and set(res["unseen"]["all"]) == {"raw", "isotonic", "temperature"}
    assert (out / "reliability.png").stat().st_size > 0 and "| unseen | map | isotonic |" in (out / "results.md").read_text()
    model = checkpoint.load(out / "cal")
    assert model.calibrator.to_dict() == calibrator_from_dict(res["calibrators"]["isotonic"]).to_dict()
    # The probabilities in attempts.csv are the model's raw ones, in [0, 1].
    rows = bench.read_csv(out / "attempts.csv")
    p = np.array([r["p_raw"] for r in rows])
    assert np.all((p >= 0) & (p <= 1))
    assert np.allclose(p, [np.mean(r["p_members"]) for r in rows], atol=1e-6)
    # --reuse reads them back and reproduces the report.
    out2 = tmp_path / "out2"
    out2.mkdir()
    (out2 / "attempts.csv").write_text((out / "attempts.csv").read_text())
    assert bench.main(["--run", str(run), "--out", str(out2), "--fit-scenes", "2", "--min-fit", "20", "--reuse",
                       "--no-progress"]) == 0
    res2 = json.loads((out2 / "results.json").read_text())
    assert res2["unseen"] == res["unseen"] and res2["calibrators"] == res["calibrators"]
