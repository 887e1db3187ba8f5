"""Grasp proposals: samplers agree with their densities; importance weights recover the prior."""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.data.proposals import (
    MixtureProposal,
    PosteriorProposal,
    PriorProposal,
    ProposalContext,
    SurfaceNormalProposal,
    TopDownProposal,
    build_proposal,
    uniform_prior,
)
from bayesgrasp.distributions import ProductDistribution, UniformBox, UniformSphere
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix, quat_xyzw_to_top_down_angle

LOW, HIGH = (0.02, 0.02, 0.055), (0.28, 0.28, 0.30)


def _context() -> ProposalContext:
    # Three surface points of a small object: top face (normal +z), two sides.
    pts = torch.tensor([[0.15, 0.15, 0.10], [0.17, 0.15, 0.08], [0.15, 0.13, 0.08]], dtype=torch.float64)
    nrm = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    return ProposalContext(pts, nrm)


def test_uniform_prior_density_and_support() -> None:
    prop = PriorProposal()
    b = prop.sample(500, 0)
    assert b.position.shape == (500, 3) and b.quat_xyzw.shape == (500, 4) and b.angle is None
    assert bool(((b.position >= torch.tensor(LOW, dtype=torch.float64))
                 & (b.position <= torch.tensor(HIGH, dtype=torch.float64))).all())
    torch.testing.assert_close(b.quat_xyzw.norm(dim=-1), torch.ones(500, dtype=torch.float64))
    vol = math.prod(h - lo for lo, h in zip(LOW, HIGH))
    expected = -math.log(vol) - math.log(2 * math.pi**2)
    torch.testing.assert_close(b.log_q, torch.full((500,), expected, dtype=torch.float64))


def test_same_seed_same_grasps_and_seed_zero_is_a_seed() -> None:
    prop = build_proposal({"type": "mixture", "components": [{"type": "uniform"}, {"type": "surface"}]})
    a, b = prop.sample(64, 0, _context()), prop.sample(64, 0, _context())
    c = prop.sample(64, 1, _context())
    assert torch.equal(a.h, b.h) and torch.equal(a.log_q, b.log_q)
    assert not torch.equal(a.h, c.h)
    with pytest.raises(TypeError):
        prop.sample(4, None, _context())  # type: ignore[arg-type]


def test_top_down_is_four_dof_with_angle() -> None:
    prop = TopDownProposal()
    b = prop.sample(200, 3)
    assert prop.dof == 4 and b.angle is not None and b.h.shape == (200, 4)
    torch.testing.assert_close(quat_xyzw_to_top_down_angle(b.quat_xyzw), b.angle)
    approach = quat_xyzw_to_matrix(b.quat_xyzw)[..., :, 2]
    torch.testing.assert_close(approach, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand(200, 3))
    vol = math.prod(h - lo for lo, h in zip(LOW, HIGH))
    torch.testing.assert_close(b.log_q, torch.full((200,), -math.log(vol) - math.log(2 * math.pi),
                                                    dtype=torch.float64))


def test_surface_density_matches_its_sampler() -> None:
    """Two independent estimates of q's mass in a box: P_q(box) from samples of q,
    and E_u[q / u] from uniform samples and q's density.  A density off by any
    factor, or a sampler that draws from another law, fails."""
    prop = SurfaceNormalProposal(kappa=3.0, sigma=0.02, standoff_min=0.0, standoff_max=0.03)
    ctx = _context()
    lo = torch.tensor([0.07, 0.07, 0.02], dtype=torch.float64)
    hi = torch.tensor([0.23, 0.23, 0.18], dtype=torch.float64)
    n = 20000
    s = prop.sample(n, 11, ctx)
    inside = ((s.position >= lo) & (s.position <= hi)).all(-1).double()
    p_box, se_box = inside.mean(), inside.std() / math.sqrt(n)
    u = ProductDistribution([UniformBox(lo, hi), UniformSphere(3, dtype=torch.float64)])
    hu = u.sample((n,), generator=torch.Generator().manual_seed(12))
    ratio = torch.exp(prop.log_prob(hu, ctx) - u.log_prob(hu))
    est, se_est = ratio.mean(), ratio.std() / math.sqrt(n)
    assert 0.5 < float(p_box) < 0.999  # the box holds most, not all, of the mass
    assert abs(float(est - p_box)) < 4 * float(torch.sqrt(se_box**2 + se_est**2)), (float(est), float(p_box))


def test_surface_orientation_follows_the_normal() -> None:
    prop = SurfaceNormalProposal(kappa=20.0)
    pts = torch.tensor([[0.15, 0.15, 0.10]], dtype=torch.float64)
    ctx = ProposalContext(pts, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))
    b = prop.sample(4000, 5, ctx)
    z = quat_xyzw_to_matrix(b.quat_xyzw)[..., :, 2]
    # Power spherical on S^2: E[mu . z] = kappa / (kappa + 2) with mu = -normal.
    assert abs(float(-z[:, 2].mean()) - 20.0 / 22.0) < 0.01
    # The palm stands off the surface along -z by U[0.025, 0.05] (+ 4 mm blur).
    t = -((b.position - pts) * z).sum(-1)
    assert abs(float(t.mean()) - 0.0375) < 0.002
    # q and -q are the same rotation: same density.
    h = b.h[:50]
    torch.testing.assert_close(prop.log_prob(h, ctx),
                               prop.log_prob(torch.cat([h[:, :3], -h[:, 3:]], -1), ctx))


def test_mixture_density_is_the_weighted_sum() -> None:
    a, b = PriorProposal(), SurfaceNormalProposal()
    mix = MixtureProposal([a, b], [0.25, 0.75])
    ctx = _context()
    s = mix.sample(4000, 2, ctx)
    expected = torch.log(0.25 * torch.exp(a.log_prob(s.h, ctx)) + 0.75 * torch.exp(b.log_prob(s.h, ctx)))
    torch.testing.assert_close(s.log_q, expected)
    # About a quarter of the draws are uniform ones (positions far from the surface points).
    far = (torch.cdist(s.position, ctx.points).min(-1).values > 0.08).double().mean()
    assert 0.1 < float(far) < 0.25
    with pytest.raises(ValueError, match="dof"):
        MixtureProposal([a, TopDownProposal()])
    with pytest.raises(ValueError, match="weights"):
        MixtureProposal([a, b], [1.0, -1.0])


def test_importance_weights_recover_prior_expectations() -> None:
    """E_q[p/q * S(h)] = E_p[S(h)] for a 'simulator' label S that depends on h:
    the correctness argument of training on proposal data, checked numerically."""
    prior = PriorProposal()
    mix = MixtureProposal([prior, SurfaceNormalProposal()], [0.3, 0.7])
    ctx = _context()

    def label(h: torch.Tensor) -> torch.Tensor:
        # Succeeds near the object with a roughly downward approach.
        z = quat_xyzw_to_matrix(h[:, 3:])[..., :, 2]
        near = (h[:, :3] - torch.tensor([0.15, 0.15, 0.12], dtype=torch.float64)).norm(dim=-1) < 0.06
        return (near & (z[:, 2] < -0.3)).double()

    n = 40000
    hp = prior.sample(n, 21).h
    truth = label(hp).mean()
    sq = mix.sample(n, 22, ctx)
    w = torch.exp(prior.log_prob(sq.h) - sq.log_q)
    assert float(w.max()) <= 1 / 0.3 + 1e-9  # bounded by 1 / weight of the prior component
    weighted = (w * label(sq.h)).mean()
    se = torch.sqrt((label(hp).var() + (w * label(sq.h)).var()) / n)
    assert abs(float(weighted - truth)) < 4 * float(se)
    # Unweighted proposal data would be badly biased: the proposal targets successes.
    assert float(label(sq.h).mean()) > 3 * float(truth)


def test_posterior_hook_uses_any_sampler_with_a_density() -> None:
    class Fitted:
        def __init__(self) -> None:
            self.d = uniform_prior((0.1, 0.1, 0.1), (0.2, 0.2, 0.2))

        def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
            return self.d.sample((n,), generator=generator)

        def log_prob(self, h: torch.Tensor) -> torch.Tensor:
            return self.d.log_prob(h)

    prop = PosteriorProposal(Fitted())
    b = prop.sample(10, 0)
    torch.testing.assert_close(b.log_q, Fitted().log_prob(b.h))
    seen = []
    cond = PosteriorProposal(lambda ctx: seen.append(ctx.observation) or Fitted())
    assert cond.needs_context
    assert torch.equal(cond.sample(10, 0, _context()).h, b.h)
    with pytest.raises(TypeError):
        PosteriorProposal(object())


def test_bad_input_is_refused_by_name() -> None:
    prop = SurfaceNormalProposal()
    with pytest.raises(ValueError, match="ProposalContext"):
        prop.sample(3, 0)
    with pytest.raises(ValueError, match="n must"):
        PriorProposal().sample(-1, 0)
    with pytest.raises(ValueError, match="h must"):
        PriorProposal().log_prob(torch.zeros(3, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="unit quaternions"):
        PriorProposal().log_prob(torch.ones(3, 7, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        PriorProposal().log_prob(torch.full((3, 7), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="kappa"):
        SurfaceNormalProposal(kappa=0.0)
    with pytest.raises(ValueError, match="normals must be unit"):
        ProposalContext(torch.zeros(2, 3), torch.ones(2, 3))
    with pytest.raises(ValueError, match="proposal type"):
        build_proposal({"type": "nope"})
    with pytest.raises(ValueError, match="unknown keys"):
        build_proposal({"type": "uniform", "lo": [0, 0, 0]})


def test_top_down_surface_density_matches_its_sampler(mass_in_box) -> None:
    from bayesgrasp.data.proposals import TopDownSurfaceProposal

    prop = TopDownSurfaceProposal(sigma=0.02, standoff_min=0.0, standoff_max=0.03)
    ctx = _context()
    lo = torch.tensor([0.10, 0.10, 0.06], dtype=torch.float64)
    hi = torch.tensor([0.20, 0.20, 0.16], dtype=torch.float64)
    p_box, est, se = mass_in_box(prop, ctx, lo, hi, dof=4)
    assert 0.5 < p_box < 0.999
    assert abs(est - p_box) < 4 * se, (est, p_box)
    b = prop.sample(200, 0, ctx)
    # Only the upward-facing point is a candidate: palms sit above it.
    assert b.angle is not None and float(b.position[:, 2].mean()) > 0.10
    torch.testing.assert_close(b.quat_xyzw, __import__("bayesgrasp.geometry.rotations", fromlist=["x"]).top_down_angle_to_quat_xyzw(b.angle))


def test_builders_extend_the_spec_types_and_reach_mixture_components() -> None:
    """Types above the data layer come from injected builders (the spec minus its type, name kept)."""
    seen = []

    def builder(spec):
        seen.append(dict(spec))
        return TopDownProposal(name=spec.get("name", "injected"))

    spec = {"type": "mixture", "weights": [0.5, 0.5],
            "components": [{"type": "custom", "name": "c1"}, {"type": "top_down"}]}
    prop = build_proposal(spec, {"custom": builder})
    assert isinstance(prop, MixtureProposal) and seen == [{"name": "c1"}]
    assert [c.name for c in prop.components] == ["c1", "top_down"] and prop.dof == 4
    with pytest.raises(ValueError, match="one of uniform.*custom"):
        build_proposal({"type": "nope"}, {"custom": builder})
    with pytest.raises(TypeError, match="not a Proposal"):
        build_proposal({"type": "custom"}, {"custom": lambda spec: object()})
    # The network-conditioned types are named, with where their builders are.
    for kind in ("occupancy_prior", "posterior"):
        with pytest.raises(ValueError, match="PROPOSAL_BUILDERS"):
            build_proposal({"type": "mixture", "components": [{"type": kind, "dof": 6}]})


def _box_context(seed: int = 0) -> ProposalContext:
    """A 4 x 6 x 7 cm box seen from all sides: two faces along x, two along y, the top."""
    g = torch.Generator().manual_seed(seed)
    parts = []
    for axis, half in ((0, 0.02), (1, 0.03)):
        for s in (-1.0, 1.0):
            p = torch.rand(600, 3, generator=g, dtype=torch.float64) * torch.tensor([0.04, 0.06, 0.07]) \
                + torch.tensor([0.13, 0.12, 0.05])
            p[:, axis] = (0.15, 0.15)[axis] + s * half
            n = torch.zeros(600, 3, dtype=torch.float64)
            n[:, axis] = s
            parts.append((p, n))
    top = torch.rand(400, 3, generator=g, dtype=torch.float64) * torch.tensor([0.04, 0.06, 0.0]) \
        + torch.tensor([0.13, 0.12, 0.12])
    parts.append((top, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(400, 3)))
    return ProposalContext(torch.cat([p for p, _ in parts]), torch.cat([n for _, n in parts]))


@pytest.mark.parametrize("name, kappa, dof", [("AntipodalProposal", 2.0, 6), ("TopDownAntipodalProposal", 3.0, 4)])
def test_antipodal_density_matches_its_sampler(mass_in_box, name, kappa, dof) -> None:
    from bayesgrasp.data import proposals

    prop = getattr(proposals, name)(sigma=0.02, kappa=kappa, n_samples=60)
    ctx = _box_context()
    assert prop.anchors(ctx) is not None and prop.dof == dof
    lo = torch.tensor([0.08, 0.08, 0.06], dtype=torch.float64)
    hi = torch.tensor([0.22, 0.22, 0.20], dtype=torch.float64)
    p_box, est, se = mass_in_box(prop, ctx, lo, hi, dof=dof)
    assert 0.5 < p_box < 0.999
    assert abs(est - p_box) < 4 * se, (est, p_box)


def test_antipodal_grasps_close_across_the_box_and_both_quaternions_share_a_density() -> None:
    from bayesgrasp.data.proposals import AntipodalProposal
    from bayesgrasp.perception.antipodal import antipodal_poses

    prop = AntipodalProposal(n_samples=80)
    ctx = _box_context()
    X, Q = prop.anchors(ctx)
    ref = antipodal_poses(ctx.points.numpy(), ctx.normals.numpy(), rng=0, n_samples=80)
    assert X.shape == (len(ref), 3) and len(ref) > 10
    torch.testing.assert_close(X, torch.as_tensor(ref.position))
    b = prop.sample(2000, 4, ctx)
    # Every draw lies near one of the heuristic's poses (5 mm kernel), closing along x or y,
    # the box's two spans that fit the 8 cm opening.
    d = torch.cdist(b.position, X).min(dim=1).values
    assert float(torch.quantile(d, 0.99)) < 0.025
    closing = quat_xyzw_to_matrix(b.quat_xyzw)[..., :, 1]
    assert float(closing[:, :2].norm(dim=-1).median()) > 0.95
    h = b.h[:100]
    torch.testing.assert_close(prop.log_prob(h, ctx), prop.log_prob(torch.cat([h[:, :3], -h[:, 3:]], -1), ctx))
    torch.testing.assert_close(b.log_q, prop.log_prob(b.h, ctx))


def test_antipodal_falls_back_to_the_surface_proposal_and_checks_its_arguments() -> None:
    import pickle

    from bayesgrasp.data.proposals import AntipodalProposal

    flat = ProposalContext(torch.tensor([[0.15 + 0.001 * i, 0.15, 0.1] for i in range(20)], dtype=torch.float64),
                           torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(20, 3))
    prop = build_proposal({"type": "antipodal", "name": "ap"})
    assert isinstance(prop, AntipodalProposal) and prop.name == "ap"
    assert prop.anchors(flat) is None  # one face: no pair
    b = prop.sample(50, 1, flat)
    torch.testing.assert_close(b.log_q, SurfaceNormalProposal().log_prob(b.h, flat))
    prop.anchors(_box_context())
    clone = pickle.loads(pickle.dumps(prop))
    assert clone._cache is None and clone.kappa == prop.kappa
    for bad in ({"sigma": 0.0}, {"kappa": -1.0}, {"n_samples": 0}, {"search_seed": -1}, {"kappa": True}):
        with pytest.raises(ValueError):
            AntipodalProposal(**bad)
    with pytest.raises(ValueError, match="needs a ProposalContext"):
        prop.sample(3, 0)


def test_top_down_antipodal_grasps_come_from_above_and_close_across_the_box() -> None:
    from bayesgrasp.data.proposals import TopDownAntipodalProposal
    from bayesgrasp.geometry.rotations import top_down_angle_to_quat_xyzw

    from bayesgrasp.perception.antipodal import antipodal_poses

    prop = TopDownAntipodalProposal(n_samples=80)
    ctx = _box_context()
    X, A = prop.anchors(ctx)
    assert X.shape[0] == A.shape[0] > 10
    # Each anchor's hand closes along its search pose's closing axis laid flat (the box's sides are vertical, so
    # the search's poses are within a few degrees of top-down and all kept): the frame R = Rz(a) Rx(pi) of the
    # angle has that axis as its y; its palm is 5 cm straight above the search pose's fingertip midpoint.
    ref = antipodal_poses(ctx.points.numpy(), ctx.normals.numpy(), rng=0, n_samples=80, tilts=(0.0,))
    assert len(ref) == X.shape[0]
    R_ref = quat_xyzw_to_matrix(torch.as_tensor(ref.quat_xyzw))
    flat = torch.nn.functional.pad(R_ref[..., :2, 1], (0, 1))
    flat = flat / flat.norm(dim=-1, keepdim=True)
    y_anchor = quat_xyzw_to_matrix(top_down_angle_to_quat_xyzw(A))[..., :, 1]
    assert float((flat * y_anchor).sum(-1).abs().min()) > 1 - 1e-9
    tips = torch.as_tensor(ref.position) + 0.05 * R_ref[..., :, 2]
    torch.testing.assert_close(X, tips + torch.tensor([0.0, 0.0, 0.05], dtype=torch.float64), atol=1e-9, rtol=0)
    assert float(X[:, 2].min()) > 0.12 - 0.05 - 0.01  # above the box top (z = 0.12) less the fingers
    b = prop.sample(2000, 4, ctx)
    assert prop.dof == 4 and b.angle is not None and b.h.shape == (2000, 4)
    torch.testing.assert_close(b.quat_xyzw, top_down_angle_to_quat_xyzw(b.angle))
    assert float(torch.quantile(torch.cdist(b.position, X).min(dim=1).values, 0.99)) < 0.025
    # The hand is symmetric under a half turn, and so is the density.
    h = b.h[:100]
    turned = torch.cat([h[:, :3], torch.remainder(h[:, 3:] + 2 * math.pi, 2 * math.pi) - math.pi], -1)
    torch.testing.assert_close(prop.log_prob(h, ctx), prop.log_prob(turned, ctx))
    torch.testing.assert_close(b.log_q, prop.log_prob(b.h, ctx))


def test_top_down_antipodal_keeps_only_near_vertical_approaches_and_falls_back() -> None:
    from bayesgrasp.data.proposals import TopDownAntipodalProposal, TopDownSurfaceProposal

    # A box lying at 45 degrees: its faces' pairs close along tilted axes, none within 5 degrees.
    c = math.cos(math.pi / 4)
    g = torch.Generator().manual_seed(1)
    pts, nrm = [], []
    for s in (-1.0, 1.0):
        u = torch.rand(800, 2, generator=g, dtype=torch.float64)
        n = torch.tensor([s * c, 0.0, s * c], dtype=torch.float64)
        t1 = torch.tensor([-c, 0.0, c], dtype=torch.float64)
        t2 = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
        p = torch.tensor([0.15, 0.15, 0.12]) + 0.02 * n + (u[:, :1] - 0.5) * 0.05 * t1 + (u[:, 1:] - 0.5) * 0.05 * t2
        pts.append(p)
        nrm.append(n.expand(800, 3))
    tilted = ProposalContext(torch.cat(pts), torch.cat(nrm))
    assert TopDownAntipodalProposal(n_samples=80, max_tilt=math.radians(60.0)).anchors(tilted) is not None
    prop = build_proposal({"type": "top_down_antipodal", "max_tilt": math.radians(5.0), "n_samples": 80,
                           "name": "tda"})
    assert isinstance(prop, TopDownAntipodalProposal) and prop.name == "tda"
    assert prop.anchors(tilted) is None
    b = prop.sample(50, 1, tilted)
    torch.testing.assert_close(b.log_q, TopDownSurfaceProposal().log_prob(b.h, tilted))
    for bad in ({"sigma": 0.0}, {"kappa": -1.0}, {"max_tilt": 2.0}, {"n_samples": 0}, {"search_seed": -1}):
        with pytest.raises(ValueError):
            TopDownAntipodalProposal(**bad)
