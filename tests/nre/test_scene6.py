"""The Ch. 8 TSDF ratio: shapes, the embedding contract, the base-rate conversion, the ensemble's log mean exp."""

import math

import pytest
import torch

from bayesgrasp.models import checkpoint
from bayesgrasp.nre.ensembles import RatioEnsemble
from bayesgrasp.nre.scene6 import TSDFRatio, pack_observation, tsdf_ensemble


def _obs(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    grid = torch.rand(n, 1, 40, 40, 40, generator=g) * (torch.rand(n, 1, 40, 40, 40, generator=g) < 0.05)
    pose = torch.tensor([[0.15, 0.12, 0.09, 0.3]]).expand(n, 4)
    return pack_observation(grid, pose)


def _hands(n: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g)
    return torch.cat([0.1 + 0.1 * torch.rand(n, 3, generator=g), q / q.norm(dim=-1, keepdim=True)], -1)


def test_shapes_broadcast_and_embedding_once_equals_forward():
    net = TSDFRatio(seed=3).eval()
    x = _obs(2)
    assert x.shape == (2, 40**3 + 4)
    e = net.embed_x(x)
    assert e.shape == (2, net.x_embedded_features) and torch.equal(e[:, -4:], x[:, -4:])
    h = _hands(5)
    with torch.no_grad():
        full = net(h[:, None, :], x)  # (5, 1, 7) x (2, X) -> (5, 2)
        assert full.shape == (5, 2)
        assert torch.allclose(full[:, 1], net.forward_embedded(h, e[1]), atol=1e-6)
        # q and -q are the same rotation: the same ratio.
        flipped = torch.cat([h[:, :3], -h[:, 3:]], -1)
        assert torch.allclose(net.forward_embedded(flipped, e[0]), net.forward_embedded(h, e[0]), atol=1e-6)
    with pytest.raises(ValueError, match=r"\(\*, 7\)"):
        net.forward_embedded(h[:, :6], e[0])
    with pytest.raises(ValueError, match="observation vectors"):
        net.embed_x(x[:, :-1])
    with pytest.raises(ValueError, match="pose_4d"):
        pack_observation(torch.zeros(40, 40, 40), torch.zeros(3))


def test_base_rate_turns_the_balanced_logit_into_log_r_bounded_by_minus_log_pi():
    net = TSDFRatio(seed=4).eval()
    net.set_base_rate(0.1)
    e = net.embed_x(_obs(1))[0]
    h = _hands(50)
    with torch.no_grad():
        lg = net.logit_embedded(h, e)
        lr = net.forward_embedded(h, e)
    # log r = log p(S=1 | h, V) - log pi with p(S=1 | h, V) = pi e^l / (pi e^l + 1 - pi).
    p = 0.1 * lg.exp() / (0.1 * lg.exp() + 0.9)
    assert torch.allclose(lr, p.log() - math.log(0.1), atol=1e-5)
    assert bool((lr < -math.log(0.1)).all())
    with pytest.raises(ValueError, match="base_rate"):
        net.set_base_rate(1.0)


def test_ensemble_is_log_mean_exp_of_its_members_and_round_trips(tmp_path):
    members = [TSDFRatio(seed=k).eval() for k in range(4)]
    ens = tsdf_ensemble(members).eval()
    assert isinstance(ens, RatioEnsemble) and ens.combine == "mean_ratio"
    x = _obs(1)[0]
    h = _hands(7)
    with torch.no_grad():
        each = torch.stack([m(h, x) for m in members])
        want = torch.logsumexp(each, 0) - math.log(4)
        assert torch.allclose(ens(h, x), want, atol=1e-5)
        f = ens.embedded_evaluator(ens.embed_x(x))  # the grid embedded once; the head runs per call
        assert torch.allclose(f(h), want, atol=1e-5)
    checkpoint.save(ens, tmp_path / "ens")
    back = checkpoint.load(tmp_path / "ens").eval()
    with torch.no_grad():
        assert torch.allclose(back(h, x), want, atol=1e-6)
    with pytest.raises(TypeError):
        tsdf_ensemble([torch.nn.Linear(2, 2)])


def test_weights_come_from_the_seed_not_the_global_rng():
    torch.manual_seed(0)
    a = TSDFRatio(seed=11)
    torch.manual_seed(1)
    b = TSDFRatio(seed=11)
    assert all(torch.equal(p, q) for p, q in zip(a.state_dict().values(), b.state_dict().values()))
