"""The brute-force coverage study: grid, brute-force posterior, seeded resumable simulation."""

import json
import math

import numpy as np
import pytest
import torch

from bayesgrasp.experiments.coverage import (
    CoverageConfig,
    brute_force_posterior,
    budget_config,
    cell_of,
    grasp_features,
    grid_cells,
    learned_log_mass,
    run_coverage,
    simulate_stage,
)


def test_brute_force_posterior_on_a_tiny_grid():
    # 3 cells: cell 0 succeeds 2 of 4, cell 1 never (4 rows), cell 2 always (2 rows).
    cell = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    label = np.array([1, 1, 0, 0, 0, 0, 0, 0, 1, 1], bool)
    post, p = brute_force_posterior(cell, label, 3)
    np.testing.assert_allclose(p, [0.5, 0.0, 1.0])
    # p(c | S) is proportional to the frequencies, not the counts: cell 2 has fewer rows.
    np.testing.assert_allclose(post[1], [0.5 / 1.5, 0.0, 1.0 / 1.5])
    np.testing.assert_allclose(post[0], [0.5 / 1.5, 1.0 / 1.5, 0.0])
    post4, p4 = brute_force_posterior(cell, label, 4)  # a cell with no rows gets no mass
    assert math.isnan(p4[3]) and post4[:, 3].tolist() == [0.0, 0.0]
    with pytest.raises(ValueError, match="S = 1"):
        brute_force_posterior(cell, np.zeros(10, bool), 3)
    with pytest.raises(ValueError, match="cell indices"):
        brute_force_posterior(cell, label, 2)


def test_cells_and_features():
    cfg = budget_config("tiny", grid=(3, 4, 5))
    corners, size = grid_cells(cfg)
    assert corners.shape == (60, 3)
    np.testing.assert_array_equal(cell_of(corners + size / 2, cfg), np.arange(60))
    np.testing.assert_array_equal(cell_of(corners + size * 0.999, cfg), np.arange(60))
    np.testing.assert_allclose(corners.min(0), cfg.low)
    np.testing.assert_allclose((corners + size).max(0), cfg.high)
    h = torch.tensor([[0.15, 0.15, 0.3], [0.19, 0.08, 0.3 + math.pi]], dtype=torch.float64)
    f = grasp_features(h, cfg)
    assert f.shape == (2, 4)
    np.testing.assert_allclose(f[1, :2], [1.0, -1.0])
    np.testing.assert_allclose(f[0, 2:], f[1, 2:], atol=1e-12)  # a half turn is the same grasp


def test_learned_log_mass_of_a_constant_ratio_is_uniform():
    cfg = budget_config("tiny")

    class Flat(torch.nn.Module):
        def forward(self, theta, x):
            return torch.zeros(theta.shape[:-1]) + 3.0 * x[..., 0]

    lm = learned_log_mass(Flat(), cfg)
    assert lm.shape == (2, cfg.n_cells)
    np.testing.assert_allclose(lm[0].numpy(), 0.0, atol=1e-12)
    np.testing.assert_allclose(lm[1].numpy(), 3.0, atol=1e-12)


def test_rows_are_seeded_and_resumable(tmp_path):
    cfg = budget_config("tiny", chunk=3)
    a = simulate_stage(cfg, tmp_path / "a", "grid", 7)
    assert a["index"].tolist() == list(range(7)) and len(set(a["seed"].tolist())) == 7
    assert (a["cell"] == np.arange(7) // cfg.repeats).all()
    corners, size = grid_cells(cfg)
    assert ((a["h"] >= corners[a["cell"]]) & (a["h"] <= corners[a["cell"]] + size)).all()
    # A lost chunk is simulated again and comes out the same; kept ones are not redone.
    kept = (tmp_path / "a" / "grid" / "chunk_00000.npz").stat().st_mtime_ns
    (tmp_path / "a" / "grid" / "chunk_00001.npz").unlink()
    b = simulate_stage(cfg, tmp_path / "a", "grid", 7)
    assert (tmp_path / "a" / "grid" / "chunk_00000.npz").stat().st_mtime_ns == kept
    for k in a:
        if k not in ("time_s", "time_full_s"):  # wall-clock, the only thing that may differ
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # Another folder, another chunking: each row depends on its seed alone.
    c = simulate_stage(budget_config("tiny", chunk=5), tmp_path / "c", "grid", 7)
    for k in ("seed", "h", "label", "reason", "finger_force", "table"):
        np.testing.assert_array_equal(a[k], c[k], err_msg=k)


def test_a_folder_with_other_settings_is_refused(tmp_path):
    cfg = budget_config("tiny")
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    with pytest.raises(ValueError, match="repeats"):
        run_coverage(budget_config("tiny", repeats=3), tmp_path, stages=("grid",))
    assert CoverageConfig.from_dict(json.loads((tmp_path / "config.json").read_text())) == cfg


def test_bad_config():
    with pytest.raises(ValueError, match="grid"):
        CoverageConfig(grid=(2, 0, 2))
    with pytest.raises(ValueError, match="n_train"):
        CoverageConfig(n_train=3)
    with pytest.raises(ValueError, match="budget"):
        budget_config("huge")
