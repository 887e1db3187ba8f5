"""Gripper specs and the loaded hands: frames, opening, controllers, closing boxes."""

from __future__ import annotations

import math

import numpy as np
import pybullet
import pytest

from bayesgrasp.geometry.hand import PANDA_COLLISION_MARGIN
from bayesgrasp.sim.gripper import (
    TF_DISTAL_LIMIT,
    TF_PROXIMAL_LIMIT,
    TF_SPREAD,
    ClosingBox,
    Gripper,
    GripperSpec,
    PandaHand,
    ThreeFingerHand,
    check_transform,
    invert_transform,
    matrix_to_pose,
    pose_to_matrix,
    translation,
)
from bayesgrasp.sim.world import World

#: Where the hands are put for geometry checks: high above the table, axis-aligned.
X0, Y0, Z0 = 0.15, 0.15, 1.0


def _ray(world: World, start, end) -> tuple[int, np.ndarray]:
    hit = pybullet.rayTest(list(start), list(end), physicsClientId=world.client)[0]
    return hit[0], np.asarray(hit[3])


@pytest.fixture(scope="module")
def world():
    with World() as w:
        yield w


@pytest.fixture(scope="module")
def panda(world):
    return Gripper(world, PandaHand())


@pytest.fixture(scope="module")
def three(world):
    return Gripper(world, ThreeFingerHand())


@pytest.fixture(autouse=True)
def _park_after(request):
    # A failed test must not leave a hand in the next test's way.
    yield
    for name in ("panda", "three"):
        if name in request.fixturenames:
            request.getfixturevalue(name).park()


def test_pose_round_trip_and_inverse() -> None:
    rng = np.random.default_rng(0)
    quats = list(rng.normal(size=(50, 4)))
    # Rotations by pi (the trace-negative branches) and the identity.
    quats += [np.array(q, dtype=float) for q in ([1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1])]
    for q in quats:
        q = q / np.linalg.norm(q)
        pos = rng.uniform(-1, 1, size=3)
        T = pose_to_matrix(pos, q)
        check_transform(T, "T")
        pos2, q2 = matrix_to_pose(T)
        np.testing.assert_allclose(pos2, pos, atol=1e-12)
        assert abs(abs(float(np.dot(q2, q))) - 1.0) < 1e-9  # same rotation up to sign
        np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)


def test_check_transform_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="T_a_b.*shape"):
        check_transform(np.eye(3), "T_a_b")
    with pytest.raises(ValueError, match="T_a_b.*rotation"):
        check_transform(np.diag([1.0, 1.0, -1.0, 1.0]), "T_a_b")  # a reflection
    bad = np.eye(4)
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        check_transform(bad, "T_a_b")
    with pytest.raises(TypeError, match="T_a_b"):
        check_transform("eye", "T_a_b")


def test_spec_validation() -> None:
    spec = PandaHand()
    with pytest.raises(ValueError, match="controller"):
        GripperSpec("x", spec.urdf, np.eye(4), 0.08, 0.05, "magic", ("p",),
                    {"p": ClosingBox((0, 0, 0), (1, 1, 1))}, 1.0)
    with pytest.raises(ValueError, match="closing_boxes"):
        GripperSpec("x", spec.urdf, np.eye(4), 0.08, 0.05, "parallel_jaw", ("p", "q"),
                    {"p": ClosingBox((0, 0, 0), (1, 1, 1))}, 1.0)
    with pytest.raises(ValueError, match="max_opening"):
        GripperSpec("x", spec.urdf, np.eye(4), -0.08, 0.05, "parallel_jaw", ("p",),
                    {"p": ClosingBox((0, 0, 0), (1, 1, 1))}, 1.0)
    with pytest.raises(ValueError, match="joint_names"):
        GripperSpec("x", spec.urdf, np.eye(4), 0.08, 0.05, "parallel_jaw", ("p",),
                    {"p": ClosingBox((0, 0, 0), (1, 1, 1))}, 1.0, joint_names=("only_one",))
    with pytest.raises(ValueError, match="read-only"):
        spec.T_flange_tcp[0, 3] = 1.0
    with pytest.raises(ValueError, match="half_extents"):
        ClosingBox((0, 0, 0), (0.1, 0.0, 0.1))
    with pytest.raises(ValueError, match="finger_force"):
        PandaHand(finger_force=0.0)
    with pytest.raises(ValueError, match="closing must be one of"):
        PandaHand(closing="torque")
    with pytest.raises(ValueError, match="grasp_type"):
        ThreeFingerHand().check_grasp_type("power")
    assert ThreeFingerHand().check_grasp_type(None) == "basic"
    with pytest.raises(TypeError, match="world"):
        Gripper("world", spec)  # type: ignore[arg-type]


def test_panda_spec_matches_the_benchmark_hand() -> None:
    spec = PandaHand()
    assert spec.max_opening == pytest.approx(0.08)
    assert spec.finger_depth == pytest.approx(0.05)
    np.testing.assert_allclose(spec.T_flange_tcp[:3, :3], np.eye(3))
    path = spec.resolved_urdf()
    text = path.read_text()
    assert path.is_file() and 'filename="franka_panda/' not in text and "/franka_panda/meshes/" in text
    assert spec.resolved_urdf() == path  # cached by content


def test_panda_fingers_are_the_reference_hands(world, panda) -> None:
    """Finger contacts as in the benchmark's reference hand (VGN's panda/hand.urdf): soft contacts
    (stiffness 30000, damping 1000), spinning friction 0.1, lateral friction 1.0; closing by position
    control under the 20 N effort."""
    assert panda.spec.closing == "position" and panda.spec.finger_force == 20.0
    c = world.client
    for name in panda.spec.joint_names:
        j = panda.joints[name]
        info = pybullet.getDynamicsInfo(panda.body, j, physicsClientId=c)
        lateral, spinning, stiffness, damping = info[1], info[7], info[9], info[8]
        assert lateral == pytest.approx(1.0) and spinning == pytest.approx(0.1)
        assert stiffness == pytest.approx(30000.0) and damping == pytest.approx(1000.0)
        assert pybullet.getJointInfo(panda.body, j, physicsClientId=c)[10] == pytest.approx(20.0)  # effort


@pytest.mark.parametrize("closing", ["position", "velocity"])
def test_both_closings_close_an_empty_hand(world, closing) -> None:
    """Closing on nothing ends (nearly) shut in 0.5 s with either controller."""
    hand = Gripper(world, PandaHand(closing=closing))
    T = np.eye(4)
    T[:3, 3] = (0.15, 0.15, 0.5)
    hand.reset(T)
    assert hand.width() == pytest.approx(0.08)
    hand.close()
    for _ in range(120):
        pybullet.stepSimulation(physicsClientId=world.client)
    assert hand.width() < 0.008


def test_panda_frames_measured_with_rays(world, panda) -> None:
    T = translation((X0, Y0, Z0))  # grasp frame axis-aligned: approach +z (up)
    panda.reset(T)
    assert panda.width() == pytest.approx(0.08)
    np.testing.assert_allclose(panda.grasp_pose(), T, atol=1e-9)
    # From the grasp axis outwards along +-y at pad height: the pads' inner faces
    # at +-0.04 (mesh) less PyBullet's ~1.1 mm convex-hull margin.
    for sign in (1.0, -1.0):
        body, p = _ray(world, (X0, Y0, Z0 + 0.045), (X0, Y0 + sign * 0.1, Z0 + 0.045))
        assert body == panda.body
        assert p[1] - Y0 == pytest.approx(sign * (0.04 - PANDA_COLLISION_MARGIN), abs=4e-4)
    # Down onto a fingertip: at z = +0.05 (+ the margin).
    body, p = _ray(world, (X0, Y0 + 0.045, Z0 + 0.2), (X0, Y0 + 0.045, Z0 - 0.2))
    assert body == panda.body and p[2] - Z0 == pytest.approx(0.05 + PANDA_COLLISION_MARGIN, abs=4e-4)
    # Down the grasp axis between the fingers: the palm face just above the origin.
    body, p = _ray(world, (X0, Y0, Z0 + 0.2), (X0, Y0, Z0 - 0.2))
    assert body == panda.body and 0.0 < p[2] - Z0 < 0.006
    panda.park()


def test_panda_fingers_close_coupled_and_stop_at_an_obstacle(world, panda) -> None:
    T = translation((X0, Y0, Z0))
    panda.reset(T)
    panda.close(20.0)
    j1, j2 = panda.joints.values()
    for _ in range(120):
        world.step()
        q1 = pybullet.getJointState(panda.body, j1, physicsClientId=world.client)[0]
        q2 = pybullet.getJointState(panda.body, j2, physicsClientId=world.client)[0]
        assert abs(q1 - q2) < 2e-3
    assert panda.width() < 1e-3
    # Now around a fixed 3 cm cube: the fingers stop at its faces.
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.015] * 3, physicsClientId=world.client)
    cube = pybullet.createMultiBody(0, shape, basePosition=[X0, Y0, Z0 + 0.035], physicsClientId=world.client)
    try:
        panda.reset(T)
        panda.close(20.0)
        world.step(120)
        # width() reads the joints: the object's width plus both pads' margins, less each soft
        # pad's sinking under the finger force (force / contact stiffness = 20 / 30000 m).
        assert panda.width() == pytest.approx(0.03 + 2 * (PANDA_COLLISION_MARGIN - 20.0 / 30000.0), abs=3e-4)
    finally:
        pybullet.removeBody(cube, physicsClientId=world.client)
        panda.park()


def test_three_finger_geometry_matches_its_constants(world, three) -> None:
    spec = three.spec
    T = translation((X0, Y0, Z0))
    three.reset(T, "basic")
    assert three.width() == pytest.approx(spec.max_opening, abs=1e-6)
    # Inner faces of the thumb (-y) and of finger B (+y, x = +0.035).
    body, p = _ray(world, (X0, Y0, Z0 + 0.07), (X0, Y0 - 0.1, Z0 + 0.07))
    assert body == three.body and p[1] - Y0 == pytest.approx(-spec.max_opening / 2, abs=5e-4)
    body, p = _ray(world, (X0 + 0.035, Y0, Z0 + 0.07), (X0 + 0.035, Y0 + 0.1, Z0 + 0.07))
    assert body == three.body and p[1] - Y0 == pytest.approx(spec.max_opening / 2, abs=5e-4)
    # Fingertip height = finger depth; palm face = grasp origin.
    body, p = _ray(world, (X0, Y0 - 0.05, Z0 + 0.3), (X0, Y0 - 0.05, Z0 - 0.3))
    assert body == three.body and p[2] - Z0 == pytest.approx(spec.finger_depth, abs=5e-4)
    body, p = _ray(world, (X0, Y0, Z0 + 0.3), (X0, Y0, Z0 - 0.3))
    assert body == three.body and p[2] - Z0 == pytest.approx(0.0, abs=5e-4)
    three.park()


def _close_in_air(world: World, hand: Gripper, grasp_type: str, steps: int = 120) -> list[dict[str, float]]:
    hand.reset(translation((X0, Y0, Z0)), grasp_type)
    hand.close()
    log = []
    for _ in range(steps):
        hand.control_step()
        world.step()
        log.append({n: pybullet.getJointState(hand.body, j, physicsClientId=world.client)[0]
                    for n, j in hand.joints.items()})
    return log


def test_underactuated_fingers_close_proximal_then_distal(world, three) -> None:
    log = _close_in_air(world, three, "basic")
    for f in "abc":
        before = [q for q in log if q[f"proximal_{f}"] < TF_PROXIMAL_LIMIT - 0.1]
        assert len(before) > 3
        assert max(abs(q[f"distal_{f}"]) for q in before) < 0.05
        assert log[-1][f"proximal_{f}"] > TF_PROXIMAL_LIMIT - 0.05
        assert log[-1][f"distal_{f}"] > TF_DISTAL_LIMIT - 0.05
    # Closed on nothing: the fingers cross (negative width).
    assert three.width() < 0.0
    three.park()


def test_grasp_types_set_the_spread(world, three) -> None:
    tips = {}
    for gt in ("basic", "wide", "pinch"):
        _close_in_air(world, three, gt, steps=40)
        pos = pybullet.getLinkState(three.body, three.joints["distal_b"], physicsClientId=world.client)[4]
        tips[gt] = pos[0] - X0
    assert tips["wide"] > tips["basic"] + 0.01 > tips["pinch"] + 0.02
    three.park()


@pytest.mark.parametrize("grasp_type", ["basic", "wide", "pinch"])
def test_closing_box_covers_the_finger_sweep(world, three, grasp_type: str) -> None:
    box = three.spec.closing_boxes[grasp_type]
    lo = np.asarray(box.center) - np.asarray(box.half_extents) - 0.003
    hi = np.asarray(box.center) + np.asarray(box.half_extents) + 0.003
    three.reset(translation((X0, Y0, Z0)), grasp_type)
    three.close()
    for step in range(120):
        three.control_step()
        world.step()
        if step % 10:
            continue
        for f in "abc":
            pos, quat = pybullet.getLinkState(three.body, three.joints[f"distal_{f}"],
                                              physicsClientId=world.client)[4:6]
            T = pose_to_matrix(pos, quat)
            # The inner edge of the fingertip (it faces the palm axis).
            for x in (-0.011, 0.011):
                for y in (-0.008, 0.008):
                    tip = (T @ np.array([x, y, 0.04, 1.0]))[:3] - (X0, Y0, Z0)
                    if abs(tip[1]) < three.spec.max_opening / 2 - 0.001:
                        assert np.all(tip >= lo) and np.all(tip <= hi), (f, step, tip)
    three.park()


def test_closing_box_query(world, panda) -> None:
    T = translation((X0, Y0, Z0))
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.005] * 3, physicsClientId=world.client)
    box = panda.spec.closing_boxes["parallel"]
    edge = box.center[0] + box.half_extents[0]
    cases = [((0.0, 0.0, 0.03), True), ((edge + 0.005 + 0.002, 0.0, 0.03), True),
             ((edge + 0.005 + 0.005, 0.0, 0.03), False), ((0.0, 0.0, 0.05 + 0.005 + 0.004), False)]
    for offset, occupied in cases:
        cube = pybullet.createMultiBody(0, shape, basePosition=list(np.add((X0, Y0, Z0), offset)),
                                        physicsClientId=world.client)
        try:
            assert bool(panda.closing_box_occupied(T, [cube], margin=0.003)) is occupied, offset
        finally:
            pybullet.removeBody(cube, physicsClientId=world.client)


def test_overlaps_sees_a_body_right_after_a_move(world, panda) -> None:
    shape = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[0.01] * 3, physicsClientId=world.client)
    cube = pybullet.createMultiBody(0, shape, basePosition=[X0, Y0 + 0.05, Z0 + 0.03], physicsClientId=world.client)
    try:
        # The left finger (y = +0.04 .. +0.066) sits inside the cube.
        assert panda.overlaps(translation((X0, Y0, Z0)), [cube]) == [cube]
        assert panda.overlaps(translation((X0, Y0, Z0 + 0.2)), [cube]) == []
    finally:
        pybullet.removeBody(cube, physicsClientId=world.client)
        panda.park()


def test_hand_is_held_by_the_constraint(world, panda) -> None:
    T = translation((X0, Y0, Z0))
    T[:3, :3] = pose_to_matrix((0, 0, 0), (0.0, math.sin(0.4), 0.0, math.cos(0.4)))[:3, :3]
    panda.reset(T)
    world.step(60)
    # Gravity pulls; the 300 N constraint holds the hand within a fraction of a millimetre.
    np.testing.assert_allclose(panda.grasp_pose()[:3, 3], T[:3, 3], atol=5e-4)
    target = T.copy()
    target[2, 3] += 0.01
    panda.move_to(target)
    world.step(60)
    np.testing.assert_allclose(panda.grasp_pose()[:3, 3], target[:3, 3], atol=5e-4)
    panda.park()


def test_placement_is_right_after_a_restore(world, three) -> None:
    # restoreState can put back a configuration the hand object did not set
    # last (here: the basic spread while it believes it holds "wide").
    three.park()
    state = world.save_state()
    try:
        T = translation((X0, Y0, Z0))
        three.place_open(T, "wide")
        world.restore_state(state)
        three.place_open(T, "wide")
        q = pybullet.getJointState(three.body, three.joints["spread_b"], physicsClientId=world.client)[0]
        assert q == pytest.approx(TF_SPREAD["wide"])
        np.testing.assert_allclose(three.grasp_pose(), T, atol=1e-9)
    finally:
        world.remove_state(state)
