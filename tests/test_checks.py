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


def test_trusted_values_skips_only_the_value_checks_and_nests() -> None:
    import pytest
    import torch

    from bayesgrasp._checks import check_finite, check_tensor, trusted_values, values_trusted
    from bayesgrasp.geometry.manifolds import Sphere

    bad = torch.tensor([1.0, float("nan")])
    off = torch.tensor([[3.0, 0.0]])  # not on S^1
    s1 = Sphere(1)
    with pytest.raises(ValueError, match="non-finite"):
        check_finite(bad, "x")
    with pytest.raises(ValueError):
        s1.check_point(off)
    assert not values_trusted()
    with trusted_values():
        assert values_trusted()
        assert check_finite(bad, "x") is bad
        assert s1.check_point(off) is off
        with trusted_values():
            assert values_trusted()
        assert values_trusted()  # the inner block restored the outer state
        with pytest.raises(TypeError):  # type and shape checks stay
            check_tensor(torch.tensor([1, 2]), "x")
        with pytest.raises(ValueError):
            s1.check_point(torch.zeros(1, 3))
    assert not values_trusted()
    with pytest.raises(ValueError, match="non-finite"):
        check_finite(bad, "x")
