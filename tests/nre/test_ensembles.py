"""RatioEnsemble: the three combination rules on hand-set members, and the estimator API."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from bayesgrasp.nre.ensembles import RatioEnsemble, combine_log_ratios
from bayesgrasp.nre.estimators import RatioEstimator


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _constant_member(log_r: float) -> RatioEstimator:
    """A real estimator whose output layer is set by hand to return ``log_r`` everywhere."""
    est = RatioEstimator(3, 2, hidden=(4,), seed=0).double()
    out = est.trunk[-1]
    with torch.no_grad():
        out.weight.zero_()
        out.bias.fill_(log_r)
    return est


THETA = torch.randn(6, 3, generator=_gen(0), dtype=torch.float64)
X = torch.randn(2, generator=_gen(1), dtype=torch.float64)


@pytest.mark.parametrize(
    ("combine", "expected"),
    [
        ("mean_ratio", math.log(2.0)),  # r = (1 + 3) / 2
        ("mean_log", 0.5 * math.log(3.0)),  # sqrt(1 * 3)
        ("mean_prob", math.log(0.6125 / 0.3875)),  # d = (0.5 + 0.75) / 2 ... see below
        ("min", 0.0),  # the pessimistic member
    ],
)
def test_hand_set_members(combine: str, expected: float) -> None:
    # members: log r = 0 (d = 1/2) and log r = log 3 (d = 3/4); mean d = 5/8 -> logit = log(5/3)
    if combine == "mean_prob":
        expected = math.log(5.0 / 3.0)
    ens = RatioEnsemble([_constant_member(0.0), _constant_member(math.log(3.0))], combine=combine)
    out = ens(THETA, X)
    assert out.shape == (6,)
    torch.testing.assert_close(out, torch.full((6,), expected, dtype=torch.float64))
    torch.testing.assert_close(ens.forward_embedded(THETA, ens.embed_x(X)), out)


def test_rules_match_their_definitions_on_varying_members() -> None:
    members = [RatioEstimator(3, 2, hidden=(8, 8), seed=s).double() for s in range(4)]
    per = torch.stack([m(THETA, X) for m in members])
    r = per.exp()
    d = torch.sigmoid(per)
    expected = {
        "mean_ratio": r.mean(0).log(),
        "mean_log": per.mean(0),
        "mean_prob": torch.log(d.mean(0) / (1 - d.mean(0))),
        "min": per.min(0).values,
    }
    for combine, value in expected.items():
        ens = RatioEnsemble(members, combine=combine)
        torch.testing.assert_close(ens(THETA, X), value)
        torch.testing.assert_close(ens.member_log_r(THETA, X), per)
    # Ordering: arithmetic mean of ratios >= geometric mean (Jensen) >= the smallest member.
    assert bool((expected["mean_ratio"] >= expected["mean_log"] - 1e-12).all())
    assert bool((expected["mean_log"] >= expected["min"] - 1e-12).all())


def test_single_member_ensemble_equals_member() -> None:
    m = RatioEstimator(3, 2, hidden=(8,), seed=5).double()
    for combine in ("mean_ratio", "mean_log", "mean_prob", "min"):
        torch.testing.assert_close(RatioEnsemble([m], combine)(THETA, X), m(THETA, X))


def test_extreme_values_stay_finite() -> None:
    log_r = torch.tensor([[1000.0, -1000.0, 80.0], [0.0, -1000.0, -80.0]], dtype=torch.float64)
    mr = combine_log_ratios(log_r, "mean_ratio")
    torch.testing.assert_close(mr, torch.tensor([1000.0 - math.log(2), -1000.0, 80.0 - math.log(2)], dtype=torch.float64))
    mp = combine_log_ratios(log_r, "mean_prob")
    assert torch.isfinite(mp).all()
    assert mp[2].abs() < 1e-12  # d = (1 + 0) / 2
    assert mp[1] == pytest.approx(-1000.0, abs=1e-9)


def test_embedding_api_broadcasts_and_gradients_reach_members() -> None:
    members = [RatioEstimator(3, 2, hidden=(8,), seed=s) for s in (1, 2)]
    ens = RatioEnsemble(members)
    assert ens.x_embedded_features == 4
    xs = torch.randn(5, 2, generator=_gen(2))
    theta = torch.randn(7, 5, 3, generator=_gen(3))
    e = ens.embed_x(xs)
    assert e.shape == (5, 4)
    out = ens.forward_embedded(theta, e)
    assert out.shape == (7, 5)
    torch.testing.assert_close(out, ens(theta, xs))
    out.sum().backward()
    assert all(p.grad is not None for p in ens.parameters())
    with pytest.raises(ValueError, match="x_embedded"):
        ens.forward_embedded(theta, torch.ones(5, 3))


class PlainRatio(nn.Module):
    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return (theta[..., :2] * x).sum(-1)


def test_members_without_embedding_api() -> None:
    ens = RatioEnsemble([PlainRatio(), PlainRatio()], combine="mean_log")
    torch.testing.assert_close(ens(THETA, X), PlainRatio()(THETA, X))
    with pytest.raises(TypeError, match="embed_x"):
        ens.embed_x(X)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="at least one"):
        RatioEnsemble([])
    with pytest.raises(ValueError, match="combine"):
        RatioEnsemble([PlainRatio()], combine="median")
    with pytest.raises(TypeError, match="members"):
        RatioEnsemble([lambda t, x: t])
    with pytest.raises(ValueError, match="combine"):
        combine_log_ratios(torch.zeros(2, 3), "max")


def test_losses_accept_an_ensemble_of_plain_members() -> None:
    from bayesgrasp.nre.losses import NRELoss

    theta = torch.randn(8, 3, generator=_gen(4), dtype=torch.float64)
    x = torch.randn(8, 2, generator=_gen(5), dtype=torch.float64)
    ens = RatioEnsemble([PlainRatio(), PlainRatio()], combine="mean_ratio")
    torch.testing.assert_close(NRELoss(ens)(theta, x), NRELoss(PlainRatio())(theta, x))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(st.floats(-50, 50, allow_nan=False), min_size=1, max_size=6))
def test_every_rule_is_a_mean_between_the_members(vals: list[float]) -> None:
    log_r = torch.tensor(vals, dtype=torch.float64)[:, None]
    lo, hi = log_r.min().item(), log_r.max().item()
    for combine in ("mean_ratio", "mean_log", "mean_prob", "min"):
        out = combine_log_ratios(log_r, combine).item()
        assert lo - 1e-9 <= out <= hi + 1e-9, (combine, vals, out)


def test_logit_members_give_log_sigmoid_ratios_on_every_path() -> None:
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble

    base = grasp_ratio_ensemble(6, 3, seed=2, feature_dim=6, resolution=16, reduced_dim=3, hidden=(24, 16), labelled=False)
    logit = RatioEnsemble(list(base.members), "mean_ratio", member_output="logit", log_base_rate=math.log(0.1))
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 3, 6, 16, 16, generator=g)
    emb = logit.embed_x(x)
    q = torch.randn(5, 4, generator=g)
    h = torch.cat([torch.rand(5, 3, generator=g) * 0.3, q / q.norm(dim=-1, keepdim=True)], -1)
    raw = base.member_log_r_embedded(h, emb[0], batched=False)  # the members' own outputs: logits here
    expected = torch.log(torch.sigmoid(raw).mean(0)) - math.log(0.1)  # log mean_k p_k - log p(S = 1 | obs)
    for got in (logit.forward_embedded(h, emb[0]), logit.embedded_evaluator(emb)(h), logit(h, x[0]),
                combine_log_ratios(logit.member_log_r_embedded(h, emb[0], batched=False), "mean_ratio")):
        torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="member_output"):
        RatioEnsemble(list(base.members), member_output="probability")
    with pytest.raises(ValueError, match="log_base_rate"):
        RatioEnsemble(list(base.members), member_output="logit", log_base_rate=0.5)
    with pytest.raises(ValueError, match="logit"):
        RatioEnsemble(list(base.members), log_base_rate=-1.0)
