"""Grasp motions: IK + RRT-Connect paths are collision-free, seeded, and reachable grasps replace unreachable ones."""

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.kinematics import interpolate_joints
from bayesgrasp.planning.motion import GraspMotion, MotionConfig, MotionFailure, MotionPlanner, first_reachable
from bayesgrasp.sim import World
from bayesgrasp.sim.arm import Arm, UR5Arm
from bayesgrasp.sim.gripper import PandaHand

pytest.importorskip("ompl")


def top_down(x, y, z):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


GOOD = top_down(0.2, 0.15, 0.12)          # a 4 cm box standing at (0.2, 0.15): fingertips 3 cm below its top
SPAWN_IN_BOX = top_down(0.2, 0.15, 0.04)  # the palm inside the box at the pre-grasp: no motion
FAR = top_down(1.5, 0.15, 0.10)           # out of reach


@pytest.fixture
def scene():
    with World() as world:
        box = world.add_box((0.02, 0.02, 0.025), (0.2, 0.15, 0.075), mass=0.1, role="object")
        arm = Arm(world, UR5Arm(), PandaHand())
        yield world, arm, box


def _block_the_straight_path(world, arm, planner):
    """Put a fixed box where the straight joint path home -> pre-grasp sweeps the hand."""
    motion = planner.plan(GOOD, seed=0)
    assert isinstance(motion, GraspMotion) and len(motion.transit) == 2  # straight when nothing is in the way
    home = np.asarray(arm.spec.home)
    for t in (0.5, 0.4, 0.6, 0.3, 0.7):
        for half in (0.03, 0.02):
            mid = home + t * (motion.q_pregrasp - home)
            arm.set_joints(mid)
            centre = arm.flange_pose()[:3, 3]
            arm.set_joints(home)
            wall = world.add_box((half, half, half), tuple(centre), role="fixture")
            if arm.in_collision(mid) and not arm.in_collision(home, margin=0.01) \
                    and not arm.in_collision(motion.q_pregrasp, margin=0.01):
                arm.set_joints(home)
                return
            world.remove_body(wall)
    raise AssertionError("no box blocks the straight path without touching its ends")


def _dense_free(arm, path, *, hand, step=0.01):
    dense = interpolate_joints(torch.tensor(path), step).numpy()
    return not any(arm.in_collision(q, hand=hand) for q in dense)


def test_path_is_collision_free_along_dense_interpolation(scene):
    world, arm, box = scene
    planner = MotionPlanner(arm)
    _block_the_straight_path(world, arm, planner)
    motion = planner.plan(GOOD, seed=1)
    assert isinstance(motion, GraspMotion), motion
    assert len(motion.transit) > 2  # went around the box
    home = np.asarray(arm.spec.home)
    np.testing.assert_allclose(arm.joint_values(), home, atol=1e-9)  # the arm is left where it was
    np.testing.assert_allclose(motion.transit[0], home)
    np.testing.assert_allclose(motion.transit[-1], motion.approach[0], atol=1e-6)
    assert _dense_free(arm, motion.transit, hand=True)
    assert _dense_free(arm, motion.approach, hand=False) and _dense_free(arm, motion.retreat, hand=False)
    # The approach ends at the grasp, the retreat 0.1 m above it (a top-down grasp retreats back up).
    chain = arm.spec.tcp_chain(arm.hand.spec)
    end = arm.base_to_world(chain.forward(torch.tensor(motion.q_grasp))).numpy()
    np.testing.assert_allclose(end[:3, 3], GOOD[:3, 3], atol=2e-3)
    lifted = arm.base_to_world(chain.forward(torch.tensor(motion.retreat[-1]))).numpy()
    np.testing.assert_allclose(lifted[:3, 3], GOOD[:3, 3] + (0, 0, 0.1), atol=2e-3)
    assert motion.planning_time_s >= motion.path_time_s > 0


def test_same_seed_same_path(scene):
    world, arm, _ = scene
    planner = MotionPlanner(arm)
    _block_the_straight_path(world, arm, planner)
    a, b = planner.plan(GOOD, seed=4), planner.plan(GOOD, seed=4)
    assert isinstance(a, GraspMotion) and isinstance(b, GraspMotion)
    assert np.array_equal(a.transit, b.transit)


def test_no_path_when_the_time_runs_out(scene):
    world, arm, _ = scene
    planner = MotionPlanner(arm)
    _block_the_straight_path(world, arm, planner)
    out = MotionPlanner(arm, MotionConfig(planning_time=1e-6)).plan(GOOD, seed=0)
    assert isinstance(out, MotionFailure) and out.reason == "no_path"


def test_unreachable_grasp_is_skipped_for_a_reachable_one(scene):
    _, arm, _ = scene
    planner = MotionPlanner(arm)
    out = planner.plan(FAR, seed=0)
    assert isinstance(out, MotionFailure) and out.reason == "unreachable" and "out of reach" in out.detail
    index, motion, log = first_reachable(planner, [FAR, GOOD], seed=0)
    assert index == 1 and isinstance(motion, GraspMotion)
    assert log.skipped_unreachable == [0] and log.tried == [(1, None)]


def test_replanning_stops_after_max_replans(scene):
    _, arm, _ = scene
    planner = MotionPlanner(arm)
    bad = planner.plan(SPAWN_IN_BOX, seed=0)
    assert isinstance(bad, MotionFailure) and "collision_at_spawn" in bad.detail
    ranked = [SPAWN_IN_BOX] * 4 + [GOOD]
    index, motion, log = first_reachable(planner, ranked, seed=0, max_replans=3)
    assert index is None and motion is None
    assert [i for i, _ in log.tried] == [0, 1, 2, 3] and log.n_replans == 4
    index, motion, log = first_reachable(planner, ranked, seed=0, max_replans=4)
    assert index == 4 and isinstance(motion, GraspMotion) and log.n_replans == 4


def test_bad_inputs_are_named(scene):
    _, arm, _ = scene
    planner = MotionPlanner(arm)
    with pytest.raises(ValueError, match="seed"):
        planner.plan(GOOD, seed=-1)
    with pytest.raises(ValueError, match="max_replans"):
        first_reachable(planner, [GOOD], seed=0, max_replans=-1)
    with pytest.raises(ValueError, match="planning_time"):
        MotionConfig(planning_time=0.0)
    with pytest.raises(TypeError, match="Arm"):
        MotionPlanner("ur5")


def _tiny_model_and_observation():
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.perception.depth import Box, Plane, look_at, raycast_depth
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
    from bayesgrasp.planning import GraspModel, Observation

    K = np.array([[270.0, 0.0, 160.0], [0.0, 270.0, 120.0], [0.0, 0.0, 1.0]])
    T = look_at((0.15, -0.3, 0.45), (0.15, 0.15, 0.05))
    depth, _ = raycast_depth([Plane(), Box((0.15, 0.15, 0.08), (0.05, 0.04, 0.06))], K, T, 320, 240)
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8,
                               init_seed=0)
    model = GraspModel(occ, grasp_ratio_ensemble(4, 2, seed=0, feature_dim=8, resolution=16, reduced_dim=4,
                                                 hidden=(16,)), 4, n_points=512)
    return model, Observation.from_depth(depth, K, T)


@pytest.mark.parametrize("base_x", [-0.35, -3.0])
def test_plan_with_an_arm_returns_only_reachable_grasps(base_x):
    from bayesgrasp.planning import plan
    from bayesgrasp.sim.arm import base_pose

    model, obs = _tiny_model_and_observation()
    options = dict(n_prior=200, k=8, steps=5, n_success_samples=100, n_alternatives=8)
    free = plan(obs, model, generator=0, **options)
    assert free.motion is None and free.reachability is None
    with World() as world:
        world.add_box((0.05, 0.04, 0.03), (0.15, 0.15, 0.08), role="object")
        arm = Arm(world, UR5Arm(T_world_base=base_pose(base_x, yaw=np.pi)), PandaHand())
        planner = MotionPlanner(arm)
        result = plan(obs, model, generator=0, arm=planner, **options)
        # The same posterior and optimisation: the arm only filters the free hand's ranking.
        ranked = [g.T_world_grasp.tobytes() for g in free.grasps]
        assert all(g.T_world_grasp.tobytes() in ranked for g in result.grasps)
        if base_x < -1.0:  # nothing within reach
            assert result.grasps == [] and result.motion is None
            assert result.reachability.ik_reachable == [False] * len(free.grasps)
        else:
            assert result.grasps and isinstance(result.motion, GraspMotion)
            ok, _ = planner.reachable([g.T_world_grasp for g in result.grasps], seed=0)
            assert ok.all()
            T0, Tm = result.grasps[0].T_world_grasp, result.motion.T_world_grasp
            assert np.allclose(Tm, T0) or np.allclose(Tm[:3, 2], T0[:3, 2])  # itself or turned by pi about z
        assert result.timing["motion"] > 0
