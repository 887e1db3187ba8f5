"""UniformSphere and UniformBox."""

import math

import pytest
import scipy.stats
import torch

from bayesgrasp.distributions import UniformBox, UniformSphere, log_sphere_area


def test_sphere_areas_known_values():
    assert math.exp(log_sphere_area(1)) == pytest.approx(2 * math.pi)
    assert math.exp(log_sphere_area(2)) == pytest.approx(4 * math.pi)
    assert math.exp(log_sphere_area(3)) == pytest.approx(2 * math.pi**2)
    x = UniformSphere(3, dtype=torch.float64).sample((5,), generator=0)
    torch.testing.assert_close(
        UniformSphere(3).log_prob(x), torch.full((5,), -math.log(2 * math.pi**2), dtype=torch.float64)
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sphere_samples_are_unit_uniform_and_reproducible(dtype):
    s2 = UniformSphere(2, dtype=dtype)
    x = s2.sample((4000,), generator=0)
    assert x.shape == (4000, 3) and x.dtype == dtype
    assert (x.norm(dim=-1) - 1).abs().max() < (1e-6 if dtype == torch.float32 else 1e-12)
    assert torch.equal(x, s2.sample((4000,), generator=0))
    # Archimedes: the height of a uniform point on S^2 is uniform on [-1, 1]
    assert scipy.stats.kstest(x[:, 2].double().numpy(), scipy.stats.uniform(-1, 2).cdf).pvalue > 1e-3
    # angle on S^1 uniform
    a = UniformSphere(1, dtype=dtype).sample((4000,), generator=1).double()
    phi = torch.atan2(a[:, 1], a[:, 0]).numpy()
    assert scipy.stats.kstest(phi, scipy.stats.uniform(-math.pi, 2 * math.pi).cdf).pvalue > 1e-3


def test_sphere_s3_second_moment_is_isotropic():
    q = UniformSphere(3, dtype=torch.float64).sample((100_000,), generator=2)
    m = (q.unsqueeze(-1) * q.unsqueeze(-2)).mean(0)
    torch.testing.assert_close(m, torch.eye(4, dtype=torch.float64) / 4, atol=0.006, rtol=0)


def test_sphere_bad_input():
    for n in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="n must"):
            UniformSphere(n)
    s = UniformSphere(2)
    with pytest.raises(TypeError, match="generator"):
        s.sample((3,))
    with pytest.raises(ValueError, match="value"):
        s.log_prob(torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="unit sphere"):
        s.log_prob(torch.tensor([1.0, 1.0, 0.0]))


def _box(dtype=torch.float64):
    return UniformBox(torch.tensor([-0.1, 0.0, 0.2], dtype=dtype), torch.tensor([0.1, 0.3, 0.25], dtype=dtype))


def test_box_log_prob_inside_outside_boundary():
    box = _box()
    vol = 0.2 * 0.3 * 0.05
    pts = torch.tensor(
        [[0.0, 0.1, 0.22], [-0.1, 0.0, 0.2], [0.1, 0.3, 0.25], [0.11, 0.1, 0.22], [0.0, -1e-9, 0.22]],
        dtype=torch.float64,
    )
    lp = box.log_prob(pts)
    torch.testing.assert_close(lp[:3], torch.full((3,), -math.log(vol), dtype=torch.float64))
    assert torch.isneginf(lp[3:]).all()
    assert float(box.log_volume) == pytest.approx(math.log(vol))


def test_box_density_integrates_to_one():
    # uniform points on a box twice as large in each axis: mean density * its volume = 1
    box = _box()
    big = UniformBox(box.low - box.width / 2, box.high + box.width / 2)
    x = big.sample((200_000,), generator=0)
    est = float(box.log_prob(x).exp().mean() * big.log_volume.exp())
    assert est == pytest.approx(1.0, rel=0.03)


def test_box_unit_bijection():
    box = _box()
    torch.testing.assert_close(box.to_unit(box.low), -torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(box.to_unit(box.high), torch.ones(3, dtype=torch.float64))
    u = torch.rand(10, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 - 1
    torch.testing.assert_close(box.to_unit(box.from_unit(u)), u)
    x = box.sample((10,), generator=1)
    torch.testing.assert_close(box.from_unit(box.to_unit(x)), x)
    assert (box.to_unit(x).abs() <= 1).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_box_samples_uniform_and_gradients(dtype):
    box = _box(dtype)
    x = box.sample((4000,), generator=2)
    assert x.shape == (4000, 3) and x.dtype == dtype
    assert torch.isfinite(box.log_prob(x)).all()
    u = box.to_unit(x).double()
    for j in range(3):
        assert scipy.stats.kstest(u[:, j].numpy(), scipy.stats.uniform(-1, 2).cdf).pvalue > 1e-3
    low = box.low.clone().requires_grad_(True)
    high = box.high.clone().requires_grad_(True)
    UniformBox(low, high).rsample((20_000,), generator=3).mean(0).sum().backward()
    # E[x] = (low + high) / 2
    torch.testing.assert_close(low.grad, torch.full((3,), 0.5, dtype=dtype), atol=0.01, rtol=0)
    torch.testing.assert_close(high.grad, torch.full((3,), 0.5, dtype=dtype), atol=0.01, rtol=0)


def test_box_batched():
    box = UniformBox(torch.zeros(2, 3, dtype=torch.float64), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert box.batch_shape == (2,) and box.event_shape == (3,)
    assert box.sample((4,), generator=0).shape == (4, 2, 3)
    assert box.log_prob(torch.full((5, 1, 3), 0.5, dtype=torch.float64)).shape == (5, 2)


def test_box_bad_input():
    with pytest.raises(ValueError, match="high must be > low"):
        UniformBox(torch.zeros(3), torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="high"):
        UniformBox(torch.zeros(3), torch.ones(2))
    with pytest.raises(ValueError, match="low"):
        UniformBox(torch.tensor([float("nan"), 0.0]), torch.ones(2))
    with pytest.raises(ValueError):
        UniformBox(torch.tensor(0.0), torch.tensor(1.0))
    with pytest.raises(TypeError, match="low"):
        UniformBox([0.0, 0.0], torch.ones(2))
    box = _box()
    with pytest.raises(TypeError, match="generator"):
        box.sample((2,))
    with pytest.raises(ValueError, match="value"):
        box.log_prob(torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        box.log_prob(torch.full((3,), float("nan"), dtype=torch.float64))


def test_box_expand():
    big = _box().expand((4,))
    assert big.batch_shape == (4,) and big.sample((2,), generator=0).shape == (2, 4, 3)
