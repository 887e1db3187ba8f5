"""The shared input checks and shape helpers of ``bayesgrasp._checks``."""

from __future__ import annotations

import itertools

import pytest
import torch

from bayesgrasp._checks import broadcast_shapes


def test_broadcast_shapes_agrees_with_torch_on_every_small_case() -> None:
    sizes = (0, 1, 2, 3)
    shapes = [()] + [(a,) for a in sizes] + [(a, b) for a in sizes for b in sizes] + [(2, 1, 3), (1, 0, 1)]
    for combo in itertools.chain(itertools.product(shapes, repeat=2), itertools.product(shapes[:8], repeat=3)):
        try:
            expected = torch.broadcast_shapes(*combo)
        except RuntimeError:
            with pytest.raises(RuntimeError, match="broadcast"):
                broadcast_shapes(*combo)
            continue
        got = broadcast_shapes(*combo)
        assert isinstance(got, torch.Size) and got == expected, combo
    assert broadcast_shapes() == torch.Size([])
    assert broadcast_shapes(torch.Size([5, 1]), torch.zeros(4).shape) == torch.Size([5, 4])
