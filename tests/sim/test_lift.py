"""Physical tests of the lift test: outcomes that can fail, early exits vs full simulation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet
import pytest

from bayesgrasp.sim.gripper import Gripper, PandaHand, ThreeFingerHand
from bayesgrasp.sim.lift import REASONS, LiftConfig, LiftResult, lift_test
from bayesgrasp.sim.world import TABLE_HEIGHT, World


def _urdf(path: Path, geometry: str, mass: float, friction: float = 1.0) -> Path:
    # Inertia is recomputed by PyBullet from the collision shape; the value here is a placeholder.
    path.write_text(
        f"""<?xml version="1.0"?>
<robot name="{path.stem}"><link name="body">
  <contact><lateral_friction value="{friction}"/><spinning_friction value="0.001"/></contact>
  <inertial><mass value="{mass}"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
  <visual><geometry>{geometry}</geometry></visual>
  <collision><geometry>{geometry}</geometry></collision>
</link></robot>
"""
    )
    return path


def box_urdf(tmp: Path, size: tuple[float, float, float], mass: float = 0.1) -> Path:
    s = " ".join(f"{v:g}" for v in size)
    return _urdf(tmp / f"box_{s.replace(' ', '_')}_{mass:g}.urdf", f'<box size="{s}"/>', mass)


def cylinder_urdf(tmp: Path, radius: float, length: float, mass: float = 0.1) -> Path:
    return _urdf(tmp / f"cyl_{radius:g}_{length:g}.urdf", f'<cylinder radius="{radius}" length="{length}"/>', mass)


def top_down(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """Grasp frame with +z pointing down (approach from above), closing axis at ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


def side(x: float, y: float, z: float) -> np.ndarray:
    """Grasp frame approaching along world +x, closing along world y."""
    T = np.eye(4)
    T[:3, :3] = np.column_stack([(0, 0, -1), (0, 1, 0), (1, 0, 0)])
    T[:3, 3] = (x, y, z)
    return T


CENTRE = (0.15, 0.15)
# Top-down Panda grasp whose fingertips stop 1 cm above the table.
PANDA_Z = TABLE_HEIGHT + 0.01 + 0.05


@pytest.fixture(scope="module")
def panda_box(tmp_path_factory: pytest.TempPathFactory):
    """A world with one settled 5 cm box at the centre and a loaded Panda hand."""
    tmp = tmp_path_factory.mktemp("panda_box")
    world = World()
    box = world.load_urdf(box_urdf(tmp, (0.05, 0.05, 0.05)), (*CENTRE, TABLE_HEIGHT + 0.026))
    world.settle()
    hand = Gripper(world, PandaHand())
    yield world, hand, box
    world.close()


def test_centred_top_down_grasp_lifts_the_box(panda_box) -> None:
    world, hand, box = panda_box
    before, _ = world.get_pose(box)
    state = world.save_state()
    try:
        r = lift_test(world, hand, top_down(*CENTRE, PANDA_Z), restore=False)
        after, _ = world.get_pose(box)
    finally:
        # The module's other tests need the box back on the table.
        world.restore_state(state)
        world.remove_state(state)
    assert r.reason == "success" and r.label and r.valid
    assert r.object_id == box
    assert r.width == pytest.approx(0.05, abs=0.004)
    assert not r.early_exit and r.n_steps > 300
    # The box really went up with the hand (0.1 m retreat), not just stayed in contact.
    assert after[2] - before[2] > 0.08


def test_restore_leaves_world_exactly_as_found(tmp_path: Path) -> None:
    with World() as world:
        box = world.load_urdf(box_urdf(tmp_path, (0.05, 0.05, 0.05)), (*CENTRE, TABLE_HEIGHT + 0.026))
        world.settle()
        hand = Gripper(world, PandaHand())
        before = world.get_pose(box)
        r = lift_test(world, hand, top_down(*CENTRE, PANDA_Z))
        assert r.label
        after = world.get_pose(box)
        np.testing.assert_array_equal(before[0], after[0])
        np.testing.assert_array_equal(before[1], after[1])


def test_grasp_in_empty_air_closes_on_nothing_without_stepping(panda_box) -> None:
    world, hand, _ = panda_box
    # Fingertips 10 cm above an empty part of the table.
    T = top_down(0.05, 0.05, TABLE_HEIGHT + 0.10 + 0.05)
    fast = lift_test(world, hand, T)
    assert (fast.reason, fast.label, fast.n_steps, fast.early_exit) == ("closed_on_nothing", False, 0, True)
    full = lift_test(world, hand, T, early_exit=False)
    assert full.reason == "closed_on_nothing" and not full.label
    assert full.n_steps > 100 and full.width < 0.008
    assert fast.time_s < full.time_s


def test_grasp_inside_the_table_collides_at_spawn(panda_box) -> None:
    world, hand, _ = panda_box
    for early in (True, False):
        # Grasp origin 2 cm under the table top: even the pre-grasp (5 cm back) has the fingers in it.
        r = lift_test(world, hand, top_down(0.05, 0.05, TABLE_HEIGHT - 0.02), early_exit=early)
        assert r.reason == "collision_at_spawn" and r.n_steps == 0 and not r.label
        assert r.object_id == world.table_id


def test_finger_on_the_box_is_contact_on_approach(panda_box) -> None:
    world, hand, box = panda_box
    # Shifted 4 cm along the closing axis: one finger comes down on the box's top face.
    T = top_down(CENTRE[0], CENTRE[1] + 0.04, PANDA_Z)
    fast = lift_test(world, hand, T)
    full = lift_test(world, hand, T, early_exit=False)
    assert fast.reason == full.reason == "contact_on_approach"
    assert fast.n_steps == 0 and full.n_steps > 0
    assert fast.object_id == full.object_id == box


def test_contact_allowed_in_evaluation_mode(panda_box) -> None:
    world, hand, _ = panda_box
    # Fingertips end 3 mm into the table: aborting fails, evaluation closes there and lifts.
    T = top_down(*CENTRE, TABLE_HEIGHT - 0.003 + 0.05)
    assert lift_test(world, hand, T).reason == "contact_on_approach"
    r = lift_test(world, hand, T, abort_on_contact=False)
    assert r.reason == "success" and r.label


def test_side_grasp_lifts_a_tall_cylinder(tmp_path: Path) -> None:
    with World() as world:
        cyl = world.load_urdf(cylinder_urdf(tmp_path, 0.02, 0.14), (*CENTRE, TABLE_HEIGHT + 0.071))
        world.settle()
        hand = Gripper(world, PandaHand())
        # Cylinder axis 3 cm deep between the fingers, 8 cm above the table.
        T = side(CENTRE[0] - 0.03, CENTRE[1], TABLE_HEIGHT + 0.08)
        r = lift_test(world, hand, T, restore=False)
        assert r.reason == "success" and r.object_id == cyl
        assert r.width == pytest.approx(0.04, abs=0.004)
        # Approach 90 deg from vertical: the retreat went straight up.
        pos, _ = world.get_pose(cyl)
        assert pos[2] > TABLE_HEIGHT + 0.07 + 0.08
        assert abs(pos[0] - CENTRE[0]) < 0.02


@pytest.mark.parametrize("grasp_type", ["basic", "wide", "pinch"])
def test_three_finger_hand_lifts_a_box(tmp_path: Path, grasp_type: str) -> None:
    with World() as world:
        box = world.load_urdf(box_urdf(tmp_path, (0.07, 0.05, 0.05)), (*CENTRE, TABLE_HEIGHT + 0.026))
        world.settle()
        hand = Gripper(world, ThreeFingerHand())
        # Fingertips (depth 0.09) 5 mm above the table.
        T = top_down(*CENTRE, TABLE_HEIGHT + 0.005 + 0.09)
        r = lift_test(world, hand, T, grasp_type=grasp_type, restore=False)
        assert r.reason == "success" and r.object_id == box, r
        assert world.get_pose(box)[0][2] > TABLE_HEIGHT + 0.025 + 0.08


def test_three_finger_in_air_closes_on_nothing(panda_box, tmp_path: Path) -> None:
    with World() as world:
        hand = Gripper(world, ThreeFingerHand())
        T = top_down(*CENTRE, TABLE_HEIGHT + 0.2)
        for gt in ("basic", "pinch"):
            assert lift_test(world, hand, T, grasp_type=gt).reason == "closed_on_nothing"
        full = lift_test(world, hand, T, grasp_type="wide", early_exit=False)
        assert full.reason == "closed_on_nothing" and full.n_steps > 0


def test_same_grasp_same_label_after_other_trials(panda_box) -> None:
    world, hand, _ = panda_box
    T = top_down(0.152, 0.149, PANDA_Z, yaw=0.3)
    first = lift_test(world, hand, T, early_exit=False)
    # Unrelated trials in between, including one that lifts the box.
    lift_test(world, hand, top_down(*CENTRE, PANDA_Z, yaw=1.0))
    lift_test(world, hand, top_down(0.13, 0.15, PANDA_Z), abort_on_contact=False)
    second = lift_test(world, hand, T, early_exit=False)
    assert first.label and second.label
    assert (first.reason, first.width, first.n_steps) == (second.reason, second.width, second.n_steps)


def test_heavy_box_with_weak_fingers_slips(tmp_path: Path) -> None:
    with World() as world:
        world.load_urdf(box_urdf(tmp_path, (0.05, 0.05, 0.05), mass=2.0), (*CENTRE, TABLE_HEIGHT + 0.026))
        world.settle()
        hand = Gripper(world, PandaHand())
        T = top_down(*CENTRE, PANDA_Z)
        # Friction 2 x 1 N x mu 1 cannot hold 2 kg; 60 N per finger can.
        weak = lift_test(world, hand, T, finger_force=1.0)
        # It held while on the table (else closed_on_nothing), then fell out of the fingers.
        assert weak.reason == "slipped" and not weak.label and weak.width < 0.008
        assert lift_test(world, hand, T, finger_force=60.0).label


def test_exploding_object_marks_the_trial_invalid(panda_box) -> None:
    world, hand, box = panda_box
    state = world.save_state()
    try:
        # An object flying off at 50 m/s stands in for a solver blow-up.
        pybullet.resetBaseVelocity(box, [0.0, 0.0, 50.0], [0.0, 0.0, 0.0], physicsClientId=world.client)
        r = lift_test(world, hand, top_down(*CENTRE, PANDA_Z), early_exit=False)
        assert r.reason == "physics_unstable" and not r.valid and not r.label
    finally:
        world.restore_state(state)
        world.remove_state(state)


def test_early_exit_agrees_with_full_simulation(panda_box) -> None:
    world, hand, _ = panda_box
    cases = [
        top_down(*CENTRE, PANDA_Z),                      # success
        top_down(0.151, 0.148, PANDA_Z, yaw=0.7),        # success
        top_down(*CENTRE, PANDA_Z + 0.06),               # tips 1 cm above the box top: nothing
        top_down(0.23, 0.15, PANDA_Z),                   # beside the box: nothing between fingers
        top_down(0.15, 0.19, PANDA_Z),                   # a finger lands on the box top
        top_down(*CENTRE, PANDA_Z - 0.012),              # fingertips end 2 mm into the table
        top_down(0.05, 0.25, TABLE_HEIGHT - 0.02),       # inside the table
        side(CENTRE[0] - 0.06, CENTRE[1], TABLE_HEIGHT + 0.03),  # side grasp: hand in the table
        side(CENTRE[0] - 0.035, CENTRE[1], TABLE_HEIGHT + 0.038),  # side grasp on the box top
    ]
    for i, T in enumerate(cases):
        for abort in (True, False):
            fast = lift_test(world, hand, T, abort_on_contact=abort)
            full = lift_test(world, hand, T, abort_on_contact=abort, early_exit=False)
            assert fast.label == full.label, (i, abort, fast, full)
            assert fast.reason == full.reason, (i, abort, fast, full)
            if fast.early_exit:
                assert fast.n_steps == 0


def test_results_are_well_formed(panda_box) -> None:
    """Each kind of outcome fills every field consistently (label iff success, the body it names, the width)."""
    world, hand, box = panda_box
    cases = {
        "success": (top_down(*CENTRE, PANDA_Z), box),
        "closed_on_nothing": (top_down(0.05, 0.05, 0.25), None),
        "collision_at_spawn": (top_down(0.05, 0.05, TABLE_HEIGHT - 0.02), world.table_id),
    }
    for want, (T, body) in cases.items():
        r = lift_test(world, hand, T)
        assert isinstance(r, LiftResult) and r.reason == want, (want, r)
        assert isinstance(r.label, bool) and r.label == (want == "success") and r.valid
        assert r.object_id == body, (want, r.object_id)
        assert 0.0 <= r.width <= hand.spec.max_opening + 1e-6
        assert isinstance(r.n_steps, int) and (r.n_steps == 0) == r.early_exit, (want, r)
        assert r.time_s >= 0
    assert set(cases) <= set(REASONS)


def test_bad_inputs_are_refused(panda_box) -> None:
    world, hand, _ = panda_box
    T = top_down(*CENTRE, PANDA_Z)
    with pytest.raises(TypeError, match="gripper"):
        lift_test(world, PandaHand(), T)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="T_world_grasp"):
        lift_test(world, hand, T[:3])
    bad = T.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="T_world_grasp"):
        lift_test(world, hand, bad)
    nan = T.copy()
    nan[0, 3] = float("nan")
    with pytest.raises(ValueError, match="T_world_grasp"):
        lift_test(world, hand, nan)
    with pytest.raises(ValueError, match="grasp_type"):
        lift_test(world, hand, T, grasp_type="pinch")
    with pytest.raises(ValueError, match="finger_force"):
        lift_test(world, hand, T, finger_force=0.0)
    with pytest.raises(ValueError, match="approach_step"):
        LiftConfig(approach_step=-0.001)
    with World() as other, pytest.raises(ValueError, match="different world"):
        lift_test(other, hand, T)


def test_queries_see_current_poses_after_a_restore(panda_box) -> None:
    world, hand, box = panda_box
    T = top_down(*CENTRE, PANDA_Z)
    # A simulated trial ends with restoreState, which leaves PyBullet's
    # broad-phase boxes where the trial ended (box lifted, bodies moved apart):
    # the closing-box query must still find the box on the table.
    assert lift_test(world, hand, T, early_exit=False).label
    assert hand.closing_box_occupied(T, [box]) == [box]
    assert lift_test(world, hand, T).reason == "success"


def test_world_changes_invalidate_the_saved_state(tmp_path: Path) -> None:
    with World() as world:
        urdf = box_urdf(tmp_path, (0.05, 0.05, 0.05))
        a = world.load_urdf(urdf, (*CENTRE, TABLE_HEIGHT + 0.026))
        b = world.load_urdf(urdf, (0.06, 0.06, TABLE_HEIGHT + 0.026))
        world.settle()
        hand = Gripper(world, PandaHand())
        assert lift_test(world, hand, top_down(*CENTRE, PANDA_Z)).label
        world.remove_body(a)
        # The snapshot held body a: the next trial must save afresh, not restore it.
        r = lift_test(world, hand, top_down(*CENTRE, PANDA_Z), early_exit=False)
        assert r.reason == "closed_on_nothing"
        assert lift_test(world, hand, top_down(0.06, 0.06, PANDA_Z)).object_id == b


def _packed(seed: int):
    from bayesgrasp.sim.objects import random_urdfs_train
    from bayesgrasp.sim.scenes import generate_scene

    world = World()
    record = generate_scene("packed", seed, random_urdfs_train(), mode="eval", world=world)
    return world, Gripper(world, PandaHand()), record


def _on_object(world: World, rng: np.random.Generator) -> np.ndarray:
    """Top-down, pads (grasp z = +0.04) at a random object's AABB centre, random yaw."""
    body = world.bodies[int(rng.integers(len(world.bodies)))]
    lo, hi = world.get_aabb(body)
    c = 0.5 * (lo + hi)
    return top_down(c[0], c[1], c[2] + 0.04, yaw=float(rng.uniform(0, 2 * math.pi)))


def test_same_scene_seed_same_outcome_bit_exact() -> None:
    w1, h1, rec = _packed(7)
    w2, h2, _ = _packed(7)
    try:
        rng = np.random.default_rng(0)
        grasps = [_on_object(w1, rng) for _ in range(4)]
        key = lambda r: (r.label, r.reason, r.width, r.n_steps, r.object_id)  # noqa: E731
        first = [key(lift_test(w1, h1, T, finger_force=rec.finger_torque, early_exit=False)) for T in grasps]
        # Same scene rebuilt from the seed, grasps in reverse order (other trials before each).
        again = [key(lift_test(w2, h2, T, finger_force=rec.finger_torque, early_exit=False)) for T in grasps[::-1]]
        assert first == again[::-1]
        assert any(k[0] for k in first) or any(k[1] == "contact_on_approach" for k in first)
    finally:
        w1.close()
        w2.close()


@pytest.mark.slow
def test_early_exits_never_reject_a_positive_on_packed_scenes() -> None:
    # Scenes and grasps not used to tune the early-exit constants (bench/tuning used seeds 100+).
    rng = np.random.default_rng(2024)
    checked = decided = positives = 0
    for seed in (11, 12, 13):
        world, hand, rec = _packed(seed)
        try:
            for k in range(40):
                T = _on_object(world, rng)
                if k % 2:
                    T[:3, 3] += rng.normal(0.0, 0.01, size=3)
                for abort in (True, False):
                    fast = lift_test(world, hand, T, finger_force=rec.finger_torque, abort_on_contact=abort)
                    full = lift_test(world, hand, T, finger_force=rec.finger_torque, abort_on_contact=abort,
                                     early_exit=False)
                    checked += 1
                    decided += fast.early_exit
                    positives += full.label
                    assert fast.label == full.label, (seed, k, abort, fast, full)
        finally:
            world.close()
    assert decided > 0.2 * checked and positives > 0.1 * checked


# ------------------------------------------------------------ the fast lift test
def test_fast_lift_labels_a_held_box_success_in_fewer_steps(panda_box) -> None:
    from bayesgrasp.sim.lift import FAST_LIFT

    world, hand, box = panda_box
    T = top_down(*CENTRE, PANDA_Z)
    full = lift_test(world, hand, T)
    fast = lift_test(world, hand, T, config=FAST_LIFT)
    assert full.label and fast.label and fast.reason == "success" and fast.object_id == box
    # Closing ends when the fingers stop, success at 4 cm clear: far fewer steps.
    assert 0 < fast.n_steps < 0.7 * full.n_steps
    assert fast.width == pytest.approx(full.width, abs=0.002)


def test_fast_lift_success_needs_the_object_clear_of_the_table(tmp_path: Path) -> None:
    # A box too heavy to lift is touched and squeezed but never rises 2 cm: never an early success.
    from bayesgrasp.sim.lift import FAST_LIFT

    with World() as world:
        world.load_urdf(box_urdf(tmp_path, (0.05, 0.05, 0.05), mass=2.0), (*CENTRE, TABLE_HEIGHT + 0.026))
        world.settle()
        hand = Gripper(world, PandaHand())
        T = top_down(*CENTRE, PANDA_Z)
        full, fast = (lift_test(world, hand, T, finger_force=1.0, config=c) for c in (LiftConfig(), FAST_LIFT))
        assert full.reason == fast.reason == "slipped"
        # The early slip ends the retreat as soon as the fingers close through.
        assert fast.n_steps < full.n_steps


def test_fast_lift_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="success_clearance"):
        LiftConfig(success_clearance=0.5)
    with pytest.raises(ValueError, match="close_settle_steps"):
        LiftConfig(close_settle_steps=-1)
    with pytest.raises(ValueError, match="success_hold_waypoints"):
        LiftConfig(success_hold_waypoints=0)
