"""Exact HPD ranks on a grid posterior, coverage from ranks, and the Monte Carlo band."""

import math

import pytest
import torch

from bayesgrasp.inference.diagnostics import coverage_band, coverage_from_ranks, grid_hpd_ranks

LEVELS = torch.linspace(0.05, 0.95, 19, dtype=torch.float64)


def _posterior(g: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    # Heavy-tailed masses (a cube of exponentials): a peaked posterior with a long tail.
    return (-torch.log(torch.rand(g, generator=gen, dtype=torch.float64))) ** 3


def _draw(p: torch.Tensor, n: int, seed: int) -> torch.Tensor:
    return torch.multinomial(p / p.sum(), n, replacement=True, generator=torch.Generator().manual_seed(seed))


def _coverage(learned: torch.Tensor, truth: torch.Tensor, n: int = 20000, seed: int = 0) -> torch.Tensor:
    cells = _draw(truth, n, seed)
    r = grid_hpd_ranks(torch.log(learned).unsqueeze(0), torch.zeros(n, dtype=torch.long), cells, generator=seed + 1)
    return coverage_from_ranks(r, LEVELS)


def test_ranks_by_hand():
    # masses 0.5, 0.3, 0.2: the middle cell has 0.5 above it and its own 0.3 to share out.
    lm = torch.log(torch.tensor([[0.5, 0.3, 0.2]], dtype=torch.float64))
    r = grid_hpd_ranks(lm, torch.zeros(1000, dtype=torch.long), torch.ones(1000, dtype=torch.long), generator=0)
    assert float(r.min()) >= 0.5 and float(r.max()) <= 0.8
    assert abs(float(r.mean()) - 0.65) < 0.01
    top = grid_hpd_ranks(lm, torch.zeros(5, dtype=torch.long), torch.zeros(5, dtype=torch.long), generator=0)
    assert float(top.max()) <= 0.5  # the mode: nothing above it


def test_calibrated_posterior_is_on_the_diagonal():
    p = _posterior(60, 1)
    cov = _coverage(p, p)
    sd = torch.sqrt(LEVELS * (1 - LEVELS) / 20000)
    assert bool((cov - LEVELS).abs().max() < 4 * sd.max())


def test_ties_and_zero_mass_cells_stay_calibrated():
    # Three plateaus and cells of zero mass: only randomised tie-breaking is exact here.
    p = torch.tensor([3.0] * 5 + [1.0] * 20 + [0.2] * 30 + [0.0] * 10, dtype=torch.float64)
    cov = _coverage(p, p)
    sd = torch.sqrt(LEVELS * (1 - LEVELS) / 20000)
    assert bool((cov - LEVELS).abs().max() < 4 * sd.max())


def test_overdispersed_is_conservative_and_overconfident_falls_below():
    p = _posterior(60, 2)
    wide = _coverage(p.sqrt(), p)
    narrow = _coverage(p.square(), p)
    mid = (LEVELS > 0.2) & (LEVELS < 0.8)
    assert bool((wide[mid] > LEVELS[mid] + 0.03).all())
    assert bool((narrow[mid] < LEVELS[mid] - 0.03).all())


def test_each_pair_uses_its_own_posterior():
    a, b = _posterior(20, 3), _posterior(20, 4)
    lm = torch.log(torch.stack([a, b]))
    cells = torch.arange(20)
    which = torch.tensor([0, 1] * 10)
    both = grid_hpd_ranks(lm, which, cells, generator=5)
    u = torch.rand(20, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    for i in range(20):
        m = torch.softmax(lm[which[i]], 0)
        expect = m[m > m[i]].sum() + u[i] * m[m == m[i]].sum()
        assert math.isclose(float(both[i]), float(expect), abs_tol=1e-12)


def test_bad_inputs():
    lm = torch.zeros(2, 4, dtype=torch.float64)
    idx = torch.zeros(3, dtype=torch.long)
    with pytest.raises(ValueError, match="cell indices"):
        grid_hpd_ranks(lm, idx, torch.tensor([0, 1, 4]), generator=0)
    with pytest.raises(ValueError, match="posterior indices"):
        grid_hpd_ranks(lm, torch.tensor([0, 2, 1]), idx, generator=0)
    with pytest.raises(ValueError, match="integer"):
        grid_hpd_ranks(lm, idx.double(), idx, generator=0)
    with pytest.raises(ValueError, match="finite entry"):
        grid_hpd_ranks(torch.full((1, 3), -math.inf, dtype=torch.float64), idx, idx, generator=0)
    with pytest.raises(ValueError, match="NaN"):
        grid_hpd_ranks(torch.tensor([[0.0, math.nan]]), idx, idx, generator=0)
    with pytest.raises(TypeError):
        grid_hpd_ranks(lm, idx, idx, generator=None)


def test_coverage_from_ranks_and_band():
    r = torch.tensor([0.1, 0.4, 0.6, 0.9], dtype=torch.float64)
    assert coverage_from_ranks(r, [0.0, 0.5, 1.0]).tolist() == [0.0, 0.5, 1.0]
    lo, hi = coverage_band([0.0, 0.5, 1.0], 100)
    assert lo.tolist()[0] == hi.tolist()[0] == 0.0 and lo.tolist()[2] == hi.tolist()[2] == 1.0
    assert math.isclose(float(hi[1] - 0.5), 1.96 * 0.05)
    with pytest.raises(ValueError):
        coverage_band([0.5], 0)
    with pytest.raises(ValueError):
        coverage_from_ranks(torch.zeros(0, dtype=torch.float64), [0.5])
