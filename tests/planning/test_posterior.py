"""GraspPosterior / GraspModel: assembly, encode-once, success probabilities, proposal correction."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from bayesgrasp.distributions.occupancy_prior import OccupancyGraspPrior, OccupancyPointPrior, smooth_box_log_occupancy
from bayesgrasp.models import checkpoint
from bayesgrasp.nre.estimators import RatioEstimator
from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble, planes_to_tensor
from bayesgrasp.nre.losses import LabelledNRELoss
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
from bayesgrasp.planning import GraspModel, GraspPosterior

SMALL_RATIO = dict(feature_dim=8, resolution=16, reduced_dim=4, hidden=(32, 32))
BOX = ((0.15, 0.15, 0.09), (0.03, 0.02, 0.04))


def small_model(dof: int) -> GraspModel:
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    return GraspModel(occ, grasp_ratio_ensemble(dof, 2, seed=3, **SMALL_RATIO), dof, n_points=256)


def cloud(seed: int = 0) -> np.ndarray:
    g = np.random.default_rng(seed)
    c, h = (np.array(v) for v in BOX)
    return (c + g.uniform(-1, 1, size=(256, 3)) * h).astype(np.float32)


@pytest.mark.parametrize("dof", [4, 6])
def test_from_model_is_prior_plus_encoded_ratio(dof):
    model = small_model(dof)
    post = GraspPosterior.from_model(model, cloud(), rng=0)
    h = post.prior.sample((64,), generator=1)
    lp = post.log_prob(h)
    assert lp.shape == (64,) and bool(torch.isfinite(lp).all())
    assert torch.allclose(lp, post.log_prior(h) + post.log_ratio(h), atol=1e-5)
    # The encoded-once ratio equals the ratio evaluated from scratch.
    with torch.no_grad():
        planes = model.occupancy.encode(torch.as_tensor(cloud())[None])
        direct = model.ratio(LabelledNRELoss.join(h.float(), 1.0), planes_to_tensor(planes)[0])
    assert torch.allclose(post.log_ratio(h).float(), direct, atol=1e-5)
    # The prior is the occupancy network's: grasp points in the occupied region score higher.
    assert isinstance(post.prior, OccupancyGraspPrior)


@pytest.mark.parametrize("dof", [4, 6])
def test_grasp_model_checkpoint_round_trip(tmp_path, dof):
    model = small_model(dof)
    checkpoint.save(model, tmp_path / "model")
    loaded = checkpoint.load(tmp_path / "model")
    assert isinstance(loaded, GraspModel) and loaded.dof == dof
    a = GraspPosterior.from_model(model, cloud(), rng=0)
    b = GraspPosterior.from_model(loaded, cloud(), rng=0)
    h = a.prior.sample((20,), generator=2)
    assert torch.allclose(a.log_prob(h), b.log_prob(h), atol=1e-6)


def test_grasp_model_validates():
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8)
    with pytest.raises(ValueError, match="dof"):
        GraspModel(occ, grasp_ratio_ensemble(4, 1, **SMALL_RATIO), 6)
    with pytest.raises(ValueError, match="success_rate"):
        from bayesgrasp.nre.grasp_estimators import GraspRatioEstimator

        GraspModel(occ, GraspRatioEstimator(4, labelled=False, **SMALL_RATIO), 4, labelled=False)
    with pytest.raises(TypeError, match="ratio"):
        GraspModel(occ, torch.nn.Linear(2, 2), 4)
    with pytest.raises(ValueError, match="points"):
        GraspPosterior.from_model(small_model(4), np.zeros((10, 2)), rng=0)


def analytic_posterior(dof: int, p_fn) -> tuple[GraspPosterior, float]:
    """Exact ratios log r(S | h) = log p(S | h) - log p(S) under an analytic occupancy prior."""
    point = OccupancyPointPrior(smooth_box_log_occupancy([BOX]), (0.0, 0.0, 0.05), (0.3, 0.3, 0.3))
    prior = OccupancyGraspPrior(point, dof)
    h = prior.sample((20_000,), generator=123)
    p1 = float(p_fn(h).mean())

    def log_ratio_fn(h: torch.Tensor, s: float) -> torch.Tensor:
        p = p_fn(h)
        return torch.log(p / p1) if s == 1.0 else torch.log((1 - p) / (1 - p1))

    return GraspPosterior(prior, log_ratio_fn, prior.manifold, dof), p1


def test_success_rate_and_probability_from_exact_ratios():
    def p_fn(h):  # succeeds when the yaw is across the box's narrow (y) side
        return 0.05 + 0.9 * torch.sigmoid(8 * (h[..., 3] ** 2 - 0.5))

    post, p1 = analytic_posterior(4, p_fn)
    est = post.estimate_success_rate(4000, generator=0)
    assert abs(est.success_rate - p1) < 1e-6  # the per-grasp identity is exact
    assert est.residual < 1e-6
    assert abs(est.prior_mean - p1) < 0.03  # Monte Carlo mean of p(S=1 | h)
    h = post.prior.sample((100,), generator=1)
    ps = post.success_probability(h, est.success_rate)
    assert torch.allclose(ps, p_fn(h), atol=1e-6)
    with pytest.raises(ValueError, match="success_rate"):
        post.success_probability(h, 1.5)


@pytest.mark.parametrize("dof", [4, 6])
def test_from_occupancy_is_from_models_prior_alone(dof):
    """One assembly: the network-only posterior has from_model's prior exactly, and log r = 0."""
    model = small_model(dof)
    full = GraspPosterior.from_model(model, cloud(), rng=0)
    alone = GraspPosterior.from_occupancy(model.occupancy, cloud(), dof, rng=0, prior_low=model.prior_low,
                                          prior_high=model.prior_high, fingertip_offset=model.fingertip_offset)
    h = full.prior.sample((64,), generator=1)
    assert torch.equal(alone.prior.sample((64,), generator=1), h)
    assert torch.equal(alone.log_prior(h), full.log_prior(h))
    assert torch.equal(alone.log_ratio(h), torch.zeros(64, dtype=h.dtype))
    assert torch.equal(alone.log_prob(h), alone.log_prior(h))
    assert alone.dof == dof and alone.planes is not None


def test_with_normalised_prior_makes_the_prior_a_density():
    post, _ = analytic_posterior(6, lambda h: torch.full(h.shape[:-1], 0.5, dtype=h.dtype))
    normed = post.with_normalised_prior(2**15, generator=0)
    point = normed.prior.point_prior
    # Mass 1 over the box: E_U[p(c)] vol(box) (an independent Monte Carlo estimate).
    c = point.box.sample((2**17,), generator=torch.Generator().manual_seed(9))
    mass = torch.exp(point.log_prob(c)) * torch.prod(point.high - point.low)
    se = float(mass.std()) / len(mass) ** 0.5
    assert abs(float(mass.mean()) - 1.0) < 4 * se + 0.02  # + the normaliser's own error (~1 %)
    # Only log Z moved: a constant shift of log_prior, the ratio and the draws are the same.
    h = post.prior.sample((50,), generator=3)
    shift = normed.log_prior(h) - post.log_prior(h)
    assert float(shift.max() - shift.min()) < 1e-12 and float(shift[0]) > 0
    assert torch.equal(normed.log_ratio(h), post.log_ratio(h))
    assert torch.equal(normed.prior.sample((50,), generator=3), h)
    torch.testing.assert_close(normed.log_prob(h), normed.log_prior(h) + normed.log_ratio(h))
    assert post.log_prior(h).shape == (50,)  # the original is untouched
    with pytest.raises(TypeError, match="OccupancyGraspPrior"):
        GraspPosterior(point.box, lambda h, s: h[..., 0], post.manifold, 6).with_normalised_prior(100, generator=0)


def test_sample_sir_puts_its_draws_where_a_known_posterior_has_its_mass():
    """log r = k cos(a) - log I0(k) on the angle of a 4-DoF grasp (E_p[r] = 1): the posterior's angle is
    von Mises(0, k), E[cos a] = I1(k) / I0(k), its position the prior's; SIR's weights are log r exactly."""
    from scipy.special import i0, i1

    k = 2.0
    point = OccupancyPointPrior(smooth_box_log_occupancy([BOX]), (0.0, 0.0, 0.05), (0.3, 0.3, 0.3))
    prior = OccupancyGraspPrior(point, 4)

    def log_ratio_fn(h: torch.Tensor, s: float) -> torch.Tensor:
        return k * h[..., 3] - float(np.log(i0(k)))

    post = GraspPosterior(prior, log_ratio_fn, prior.manifold, 4, labelled=False, success_rate=0.5)
    res = post.sample_sir(4000, 40_000, generator=7)
    assert res.samples.shape == (4000, 5) and res.proposals.shape == (40_000, 5)
    assert torch.equal(res.proposals, prior.sample((40_000,), generator=7))  # candidates: the prior's draws
    assert torch.equal(res.log_weights, log_ratio_fn(res.proposals, 1.0))
    assert abs(res.log_evidence) < 0.02  # log E_p[r] = 0
    cos = res.samples[:, 3]
    exact = float(i1(k) / i0(k))
    assert abs(float(cos.mean()) - exact) < 4 * float(cos.std()) / min(res.ess, 4000) ** 0.5
    assert abs(float(res.samples[:, 3].mean()) - float(res.proposals[:, 3].mean())) > 0.5  # moved off the prior
    # The position marginal is the prior's (the ratio ignores it).
    assert abs(float(res.samples[:, 2].mean() - res.proposals[:, 2].mean())) < 0.005
    none = post.sample_sir(0, 40_000, generator=7)
    assert none.samples.shape == (0, 5) and none.log_evidence == res.log_evidence


# --------------------------------------------------------------------------
# Proposal correction: a ratio trained on q-data with weights p/q yields
# p(h | S=1) for the stated prior p (docstring of bayesgrasp.planning.posterior).
# Analytic 1-D problem: p(h) = U[0, 1], q(h) = 0.2 + 1.6 h, p(S=1 | h) = sigmoid(12 (h - 0.7)).

def _one_d_data(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, generator=g, dtype=torch.float64)
    h = (-0.2 + torch.sqrt(0.04 + 3.2 * u)) / 1.6  # inverse CDF of q
    s = (torch.rand(n, generator=g, dtype=torch.float64) < torch.sigmoid(12 * (h - 0.7))).double()
    return h, s, 1.0 / (0.2 + 1.6 * h)


def _train_1d(h, s, weight, seed: int, steps: int = 1000) -> RatioEstimator:
    est = RatioEstimator(2, 1, hidden=(32, 32), seed=seed).double()
    loss_fn = LabelledNRELoss(est)
    opt = torch.optim.Adam(est.parameters(), lr=4e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed)
    obs = torch.zeros(h.shape[0], 1, dtype=torch.float64)
    for _ in range(steps):
        idx = torch.randint(0, h.shape[0], (256,), generator=g)
        loss = loss_fn(h[idx, None], s[idx], obs[idx], weight=None if weight is None else weight[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return est


def _implied(est: RatioEstimator):
    grid = (torch.arange(400, dtype=torch.float64) + 0.5) / 400
    zero = torch.zeros(1, dtype=torch.float64)
    with torch.no_grad():
        log_r1 = est(LabelledNRELoss.join(grid[:, None], 1.0), zero)
    p_true = torch.sigmoid(12 * (grid - 0.7))
    post = torch.softmax(log_r1, 0)  # r(S=1 | h) p(h) on the grid, p uniform
    tv = 0.5 * float((post - p_true / p_true.sum()).abs().sum())
    return tv, float(log_r1.exp().mean()), float((log_r1.exp() * p_true.mean() - p_true).abs().max())


def test_weighted_loss_on_proposal_data_has_the_prior_data_expectation():
    """The identity behind the correction, for a fixed (untrained) estimator."""
    est = RatioEstimator(2, 1, hidden=(16,), seed=0).double()
    loss_fn = LabelledNRELoss(est)
    n = 200_000
    h_q, s_q, w = _one_d_data(n, 1)
    g = torch.Generator().manual_seed(2)
    h_p = torch.rand(n, generator=g, dtype=torch.float64)
    s_p = (torch.rand(n, generator=g, dtype=torch.float64) < torch.sigmoid(12 * (h_p - 0.7))).double()
    obs = torch.zeros(n, 1, dtype=torch.float64)
    with torch.no_grad():
        on_prior = float(loss_fn(h_p[:, None], s_p, obs))
        weighted = float(loss_fn(h_q[:, None], s_q, obs, weight=w))
        unweighted = float(loss_fn(h_q[:, None], s_q, obs))
    assert abs(weighted - on_prior) < 0.2 * abs(unweighted - on_prior)
    assert abs(weighted - on_prior) < 2e-3


def test_ratio_trained_on_weighted_proposal_data_gives_the_prior_posterior():
    h, s, w = _one_d_data(20_000, 0)
    tv, mean_r1, max_err = _implied(_train_1d(h, s, w, seed=1))
    assert tv < 0.02  # implied p(h | S=1) vs exact
    assert abs(mean_r1 - 1.0) < 0.05  # calibrated under the stated prior: E_p[r] = 1
    assert max_err < 0.06  # r(S=1 | h) p_p(S=1) = p(S=1 | h)


@pytest.mark.slow
def test_unweighted_proposal_training_is_calibrated_to_the_proposal_instead():
    """Without weights the shape survives but the constant is p_q(S=1), not p_p(S=1)."""
    h, s, _ = _one_d_data(20_000, 0)
    tv, mean_r1, max_err = _implied(_train_1d(h, s, None, seed=1))
    grid = (torch.arange(400, dtype=torch.float64) + 0.5) / 400
    p_true = torch.sigmoid(12 * (grid - 0.7))
    ratio_pq = float(p_true.mean() / ((0.2 + 1.6 * grid) * p_true).mean())  # p_p(S) / p_q(S)
    assert tv < 0.05
    assert abs(mean_r1 - ratio_pq) < 0.08 and abs(mean_r1 - 1.0) > 0.2
    assert max_err > 0.2


def test_approach_kappa_gives_the_prior_an_approach_factor_and_plans_from_above():
    from bayesgrasp.distributions.approach import ApproachVonMisesFisher, approach_axis
    from bayesgrasp.planning import plan

    model = small_model(6)
    post = GraspPosterior.from_model(model, cloud(), rng=0, approach_kappa=6.0)
    assert isinstance(post.prior.orientation, ApproachVonMisesFisher) and post.prior.orientation.kappa == 6.0
    h = post.prior.sample((4000,), generator=1)
    assert float((-approach_axis(h[:, 3:])[:, 2]).mean()) == pytest.approx(1 / np.tanh(6.0) - 1 / 6.0, abs=0.02)
    plain = GraspPosterior.from_model(model, cloud(), rng=0)
    # Same point prior and ratio; the log prior differs by the orientation factor only.
    diff = post.log_prior(h) - plain.log_prior(h)
    torch.testing.assert_close(diff, post.prior.orientation.log_prob(h[:, 3:]) + 2 * np.log(np.pi) + np.log(2.0))
    torch.testing.assert_close(post.log_ratio(h), plain.log_ratio(h))
    # The MAP of an untrained ratio is pulled towards approaching from above.
    down = [float(-approach_axis(plan(cloud(), model, generator=s, approach_kappa=k, n_prior=200, steps=5)
                                 .map_result.point[3:7])[2]) for k in (0.0, 30.0) for s in range(3)]
    assert min(down[3:]) > 0.9 and sum(down[3:]) > sum(down[:3])
    with pytest.raises(ValueError, match="6-DoF"):
        GraspPosterior.from_model(small_model(4), cloud(), rng=0, approach_kappa=2.0)
    with pytest.raises(ValueError, match="approach_kappa"):
        GraspPosterior.from_model(model, cloud(), rng=0, approach_kappa=-1.0)


def test_a_model_carries_its_approach_prior(tmp_path):
    base = small_model(6)
    model = GraspModel(base.occupancy, base.ratio, 6, n_points=256, approach_kappa=3.0)
    assert "approach_kappa" not in base.get_config()  # 0 stays out: older checkpoints keep their checksums
    checkpoint.save(model, tmp_path / "m")
    back = checkpoint.load(tmp_path / "m")
    assert back.approach_kappa == 3.0
    post = GraspPosterior.from_model(back, cloud(), rng=0)  # the model's own by default
    assert post.prior.orientation.kappa == 3.0
    assert GraspPosterior.from_model(back, cloud(), rng=0, approach_kappa=0.0).prior.uniform_orientation
    with pytest.raises(ValueError, match="6-DoF"):
        GraspModel(small_model(4).occupancy, small_model(4).ratio, 4, approach_kappa=1.0)
