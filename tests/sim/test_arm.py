"""Arms: chains parsed from the URDFs agree with PyBullet and with the UR5's DH table; the loaded arm
holds, follows, carries its hand, stays out of the cameras' way, and executes a grasp."""

import math

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.kinematics import solve_ik
from bayesgrasp.sim import World
from bayesgrasp.sim.arm import ARMS, Arm, PandaArm, UR5Arm, get_arm, parse_chain
from bayesgrasp.sim.arm_grasp import execute_grasp
from bayesgrasp.sim.camera import CameraIntrinsics, benchmark_views, render, side_view
from bayesgrasp.sim.gripper import PandaHand, ThreeFingerHand

DH_D = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823]
DH_A = [0, -0.425, -0.39225, 0, 0, 0]
DH_ALPHA = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]


def _dh(q):
    T = np.eye(4)
    for i in range(6):
        ct, st, ca, sa = math.cos(q[i]), math.sin(q[i]), math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        A = np.array([[ct, -st * ca, st * sa, DH_A[i] * ct],
                      [st, ct * ca, -ct * sa, DH_A[i] * st],
                      [0, sa, ca, DH_D[i]],
                      [0, 0, 0, 1]])
        T = T @ A
    return T


def test_ur5_urdf_is_the_published_dh_table():
    chain = UR5Arm().chain()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-math.pi, math.pi, 6)
        np.testing.assert_allclose(chain.forward(torch.tensor(q)).numpy(), _dh(q), atol=1e-9)


@pytest.mark.parametrize("name", sorted(ARMS))
def test_chain_matches_pybullet_and_the_hand_rides_on_the_flange(name):
    spec = get_arm(name)
    with World() as world:
        arm = Arm(world, spec, PandaHand())
        chain = spec.tcp_chain(PandaHand())
        assert chain.names == spec.joint_names
        lo, hi = chain.limits()
        rng = np.random.default_rng(1)
        for _ in range(4):
            q = lo.numpy() + (hi - lo).numpy() * rng.random(chain.n_dof)
            arm.set_joints(q)
            T = arm.base_to_world(chain.forward(torch.tensor(q))).numpy()
            np.testing.assert_allclose(T, arm.tcp_pose(), atol=1e-6)
            np.testing.assert_allclose(arm.hand.grasp_pose(), arm.tcp_pose(), atol=1e-6)


@pytest.mark.parametrize("name", sorted(ARMS))
def test_home_is_free_and_invisible_to_the_benchmark_cameras(name):
    intr = CameraIntrinsics.benchmark().scaled(0.2)
    with World() as world:
        world.add_box((0.03, 0.03, 0.03), (0.15, 0.15, 0.08), role="object")
        views = [side_view(), *benchmark_views()]
        before = [render(world, intr, T).depth for T in views]
        arm = Arm(world, get_arm(name), PandaHand())
        assert not arm.in_collision(np.asarray(arm.spec.home), margin=0.01)
        after = [render(world, intr, T).depth for T in views]
    # The side view (the benchmark's setting) does not see the arm at all; the six-view ring
    # sees its base only where a pixel looks past the workspace, never at a point inside it.
    assert np.array_equal(before[0], after[0])
    for d0, d1, T in zip(before, after, views):
        changed = d0 != d1
        if changed.any():
            v, u = np.nonzero(changed)
            z = d0[v, u]
            K = intr.K
            pts_cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z, np.ones_like(z)])
            pts = (T @ pts_cam)[:3].T
            inside = ((pts > 0.0) & (pts < 0.3)).all(1) & (pts[:, 2] > 0.051) & (z > 0)
            assert not inside.any(), f"{name} at home hides {int(inside.sum())} workspace points in a view"


@pytest.mark.parametrize("name", sorted(ARMS))
def test_position_control_holds_and_follows(name):
    with World() as world:
        arm = Arm(world, get_arm(name), PandaHand())
        home = np.asarray(arm.spec.home)
        world.step(120)
        assert np.abs(arm.joint_values() - home).max() < 2e-3
        target = home + 0.3
        steps, stopped = arm.follow(np.stack([home, target]))
        assert not stopped and steps >= 0.3 / (arm.spec.max_joint_speed * world.config.time_step)
        assert np.abs(arm.joint_values() - target).max() < 2e-3
        np.testing.assert_allclose(arm.hand.grasp_pose(), arm.tcp_pose(), atol=2e-3)


def test_three_finger_hand_mounts_on_the_ur5():
    with World() as world:
        arm = Arm(world, UR5Arm(), ThreeFingerHand())
        np.testing.assert_allclose(arm.hand.grasp_pose(), arm.tcp_pose(), atol=1e-6)
        T = UR5Arm().tcp_chain(ThreeFingerHand()).forward(torch.tensor(arm.spec.home))
        np.testing.assert_allclose(arm.base_to_world(T).numpy(), arm.tcp_pose(), atol=1e-6)


def test_execute_a_top_down_grasp_through_the_arm():
    with World() as world:
        box = world.add_box((0.02, 0.02, 0.025), (0.2, 0.15, 0.075), mass=0.1, role="object")
        arm = Arm(world, UR5Arm(), PandaHand())
        chain = arm.spec.tcp_chain(arm.hand.spec)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (0.2, 0.15, 0.12)
        poses = []
        for dz in (0.05, 0.0, 0.1):  # pre-grasp, grasp, lifted
            P = T.copy()
            P[2, 3] += dz
            poses.append(P)
        res = solve_ik(chain, arm.world_to_base(torch.tensor(np.stack(poses[:2]))), generator=0,
                       q_init=torch.tensor(arm.spec.home))
        assert bool(res.success.all())
        q_pre, q_grasp = res.q.numpy()
        up = solve_ik(chain, arm.world_to_base(torch.tensor(poses[2])), generator=0, q_init=torch.tensor(q_grasp))
        assert bool(up.success[0])
        q_up = up.q[0].numpy()
        out = execute_grasp(arm, np.stack([np.asarray(arm.spec.home), q_pre]), np.stack([q_pre, q_grasp]),
                            np.stack([q_grasp, q_up]))
        assert out.label == 1 and out.reason == "success" and out.object_id == box
        assert world.get_pose(box)[0][2] > 0.1  # lifted


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="kuka"):
        get_arm("kuka")
    with pytest.raises(ValueError, match="no link named 'nope'"):
        parse_chain(UR5Arm().urdf, "nope")
    with World() as world:
        with pytest.raises(TypeError, match="ArmSpec"):
            Arm(world, "panda", PandaHand())
        arm = Arm(world, PandaArm(), PandaHand())
        with pytest.raises(ValueError, match="7 finite joint values"):
            arm.set_joints(np.zeros(6))
        with pytest.raises(ValueError, match="path must be finite"):
            arm.follow(np.zeros((3, 6)))
