"""RatioEstimator: shapes, broadcasting, embedded path, gradients, bad input."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from bayesgrasp.nre.embeddings import IdentityEmbedding, r3s3_embedding
from bayesgrasp.nre.estimators import RatioEstimator


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _grasps(n: int, seed: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    g = _gen(seed)
    pos = torch.rand(n, 3, generator=g, dtype=dtype)
    q = torch.randn(n, 4, generator=g, dtype=dtype)
    return torch.cat((pos, q / q.norm(dim=-1, keepdim=True)), dim=-1)


class CountingEmbedding(nn.Module):
    """A real linear x-encoder that counts its calls."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        self.linear = nn.Linear(in_features, out_features)
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return torch.tanh(self.linear(x))


class FlattenVoxels(nn.Module):
    """x (*, 1, 4, 4, 4) -> (*, 8): a tiny real conv encoder."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv3d(1, 2, kernel_size=3, stride=2, padding=1)
        self.out_features = 16

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch = x.shape[:-4]
        y = self.conv(x.reshape(-1, 1, 4, 4, 4))
        return y.reshape(*batch, 16)


def _estimator(seed: int = 0, **kw) -> RatioEstimator:
    kw.setdefault("theta_embedding", r3s3_embedding([0.0] * 3, [1.0] * 3))
    return RatioEstimator(7, 5, hidden=(16, 16), seed=seed, **kw)


def test_shapes_and_broadcasting() -> None:
    est = _estimator()
    theta = _grasps(10, seed=1)
    x = torch.randn(5, generator=_gen(2))
    assert est(theta, x).shape == (10,)
    assert est(theta, x[None]).shape == (10,)
    assert est(theta, x.expand(10, 5)).shape == (10,)
    torch.testing.assert_close(est(theta, x), est(theta, x.expand(10, 5)))
    # (A, B) grid of thetas against B observations
    xs = torch.randn(3, 5, generator=_gen(3))
    grid = _grasps(12, seed=4).reshape(4, 3, 7)
    out = est(grid, xs)
    assert out.shape == (4, 3)
    looped = torch.stack([torch.stack([est(grid[a, b], xs[b]) for b in range(3)]) for a in range(4)])
    torch.testing.assert_close(out, looped)
    with pytest.raises(ValueError, match="broadcast"):
        est(_grasps(4, seed=5), torch.randn(3, 5, generator=_gen(6)))


def test_embedded_path_agrees_and_encodes_once() -> None:
    enc = CountingEmbedding(5, 8)
    est = _estimator(x_embedding=enc)
    assert est.x_embedded_features == 8
    x = torch.randn(5, generator=_gen(7))
    thetas = [_grasps(100, seed=s) for s in (8, 9, 10)]
    direct = [est(t, x) for t in thetas]
    enc.calls = 0
    x_emb = est.embed_x(x)
    assert x_emb.shape == (8,)
    reused = [est.forward_embedded(t, x_emb) for t in thetas]
    assert enc.calls == 1
    for a, b in zip(direct, reused):
        torch.testing.assert_close(a, b)


def test_split_first_layer_equals_one_linear_on_concatenation() -> None:
    est = RatioEstimator(3, 2, hidden=(8,), seed=11)
    theta = torch.randn(6, 3, generator=_gen(12))
    x = torch.randn(6, 2, generator=_gen(13))
    cat_layer = nn.Linear(5, 8)
    with torch.no_grad():
        cat_layer.weight.copy_(torch.cat((est.theta_in.weight, est.x_in.weight), dim=1))
        cat_layer.bias.copy_(est.theta_in.bias)
    expected = est.trunk(cat_layer(torch.cat((theta, x), dim=-1))).squeeze(-1)
    torch.testing.assert_close(est(theta, x), expected)


def test_gradients_reach_every_parameter_and_inputs() -> None:
    est = _estimator(x_embedding=CountingEmbedding(5, 4))
    theta = _grasps(8, seed=14).requires_grad_(True)
    x = torch.randn(8, 5, generator=_gen(15))
    est(theta, x).sum().backward()
    for name, p in est.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert theta.grad is not None and torch.isfinite(theta.grad).all()


def test_seeded_init_is_reproducible_and_seed_dependent() -> None:
    a, b, c = _estimator(seed=0), _estimator(seed=0), _estimator(seed=1)
    for (ka, pa), (_, pb), (_, pc) in zip(a.state_dict().items(), b.state_dict().items(), c.state_dict().items()):
        assert torch.equal(pa, pb), ka
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()))
    # default-like scale: |w| <= 1 / sqrt(fan_in) with fan_in of the concatenated first layer
    bound = 1.0 / (12 + 5) ** 0.5
    assert a.theta_in.weight.abs().max() <= bound and a.x_in.weight.abs().max() <= bound


def test_float64_and_linear_model() -> None:
    est = RatioEstimator(2, 1, hidden=(), seed=3).double()
    theta = torch.randn(4, 2, generator=_gen(16), dtype=torch.float64)
    out = est(theta, torch.zeros(1, dtype=torch.float64))
    assert out.dtype == torch.float64 and out.shape == (4,)
    w = est.theta_in.weight[0]
    torch.testing.assert_close(out, theta @ w + est.theta_in.bias[0])


def test_multi_axis_observation_with_encoder() -> None:
    est = RatioEstimator(7, (1, 4, 4, 4), x_embedding=FlattenVoxels(), hidden=(8,), seed=4)
    vox = torch.rand(2, 1, 4, 4, 4, generator=_gen(17))
    assert est(_grasps(2, seed=18), vox).shape == (2,)
    assert est(_grasps(5, seed=18), vox[0]).shape == (5,)
    with pytest.raises(ValueError, match="x must have shape"):
        est(_grasps(2, seed=18), torch.rand(2, 4, 4, 4, generator=_gen(19)))
    with pytest.raises(ValueError, match="x_embedding"):
        RatioEstimator(7, (1, 4, 4, 4))


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="theta_dim"):
        RatioEstimator(0, 3)
    with pytest.raises(ValueError, match="x_dim"):
        RatioEstimator(3, 0)
    with pytest.raises(ValueError, match="theta_embedding"):
        RatioEstimator(3, 2, theta_embedding=IdentityEmbedding(4))
    with pytest.raises(TypeError, match="out_features"):
        RatioEstimator(3, 2, x_embedding=nn.Tanh())
    with pytest.raises(ValueError, match="activation"):
        RatioEstimator(3, 2, activation=nn.Hardswish)
    with pytest.raises(ValueError, match="hidden"):
        RatioEstimator(3, 2, hidden=(8, 0))
    est = RatioEstimator(3, 2, hidden=(4,), seed=0)
    with pytest.raises(ValueError, match="theta"):
        est(torch.ones(4, 2), torch.ones(2))
    with pytest.raises(ValueError, match="theta"):
        est(torch.tensor([[float("inf"), 0.0, 0.0]]), torch.ones(2))
    with pytest.raises(ValueError, match="x"):
        est(torch.ones(4, 3), torch.ones(3))
    with pytest.raises(ValueError, match="x"):
        est(torch.ones(4, 3), torch.tensor([float("nan"), 1.0]))
    with pytest.raises(TypeError, match="theta"):
        est([[1.0, 2.0, 3.0]], torch.ones(2))
    with pytest.raises(TypeError, match="seed"):
        RatioEstimator(3, 2, seed=1.5)
