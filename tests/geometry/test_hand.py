"""One source of the Panda hand's numbers: the simulated hand, the prior, the planners and the figures read them."""

from __future__ import annotations

import pytest

from bayesgrasp.geometry import hand


def test_every_user_reads_the_hand_geometry():
    from bayesgrasp.benchmark.heuristic import HandGeometry
    from bayesgrasp.benchmark.prior_planner import MAX_OPENING
    from bayesgrasp.distributions.occupancy_prior import PANDA_FINGERTIP_OFFSET
    from bayesgrasp.planning.posterior import GraspModel
    from bayesgrasp.viz.frames import gripper_segments

    assert PANDA_FINGERTIP_OFFSET == hand.PANDA_FINGER_DEPTH == 0.05
    assert MAX_OPENING == hand.PANDA_MAX_OPENING == 0.08
    h = HandGeometry()
    assert (h.max_opening, h.finger_depth, h.finger_half_width) == (0.08, 0.05, 0.0105)
    import inspect

    assert inspect.signature(GraspModel).parameters["max_opening"].default == hand.PANDA_MAX_OPENING
    for name in ("max_opening", "finger_depth"):
        assert inspect.signature(gripper_segments).parameters[name].default == getattr(hand, f"PANDA_{name.upper()}")


def test_the_simulated_hand_is_built_from_it():
    pytest.importorskip("pybullet")
    from bayesgrasp.sim.gripper import PandaHand

    spec = PandaHand()
    assert spec.max_opening == hand.PANDA_MAX_OPENING and spec.finger_depth == hand.PANDA_FINGER_DEPTH
    box = spec.closing_boxes["parallel"]
    half_x, half_y, _ = box.half_extents
    assert half_x == pytest.approx(hand.PANDA_FINGER_HALF_WIDTH) and half_y == pytest.approx(hand.PANDA_MAX_OPENING / 2)
    assert box.center[2] + box.half_extents[2] == pytest.approx(hand.PANDA_FINGER_DEPTH)
    tcp_z = spec.T_flange_tcp[2, 3]
    assert tcp_z == pytest.approx(hand.PANDA_FINGER_BASE_Z + hand.PANDA_FINGER_LENGTH - hand.PANDA_FINGER_DEPTH)
