"""Motions planned against the observed cloud (no simulated scene), and hand-arm self-collision."""

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.kinematics import interpolate_joints
from bayesgrasp.perception.depth import Box, Plane, look_at, raycast_depth
from bayesgrasp.planning import Observation
from bayesgrasp.planning.collision_map import CollisionMap, voxel_boxes
from bayesgrasp.planning.motion import GraspMotion, MotionPlanner
from bayesgrasp.sim import World
from bayesgrasp.sim.arm import Arm, PandaArm, UR5Arm
from bayesgrasp.sim.gripper import PandaHand

pytest.importorskip("ompl")

K = np.array([[270.0, 0.0, 160.0], [0.0, 270.0, 120.0], [0.0, 0.0, 1.0]])
WIDE = dict(low=(-0.3, -0.3, 0.055), high=(0.5, 0.6, 0.8))


def top_down(x, y, z):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


GOAL = top_down(0.2, 0.15, 0.12)


def observe(boxes, centre, *, views=((0.0, -0.55, 0.25), (0.0, 0.55, 0.25), (0.55, 0.0, 0.3))):
    """Depth views of ``boxes`` (perception Boxes) on the table from around ``centre``."""
    T = [look_at(tuple(np.asarray(centre) + v), tuple(centre)) for v in views]
    depth = [raycast_depth([Plane(), *boxes], K, t, 320, 240)[0] for t in T]
    return Observation.from_depth(depth, K, T)


def cloud_cubes_world(points, side):
    """An independent check: a world with the arm and a cube of ``side`` centred on every observed point."""
    world = World()
    arm = Arm(world, UR5Arm(), PandaHand())
    p = np.unique(np.round(points / 0.002) * 0.002, axis=0)
    return world, arm, world.add_boxes(np.full(p.shape, side / 2), p)


def dense_clear(arm, bodies, path, step=0.01):
    dense = interpolate_joints(torch.tensor(path), step).numpy()
    return not any(arm.in_collision(q, hand=True, obstacles=bodies) for q in dense)


@pytest.fixture(scope="module")
def blocked():
    """A 6 cm box where the straight joint path home -> GOAL's pre-grasp sweeps the hand, and its observation."""
    with MotionPlanner.from_observation(observe([], (0.1, 0.15, 0.3)), UR5Arm(), PandaHand(), **WIDE) as free:
        motion = free.plan(GOAL, seed=0)
        assert isinstance(motion, GraspMotion) and len(motion.transit) == 2  # nothing observed: straight
        arm, home = free.arm, np.asarray(free.arm.spec.home)
        for t in (0.3, 0.4, 0.5, 0.6, 0.7):
            arm.set_joints(home + t * (motion.q_pregrasp - home))
            centre = arm.flange_pose()[:3, 3]
            with World() as probe:  # the box must leave home, the approach and the retreat clear
                probe_arm = Arm(probe, UR5Arm(), PandaHand())
                wall = probe.add_box((0.03, 0.03, 0.03), tuple(centre))
                ends = [home, *motion.approach, *motion.retreat]
                ends_clear = not any(probe_arm.in_collision(q, margin=0.03, obstacles=[wall]) for q in ends)
            if ends_clear:
                arm.set_joints(home)
                return observe([Box(tuple(centre), (0.06, 0.06, 0.06))], centre), motion
    raise AssertionError("no box blocks the straight path away from its ends")


def test_an_observed_box_blocks_the_straight_path_and_the_path_avoids_its_voxels(blocked):
    obs, free_motion = blocked
    with MotionPlanner.from_observation(obs, UR5Arm(), PandaHand(), **WIDE) as planner:
        assert planner.collision_map.n_boxes > 0 and len(planner.arm.world.bodies) == 0  # no simulated scene
        straight = np.stack([np.asarray(planner.arm.spec.home), free_motion.q_pregrasp])
        assert not planner._segment_free(straight, hand=True, margin=0.0)
        motion = planner.plan(GOAL, seed=1, q_start=straight[0])
        assert isinstance(motion, GraspMotion), motion
        assert len(motion.transit) > 2  # went around what the cameras saw
        np.testing.assert_allclose(motion.transit[0], straight[0])
    points = np.concatenate(obs.table_views(**WIDE)[0])
    world, arm, body = cloud_cubes_world(points, 0.01)
    with world:
        assert arm.in_collision(straight[0] + 0.5 * (straight[1] - straight[0]), obstacles=body)  # the check bites
        for path in (motion.transit, motion.approach, motion.retreat):
            assert dense_clear(arm, body, path)


def test_plan_with_only_an_observation():
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
    from bayesgrasp.planning import GraspModel, plan

    obs = observe([Box((0.15, 0.15, 0.08), (0.05, 0.04, 0.06))], (0.15, 0.15, 0.08),
                  views=((0.0, -0.45, 0.37),))
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8,
                               init_seed=0)
    model = GraspModel(occ, grasp_ratio_ensemble(4, 2, seed=0, feature_dim=8, resolution=16, reduced_dim=4,
                                                 hidden=(16,)), 4, n_points=512)
    with MotionPlanner.from_observation(obs, UR5Arm(), PandaHand()) as planner:
        result = plan(obs, model, generator=0, arm=planner, n_prior=200, k=8, steps=5, n_success_samples=100,
                      n_alternatives=8)
        cmap = planner.collision_map
    assert isinstance(result.motion, GraspMotion) and result.grasps
    # The observed box's surface is an obstacle, the space in front of it is not.
    assert cmap.contains(np.array([[0.15, 0.13 - 0.002, 0.10]])).all()   # its front face (camera side: -y)
    assert not cmap.contains(np.array([[0.15, 0.05, 0.10], [0.15, 0.15, 0.2]])).any()
    points = np.concatenate(obs.table_views()[0])
    world, arm, body = cloud_cubes_world(points, 0.01)
    with world:
        assert dense_clear(arm, body, result.motion.transit)


def test_unseen_space_counts_only_when_asked():
    obs = observe([Box((0.15, 0.15, 0.08), (0.05, 0.04, 0.06))], (0.15, 0.15, 0.08), views=((0.0, -0.45, 0.37),))
    free = CollisionMap.from_observation(obs)
    occupied = CollisionMap.from_observation(obs, unknown="occupied")
    behind = np.array([[0.15, 0.20, 0.07]])   # in the box's shadow, beyond its back face (y = 0.17)
    seen_free = np.array([[0.15, 0.05, 0.10]])  # between the camera and the box
    assert not free.contains(behind).any() and occupied.contains(behind).all()
    assert not free.contains(seen_free).any() and not occupied.contains(seen_free).any()
    assert occupied.n_boxes > free.n_boxes


def test_voxel_boxes_cover_the_padded_voxels_and_merge_runs():
    rng = np.random.default_rng(0)
    points = rng.uniform((0.0, 0.0, 0.0), (0.1, 0.02, 0.02), (500, 3))
    centres, half = voxel_boxes(points, 0.01, 0.004)
    n_voxels = len(np.unique(np.floor(points / 0.01), axis=0))
    assert len(centres) < n_voxels  # runs along x are one box each
    cmap = CollisionMap.from_points(points, voxel_size=0.01, padding=0.004)
    offsets = rng.normal(size=(500, 3))
    offsets *= 0.0039 / np.linalg.norm(offsets, axis=1, keepdims=True)
    assert cmap.contains(points).all() and cmap.contains(points + offsets).all()
    far = points + np.array([0.0, 0.0, 0.2])
    assert not cmap.contains(far).any()
    assert CollisionMap.from_points(np.zeros((0, 3))).n_boxes == 0


def test_bad_inputs_are_named():
    obs = observe([], (0.15, 0.15, 0.1), views=((0.0, -0.45, 0.37),))
    with pytest.raises(TypeError, match="Observation"):
        CollisionMap.from_observation(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="voxel_size"):
        CollisionMap.from_observation(obs, voxel_size=0.0)
    with pytest.raises(ValueError, match="padding"):
        CollisionMap.from_observation(obs, padding=-0.01)
    with pytest.raises(ValueError, match="unknown"):
        CollisionMap.from_observation(obs, unknown="maybe")
    with pytest.raises(ValueError, match="high > low"):
        CollisionMap.from_observation(obs, low=(0.3, 0.0, 0.05), high=(0.0, 0.3, 0.3))
    with pytest.raises(ValueError, match="TSDF"):
        CollisionMap.from_observation(obs, unknown="occupied", voxel_size=0.001)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        voxel_boxes(np.zeros((4, 2)), 0.01, 0.0)
    with pytest.raises(TypeError, match="ArmSpec"):
        MotionPlanner.from_observation(obs, "ur5", PandaHand())
    with pytest.raises(TypeError, match="GripperSpec"):
        MotionPlanner.from_observation(obs, UR5Arm(), "panda")
    # The arm's own points in the cloud (here: a box where the arm stands at home) are refused.
    arm_seen = CollisionMap.from_points(np.array([[-0.35, 0.15, 0.15]]), voxel_size=0.05)
    with pytest.raises(ValueError, match="at home"):
        MotionPlanner.from_collision_map(arm_seen, UR5Arm(), PandaHand())


@pytest.mark.parametrize("spec, q_fold", [
    (UR5Arm(), (-0.372, -1.984, 1.547, -0.45, -2.72, -4.24)),
    (PandaArm(), (0.0, -0.785, 0.0, -2.356, 0.31, 0.37, -0.51)),
])
def test_a_configuration_folding_the_hand_into_the_arm_is_refused(spec, q_fold):
    with World() as world:
        arm = Arm(world, spec, PandaHand())
        mount = {arm._rigid_group(arm.flange), arm.flange}
        assert arm.hand_pairs and not any(a in mount for a, _ in arm.hand_pairs)
        planner = MotionPlanner(arm)
        assert planner.state_valid(np.asarray(spec.home))
        hit = arm.self_collision(np.asarray(q_fold))
        assert hit is not None and hit[2] == "hand"  # the arm's own pairs are clear: the hand hits it
        assert not planner.state_valid(np.asarray(q_fold))
        assert arm.in_collision(np.asarray(q_fold), hand=False, obstacles=[])  # no obstacle involved


def test_the_arm_seen_by_the_cameras_is_filtered_out_given_its_configuration():
    with World() as world:
        arm = Arm(world, UR5Arm(), PandaHand())
        hand = 0.5 * (arm.flange_pose()[:3, 3] + arm.tcp_pose()[:3, 3])  # the hand at home, as the cameras saw it
    other = np.array((0.2, 0.1, 0.3))  # an obstacle 0.3 m from the hand
    seen = [Box(tuple(hand), (0.06, 0.06, 0.06)), Box(tuple(other), (0.04, 0.04, 0.04))]
    obs = observe(seen, (hand + other) / 2, views=((0.0, -0.7, 0.2), (0.6, -0.3, 0.3)))
    with pytest.raises(ValueError, match="at home"):
        MotionPlanner.from_observation(obs, UR5Arm(), PandaHand(), **WIDE)
    with MotionPlanner.from_observation(obs, UR5Arm(), PandaHand(), q_observed=UR5Arm().home, **WIDE) as planner:
        cmap = planner.collision_map
    unfiltered = CollisionMap.from_observation(obs, **WIDE)
    points = np.concatenate(obs.table_views(**WIDE)[0])
    on_hand = points[np.abs(points - hand).max(1) < 0.035]
    on_other = points[np.abs(points - other).max(1) < 0.025]
    assert len(on_hand) > 100 and len(on_other) > 100
    assert unfiltered.contains(on_hand).all() and not cmap.contains(on_hand).any()
    assert cmap.contains(on_other).all()


def test_the_simulated_boxes_are_the_map_beyond_pybullets_compound_limits():
    import pybullet

    rng = np.random.default_rng(1)
    points = rng.uniform(0.0, 0.5, (3000, 3))
    cmap = CollisionMap.from_points(points, voxel_size=0.01, padding=0.002)
    grown = CollisionMap.from_points(points, voxel_size=0.01, padding=0.004)
    assert cmap.n_boxes > 2048  # more than one body of 128 links x 16 boxes
    probes = rng.uniform(0.0, 0.5, (400, 3))
    inside, outside = probes[cmap.contains(probes)], probes[~grown.contains(probes)]
    assert len(inside) > 20 and len(outside) > 20
    with World() as world:
        bodies = cmap.add_to(world)
        assert len(bodies) == 2
        ball = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=1e-3, physicsClientId=world.client)

        def hit(x):
            return any(pybullet.getClosestPoints(bodyA=b, bodyB=-1, distance=0.0, collisionShapeB=ball,
                                                 collisionShapePositionB=list(x), physicsClientId=world.client)
                       for b in bodies)

        assert all(hit(x) for x in points[::10]) and all(hit(x) for x in inside)
        assert not any(hit(x) for x in outside)
