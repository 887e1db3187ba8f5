"""The planner interface: Grasp / PlannerOutput contracts, privileged state, and every planner satisfying it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.benchmark.heuristic import AntipodalHeuristicPlanner
from bayesgrasp.benchmark.planner import (
    Grasp,
    Observation,
    Planner,
    PlannerOutput,
    SimulatorState,
    is_privileged,
    planner_name,
    privileged,
    run_planner,
    time_planner,
)
from bayesgrasp.planning import Grasp as PlanningGrasp
from bayesgrasp.planning import Observation as PlanningObservation
from bayesgrasp.benchmark.vgn import VGNPlanner, default_weights_path
from bayesgrasp.geometry.rotations import matrix_to_quat_xyzw, quat_xyzw_angle


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def test_grasp_matrix_round_trip_matches_rotations_module() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = np.eye(4)
        T[:3, :3] = _random_rotation(rng)
        T[:3, 3] = rng.uniform(0, 0.3, size=3)
        g = Grasp(T, 0.04, 0.5, "test")
        assert np.array_equal(g.T_world_grasp, T)  # the pose travels as it is
        np.testing.assert_allclose(g.position, T[:3, 3], atol=0)
        q_ref = matrix_to_quat_xyzw(torch.from_numpy(T[:3, :3]))
        assert float(quat_xyzw_angle(torch.from_numpy(g.quat_xyzw), q_ref)) < 1e-6
        np.testing.assert_allclose(g.approach, T[:3, 2], atol=1e-9)
        np.testing.assert_allclose(g.closing_axis, T[:3, 1], atol=1e-9)


def test_top_down_quaternion_convention() -> None:
    # (1, 0, 0, 0) is Rx(pi): approach straight down, closing axis along -y.
    g = Grasp.from_pose([0.1, 0.1, 0.1], [1.0, 0.0, 0.0, 0.0], 0.05, 0.9)
    np.testing.assert_allclose(g.approach, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(g.closing_axis, [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"position": [0, 0]}, "position"),
        ({"position": [0, 0, np.nan]}, "position"),
        ({"quat_xyzw": [0, 0, 0, 2.0]}, "quat_xyzw"),
        ({"width": -0.01}, "width"),
        ({"score": 1.5}, "score"),
        ({"score": float("nan")}, "score"),
        ({"success_probability": -0.1}, "success_probability"),
    ],
)
def test_grasp_rejects_bad_input(kwargs: dict, match: str) -> None:
    base = {"position": [0.1, 0.1, 0.1], "quat_xyzw": [0, 0, 0, 1.0], "width": 0.04, "score": 0.5}
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Grasp.from_pose(**base)


def test_grasp_rejects_a_non_rigid_pose() -> None:
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(ValueError, match="T_world_grasp"):
        Grasp(T, 0.04, 0.5)
    with pytest.raises(ValueError, match="T_world_grasp"):
        Grasp(np.eye(3), 0.04, 0.5)


def test_one_grasp_and_one_observation_type() -> None:
    assert Grasp is PlanningGrasp and Observation is PlanningObservation
    q = np.array([0.0, -0.6, 0.0, -0.8])  # w < 0: a quaternion given is reported as given
    g = Grasp.from_pose([0.1, 0.1, 0.1], q, 0.04, 0.5)
    np.testing.assert_array_equal(g.quat_xyzw, q)
    assert Grasp(g.T_world_grasp, 0.04).quat_xyzw[3] > 0  # from a matrix: w >= 0
    assert not g.T_world_grasp.flags.writeable


def _g(score: float) -> Grasp:
    return Grasp.from_pose([0.1, 0.1, 0.1], [0, 0, 0, 1.0], 0.04, score, "t")


def test_planner_output_must_be_ranked_and_consistent() -> None:
    out = PlannerOutput((_g(0.9), _g(0.4)), [0.9, 0.4], 0.01)
    assert len(out) == 2 and out.best is out.grasps[0]
    with pytest.raises(ValueError, match="ranked"):
        PlannerOutput((_g(0.4), _g(0.9)), [0.4, 0.9], 0.01)
    with pytest.raises(ValueError, match="scores"):
        PlannerOutput((_g(0.9),), [0.5], 0.01)
    with pytest.raises(ValueError, match="planning_time_s"):
        PlannerOutput((), [], -1.0)
    assert PlannerOutput((), [], 0.0).best is None


def test_run_planner_ranks_a_bare_sequence_and_times_it() -> None:
    def unranked(observation: Observation) -> list[Grasp]:
        return [_g(0.2), _g(0.7), _g(0.5)]

    obs = Observation(np.full((4, 4), 0.5, dtype=np.float32), np.eye(3), np.eye(4))
    out = run_planner(unranked, obs)
    assert list(out.scores) == [0.7, 0.5, 0.2]
    assert out.planning_time_s >= 0
    assert planner_name(unranked) == "unranked"
    with pytest.raises(TypeError, match="planner"):
        run_planner(lambda o: None, obs)


def test_only_privileged_planners_get_the_simulator_state() -> None:
    obs = Observation(np.full((4, 4), 0.5, dtype=np.float32), np.eye(3), np.eye(4))
    state = SimulatorState(world="w", gripper="g", record="r")
    seen = []

    @privileged
    def oracle(observation: Observation, st: SimulatorState) -> list[Grasp]:
        seen.append(st)
        return [_g(0.5)]

    def plain(observation: Observation) -> list[Grasp]:
        return [_g(0.5)]

    assert is_privileged(oracle) and not is_privileged(plain)
    assert len(run_planner(oracle, obs, state=state)) == 1 and seen == [state]
    assert len(run_planner(plain, obs, state=state)) == 1  # called on the observation alone
    with pytest.raises(TypeError, match="privileged"):
        run_planner(oracle, obs)
    assert not hasattr(obs, "truth")


def test_observation_validation_and_empty() -> None:
    with pytest.raises(ValueError, match="T_world_camera"):
        Observation(np.full((2, 4, 4), 0.5, np.float32), np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="K"):
        Observation(np.full((4, 4), 0.5, np.float32), np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="no valid pixel"):  # the planning observation's rule
        Observation(np.full((8, 8), np.nan, dtype=np.float32), np.eye(3), np.eye(4))
    flat = Observation(np.full((8, 8), 0.5, dtype=np.float32), np.eye(3), np.eye(4))  # no table, nothing on it
    assert flat.is_empty()


def test_observation_point_cloud_lies_on_the_box(thin_box_observation: Observation, thin_box) -> None:
    pts, nrm = thin_box_observation.points_with_normals()
    assert pts.shape[0] > 1000 and nrm.shape == pts.shape
    assert np.abs(thin_box.surface_distance(pts)).max() < 1e-4
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)
    # Normals point out of the box: from the centre to the point.
    assert (np.einsum("ij,ij->i", nrm, pts - np.asarray(thin_box.center)) > 0).mean() > 0.99
    assert not thin_box_observation.is_empty()


def _planners() -> list:
    out = [pytest.param(lambda: AntipodalHeuristicPlanner(0), id="antipodal")]
    vgn = pytest.param(
        VGNPlanner,
        id="vgn",
        marks=pytest.mark.skipif(not default_weights_path().is_file(), reason="VGN weights absent"),
    )
    return out + [vgn]


@pytest.mark.parametrize("make", _planners())
def test_every_planner_satisfies_the_interface(make, thin_box_observation: Observation, thin_box) -> None:
    planner = make()
    assert isinstance(planner, Planner)
    assert planner_name(planner) in ("antipodal", "vgn")
    out = run_planner(planner, thin_box_observation)
    assert isinstance(out, PlannerOutput) and len(out) >= 1
    assert all(isinstance(g, Grasp) and g.planner == planner_name(planner) for g in out.grasps)
    assert np.all(np.diff(out.scores) <= 0) and 0 <= out.scores.min() and out.scores.max() <= 1
    assert math.isfinite(out.planning_time_s) and out.planning_time_s > 0
    # The best grasp is near the box (within a finger length of its surface).
    assert thin_box.surface_distance(out.best.position[None])[0] < 0.05


def test_time_planner_uses_the_planners_own_time() -> None:
    calls = []

    def fixed(observation: object) -> PlannerOutput:
        calls.append(1)
        return PlannerOutput((_g(0.5),), [0.5], 0.25)

    times = time_planner(fixed, None, repeats=4, warmup=2)
    np.testing.assert_array_equal(times, [0.25] * 4)
    assert len(calls) == 6
    with pytest.raises(ValueError, match="repeats"):
        time_planner(fixed, None, repeats=0)
