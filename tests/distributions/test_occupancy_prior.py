"""Occupancy prior p(x | o=1, P) ~ p(o=1 | x, P) U_B(x) and the grasp prior built on it.

The occupancy here is analytic (smooth indicators of boxes), so every
reference is computed exactly on a fine grid; no trained network is needed.
"""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.distributions.occupancy_prior import (
    PANDA_FINGERTIP_OFFSET,
    OccupancyGraspPrior,
    OccupancyPointPrior,
    PriorExhaustedError,
    grasp_point,
    network_log_occupancy,
    smooth_box_log_occupancy,
)
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.inference.diagnostics import mmd

LOW = (0.0, 0.0, 0.05)
HIGH = (0.3, 0.3, 0.3)
# Two disjoint boxes (rejection) and an L-shaped connected union (HMC mixes).
DISJOINT = [((0.08, 0.10, 0.09), (0.03, 0.02, 0.04)), ((0.21, 0.20, 0.07), (0.03, 0.04, 0.02))]
L_SHAPE = [((0.12, 0.15, 0.08), (0.05, 0.015, 0.03)), ((0.155, 0.19, 0.08), (0.015, 0.04, 0.03))]


def grid_reference(log_occ, n: int = 96):
    """Cell-centre grid over the box: points (n^3, 3), normalised weights, Z."""
    axes = [torch.linspace(lo, hi, n + 1, dtype=torch.float64) for lo, hi in zip(LOW, HIGH)]
    centres = [0.5 * (a[1:] + a[:-1]) for a in axes]
    pts = torch.stack(torch.meshgrid(*centres, indexing="ij"), -1).reshape(-1, 3)
    occ = torch.exp(log_occ(pts))
    return pts, occ / occ.sum(), float(occ.mean())


def in_box(x, box, pad=0.0):
    c, h = (torch.tensor(v, dtype=x.dtype) for v in box)
    return ((x - c).abs() <= h + pad).all(-1)


@pytest.fixture(scope="module")
def disjoint_prior():
    return OccupancyPointPrior(smooth_box_log_occupancy(DISJOINT), LOW, HIGH)


@pytest.fixture(scope="module")
def l_prior():
    return OccupancyPointPrior(smooth_box_log_occupancy(L_SHAPE), LOW, HIGH)


def test_smooth_box_occupancy_is_a_probability_and_indicator_like():
    f = smooth_box_log_occupancy(DISJOINT)
    x = torch.tensor([[0.08, 0.10, 0.09], [0.21, 0.20, 0.07], [0.15, 0.15, 0.25]], dtype=torch.float64)
    p = torch.exp(f(x))
    assert p[0] > 0.99 and p[1] > 0.99 and p[2] < 1e-6
    u = torch.rand(5000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.3
    assert bool((f(u) <= 0).all())


def test_rejection_acceptance_equals_normaliser(disjoint_prior):
    _, _, z_grid = grid_reference(disjoint_prior.log_occupancy)
    res = disjoint_prior.sample_rejection(3000, generator=0)
    assert res.samples.shape == (3000, 3)
    # acceptance ~ Binomial(n_proposed, Z) / n_proposed
    se = math.sqrt(z_grid * (1 - z_grid) / res.n_proposed)
    assert abs(res.acceptance_rate - z_grid) < 5 * se + 0.01 * z_grid
    est = disjoint_prior.estimate_log_normalizer(200_000, generator=1)
    assert abs(est.z - z_grid) < 5 * est.stderr + 0.01 * z_grid


def test_rejection_samples_match_grid_reference(disjoint_prior):
    pts, w, _ = grid_reference(disjoint_prior.log_occupancy)
    x = disjoint_prior.sample_rejection(4000, generator=2).samples
    assert bool(((x >= torch.tensor(LOW, dtype=x.dtype)) & (x <= torch.tensor(HIGH, dtype=x.dtype))).all())
    frac_ref = float(w[in_box(pts, DISJOINT[0], 0.01)].sum())
    frac = float(in_box(x, DISJOINT[0], 0.01).double().mean())
    assert abs(frac - frac_ref) < 5 * math.sqrt(frac_ref * (1 - frac_ref) / 4000)
    mean_ref = (w[:, None] * pts).sum(0)
    assert torch.allclose(x.mean(0), mean_ref, atol=0.004)
    # Almost nothing outside the (padded) boxes.
    inside = in_box(x, DISJOINT[0], 0.01) | in_box(x, DISJOINT[1], 0.01)
    assert float(inside.double().mean()) > 0.99


def test_envelope_bounds_the_occupancy_and_matches_the_grid_reference(disjoint_prior):
    env = disjoint_prior.envelope(24)
    assert env.shape == (24, 24, 24) and bool((env > 0).all()) and bool((env <= 1).all())
    # The bound holds at dense points of every cell (the boxes are much wider than a cell).
    pts, w, z_grid = grid_reference(disjoint_prior.log_occupancy)
    low, high = torch.tensor(LOW, dtype=torch.float64), torch.tensor(HIGH, dtype=torch.float64)
    ijk = ((pts - low) / (high - low) * 24).long().clamp(0, 23)
    bound = env[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
    assert bool((torch.exp(disjoint_prior.log_occupancy(pts)) <= bound).all())
    res = disjoint_prior.sample_envelope(4000, generator=2)
    x = res.samples
    assert x.shape == (4000, 3) and res.n_violations == 0
    assert bool(((x >= low) & (x <= high)).all())
    frac_ref = float(w[in_box(pts, DISJOINT[0], 0.01)].sum())
    frac = float(in_box(x, DISJOINT[0], 0.01).double().mean())
    assert abs(frac - frac_ref) < 5 * math.sqrt(frac_ref * (1 - frac_ref) / 4000)
    assert torch.allclose(x.mean(0), (w[:, None] * pts).sum(0), atol=0.004)
    # The Z estimate is unbiased; it costs far fewer proposals than plain rejection.
    rej = disjoint_prior.sample_rejection(4000, generator=3)
    assert abs(res.z_estimate - z_grid) < 0.08 * z_grid
    assert res.n_proposed + res.n_grid < 0.5 * rej.n_proposed
    # Same law as plain rejection: the kernel two-sample statistic is at the level of two rejection runs.
    same = float(mmd(rej.samples, disjoint_prior.sample_rejection(4000, generator=4).samples))
    assert float(mmd(rej.samples, x)) < abs(same) + 0.002


def test_envelope_violation_raises_the_bound_and_restarts():
    # A plate 4 mm thick, between the corners of a 24-cell grid (cells 12.5 mm): the corners see
    # almost nothing, so the first envelope is the floor there and proposals in the plate break it.
    plate = [((0.15, 0.15, 0.1565), (0.1, 0.1, 0.002))]
    prior = OccupancyPointPrior(smooth_box_log_occupancy(plate, sharpness=0.0003), LOW, HIGH)
    res = prior.sample_envelope(1500, generator=5, floor=0.01)
    assert res.n_violations > 0
    z = res.samples[:, 2]
    assert float(((z - 0.1565).abs() < 0.004).double().mean()) > 0.95
    assert not res.fell_back
    with pytest.raises(RuntimeError, match="exceeded the envelope"):
        prior.sample_envelope(1500, generator=5, floor=0.01, max_restarts=0, on_exhausted="raise")
    # By default a run out of restarts finishes as plain rejection from the box: the same law.
    fb = prior.sample_envelope(1500, generator=5, floor=0.01, max_restarts=0)
    assert fb.fell_back and fb.n_violations > 0 and fb.samples.shape == (1500, 3)
    assert float(((fb.samples[:, 2] - 0.1565).abs() < 0.004).double().mean()) > 0.95
    assert abs(fb.z_estimate - res.z_estimate) < 0.1 * res.z_estimate
    for bad in ({"grid": 0}, {"margin": 0.5}, {"floor": 0.0}, {"on_exhausted": "ignore"}):
        with pytest.raises(ValueError):
            prior.sample_envelope(10, generator=0, **bad)


def test_normalised_log_prob_integrates_to_one(disjoint_prior):
    est = disjoint_prior.estimate_log_normalizer(100_000, generator=3)
    prior = disjoint_prior.with_log_normalizer(est.log_z)
    assert prior.normalized and not disjoint_prior.normalized
    pts, _, _ = grid_reference(prior.log_occupancy, n=64)
    volume = math.prod(h - lo for lo, h in zip(LOW, HIGH))
    integral = float(torch.exp(prior.log_prob(pts)).mean()) * volume
    assert abs(integral - 1.0) < 0.03


def test_log_prob_outside_box_is_minus_inf_and_validated(disjoint_prior):
    x = torch.tensor([[0.1, 0.1, 0.01], [0.08, 0.10, 0.09]], dtype=torch.float64)
    lp = disjoint_prior.log_prob(x)
    assert lp[0] == -math.inf and torch.isfinite(lp[1])
    with pytest.raises(ValueError, match="x"):
        disjoint_prior.log_prob(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="non-finite"):
        disjoint_prior.log_prob(torch.full((1, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(TypeError, match="generator"):
        disjoint_prior.sample((3,))
    with pytest.raises(ValueError, match="sampler"):
        OccupancyPointPrior(disjoint_prior.log_occupancy, LOW, HIGH, sampler="mcmc")
    with pytest.raises(ValueError, match="high"):
        OccupancyPointPrior(disjoint_prior.log_occupancy, HIGH, LOW)


def test_rejection_refuses_occupancy_above_one():
    prior = OccupancyPointPrior(lambda x: torch.full(x.shape[:1], 0.5, dtype=x.dtype), LOW, HIGH)
    with pytest.raises(ValueError, match="probability"):
        prior.sample_rejection(10, generator=0)


def test_rejection_gives_up_with_a_clear_message():
    prior = OccupancyPointPrior(lambda x: torch.full(x.shape[:1], -40.0, dtype=x.dtype), LOW, HIGH)
    with pytest.raises(PriorExhaustedError, match="max_proposals") as err:
        prior.sample_rejection(10, generator=0, max_proposals=20_000)
    assert isinstance(err.value, RuntimeError)  # what callers caught before it had a type of its own
    assert err.value.accepted == 0 and err.value.proposed >= 20_000


def test_only_the_typed_error_means_nothing_to_grasp():
    from bayesgrasp.planning.observation import EmptyObservationError
    from bayesgrasp.planning.planner import prior_exhausted

    empty = prior_exhausted(PriorExhaustedError("rejection sampling accepted 0 of 9", accepted=0, proposed=9))
    assert isinstance(empty, EmptyObservationError) and empty.reason == "no_occupancy"
    assert prior_exhausted(RuntimeError("rejection sampling accepted 0 of 9")) is None  # the text alone is not it


def test_hmc_agrees_with_rejection_and_grid(l_prior):
    pts, w, _ = grid_reference(l_prior.log_occupancy)
    ref = l_prior.sample_rejection(1500, generator=4).samples
    ref2 = l_prior.sample_rejection(1500, generator=5).samples
    hmc = l_prior.sample_hmc(40, generator=6, n_chains=40, burn_in=60, step_size=0.005, n_leapfrog=8)
    x = hmc.samples
    assert x.shape == (1600, 3)
    assert 0.3 < hmc.acceptance_rate <= 1.0
    mean_ref = (w[:, None] * pts).sum(0)
    assert torch.allclose(x.mean(0), mean_ref, atol=0.006)
    inside = in_box(x, L_SHAPE[0], 0.008) | in_box(x, L_SHAPE[1], 0.008)
    assert float(inside.double().mean()) > 0.97
    # MMD(HMC, rejection) is of the order of MMD between two rejection sets,
    # and far below MMD(rejection, uniform).
    bw = 0.02
    d_same = float(mmd(ref, ref2, bandwidth=bw))
    d_hmc = float(mmd(ref, x[::2], bandwidth=bw))
    uniform = l_prior.box.sample((1500,), generator=7)
    d_unif = float(mmd(ref, uniform, bandwidth=bw))
    assert d_hmc < 0.1 * d_unif
    assert d_hmc < abs(d_same) + 0.02 * d_unif


def test_sample_uses_configured_sampler(l_prior):
    prior = OccupancyPointPrior(l_prior.log_occupancy, LOW, HIGH, sampler="hmc",
                                hmc_options={"n_chains": 8, "burn_in": 20, "n_leapfrog": 5})
    x = prior.sample((3, 4), generator=0)
    assert x.shape == (3, 4, 3)
    assert bool(torch.isfinite(prior.log_prob(x)).all())
    y = l_prior.sample((5,), generator=1)
    assert torch.equal(y, l_prior.sample((5,), generator=1))
    for sampler in ("rejection", "envelope", "hmc"):  # no rows asked: none drawn
        empty = OccupancyPointPrior(l_prior.log_occupancy, LOW, HIGH, sampler=sampler).sample((0,), generator=0)
        assert empty.shape == (0, 3)
    env = OccupancyPointPrior(l_prior.log_occupancy, LOW, HIGH, sampler="envelope")
    z = env.sample((6,), generator=1)
    assert z.shape == (6, 3) and torch.equal(z, env.sample((6,), generator=1))
    with pytest.raises(ValueError, match="sampler"):
        OccupancyPointPrior(l_prior.log_occupancy, LOW, HIGH, sampler="grid")


@pytest.mark.parametrize("dof", [4, 6])
def test_grasp_prior_point_is_the_fingertip_centre(disjoint_prior, dof):
    prior = OccupancyGraspPrior(disjoint_prior, dof)
    h = prior.sample((500,), generator=8)
    assert h.shape == (500, 5 if dof == 4 else 7)
    prior.manifold.check_point(h)
    c = prior.grasp_point(h)
    if dof == 4:
        # top-down: fingertips 5 cm below the palm-centred TCP
        assert torch.allclose(h[:, 2] - c[:, 2], torch.full((500,), PANDA_FINGERTIP_OFFSET, dtype=h.dtype))
        assert torch.allclose(h[:, :2], c[:, :2])
    else:
        R = quat_xyzw_to_matrix(h[:, 3:])
        assert torch.allclose(c, h[:, :3] + PANDA_FINGERTIP_OFFSET * R[:, :, 2], atol=1e-9)
    inside = in_box(c, DISJOINT[0], 0.01) | in_box(c, DISJOINT[1], 0.01)
    assert float(inside.double().mean()) > 0.98
    # A palm-centred reading of the same samples would mostly miss the objects.
    palm_inside = in_box(h[:, :3], DISJOINT[0], 0.0) | in_box(h[:, :3], DISJOINT[1], 0.0)
    assert float(palm_inside.double().mean()) < 0.6
    area = 2 * math.pi if dof == 4 else 2 * math.pi**2
    assert torch.allclose(prior.log_prob(h), disjoint_prior.log_prob(c) - math.log(area))


@pytest.mark.parametrize("dof", [4, 6])
def test_grasp_prior_is_normalised(disjoint_prior, dof):
    """E over x ~ U(box enlarged by d), q ~ U(S^k) of p(h) / q(h) = 1."""
    est = disjoint_prior.estimate_log_normalizer(100_000, generator=9)
    prior = OccupancyGraspPrior(disjoint_prior.with_log_normalizer(est.log_z), dof)
    g = torch.Generator().manual_seed(10)
    n = 200_000
    d = PANDA_FINGERTIP_OFFSET
    lo = torch.tensor(LOW, dtype=torch.float64) - d
    hi = torch.tensor(HIGH, dtype=torch.float64) + d
    x = lo + torch.rand(n, 3, generator=g, dtype=torch.float64) * (hi - lo)
    q = prior.orientation.sample((n,), generator=g)
    h = torch.cat([x, q], -1)
    log_q = -torch.log(hi - lo).sum() - prior.orientation.log_area
    w = torch.exp(prior.log_prob(h) - log_q)
    mean, se = float(w.mean()), float(w.std() / math.sqrt(n))
    assert abs(mean - 1.0) < 4 * se + 0.02


def test_grasp_point_validates_and_is_differentiable():
    with pytest.raises(ValueError, match="h"):
        grasp_point(torch.zeros(3, 4))
    h = torch.tensor([[0.1, 0.1, 0.2, 0.0, 0.0, 0.0, 1.0]], requires_grad=True)
    grasp_point(h).sum().backward()
    assert h.grad is not None and torch.isfinite(h.grad).all()
    with pytest.raises(ValueError, match="dof"):
        OccupancyGraspPrior(OccupancyPointPrior(smooth_box_log_occupancy(DISJOINT), LOW, HIGH), 5)


def test_network_log_occupancy_from_untrained_network():
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork

    net = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    points = torch.rand(1, 256, 3, generator=torch.Generator().manual_seed(0)) * 0.2 + 0.05
    planes = net.encode(points)
    f = network_log_occupancy(net, planes)
    x = (torch.rand(100, 3, generator=torch.Generator().manual_seed(1)) * 0.3).requires_grad_(True)
    lo = f(x)
    assert lo.shape == (100,) and bool((lo <= 0).all())
    lo.sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    prior = OccupancyPointPrior(lambda p: f(p.float()).double(), LOW, HIGH)
    res = prior.sample_rejection(50, generator=0)
    assert res.samples.shape == (50, 3) and 0 < res.acceptance_rate <= 1
    with pytest.raises(ValueError, match="one observation"):
        network_log_occupancy(net, net.encode(points.expand(2, -1, -1)))
