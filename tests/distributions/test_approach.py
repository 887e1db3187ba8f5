"""The approach prior: a density on S^3 that integrates to one, exact draws, and its invariances."""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.distributions.approach import ApproachVonMisesFisher, approach_axis
from bayesgrasp.distributions.occupancy_prior import (
    PANDA_FINGERTIP_OFFSET,
    OccupancyGraspPrior,
    OccupancyPointPrior,
    smooth_box_log_occupancy,
)
from bayesgrasp.distributions.uniform import UniformSphere, log_sphere_area
from bayesgrasp.geometry.rotations import quat_xyzw_multiply, quat_xyzw_to_matrix


@pytest.mark.parametrize("kappa", [0.5, 5.0, 40.0])
def test_density_integrates_to_one_on_s3(kappa: float) -> None:
    prior = ApproachVonMisesFisher(kappa)
    n = 400_000
    q = UniformSphere(3, dtype=torch.float64).sample((n,), generator=1)
    w = torch.exp(prior.log_prob(q) + log_sphere_area(3))  # p / uniform
    mean, se = float(w.mean()), float(w.std() / math.sqrt(n))
    assert abs(mean - 1.0) < 5 * se + 1e-3


@pytest.mark.parametrize("kappa", [1.0, 5.0, 20.0])
def test_draws_have_the_vmf_approach_and_a_uniform_roll(kappa: float) -> None:
    prior = ApproachVonMisesFisher(kappa)
    q = prior.sample((100_000,), generator=2)
    assert q.shape == (100_000, 4) and q.dtype == torch.float64
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(100_000, dtype=torch.float64))
    cos = -approach_axis(q)[:, 2]  # a . (0, 0, -1)
    expected = 1.0 / math.tanh(kappa) - 1.0 / kappa  # E[a . d] of a vMF on S^2
    assert abs(float(cos.mean()) - expected) < 0.005
    # Roll: the gripper's closing axis R e_y seen in a frame fixed to the approach axis is uniform.
    R = quat_xyzw_to_matrix(q)
    ref = torch.linalg.cross(R[:, :, 2], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).expand(100_000, 3))
    ref = ref / ref.norm(dim=-1, keepdim=True)
    ang = torch.atan2((torch.linalg.cross(ref, R[:, :, 1]) * R[:, :, 2]).sum(-1), (ref * R[:, :, 1]).sum(-1))
    hist = torch.histc(ang, bins=8, min=-math.pi, max=math.pi) / 100_000
    assert float((hist - 1 / 8).abs().max()) < 0.01
    assert abs(float((q[:, 3] > 0).double().mean()) - 0.5) < 0.01  # both signs of the double cover


def test_log_prob_depends_on_the_approach_only() -> None:
    prior = ApproachVonMisesFisher(5.0)
    q = UniformSphere(3, dtype=torch.float64).sample((50,), generator=3)
    roll = torch.tensor([0.0, 0.0, math.sin(0.35), math.cos(0.35)], dtype=torch.float64).expand(50, 4)
    lp = prior.log_prob(q)
    torch.testing.assert_close(prior.log_prob(quat_xyzw_multiply(q, roll)), lp)  # a turn about the gripper's z
    torch.testing.assert_close(prior.log_prob(-q), lp)  # the same rotation
    down = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)  # half a turn about x: approach straight down
    up = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)  # the identity: approach straight up
    assert float(prior.log_prob(down) - prior.log_prob(up)) == pytest.approx(2 * 5.0)
    x = q.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(prior.log_prob(x).sum(), x)
    assert bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0


def test_bad_arguments_are_refused() -> None:
    for kappa in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="kappa"):
            ApproachVonMisesFisher(kappa)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="direction"):
        ApproachVonMisesFisher(2.0, direction=(0.0, 0.0, 0.0))
    with pytest.raises(TypeError, match="generator"):
        ApproachVonMisesFisher(2.0).sample((3,))


def test_grasp_prior_with_an_approach_factor() -> None:
    point = OccupancyPointPrior(smooth_box_log_occupancy([((0.15, 0.15, 0.1), (0.04, 0.04, 0.04))]),
                                (0.0, 0.0, 0.05), (0.3, 0.3, 0.3))
    orientation = ApproachVonMisesFisher(8.0)
    prior = OccupancyGraspPrior(point, 6, orientation=orientation)
    h = prior.sample((2000,), generator=4)
    R = quat_xyzw_to_matrix(h[:, 3:])
    c = prior.grasp_point(h)
    torch.testing.assert_close(c, h[:, :3] + PANDA_FINGERTIP_OFFSET * R[:, :, 2])
    assert float((-R[:, 2, 2]).mean()) == pytest.approx(1 / math.tanh(8.0) - 1 / 8.0, abs=0.01)
    torch.testing.assert_close(prior.log_prob(h), point.log_prob(c) + orientation.log_prob(h[:, 3:]))
    uniform = OccupancyGraspPrior(point, 6)
    torch.testing.assert_close(uniform.log_prob(h), point.log_prob(c) - log_sphere_area(3))
    with pytest.raises(ValueError, match="6-DoF"):
        OccupancyGraspPrior(point, 4, orientation=orientation)
