"""ProductDistribution over R^3 x S^3 (and batched products)."""


import pytest
import torch

from bayesgrasp.distributions import (
    PowerSpherical,
    ProductDistribution,
    UniformBox,
    UniformSphere,
    log_sphere_area,
    seed_ch7_orientation_prior,
)


def _box():
    return UniformBox(torch.tensor([-0.1, -0.1, 0.0], dtype=torch.float64),
                      torch.tensor([0.1, 0.1, 0.2], dtype=torch.float64))


def _grasp_prior():
    return ProductDistribution([_box(), seed_ch7_orientation_prior(dtype=torch.float64)])


def test_log_prob_is_sum_of_parts_and_shapes():
    prior = _grasp_prior()
    assert prior.batch_shape == () and prior.event_shape == (7,)
    h = prior.sample((6, 5), generator=0)
    assert h.shape == (6, 5, 7)
    x, q = prior.split(h)
    assert x.shape == (6, 5, 3) and q.shape == (6, 5, 4)
    torch.testing.assert_close(prior.log_prob(h), prior.parts[0].log_prob(x) + prior.parts[1].log_prob(q))
    assert torch.isfinite(prior.log_prob(h)).all()
    assert torch.equal(prior.join([x, q]), h)
    assert torch.equal(h, prior.sample((6, 5), generator=0))
    # outside the box: -inf
    h_out = h.clone()
    h_out[..., 0] = 1.0
    assert torch.isneginf(prior.log_prob(h_out)).all()


def test_density_integrates_to_one():
    prior = ProductDistribution([_box(), PowerSpherical(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 2.0)])
    base = ProductDistribution([_box(), UniformSphere(2, dtype=torch.float64)])
    h = base.sample((200_000,), generator=1)
    est = float(torch.exp(prior.log_prob(h) - base.log_prob(h)).mean())
    assert est == pytest.approx(1.0, rel=0.03)
    assert float(-base.log_prob(h[0])) == pytest.approx(float(_box().log_volume) + log_sphere_area(2))


def test_batched_parts_broadcast_and_rsample_gradients():
    loc = torch.nn.functional.normalize(torch.randn(3, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64), dim=-1)
    loc.requires_grad_(True)
    kappa = torch.tensor([1.0, 5.0, 9.0], dtype=torch.float64, requires_grad=True)
    low = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    prod = ProductDistribution([UniformBox(low, low.detach() + 1.0), PowerSpherical(loc, kappa)])
    assert prod.batch_shape == (3,) and prod.has_rsample
    h = prod.rsample((2,), generator=2)
    assert h.shape == (2, 3, 7)
    assert prod.log_prob(h).shape == (2, 3)
    (h * torch.linspace(-1, 1, 7, dtype=torch.float64)).sum().backward()
    assert loc.grad.abs().sum() > 0 and kappa.grad.abs().sum() > 0 and low.grad.abs().sum() > 0
    with pytest.raises(NotImplementedError, match="rsample"):
        _grasp_prior().rsample((2,), generator=0)


def test_entropy_adds():
    ps = PowerSpherical(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), 3.0)
    prod = ProductDistribution([_box(), ps])
    torch.testing.assert_close(prod.entropy(), _box().entropy() + ps.entropy())


def test_with_geometry_product_manifold():
    manifolds = pytest.importorskip("bayesgrasp.geometry.manifolds")
    if not hasattr(manifolds, "R3S3"):
        pytest.skip("bayesgrasp.geometry.manifolds.R3S3 not available yet")
    m = manifolds.R3S3()
    prior = ProductDistribution([_box(), seed_ch7_orientation_prior(dtype=torch.float64)], m)
    h = prior.sample((10,), generator=0)
    m.check_point(h)
    torch.testing.assert_close(prior.log_prob(h), _grasp_prior().log_prob(h))


def test_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        ProductDistribution([])
    with pytest.raises(TypeError, match="parts"):
        ProductDistribution([_box(), "not a distribution"])
    with pytest.raises(ValueError, match="event_shape"):
        ProductDistribution([torch.distributions.Normal(0.0, 1.0)])
    with pytest.raises(ValueError, match="manifold"):
        ProductDistribution([_box()], manifold=object())
    prior = _grasp_prior()
    with pytest.raises(ValueError, match="x"):
        prior.log_prob(torch.zeros(6, dtype=torch.float64))
    with pytest.raises(TypeError, match="generator"):
        prior.sample((2,))
    with pytest.raises(ValueError, match="unit sphere"):
        prior.log_prob(torch.zeros(7, dtype=torch.float64))
