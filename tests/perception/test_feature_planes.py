"""One grid_sample for the three planes: the same samples as three, and its hand-written gradient."""

from __future__ import annotations

import pytest
import torch

from bayesgrasp.perception.feature_planes import FeaturePlanes, sample_stacked, sample_stacked_backward


def _planes(batch: int, dtype: torch.dtype, seed: int) -> FeaturePlanes:
    g = torch.Generator().manual_seed(seed)
    xy, xz, yz = (torch.randn(batch, 5, 12, 12, generator=g, dtype=dtype) for _ in range(3))
    return FeaturePlanes(xy, xz, yz, torch.zeros(3, dtype=dtype), torch.full((3,), 0.3, dtype=dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("batch", [1, 3])
def test_stacked_samples_equal_the_per_plane_samples_bit_for_bit(dtype: torch.dtype, batch: int) -> None:
    planes = _planes(batch, dtype, seed=batch)
    g = torch.Generator().manual_seed(7)
    grid = torch.rand(batch, 4, 9, 3, generator=g, dtype=dtype) * 2.4 - 1.2  # some outside: border padding
    stacked = planes.stack()
    assert stacked.shape == (3 * batch, 5, 12, 12)
    out = sample_stacked(stacked, grid)
    assert out.shape == (batch, 4, 9, 5)
    assert torch.equal(out, planes.sample_normalized(grid))


@pytest.mark.parametrize("batch", [1, 2])
def test_stacked_backward_equals_autograd(batch: int) -> None:
    planes = _planes(batch, torch.float64, seed=10 + batch)
    g = torch.Generator().manual_seed(8)
    grid = torch.rand(batch, 17, 3, generator=g, dtype=torch.float64) * 2.2 - 1.1
    upstream = torch.randn(batch, 17, 5, generator=g, dtype=torch.float64)
    leaf = grid.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad((planes.sample_normalized(leaf) * upstream).sum(), leaf)
    got = sample_stacked_backward(planes.stack(), grid, upstream)
    assert got.shape == grid.shape and ref.abs().max() > 0.1
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    # and it is not the gradient of another upstream
    assert (sample_stacked_backward(planes.stack(), grid, upstream.flip(1)) - ref).abs().max() > 1e-3
