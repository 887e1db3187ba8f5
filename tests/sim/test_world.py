"""World: own client, roles, settling per protocol, workspace cleaning, states."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest

from bayesgrasp.sim.world import TABLE_HEIGHT, PhysicsConfig, World


def test_config_defaults_follow_protocol():
    c = PhysicsConfig()
    assert c.time_step == pytest.approx(1 / 240)
    assert c.solver_iterations == 150 and c.gravity == -9.81
    assert (c.settle_min_steps, c.settle_velocity, c.settle_max_time) == (60, 0.01, 2.0)


@pytest.mark.parametrize("kw", [{"time_step": 0.0}, {"solver_iterations": 0},
                                {"gravity": float("nan")}, {"settle_velocity": -1.0}])
def test_config_rejects_bad_values(kw):
    with pytest.raises(ValueError, match=next(iter(kw))):
        PhysicsConfig(**kw)


def test_config_is_applied():
    with World(PhysicsConfig(time_step=1 / 120, solver_iterations=40)) as w:
        params = pybullet.getPhysicsEngineParameters(physicsClientId=w.client)
        assert params["fixedTimeStep"] == pytest.approx(1 / 120)
        assert params["numSolverIterations"] == 40


def test_worlds_have_independent_clients():
    a, b = World(), World()
    try:
        assert a.client != b.client
        box = a.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 0.2), role="object")
        assert a.bodies == [box] and b.bodies == []
        a.close()
        b.step(3)  # the other world is unaffected by closing this one
        with pytest.raises(ValueError, match="closed"):
            a.step()
    finally:
        a.close()
        b.close()


def test_bad_inputs_are_named():
    with World() as w:
        with pytest.raises(FileNotFoundError, match="path"):
            w.load_urdf("/nonexistent.urdf", (0, 0, 0))
        with pytest.raises(ValueError, match="quat_xyzw"):
            w.add_box((0.01, 0.01, 0.01), (0, 0, 0), (0, 0, 0, 2.0))
        with pytest.raises(ValueError, match="pos"):
            w.add_box((0.01, 0.01, 0.01), (0, 0))
        with pytest.raises(ValueError, match="role"):
            w.add_box((0.01, 0.01, 0.01), (0, 0, 0), role="table")
        with pytest.raises(ValueError, match="n must"):
            w.step(-1)
        with pytest.raises(ValueError, match="renderer"):
            World(renderer="vulkan")


def test_roles_separate_objects_from_gripper_and_fixtures():
    with World() as w:
        obj = w.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 0.1), mass=0.1, role="object")
        w.add_box((0.02, 0.02, 0.02), (0.05, 0.05, 0.2), role="gripper")
        w.add_box((0.01, 0.1, 0.1), (0.25, 0.15, 0.15), role="fixture")
        assert w.bodies == [obj]
        assert w.role(w.table_id) == "table"


def test_settle_rests_a_box_on_the_table_top():
    with World() as w:
        box = w.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 0.15), mass=0.1, role="object")
        assert w.settle() is True
        pos, quat = w.get_pose(box)
        assert pos.dtype == np.float64 and pos.shape == (3,) and quat.shape == (4,)
        assert pos[2] == pytest.approx(TABLE_HEIGHT + 0.02, abs=1e-3)
        lin, ang = pybullet.getBaseVelocity(box, physicsClientId=w.client)
        assert np.linalg.norm(lin) + np.linalg.norm(ang) <= 0.01


def test_settle_gives_up_after_max_time():
    with World() as w:
        w.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 2.0), mass=0.1, role="object")
        # Falls for 0.3 s: cannot be at rest by then.
        assert w.settle(max_time=0.3) is False


def test_settle_removes_bodies_outside_workspace():
    with World() as w:
        inside = w.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 0.08), mass=0.1, role="object")
        outside = w.add_box((0.02, 0.02, 0.02), (0.45, 0.15, 0.08), mass=0.1, role="object")
        hand = w.add_box((0.02, 0.02, 0.02), (0.45, 0.45, 0.5), role="gripper")
        w.settle()
        assert w.bodies == [inside]
        assert outside not in w.bodies
        assert w.role(hand) == "gripper"  # cleaning leaves the hand alone


def test_touching_at_spawn_uses_closest_points():
    with World() as w:
        a = w.add_box((0.02, 0.02, 0.02), (0.15, 0.15, 0.1), mass=0.1, role="object")
        b = w.add_box((0.02, 0.02, 0.02), (0.17, 0.15, 0.1), mass=0.1, role="object")
        c = w.add_box((0.02, 0.02, 0.02), (0.15, 0.25, 0.1), mass=0.1, role="object")
        # No step yet: contact points would be empty, closest points are not.
        assert pybullet.getContactPoints(a, b, physicsClientId=w.client) == ()
        assert w.is_touching(a) and w.is_touching(b)
        assert not w.is_touching(c)


def test_save_restore_reproduces_poses_exactly():
    with World() as w:
        box = w.add_box((0.02, 0.03, 0.01), (0.15, 0.15, 0.2), (0.1, 0.2, 0.3, 0.927362), mass=0.1,
                        role="object")
        w.step(10)
        sid = w.save_state()
        w.step(100)
        after = w.get_pose(box)
        w.restore_state(sid)
        w.step(100)
        again = w.get_pose(box)
        np.testing.assert_array_equal(after[0], again[0])
        np.testing.assert_array_equal(after[1], again[1])
        w.remove_body(box)
        with pytest.raises(ValueError, match="bodies changed"):
            w.restore_state(sid)
        w.remove_state(sid)
        with pytest.raises(ValueError, match="state_id"):
            w.restore_state(sid)
