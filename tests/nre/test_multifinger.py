"""Ch. 7 ratio networks: hand encoding, the success ratio's Bayes conversion, checkpoints."""

import math

import pytest
import torch

from bayesgrasp.models import checkpoint
from bayesgrasp.nre.multifinger import (
    GRASP_TYPES,
    HandEncoding,
    ImageRatio,
    StateRatio,
    SuccessRatio,
    preprocess_depth,
)

LOW, HIGH = [0.1, 0.1, 0.1], [0.2, 0.2, 0.22]


def _hands(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 3, generator=g) * 0.1 + 0.1
    q = torch.randn(n, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    t = torch.randint(0, 3, (n, 1), generator=g).float()
    return torch.cat([x, q, t], -1)


def test_hand_encoding_is_the_seeds_13_vector_and_antipodal():
    enc = HandEncoding(LOW, HIGH, seed=0)
    h = _hands(5)
    e = enc(h)
    assert e.shape == (5, 13)
    flipped = h.clone()
    flipped[:, 3:7] *= -1
    assert torch.allclose(enc(flipped), e)  # q and -q: one rotation, one input
    assert torch.allclose(e[:, :3], 2 * (h[:, :3] - 0.1) / torch.tensor([0.1, 0.1, 0.12]) - 1, atol=1e-6)
    bad = h.clone()
    bad[0, 7] = 3
    with pytest.raises(ValueError, match="grasp-type"):
        enc(bad)
    with pytest.raises(ValueError, match=r"\(\*, 8\)"):
        enc(h[:, :7])


def test_success_ratio_converts_the_balanced_logit_by_bayes():
    net = SuccessRatio(LOW, HIGH, base_rate=0.04, seed=1)
    h = _hands(64)
    lg, log_r = net.logit(h), net(h)
    pi = 0.04
    p = pi * lg.exp() / (pi * lg.exp() + 1 - pi)  # p(S=1 | h) from p(h | S=1) / p(h | S=0)
    assert torch.allclose(net.log_success_probability(h), p.log(), atol=1e-5)
    assert torch.allclose(log_r, p.log() - math.log(pi), atol=1e-5)
    assert bool((net.log_success_probability(h) <= 0).all())
    with pytest.raises(ValueError, match="base_rate"):
        net.set_base_rate(1.0)


def test_preprocess_depth_maps_to_zero_or_045_to_1():
    d = torch.tensor([[0.0, float("nan"), 0.3], [0.65, 1.0, 5.0]])
    out = preprocess_depth(d)
    assert out[0, 0] == 0 and out[0, 1] == 0
    assert torch.allclose(out[0, 2], torch.tensor(0.45)) and torch.allclose(out[1, 2], torch.tensor(1.0))
    assert torch.allclose(out[1, 0], torch.tensor(0.45 + 0.55 * 0.5))


def test_observation_factors_broadcast_and_round_trip_checkpoints(tmp_path):
    img = ImageRatio(LOW, HIGH, image_shape=(60, 80), seed=2)
    st = StateRatio(LOW, HIGH, state_dim=17, seed=3)
    st.set_standardisation(torch.randn(10, 17, generator=torch.Generator().manual_seed(0)))
    h = _hands(7)
    x = torch.rand(60, 80, generator=torch.Generator().manual_seed(1))
    emb = img.embed_x(x)
    assert img.forward_embedded(h, emb).shape == (7,)
    assert img.forward_embedded(torch.stack([h, h]), img.embed_x(torch.stack([x] * 7))).shape == (2, 7)
    with pytest.raises(ValueError, match="60, 80"):
        img.embed_x(torch.rand(48, 64))
    z = torch.randn(17, generator=torch.Generator().manual_seed(2))
    for net, obs in ((img, x), (st, z), (SuccessRatio(LOW, HIGH, base_rate=0.1, seed=4), None)):
        checkpoint.save(net, tmp_path / type(net).__name__)
        back = checkpoint.load(tmp_path / type(net).__name__)
        args = (h,) if obs is None else (h, obs)
        assert torch.equal(back(*args), net(*args))
    assert GRASP_TYPES == ("basic", "wide", "pinch")


def test_weights_come_from_the_seed_not_the_global_rng():
    torch.manual_seed(123)
    a = ImageRatio(LOW, HIGH, seed=5)
    torch.manual_seed(456)
    b = ImageRatio(LOW, HIGH, seed=5)
    c = ImageRatio(LOW, HIGH, seed=6)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
