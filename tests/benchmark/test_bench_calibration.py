"""benchmarks/bench_calibration.py: fit on half the scenes, measure on the other, end to end on a tiny dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bayesgrasp.inference.calibration import calibrator_from_dict
from bayesgrasp.models import checkpoint


@pytest.fixture(scope="module")
def bench(load_bench):
    return load_bench("bench_calibration")


def synthetic_rows(n_scenes: int, per_scene: int, seed: int) -> dict[str, np.ndarray]:
    """Grasp rows of an over-confident model: p = sigmoid(3 z), P(success) = sigmoid(z)."""
    rng = np.random.default_rng(seed)
    n = n_scenes * per_scene
    z = rng.normal(0.0, 1.5, n)
    return {"scene_seed": np.repeat(np.arange(n_scenes) + 1000, per_scene), "grasp_index": np.arange(n),
            "folder": np.zeros(n, int), "proposal": np.where(np.arange(n) % 2 == 0, "prior", "surface"),
            "label": (rng.random(n) < 1 / (1 + np.exp(-z))).astype(int), "p_raw": 1 / (1 + np.exp(-3 * z)),
            "success_rate": np.full(n, 0.5)}


def test_evaluate_fits_on_some_scenes_and_measures_on_the_others(bench):
    data = synthetic_rows(40, 250, seed=0)
    data["p_raw"][:3] = np.nan  # a scene without a p(S = 1 | obs) estimate is left out
    report, stored, fit = bench.evaluate(data, ["temperature", "isotonic"], 0.5, seed=1, n_bins=10, min_fit=100)
    finite = np.isfinite(data["p_raw"])
    seeds_fit, seeds_held = set(data["scene_seed"][fit]), set(data["scene_seed"][~fit & finite])
    assert not (fit & ~finite).any()
    assert seeds_fit.isdisjoint(seeds_held) and len(seeds_fit) == 20
    assert report["n_grasps"] == 10000 - 3 and report["n_nan"] == 3
    assert report["n_fit"] + report["n_held_out"] == report["n_grasps"]
    held = report["held_out"]
    assert set(held) == {"all", "proposal=prior", "proposal=surface"}
    assert held["all"]["raw"]["ece"] > 0.12
    assert held["all"]["temperature"]["ece"] < 0.03 and held["all"]["isotonic"]["ece"] < 0.03
    assert calibrator_from_dict(stored["temperature"]).temperature == pytest.approx(3.0, abs=0.3)
    assert sum(held["proposal=prior"]["raw"]["counts"]) + sum(held["proposal=surface"]["raw"]["counts"]) \
        == held["all"]["raw"]["n"]
    with pytest.raises(SystemExit, match="min-fit"):
        bench.evaluate(data, ["isotonic"], 0.5, seed=1, n_bins=10, min_fit=10**6)
    text = bench.markdown(report, ["# t"])
    assert f"| all | temperature | {held['all']['temperature']['n']} | {held['all']['temperature']['ece']:.4f} |" in text


def test_end_to_end_on_a_tiny_dataset(bench, tmp_path, tiny_generation_config):
    from bayesgrasp.data import load_config, run_generation
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
    from bayesgrasp.planning import GraspModel

    run_generation(load_config(tiny_generation_config), tmp_path / "data", n_scenes=4, grasps_per_scene=12,
                   seed_offset=700000)
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    model = GraspModel(occ, grasp_ratio_ensemble(6, 2, seed=0, feature_dim=8, resolution=16, reduced_dim=4, hidden=(16,)),
                       6, n_points=64)
    checkpoint.save(model, tmp_path / "tiny")
    out = tmp_path / "out"
    assert bench.main(["--data", str(tmp_path / "data"), "--out", str(out), "--model", str(tmp_path / "tiny"),
                       "--n-success-samples", "200", "--min-fit", "5", "--no-progress",
                       "--save-model", str(tmp_path / "tiny_cal")]) == 0
    results = json.loads((out / "results.json").read_text())
    rows = (out / "grasps.csv").read_text().splitlines()
    assert results["n_grasps"] == len(rows) - 1 > 0 and results["n_scenes"] == 4
    assert set(results["calibrators"]) == {"temperature", "isotonic"}
    assert (out / "reliability.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    calibrated = checkpoint.load(tmp_path / "tiny_cal")
    assert calibrated.calibrator.to_dict() == results["calibrators"][results["best"]]
