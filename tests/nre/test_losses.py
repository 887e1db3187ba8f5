"""NRE, BNRE and labelled-NRE losses: known values and Bayes-optimal contracts."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp.nre.estimators import RatioEstimator
from bayesgrasp.nre.losses import BNRELoss, LabelledNRELoss, NRELoss, within_group_successor

LOG4 = 2 * math.log(2.0)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class FnEstimator(nn.Module):
    """An estimator whose log r is a given closed-form function (plus a trainable offset)."""

    def __init__(self, fn) -> None:
        super().__init__()
        self.fn = fn
        self.offset = nn.Parameter(torch.zeros((), dtype=torch.float64))

    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        theta, x = torch.broadcast_tensors(theta, x) if theta.shape[-1] == x.shape[-1] else (theta, x)
        return self.fn(theta, x) + self.offset


def _gaussian_problem(n: int, seed: int, s: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """theta ~ N(0, 1), x | theta ~ N(theta, s^2) in 1-D."""
    g = _gen(seed)
    theta = torch.randn(n, 1, generator=g, dtype=torch.float64)
    x = theta + s * torch.randn(n, 1, generator=g, dtype=torch.float64)
    return theta, x


def _exact_log_r(theta: torch.Tensor, x: torch.Tensor, s: float = 0.5) -> torch.Tensor:
    """log N(x; theta, s^2) - log N(x; 0, 1 + s^2)."""
    lik = torch.distributions.Normal(theta[..., 0], s).log_prob(x[..., 0])
    evidence = torch.distributions.Normal(0.0, math.sqrt(1 + s * s)).log_prob(x[..., 0])
    return lik - evidence


def test_constant_estimator_scores_two_log_two() -> None:
    theta, x = _gaussian_problem(64, seed=0)
    zero = FnEstimator(lambda t, x: torch.zeros(t.shape[:-1], dtype=t.dtype))
    assert NRELoss(zero)(theta, x).item() == pytest.approx(LOG4, abs=1e-12)
    # the balance term of a constant 0.5 classifier is 0, so BNRE agrees
    assert BNRELoss(zero)(theta, x).item() == pytest.approx(LOG4, abs=1e-12)
    c = 1.7
    const = FnEstimator(lambda t, x: torch.full(t.shape[:-1], c, dtype=t.dtype))
    expected = F.softplus(torch.tensor(-c)) + F.softplus(torch.tensor(c))
    assert NRELoss(const)(theta, x).item() == pytest.approx(expected.item(), abs=1e-6)


def test_perfect_classifier_on_separable_data_scores_zero() -> None:
    theta = torch.linspace(-1.0, 1.0, 32, dtype=torch.float64)[:, None]
    x = theta.clone()  # joint pairs have x == theta; rolled pairs differ by >= 0.06
    perfect = FnEstimator(lambda t, x: 20.0 - 1e5 * ((t - x) ** 2).sum(-1))
    assert NRELoss(perfect)(theta, x).item() < 1e-8
    bnre = BNRELoss(perfect)
    assert bnre(theta, x).item() < 1e-8
    assert abs(bnre.balance(theta, x).item()) < 1e-8


def test_negatives_pair_x_i_with_the_next_theta() -> None:
    theta = torch.arange(5, dtype=torch.float64)[:, None]
    x = 10.0 * torch.arange(5, dtype=torch.float64)[:, None]
    dot = FnEstimator(lambda t, x: (t * x).sum(-1))
    log_r = NRELoss(dot).pair_log_r(theta, x)
    assert log_r.shape == (2, 5)
    torch.testing.assert_close(log_r[0], (theta * x)[:, 0])
    torch.testing.assert_close(log_r[1], (torch.roll(theta, -1, 0) * x)[:, 0])


def test_bayes_optimal_ratio_minimises_loss_and_is_balanced() -> None:
    theta, x = _gaussian_problem(20000, seed=1)
    exact = FnEstimator(_exact_log_r)
    overconfident = FnEstimator(lambda t, x: 2.0 * _exact_log_r(t, x))
    underconfident = FnEstimator(lambda t, x: 0.5 * _exact_log_r(t, x))
    nre = {name: NRELoss(e)(theta, x).item() for name, e in
           [("exact", exact), ("over", overconfident), ("under", underconfident)]}
    assert nre["exact"] < min(nre["over"], nre["under"]) - 0.01
    assert nre["exact"] < LOG4 - 0.2
    bal_exact = BNRELoss(exact).balance(theta, x).item()
    bal_over = BNRELoss(overconfident).balance(theta, x).item()
    assert abs(bal_exact) < 0.02
    assert abs(bal_exact) < abs(bal_over)
    # BNRE adds lmbda * balance^2 on top of the NRE loss
    bnre = BNRELoss(overconfident, lmbda=100.0)(theta, x).item()
    assert bnre == pytest.approx(nre["over"] + 100.0 * bal_over**2, rel=1e-9)


def test_weights() -> None:
    theta, x = _gaussian_problem(16, seed=2)
    est = FnEstimator(_exact_log_r)
    loss = NRELoss(est)
    unweighted = loss(theta, x)
    torch.testing.assert_close(loss(theta, x, torch.ones(16, dtype=torch.float64)), unweighted)
    torch.testing.assert_close(loss(theta, x, 3.0 * torch.ones(16, dtype=torch.float64)), unweighted)
    w = torch.rand(16, generator=_gen(3), dtype=torch.float64)
    log_r = loss.pair_log_r(theta, x)
    w_marg = w * torch.roll(w, -1)
    expected = (w * F.softplus(-log_r[0])).sum() / w.sum() + (w_marg * F.softplus(log_r[1])).sum() / w_marg.sum()
    torch.testing.assert_close(loss(theta, x, w), expected)
    for bad, msg in [(-w, "non-negative"), (w[:3], "weight"), (torch.full((16,), float("nan")), "weight")]:
        with pytest.raises(ValueError, match=msg):
            loss(theta, x, bad.to(torch.float64))


def test_gradients_flow_and_shapes_are_checked() -> None:
    est = RatioEstimator(2, 3, hidden=(8,), seed=0)
    theta = torch.randn(12, 2, generator=_gen(4))
    x = torch.randn(12, 3, generator=_gen(5))
    for loss in (NRELoss(est), BNRELoss(est)):
        est.zero_grad()
        value = loss(theta, x)
        assert value.dim() == 0
        value.backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in est.parameters())
    with pytest.raises(ValueError, match="x must have shape"):
        NRELoss(est)(theta, x[:5])
    with pytest.raises(ValueError, match=">= 2"):
        NRELoss(est)(theta[:1], x[:1])
    with pytest.raises(ValueError, match="theta must have shape"):
        NRELoss(est)(theta[0], x[0])
    with pytest.raises(ValueError, match="lmbda"):
        BNRELoss(est, lmbda=-1.0)
    with pytest.raises(TypeError, match="estimator"):
        NRELoss(lambda t, x: t)


def test_within_group_successor() -> None:
    groups = torch.tensor([0, 1, 0, 2, 1, 0])
    perm = within_group_successor(groups)
    assert perm.tolist() == [2, 4, 5, 3, 1, 0]
    assert torch.equal(groups[perm], groups)
    with pytest.raises(ValueError, match="groups"):
        within_group_successor(torch.zeros(3))


# --- labelled data: r(S | h, obs) -------------------------------------------------

K = 4.0


def _labelled_problem(n: int, seed: int, scene_dependent: bool = False, per_scene: int = 1):
    """obs ~ N(0,1); h ~ U(-1,1) (or N(obs, 0.3^2)); S ~ Bernoulli(sigmoid(K (h - obs)))."""
    g = _gen(seed)
    n_scenes = n // per_scene
    obs = torch.randn(n_scenes, 1, generator=g, dtype=torch.float64).repeat_interleave(per_scene, 0)
    if scene_dependent:
        h = obs + 0.3 * torch.randn(n, 1, generator=g, dtype=torch.float64)
    else:
        h = 2 * torch.rand(n, 1, generator=g, dtype=torch.float64) - 1
    p = torch.sigmoid(K * (h - obs))[:, 0]
    success = (torch.rand(n, generator=g, dtype=torch.float64) < p).to(torch.float64)
    groups = torch.arange(n_scenes).repeat_interleave(per_scene)
    return h, success, obs, groups


def _log_p_success_given_h(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    h, s = theta[..., 0], theta[..., 1]
    logit = K * (h - obs[..., 0])
    return s * F.logsigmoid(logit) + (1 - s) * F.logsigmoid(-logit)


def _exact_uniform(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """log p(S | h, obs) - log p(S | obs) for h ~ U(-1, 1)."""
    s, o = theta[..., 1], obs[..., 0]
    p1 = (F.softplus(K * (1 - o)) - F.softplus(K * (-1 - o))) / (2 * K)
    log_p_s = s * torch.log(p1) + (1 - s) * torch.log1p(-p1)
    return _log_p_success_given_h(theta, obs) - log_p_s


def test_labelled_join_and_constant_estimator() -> None:
    h, s, obs, _ = _labelled_problem(32, seed=6)
    theta = LabelledNRELoss.join(h, s)
    assert theta.shape == (32, 2) and torch.equal(theta[:, 1], s)
    assert LabelledNRELoss.join(h, 1.0)[:, 1].eq(1).all()
    zero = FnEstimator(lambda t, x: torch.zeros(t.shape[:-1], dtype=t.dtype))
    assert LabelledNRELoss(zero)(h, s, obs).item() == pytest.approx(LOG4, abs=1e-12)
    with pytest.raises(ValueError, match="0 and 1"):
        LabelledNRELoss(zero)(h, s + 0.5, obs)
    with pytest.raises(ValueError, match="success"):
        LabelledNRELoss(zero)(h, s[:4], obs)


def test_labelled_bayes_optimal_logit_is_the_success_ratio() -> None:
    h, s, obs, _ = _labelled_problem(40000, seed=7)
    loss = {}
    for name, fn in [
        ("exact", _exact_uniform),
        ("over", lambda t, o: 1.5 * _exact_uniform(t, o)),
        ("under", lambda t, o: 0.6 * _exact_uniform(t, o)),
        ("likelihood", _log_p_success_given_h),  # log p(S|h,obs) without the p(S|obs) term
    ]:
        loss[name] = LabelledNRELoss(FnEstimator(fn))(h, s, obs).item()
    assert loss["exact"] < min(loss["over"], loss["under"], loss["likelihood"]) - 0.005
    assert loss["exact"] < LOG4 - 0.05
    bal = LabelledNRELoss(FnEstimator(_exact_uniform), lmbda=1.0)(h, s, obs).item() - loss["exact"]
    assert 0 <= bal < 1e-3  # lmbda * balance^2 with balance ~ 0


def _exact_scene(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """log p(S | h, obs) - log p(S | obs) for h ~ N(obs, 0.3^2): p(S=1 | obs) = 1/2 by symmetry."""
    return _log_p_success_given_h(theta, obs) - math.log(0.5)


def _cross_scene(theta: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """The exact ratio plus log p~(h | obs) / p~(h), what cross-scene negatives reward."""
    h, o = theta[..., 0], obs[..., 0]
    log_q = torch.distributions.Normal(o, 0.3).log_prob(h)
    log_marg = torch.distributions.Normal(0.0, math.sqrt(1 + 0.09)).log_prob(h)
    return _exact_scene(theta, obs) + log_q - log_marg


def test_groups_keep_negatives_within_a_scene() -> None:
    h, s, obs, groups = _labelled_problem(24000, seed=8, scene_dependent=True, per_scene=8)
    # shuffle rows so scene members are not adjacent
    order = torch.randperm(h.shape[0], generator=_gen(9))
    h, s, obs, groups = h[order], s[order], obs[order], groups[order]
    exact, cross = FnEstimator(_exact_scene), FnEstimator(_cross_scene)
    with_groups = {n: LabelledNRELoss(e)(h, s, obs, groups=groups).item() for n, e in [("exact", exact), ("cross", cross)]}
    pooled = {n: LabelledNRELoss(e)(h, s, obs).item() for n, e in [("exact", exact), ("cross", cross)]}
    assert with_groups["exact"] < with_groups["cross"] - 0.05
    assert pooled["cross"] < pooled["exact"] - 0.05


def test_labelled_singletons_and_weights() -> None:
    h, s, obs, _ = _labelled_problem(6, seed=10)
    est = FnEstimator(_exact_uniform)
    loss = LabelledNRELoss(est)
    log_r, keep, perm = loss.pair_log_r(h, s, obs, groups=torch.tensor([0, 0, 1, 2, 2, 2]))
    assert keep.tolist() == [0, 1, 3, 4, 5] and log_r.shape == (2, 5)
    assert perm.tolist() == [1, 0, 2, 4, 5, 3]
    with pytest.raises(ValueError, match="no group"):
        loss(h, s, obs, groups=torch.arange(6))
    torch.testing.assert_close(loss(h, s, obs, weight=torch.ones(6, dtype=torch.float64)), loss(h, s, obs))
    # gradients reach a real estimator through the [h, S] input
    net = RatioEstimator(2, 1, hidden=(8,), seed=0).double()
    LabelledNRELoss(net)(h, s, obs).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())
