"""Grasp ratio estimators on occupancy planes: shapes, broadcasting, encode-once, gradients, checkpoints."""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.models import checkpoint
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.grasp_estimators import (
    GraspRatioEstimator,
    grasp_ratio_ensemble,
    planes_to_tensor,
    tensor_to_planes,
)
from bayesgrasp.nre.losses import LabelledNRELoss
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork

SMALL = dict(feature_dim=8, resolution=16, reduced_dim=4, hidden=(32, 32))


def small_network() -> ConvOccupancyNetwork:
    return ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)


def random_grasps(n: int, dof: int, seed: int, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = 0.05 + 0.2 * torch.rand(n, 3, generator=g, dtype=dtype)
    r = torch.randn(n, 2 if dof == 4 else 4, generator=g, dtype=dtype)
    return torch.cat([x, r / r.norm(dim=-1, keepdim=True)], -1)


@pytest.fixture(scope="module")
def planes_tensor() -> torch.Tensor:
    net = small_network()
    points = torch.rand(3, 300, 3, generator=torch.Generator().manual_seed(0)) * 0.2 + 0.05
    with torch.no_grad():
        return planes_to_tensor(net.encode(points))


def test_planes_tensor_round_trip(planes_tensor):
    assert planes_tensor.shape == (3, 3, 8, 16, 16)
    low, high = torch.zeros(3), torch.full((3,), 0.3)
    planes = tensor_to_planes(planes_tensor, low, high)
    assert torch.equal(planes_to_tensor(planes), planes_tensor)
    with pytest.raises(ValueError, match="B, 3, C, R, R"):
        tensor_to_planes(planes_tensor[:, :2], low, high)


@pytest.mark.parametrize("dof", [4, 6])
def test_shapes_and_encode_once(planes_tensor, dof):
    est = GraspRatioEstimator(dof, **SMALL, seed=1)
    h = LabelledNRELoss.join(random_grasps(50, dof, 0), 1.0)
    assert est.theta_dim == h.shape[-1]
    emb = est.embed_x(planes_tensor[0])
    assert emb.shape == (est.x_embedded_features,)
    out = est.forward_embedded(h, emb)
    assert out.shape == (50,)
    assert torch.allclose(out, est(h, planes_tensor[0]), atol=1e-6)
    assert torch.allclose(out, est.forward_embedded(h, emb[None]), atol=1e-6)
    # (M, 1, T) against (B, E) -> (M, B), equal to a loop over observations.
    embs = est.embed_x(planes_tensor)
    grid = est.forward_embedded(h[:, None], embs)
    assert grid.shape == (50, 3)
    for b in range(3):
        assert torch.allclose(grid[:, b], est.forward_embedded(h, embs[b]), atol=1e-5)
    # The loss's layout: (2, B, T) against (B, E).
    pair = est.forward_embedded(h[:6].reshape(2, 3, -1), embs)
    assert pair.shape == (2, 3)
    assert torch.allclose(pair[1, 2], est.forward_embedded(h[5], embs[2]), atol=1e-5)
    # S matters: log r(S=1|h) != log r(S=0|h).
    h0 = LabelledNRELoss.join(h[:, : est.h_dim], 0.0)
    assert not torch.allclose(est.forward_embedded(h0, emb), out)


@pytest.mark.parametrize("dof", [4, 6])
def test_gradient_wrt_grasp_matches_finite_differences(planes_tensor, dof):
    est = GraspRatioEstimator(dof, **SMALL, seed=2).double()
    emb = est.embed_x(planes_tensor[0].double()).detach()
    h = LabelledNRELoss.join(random_grasps(4, dof, 1, torch.float64), 1.0).requires_grad_(True)
    out = est.forward_embedded(h, emb)
    (g,) = torch.autograd.grad(out.sum(), h)
    assert torch.isfinite(g).all() and g[:, :3].abs().sum() > 0
    eps = 1e-6
    for j in range(3):  # position: a Euclidean factor, plain differences apply
        e = torch.zeros_like(h)
        e[:, j] = eps
        with torch.no_grad():
            fd = (est.forward_embedded(h + e, emb) - est.forward_embedded(h - e, emb)) / (2 * eps)
        assert torch.allclose(fd, g[:, j], rtol=1e-4, atol=1e-6)


def test_ratio_depends_on_the_observation_where_the_features_are_read():
    est = GraspRatioEstimator(4, **SMALL, seed=3)
    h = LabelledNRELoss.join(random_grasps(20, 4, 2), 1.0)
    x = torch.randn(3, 8, 16, 16, generator=torch.Generator().manual_seed(0))
    a = est(h, x)
    assert (a - est(h, 2.0 * x)).abs().max() > 1e-3
    # Changing the planes far from every grasp's crop and fingertip point leaves log r unchanged.
    far = x.clone()
    far[0, :, :, 15] += 5.0  # xy plane, column ix = 15: x in [0.28, 0.3], beyond every crop
    assert torch.allclose(est(h[h[:, 0] < 0.2], far), a[h[:, 0] < 0.2], atol=1e-6)


def test_seeds_reproduce_and_differ():
    a = GraspRatioEstimator(6, **SMALL, seed=5)
    b = GraspRatioEstimator(6, **SMALL, seed=5)
    c = GraspRatioEstimator(6, **SMALL, seed=6)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert any(not torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("dof", [4, 6])
def test_checkpoint_round_trip_estimator_and_ensemble(tmp_path, planes_tensor, dof):
    ens = grasp_ratio_ensemble(dof, 3, seed=10, **SMALL)
    assert isinstance(ens, RatioEnsemble) and len(ens.members) == 3
    h = LabelledNRELoss.join(random_grasps(30, dof, 3), 1.0)
    ref = ens(h, planes_tensor[0])
    checkpoint.save(ens, tmp_path / "ens")
    loaded = checkpoint.load(tmp_path / "ens")
    assert isinstance(loaded, RatioEnsemble)
    assert torch.allclose(loaded(h, planes_tensor[0]), ref, atol=1e-6)
    emb = loaded.embed_x(planes_tensor[0])
    assert emb.shape == (3 * loaded.members[0].x_embedded_features,)
    assert torch.allclose(loaded.forward_embedded(h, emb), ref, atol=1e-6)
    one = ens.members[1]
    checkpoint.save(one, tmp_path / "one")
    again = checkpoint.load(tmp_path / "one")
    assert isinstance(again, GraspRatioEstimator) and again.get_config() == one.get_config()
    assert torch.allclose(again(h, planes_tensor[0]), one(h, planes_tensor[0]), atol=1e-6)


def test_unlabelled_estimator_takes_h_only(planes_tensor):
    est = GraspRatioEstimator(4, **SMALL, labelled=False, seed=0)
    h = random_grasps(7, 4, 4)
    assert est(h, planes_tensor[0]).shape == (7,)
    with pytest.raises(ValueError, match="theta"):
        est(LabelledNRELoss.join(h, 1.0), planes_tensor[0])


def test_bad_inputs_are_named(planes_tensor):
    est = GraspRatioEstimator(6, **SMALL, seed=0)
    h = LabelledNRELoss.join(random_grasps(5, 6, 5), 1.0)
    with pytest.raises(ValueError, match="theta"):
        est(h[:, :5], planes_tensor[0])
    bad = h.clone()
    bad[:, 3:7] *= 2.0
    with pytest.raises(ValueError, match="unit quat_xyzw"):
        est(bad, planes_tensor[0])
    with pytest.raises(ValueError, match="stacked planes"):
        est(h, planes_tensor[0, :, :4])
    with pytest.raises(ValueError, match="broadcast"):
        est.forward_embedded(h[:, None].expand(5, 2, -1), est.embed_x(planes_tensor))
    with pytest.raises(ValueError, match="dof"):
        GraspRatioEstimator(5)
    with pytest.raises(ValueError, match="high"):
        GraspRatioEstimator(4, low=(0.3, 0.0, 0.0), high=(0.0, 0.3, 0.3))


def test_labelled_nre_loss_trains_through_the_estimator(planes_tensor):
    """A few Adam steps on a fixed labelled batch lower the loss (gradients reach every parameter)."""
    est = GraspRatioEstimator(4, **SMALL, seed=7)
    loss_fn = LabelledNRELoss(est)
    g = torch.Generator().manual_seed(0)
    n = 48
    h = random_grasps(n, 4, 6)
    # Success iff the grasp is in the left half: learnable from the position.
    s = (h[:, 0] < 0.15).float()
    obs = planes_tensor[torch.randint(0, 3, (n,), generator=g)]
    groups = torch.arange(n) % 3
    opt = torch.optim.Adam(est.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        loss = loss_fn(h, s, obs, groups=groups)
        opt.zero_grad()
        loss.backward()
        if first is None:
            first = float(loss.detach())
            assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in est.parameters())
        opt.step()
    assert float(loss.detach()) < first - 0.15
    assert math.isfinite(float(loss.detach()))
