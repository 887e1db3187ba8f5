"""The antipodal heuristic: grasps on boxes close along a face normal, over the box, without collision."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.benchmark.heuristic import AntipodalHeuristicPlanner, HandGeometry, antipodal_grasps
from bayesgrasp.benchmark.planner import Observation
from bayesgrasp.perception.depth import Box, Plane, raycast_depth
from bayesgrasp.sim.camera import CameraIntrinsics, benchmark_views

COS_10 = np.cos(np.radians(10.0))


def _face_alignment(box: Box, axis: np.ndarray) -> np.ndarray:
    """``(3,)`` |cos| between ``axis`` and the box's three face normals."""
    return np.abs(box.rotation().T @ axis)


def test_grasps_on_a_box_close_along_a_face_normal_over_the_box(thin_box_observation, thin_box: Box) -> None:
    out = AntipodalHeuristicPlanner(0)(thin_box_observation)
    assert len(out) >= 10
    R = thin_box.rotation()
    half = 0.5 * np.asarray(thin_box.extent)
    for g in out.grasps:
        align = _face_alignment(thin_box, g.closing_axis)
        assert align.max() > COS_10, align
        k = int(np.argmax(align))
        assert k in (0, 1)  # the 6 cm height does fit 8 cm, but a vertical pair cannot be reached by the hand
        # The opening covers the box side it closes across, within the hand's 8 cm.
        assert thin_box.extent[k] <= g.width <= 0.08 + 1e-9
        local = R.T @ (g.position - np.asarray(thin_box.center))
        assert np.all(np.abs(local[:2]) <= half[:2]), local
        tips = g.position + 0.05 * g.approach
        assert tips[2] < 0.05 + thin_box.extent[2] + 1e-3
        assert 0.0 <= g.score <= 1.0
    # Perfect faces: the best pairs are exactly antipodal.
    assert out.scores[0] > 0.95


def test_same_seed_same_grasps(render_box) -> None:
    obs = render_box(Box((0.15, 0.15, 0.08), (0.04, 0.06, 0.06), 0.2))
    a = AntipodalHeuristicPlanner(7)(obs)
    b = AntipodalHeuristicPlanner(7)(obs)
    assert len(a) == len(b) and all(
        np.array_equal(x.position, y.position) and np.array_equal(x.quat_xyzw, y.quat_xyzw)
        for x, y in zip(a.grasps, b.grasps)
    )


def test_a_neighbouring_wall_blocks_the_finger() -> None:
    """A 3 cm box with a 6 cm thick wall as tall 8 mm away along its x: a finger (12 mm thick) cannot
    enter the gap and box + wall (9.8 cm) exceed the opening, so no grasp on the box closes along x;
    grasps across its 5 cm y side remain."""
    box = Box((0.12, 0.15, 0.08), (0.03, 0.05, 0.06), 0.0)
    wall = Box((0.12 + 0.015 + 0.008 + 0.03, 0.15, 0.08), (0.06, 0.20, 0.06), 0.0)
    intr = CameraIntrinsics.benchmark().scaled(0.5)
    views = benchmark_views()
    depths = np.stack([raycast_depth([Plane(), box, wall], intr.K, T, 320, 240)[0] for T in views])
    obs = Observation(depths, intr.K, np.stack(views))
    out = AntipodalHeuristicPlanner(0, max_grasps=None)(obs)
    on_box = [g for g in out.grasps if abs(g.position[0] - box.center[0]) < 0.015 and abs(g.position[1] - 0.15) < 0.025]
    assert on_box, "expected grasps across the box's free side"
    for g in on_box:
        assert _face_alignment(box, g.closing_axis)[0] < 0.5
    assert any(_face_alignment(box, g.closing_axis)[1] > COS_10 for g in on_box)


def test_hand_stays_above_the_table_on_a_flat_object(render_box) -> None:
    obs = render_box(Box((0.15, 0.15, 0.05 + 0.0125), (0.03, 0.06, 0.025), 0.3))
    hand = HandGeometry()
    out = AntipodalHeuristicPlanner(1, max_grasps=None)(obs)
    corners = hand.corners()
    for g in out.grasps:
        world = corners @ g.rotation.T + g.position
        assert world[:, 2].min() >= 0.05 + 0.005 - 1e-9


def test_degenerate_and_bad_inputs() -> None:
    assert antipodal_grasps(np.zeros((0, 3)), np.zeros((0, 3)), rng=0) == []
    p = np.random.default_rng(0).uniform(0.1, 0.2, size=(50, 3))
    with pytest.raises(ValueError, match="unit"):
        antipodal_grasps(p, 2 * np.ones((50, 3)), rng=0)
    with pytest.raises(ValueError, match="normals"):
        antipodal_grasps(p, np.ones((49, 3)), rng=0)
    with pytest.raises(TypeError, match="seed"):
        antipodal_grasps(p, np.ones((50, 3)) / np.sqrt(3), rng=None)
    with pytest.raises(ValueError, match="palm_half_y"):
        HandGeometry(palm_half_y=0.03)
    with pytest.raises(TypeError, match="Observation"):
        AntipodalHeuristicPlanner(0)(np.zeros((10, 3)))


def test_best_antipodal_grasp_lifts_a_simulated_block(sim_single_block) -> None:
    """Physical outcome: the heuristic's top grasp on a simulated 2.5 x 10 x 4 cm box (seed 2) lifts it;
    the same grasp turned a quarter about its approach (closing along the 10 cm side) does not."""
    from bayesgrasp.sim.lift import lift_test

    world, gripper, obs = sim_single_block(2)
    try:
        out = AntipodalHeuristicPlanner(0)(obs)
        assert len(out) >= 1
        result = lift_test(world, gripper, out.best.T_world_grasp, abort_on_contact=False)
        assert result.label, result.reason
        Rz = np.eye(4)
        Rz[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
        assert not lift_test(world, gripper, out.best.T_world_grasp @ Rz, abort_on_contact=False).label
    finally:
        world.close()
