"""Sequential-round proposals: the normalised occupancy prior and a model's posterior, built on GraspPosterior."""

from __future__ import annotations

import math
import pickle

import pytest
import torch

from bayesgrasp.data.proposals import MixtureProposal, ProposalContext
from bayesgrasp.distributions.occupancy_prior import OccupancyGraspPrior, OccupancyPointPrior, network_log_occupancy
from bayesgrasp.models import checkpoint, load_default_occupancy
from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble, planes_to_tensor
from bayesgrasp.nre.losses import LabelledNRELoss
from bayesgrasp.planning.posterior import GraspModel
from bayesgrasp.planning.proposals import (
    PROPOSAL_BUILDERS,
    OccupancyPriorProposal,
    RatioPosteriorProposal,
    build_proposal,
)

LOW, HIGH = (0.02, 0.02, 0.055), (0.28, 0.28, 0.30)


@pytest.fixture(scope="module")
def occupancy():
    return load_default_occupancy()


def _box_cloud(shift: float = 0.0) -> ProposalContext:
    """A 6 x 4 x 7 cm box's visible faces as a point cloud (what the occupancy network encodes)."""
    g = torch.Generator().manual_seed(3)
    c = torch.tensor([0.15 + shift, 0.15, 0.085], dtype=torch.float64)
    h = torch.tensor([0.03, 0.02, 0.035], dtype=torch.float64)
    faces = []
    for axis, sign in ((2, 1.0), (0, -1.0), (1, -1.0)):
        p = (torch.rand(700, 3, generator=g, dtype=torch.float64) * 2 - 1) * h + c
        p[:, axis] = c[axis] + sign * h[axis]
        faces.append(p)
    pts = torch.cat(faces)
    nrm = torch.zeros_like(pts)
    for k, (axis, sign) in enumerate(((2, 1.0), (0, -1.0), (1, -1.0))):
        nrm[700 * k:700 * (k + 1), axis] = sign
    return ProposalContext(pts, nrm, {"points": pts.numpy().astype("float32")})


def _high_grasp_model(occupancy) -> GraspModel:
    """A labelled 6-DoF model whose log r = 3 (z_scaled + 1) + b prefers high grasps (input 2 = scaled x_z)."""
    model = GraspModel(occupancy, grasp_ratio_ensemble(6, 1, hidden=(16,), seed=4), 6)
    with torch.no_grad():
        first, last = model.ratio.members[0].mlp[0], model.ratio.members[0].mlp[-1]
        first.weight.zero_()
        first.bias.zero_()
        first.weight[0, 2], first.bias[0] = 1.0, 1.0
        last.weight.zero_()
        last.weight[0, 0] = 3.0
    return model.eval()


@pytest.mark.parametrize("dof", [4, 6])
def test_occupancy_prior_proposal_is_normalised_and_matches_its_sampler(dof: int, mass_in_box) -> None:
    prop = OccupancyPriorProposal(dof, network=load_default_occupancy)  # a loader: called on first use
    ctx = _box_cloud()
    lo = torch.tensor(LOW, dtype=torch.float64)
    hi = torch.tensor(HIGH, dtype=torch.float64)
    # Over the prior's whole box the mass is 1 (the fingertip centre never leaves it; x can, by 5 cm,
    # so integrate x over the box grown by the fingertip offset).
    p_box, est, se = mass_in_box(prop, ctx, lo - 0.05, hi + 0.05, dof, n=40000)
    assert p_box == 1.0
    assert abs(est - 1.0) < 4 * se + 0.03, est  # + the normaliser's own Monte Carlo error (~2 %)
    b = prop.sample(300, 5, ctx)
    torch.testing.assert_close(b.log_q, prop.log_prob(b.h, ctx))
    assert prop.name == "occupancy_prior" and (b.angle is not None) == (dof == 4)


def test_ratio_posterior_proposal_is_normalised_and_draws_where_the_ratio_is_high(
        tmp_path, occupancy, mass_in_box) -> None:
    model = _high_grasp_model(occupancy)
    ctx = _box_cloud()
    checkpoint.save(model, tmp_path / "m")
    prop = RatioPosteriorProposal(str(tmp_path / "m"), dof=6, n_candidates=4096)
    lo, hi = torch.tensor(LOW, dtype=torch.float64) - 0.05, torch.tensor(HIGH, dtype=torch.float64) + 0.05
    p_box, est_mass, se = mass_in_box(prop, ctx, lo, hi, 6, n=20000)
    assert abs(est_mass - 1.0) < 4 * se + 0.03, est_mass  # Z_r is estimated, q integrates to 1
    prior = OccupancyPriorProposal(6, network=occupancy)
    prior_z = prior.sample(4000, 1, ctx).position[:, 2].mean()
    post_z = prop.sample(4000, 1, ctx).position[:, 2].mean()
    assert float(post_z) > float(prior_z) + 0.005, (float(post_z), float(prior_z))
    mix = MixtureProposal([prior, prop], [0.5, 0.5])
    b = mix.sample(64, 0, ctx)
    assert sorted(set(b.names)) == ["occupancy_prior", "posterior"] and len(b.names) == 64
    torch.testing.assert_close(b.log_q, mix.log_prob(b.h, ctx))
    with pytest.raises(ValueError, match="sha256"):
        RatioPosteriorProposal(str(tmp_path / "m"), dof=6, sha256="0" * 64).sample(2, 0, ctx)
    with pytest.raises(ValueError, match="6-DoF model"):
        RatioPosteriorProposal(str(tmp_path / "m"), dof=4).sample(2, 0, ctx)


def test_mixture_log_density_is_the_direct_computation(occupancy) -> None:
    """log q of the round's mixture = log(w0 p0(h) + w1 r(1 | h) p0(h) / Z_r), every piece computed
    from the networks directly: encoding, normalised occupancy prior, ratio, Z_r over seeded prior draws."""
    model = _high_grasp_model(occupancy)
    ctx = _box_cloud()
    prior_prop = OccupancyPriorProposal(6, network=occupancy, n_normalizer=4096, normalizer_seed=2)
    post_prop = RatioPosteriorProposal(model, n_candidates=2048, n_normalizer=4096, normalizer_seed=2)
    mix = MixtureProposal([prior_prop, post_prop], [0.3, 0.7])
    b = mix.sample(200, 4, ctx)

    with torch.no_grad():
        planes = occupancy.encode(torch.as_tensor(ctx.observation["points"])[None])
        point = OccupancyPointPrior(network_log_occupancy(occupancy, planes), LOW, HIGH)
        log_z0 = min(point.estimate_log_normalizer(4096, generator=2).log_z, 0.0)
        p0 = OccupancyGraspPrior(point.with_log_normalizer(log_z0), 6)
        x = planes_to_tensor(planes)[0]

        def log_r(h):
            return model.ratio(LabelledNRELoss.join(h.float(), 1.0), x).double()

        pool = p0.sample((2048,), generator=2)
        log_zr = float(torch.logsumexp(log_r(pool), 0)) - math.log(2048)
        lp0 = p0.log_prob(b.h)
    direct = torch.logaddexp(math.log(0.3) + lp0, math.log(0.7) + lp0 + log_r(b.h) - log_zr)
    torch.testing.assert_close(b.log_q, direct, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(post_prop.posterior(ctx)[1], log_zr, rtol=0, atol=1e-5)
    # The posterior component's own density is normalised q, not p0: it differs by log r - log Z_r.
    torch.testing.assert_close(post_prop.log_prob(b.h, ctx) - prior_prop.log_prob(b.h, ctx),
                               log_r(b.h) - log_zr, rtol=1e-5, atol=1e-5)


def test_posterior_draws_are_the_posteriors_sir_on_the_same_generator(occupancy) -> None:
    """sample() is GraspPosterior.sample_sir: n_candidates fresh prior draws resampled by r."""
    model = _high_grasp_model(occupancy)
    ctx = _box_cloud()
    prop = RatioPosteriorProposal(model, n_candidates=1024, n_normalizer=4096)
    b = prop.sample(50, 9, ctx)
    post, _ = prop.posterior(ctx)
    res = post.sample_sir(50, 1024, generator=9)
    q = res.samples[:, 3:] / res.samples[:, 3:].norm(dim=-1, keepdim=True)
    assert torch.equal(b.position, res.samples[:, :3]) and torch.equal(b.quat_xyzw, q)
    torch.testing.assert_close(res.log_weights, post.log_ratio(res.proposals))
    # No rows: the candidates are still drawn (the generator moves as for any n), nothing is evaluated.
    g, g_sir = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    assert prop.sample(0, g, ctx).log_q.shape == (0,)
    post.sample_sir(0, 1024, generator=g_sir)
    assert torch.equal(g.get_state(), g_sir.get_state())
    assert not torch.equal(g.get_state(), torch.Generator().manual_seed(9).get_state())


def test_a_mixture_may_give_a_component_no_rows(occupancy) -> None:
    """With few rows a component can draw none (0.7^16 = 0.3 % of scenes at 16 grasps, prior weight 0.3)."""
    model = _high_grasp_model(occupancy)
    ctx = _box_cloud()
    prior = OccupancyPriorProposal(6, network=occupancy, n_normalizer=2048)
    post = RatioPosteriorProposal(model, n_candidates=256, n_normalizer=2048)
    for weights in ([1e-9, 1.0], [1.0, 1e-9]):
        mix = MixtureProposal([prior, post], weights)
        b = mix.sample(3, 0, ctx)
        assert len(b) == 3 and len(set(b.names)) == 1
        torch.testing.assert_close(b.log_q, mix.log_prob(b.h, ctx))
    assert prior.sample(0, 0, ctx).h.shape == (0, 7) and post.log_prob(torch.zeros(0, 7), ctx).shape == (0,)


def test_proposals_pickle_without_their_networks_and_reload_them(tmp_path, occupancy) -> None:
    model = _high_grasp_model(occupancy)
    checkpoint.save(model, tmp_path / "m")
    ctx = _box_cloud()
    by_stem = RatioPosteriorProposal(str(tmp_path / "m"), dof=6, n_candidates=512, n_normalizer=2048)
    by_loader = OccupancyPriorProposal(6, network=load_default_occupancy, n_normalizer=2048)
    for prop in (by_stem, by_loader):
        a = prop.sample(20, 3, ctx)
        state = prop.__getstate__()
        assert state["_cache"] is None
        assert state.get("_model", state.get("_network")) is None  # the worker loads it itself
        again = pickle.loads(pickle.dumps(prop)).sample(20, 3, ctx)
        assert torch.equal(a.h, again.h) and torch.equal(a.log_q, again.log_q)
    with pytest.raises(TypeError, match="network"):
        OccupancyPriorProposal(6, network=3)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="GraspModel"):
        RatioPosteriorProposal(occupancy)  # type: ignore[arg-type]


def test_occupancy_prior_proposal_never_reuses_a_freed_contexts_prior(occupancy) -> None:
    """Regression: the per-context cache was keyed by id(ctx); a later scene's context allocated at a
    freed one's address got the earlier scene's prior (wrong log_q in the dataset, order-dependent).
    Contexts made and dropped in turn must each get their own prior. (The address reuse itself depends
    on the allocator: it showed as tests/planning/test_training.py failing after tests/cli, w > 2.)"""
    base = _box_cloud()
    clouds = [base.points + torch.tensor([dx, 0.0, 0.0], dtype=torch.float64) for dx in (0.0, 0.06, -0.06)]
    obs = [{"points": p.numpy().astype("float32")} for p in clouds]
    truth = []
    for k, (p, o) in enumerate(zip(clouds, obs)):  # fresh proposals: each scene's own prior
        ctx = ProposalContext(p, base.normals, o)
        b = OccupancyPriorProposal(6, network=occupancy, n_normalizer=4096).sample(200, k, ctx)
        truth.append((b.h, b.log_q))
        del ctx
    prop = OccupancyPriorProposal(6, network=occupancy, n_normalizer=4096)
    for (p, o), (h, log_q) in zip(zip(clouds, obs), truth):
        ctx = ProposalContext(p, base.normals, o)
        torch.testing.assert_close(prop.log_prob(h, ctx), log_q)
        # Holding the context in the cache also keeps its address from being reused while cached.
        assert prop._cache is not None and prop._cache[0] is ctx
        del ctx


def test_builders_build_the_round_spec_and_validate_the_shipped_configs(tmp_path, occupancy) -> None:
    from bayesgrasp.data.generation import SHIPPED_CONFIGS, load_config
    from bayesgrasp.planning.sequential import round_config

    for name in SHIPPED_CONFIGS:
        load_config(name, builders=PROPOSAL_BUILDERS)
    checkpoint.save(_high_grasp_model(occupancy), tmp_path / "m")
    cfg = round_config(load_config("grasp6_packed", builders=PROPOSAL_BUILDERS), tmp_path / "m", 6,
                       prior_weight=0.3, n_candidates=256, n_normalizer=1024)
    mix = build_proposal(cfg["proposal"])
    prior, post = mix.components
    assert isinstance(prior, OccupancyPriorProposal) and isinstance(post, RatioPosteriorProposal)
    assert post.n_candidates == 256 and post.n_normalizer == 1024 and post.sha256 is not None
    torch.testing.assert_close(mix.weights, torch.tensor([0.3, 0.7], dtype=torch.float64))
    with pytest.raises(ValueError, match="needs model"):
        build_proposal({"type": "posterior", "dof": 6})
    with pytest.raises(TypeError):
        build_proposal({"type": "occupancy_prior", "dof": 6, "kappa": 1.0})
    with pytest.raises(ValueError, match="observed point cloud"):
        OccupancyPriorProposal(6, network=occupancy).sample(2, 0, ProposalContext(_box_cloud().points,
                                                                                  _box_cloud().normals))
