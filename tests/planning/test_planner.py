"""plan / plan_posterior: the seed's MAP recipe, ranked world-frame grasps, HMC samples."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.distributions.occupancy_prior import OccupancyGraspPrior, OccupancyPointPrior, smooth_box_log_occupancy
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
from bayesgrasp.perception.depth import Box, Plane, look_at, raycast_depth
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
from bayesgrasp.planning import Grasp, GraspModel, GraspPosterior, Observation, grasp_pose_workspace, plan, plan_posterior

BOX = ((0.15, 0.15, 0.085), (0.03, 0.02, 0.035))  # centre, half extents (m)
TARGET = torch.tensor([0.16, 0.15, 0.09], dtype=torch.float64)  # best fingertip centre
TARGET_YAW = 0.0  # top-down R = Rz(a) Rx(pi): at a = 0 the fingers close along world y, the box's narrow side


def analytic_posterior(dof: int, T_world_workspace=None) -> GraspPosterior:
    point = OccupancyPointPrior(smooth_box_log_occupancy([BOX]), (0.02, 0.02, 0.055), (0.28, 0.28, 0.3))
    prior = OccupancyGraspPrior(point, dof)

    def p_success(h: torch.Tensor) -> torch.Tensor:
        c = prior.grasp_point(h)
        near = torch.exp(-((c - TARGET.to(h.dtype)) ** 2).sum(-1) / (2 * 0.01**2))
        if dof == 4:
            align = (1 + torch.cos(2 * (torch.atan2(h[..., 4], h[..., 3]) - TARGET_YAW))) / 2
        else:  # approach from above (grasp z = world -z) and close along world y
            R = quat_xyzw_to_matrix(h[..., 3:])
            align = ((-R[..., 2, 2]).clamp(min=0) * R[..., 1, 1].abs()) ** 2
        return 1e-4 + 0.9 * near * align**4

    h = prior.sample((4000,), generator=99)
    p1 = float(p_success(h).mean())

    def log_ratio(h: torch.Tensor, s: float) -> torch.Tensor:
        p = p_success(h)
        return torch.log(p / p1) if s == 1.0 else torch.log((1 - p) / (1 - p1))

    return GraspPosterior(prior, log_ratio, prior.manifold, dof, T_world_workspace=T_world_workspace)


def rigid(yaw: float, t) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


@pytest.mark.parametrize("dof", [4, 6])
def test_map_finds_the_analytic_optimum_and_beats_every_initial_sample(dof):
    T_ww = rigid(0.4, (0.3, -0.1, 0.7))
    post = analytic_posterior(dof, T_ww)
    # The seed's Ch. 10 recipe: 20 best of 1800 prior samples.
    result = plan_posterior(post, generator=0, n_success_samples=500, n_prior=1800, k=20, steps=100 if dof == 4 else 150)
    assert result.prior_values.shape == (1800,)
    assert result.map_result.points.shape[0] == 20
    best = result.best
    # The MAP keeps the best point seen, initial samples included.
    assert best.log_posterior >= float(result.prior_values.max()) - 1e-9
    assert bool((result.map_result.values >= result.map_result.init_values - 1e-9).all())
    values = [g.log_posterior for g in result.grasps]
    assert values == sorted(values, reverse=True)
    c = post.prior.grasp_point(best.h)
    assert float((c - TARGET).norm()) < 0.006
    assert best.success_probability > 0.5
    assert all(0.0 <= g.success_probability <= 1.0 for g in result.grasps)
    # World-frame pose = T_world_workspace @ T_workspace_grasp, position/quat agree with it.
    T_ws = grasp_pose_workspace(best.h).numpy()
    assert np.allclose(best.T_world_grasp, T_ww @ T_ws, atol=1e-9)
    assert np.allclose(best.position, best.T_world_grasp[:3, 3])
    R = quat_xyzw_to_matrix(torch.as_tensor(best.quat_xyzw)).numpy()
    assert np.allclose(R, best.T_world_grasp[:3, :3], atol=1e-6)
    assert best.width == pytest.approx(0.08)
    # One grasp type: the score is the density relative to the MAP's.
    assert isinstance(best, Grasp) and best.score == 1.0
    assert all(g.score == pytest.approx(np.exp(g.log_posterior - best.log_posterior)) for g in result.grasps)
    # Timings are reported per stage.
    assert {"success_rate", "init", "optimise", "total"} <= set(result.timing)


@pytest.mark.parametrize("sampler", ["hmc", "imh"])
def test_posterior_samples_concentrate_on_the_object(sampler):
    post = analytic_posterior(4)
    result = plan_posterior(post, generator=1, n_success_samples=500, n_posterior_samples=400,
                            hmc_burn_in=30, hmc_leapfrog=10, posterior_sampler=sampler)
    assert result.samples.shape == (400, 5)
    post.manifold.check_point(result.samples)
    c = post.prior.grasp_point(result.samples)
    centre, half = (torch.tensor(v, dtype=torch.float64) for v in BOX)
    inside = ((c - centre).abs() <= half + 0.003).all(-1)
    assert float(inside.double().mean()) > 0.9
    assert result.sampler is not None and result.sampler.overall_acceptance > 0.1
    assert (result.hmc is None) == (sampler == "imh") and (result.imh is None) == (sampler == "hmc")
    assert sampler in result.timing
    assert result.effective_sample_size > (20 if sampler == "imh" else 2)


def test_imh_and_hmc_agree_on_the_analytic_posterior():
    from bayesgrasp.inference.diagnostics import mmd

    post = analytic_posterior(4)
    a = plan_posterior(post, generator=3, n_success_samples=200, n_posterior_samples=600, posterior_sampler="imh")
    b = plan_posterior(post, generator=4, n_success_samples=200, n_posterior_samples=600, posterior_sampler="hmc",
                       hmc_burn_in=50, hmc_leapfrog=10)
    # Same law: the position marginals agree (means within 3 mm) and the kernel MMD is small.
    assert float((a.samples[:, :3].mean(0) - b.samples[:, :3].mean(0)).abs().max()) < 0.003
    assert float(mmd(a.samples, b.samples)) < 0.05
    with pytest.raises(ValueError, match="posterior_sampler"):
        plan_posterior(post, generator=0, n_posterior_samples=10, posterior_sampler="nuts")


def test_alternatives_are_distinct_and_deterministic():
    post = analytic_posterior(4)
    a = plan_posterior(post, generator=2, n_success_samples=200, steps=20, n_alternatives=8)
    b = plan_posterior(post, generator=2, n_success_samples=200, steps=20, n_alternatives=8)
    assert [g.log_posterior for g in a.grasps] == [g.log_posterior for g in b.grasps]
    for i, gi in enumerate(a.grasps):
        for gj in a.grasps[:i]:
            far = np.linalg.norm(gi.position - gj.position) >= 0.01
            turned = float((gi.h[3:5] * gj.h[3:5]).sum()) < math.cos(0.2)
            assert far or turned


@pytest.mark.parametrize("dof", [4, 6])
def test_default_steps_depend_on_the_dof(dof):
    """steps=None runs DEFAULT_STEPS[dof] optimiser steps (15 for 4-DoF, 25 for 6-DoF; docs/BENCHMARKS.md 12.9)."""
    from bayesgrasp.planning.planner import DEFAULT_STEPS

    assert DEFAULT_STEPS == {4: 15, 6: 25}
    post = analytic_posterior(dof)
    opts = dict(n_prior=200, k=4, n_success_samples=200)
    default = plan_posterior(post, generator=3, **opts)
    same = plan_posterior(post, generator=3, steps=DEFAULT_STEPS[dof], **opts)
    other = plan_posterior(post, generator=3, steps=DEFAULT_STEPS[dof] + 10, **opts)
    assert torch.equal(default.best.h, same.best.h)
    assert not torch.equal(default.best.h, other.best.h)


def test_prior_weight_interpolates_between_the_mle_and_the_map():
    post = analytic_posterior(4)
    opts = dict(generator=3, n_success_samples=200, steps=20, n_alternatives=3)
    mle = plan_posterior(post, objective="ratio", **opts)
    assert [g.log_posterior for g in plan_posterior(post, prior_weight=0.0, **opts).grasps] == \
        [g.log_posterior for g in mle.grasps]
    assert [g.log_posterior for g in plan_posterior(post, prior_weight=1.0, **opts).grasps] == \
        [g.log_posterior for g in plan_posterior(post, **opts).grasps]
    half = plan_posterior(post, prior_weight=0.5, **opts)
    for g in half.grasps:  # the reported objective is log r + 0.5 log p at the grasp
        assert g.log_posterior == pytest.approx(g.log_ratio + 0.5 * g.log_prior, abs=1e-6)
    with pytest.raises(ValueError, match="prior_weight"):
        plan_posterior(post, prior_weight=1.5, **opts)


def test_plan_validates_arguments():
    post = analytic_posterior(4)
    with pytest.raises(ValueError, match="k"):
        plan_posterior(post, generator=0, n_prior=10, k=20)
    with pytest.raises(TypeError, match="int seed"):
        plan_posterior(post, generator=None)
    with pytest.raises(TypeError, match="GraspPosterior"):
        plan_posterior(object(), generator=0)


@pytest.mark.parametrize("dof", [4, 6])
def test_plan_end_to_end_with_an_untrained_model(dof):
    """Depth image -> point cloud -> planes -> ensemble -> MAP: contracts, not quality."""
    K = np.array([[270.0, 0.0, 160.0], [0.0, 270.0, 120.0], [0.0, 0.0, 1.0]])
    T = look_at((0.15, -0.3, 0.45), (0.15, 0.15, 0.05))
    depth, _ = raycast_depth([Plane(), Box((0.15, 0.15, 0.08), (0.05, 0.04, 0.06))], K, T, 320, 240)
    obs = Observation.from_depth(depth, K, T)
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    model = GraspModel(occ, grasp_ratio_ensemble(dof, 2, seed=0, feature_dim=8, resolution=16, reduced_dim=4, hidden=(16,)), dof,
                       n_points=512)
    result = plan(obs, model, generator=0, n_prior=200, k=5, steps=5, n_success_samples=100)
    assert 1 <= len(result.grasps) <= 5
    assert result.best.log_posterior >= float(result.prior_values.max()) - 1e-6
    assert result.posterior is not None and result.posterior.points.shape == (512, 3)
    assert {"posterior", "init", "optimise", "total"} <= set(result.timing)
    again = plan(obs, model, generator=0, n_prior=200, k=5, steps=5, n_success_samples=100)
    assert np.allclose(again.best.T_world_grasp, result.best.T_world_grasp)
    # min_probability keeps exactly the grasps at or above it, in rank order; above all: none.
    probs = [gr.success_probability for gr in result.grasps]
    cut = sorted(probs)[len(probs) // 2]
    kept = plan(obs, model, generator=0, n_prior=200, k=5, steps=5, n_success_samples=100, min_probability=cut)
    assert [gr.success_probability for gr in kept.grasps] == [p for p in probs if p >= cut]
    none = plan(obs, model, generator=0, n_prior=200, k=5, steps=5, n_success_samples=100,
                min_probability=min(1.0, max(probs) + 1e-9))
    assert none.grasps == [] or max(probs) >= 1.0
    for bad in (-0.1, 1.5, "0.5", True):
        with pytest.raises(ValueError, match="min_probability"):
            plan(obs, model, generator=0, min_probability=bad)


def test_fingertip_centred_grasp_lifts_a_box_in_simulation():
    """Physical check of the prior's point: the planned top-down grasp straddles the box and lifts it;
    the same grasp read as palm-centred (offset 0) does not."""
    pytest.importorskip("pybullet")
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test
    from bayesgrasp.sim.world import World

    post = analytic_posterior(4)
    result = plan_posterior(post, generator=3, n_success_samples=200)
    T = result.best.T_world_grasp
    centre, half = BOX
    with World() as world:
        world.add_box(half, centre, mass=0.1, role="object")
        world.settle()
        gripper = Gripper(world, PandaHand())
        ok = lift_test(world, gripper, T)
        # Fingertip centre inside the box: the TCP is 5 cm above it, so the palm
        # stays clear; reading the same point as the TCP pushes the palm into the box.
        T_palm = T.copy()
        T_palm[:3, 3] = post.prior.grasp_point(result.best.h).numpy()
        bad = lift_test(world, gripper, T_palm)
    assert ok.label == 1, ok.reason
    assert bad.label == 0


def test_avoid_ranks_the_results_near_a_failed_grasp_last():
    from bayesgrasp.planning.planner import near_poses

    post = analytic_posterior(4)
    opts = dict(generator=2, n_success_samples=200, steps=20, n_alternatives=8)
    free = plan_posterior(post, **opts)
    failed = free.best.T_world_grasp
    moved = plan_posterior(post, avoid=[failed], avoid_separation=(0.005, 0.1), **opts)
    near = near_poses(np.stack([g.T_world_grasp for g in moved.grasps]), failed[None], 0.005, 0.1)
    assert not near[0] and not np.allclose(moved.best.T_world_grasp, failed)  # another grasp first
    assert not near.any() or near[np.argmax(near):].all()  # results near the failed one (if kept) come last
    assert all(g.score == 0.0 for g, n in zip(moved.grasps, near) if n) and moved.best.score == 1.0
    # every result near it (one mode, a wide separation): nothing else to try, the order stays, the scores are 0
    same = plan_posterior(post, avoid=[failed], avoid_separation=(0.5, 3.2), **opts)
    assert [g.log_posterior for g in same.grasps] == [g.log_posterior for g in free.grasps]
    assert all(g.score == 0.0 for g in same.grasps)
    # the log posteriors are the grasps' own; only the order and the scores changed
    assert {round(g.log_posterior, 9) for g in moved.grasps} <= {round(float(v), 9) for v in moved.map_result.values}
    assert [g.log_posterior for g in plan_posterior(post, avoid=None, **opts).grasps] == \
        [g.log_posterior for g in free.grasps]
    for bad in ((0.0, 0.3), (0.02,), "x"):
        with pytest.raises(ValueError, match="avoid_separation"):
            plan_posterior(post, avoid=[failed], avoid_separation=bad, **opts)
