"""MAP planners in the benchmark protocol: world-frame ranked grasps, seeding, empty scenes, a whole round."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.benchmark.map_planner import MAPPlanner, planning_observation
from bayesgrasp.benchmark.planner import Observation, PlannerOutput

OFFSET = 0.05  # Panda fingertip centre along the grasp frame's +z
TINY = {"n_prior": 100, "k": 4, "steps": 5, "n_success_samples": 200}




@pytest.fixture(scope="module")
def occupancy(occupancy_network):
    return occupancy_network


def _model(occupancy, dof: int):
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.planning.posterior import GraspModel

    # Untrained ratio (random weights): the planner's plumbing, not its grasp quality, is under test.
    return GraspModel(occupancy, grasp_ratio_ensemble(dof, 2, hidden=(32,)), dof).eval()


@pytest.fixture(scope="module")
def model6(occupancy):
    return _model(occupancy, 6)


@pytest.fixture(scope="module")
def model4(occupancy):
    return _model(occupancy, 4)


def _positions(out: PlannerOutput) -> np.ndarray:
    return np.stack([g.position for g in out.grasps])


def test_map6_ranked_world_frame_grasps_on_the_object(model6, thin_box, thin_box_observation, box_distance):
    planner = MAPPlanner(model6, seed=0, **TINY)
    assert planner.name == "map6"
    out = planner(thin_box_observation)
    assert isinstance(out, PlannerOutput) and 1 <= len(out) <= 4 and out.planning_time_s > 0
    # Scores: posterior density relative to the MAP's, so the ranking is the log posterior's.
    plan = planner.last_plan
    lp = np.array([g.log_posterior for g in plan.grasps])
    assert out.scores[0] == 1.0 and np.all(np.diff(out.scores) <= 0) and (out.scores > 0).all()
    assert np.allclose(np.log(out.scores), lp - lp.max())
    for g, pg in zip(out.grasps, plan.grasps):
        assert g.planner == "map6" and g.width == pytest.approx(model6.max_opening)
        assert np.allclose(g.T_world_grasp, pg.T_world_grasp, atol=1e-9)
    # Fingertip centres inside the prior's box and on (near) the observed box; palm centres in the workspace.
    tips = np.stack([g.position + OFFSET * g.approach for g in out.grasps])
    lo, hi = np.asarray(model6.prior_low), np.asarray(model6.prior_high)
    assert (tips >= lo - 1e-6).all() and (tips <= hi + 1e-6).all()
    assert (box_distance(tips, thin_box) < 0.03).all()
    x = _positions(out)
    assert (x >= -0.05).all() and (x <= 0.35).all()
    assert 0.0 <= plan.grasps[0].success_probability <= 1.0


def test_map4_grasps_are_top_down(model4, thin_box_observation):
    out = MAPPlanner(model4, seed=3, **TINY)(thin_box_observation)
    assert len(out) >= 1
    approach = np.stack([g.approach for g in out.grasps])
    assert np.allclose(approach, [0, 0, -1], atol=1e-6)


def test_seeding_same_seed_same_grasps_other_seed_other_grasps(model6, thin_box_observation):
    a = MAPPlanner(model6, seed=0, **TINY)
    first = _positions(a(thin_box_observation))
    assert not np.array_equal(first, _positions(a(thin_box_observation)))  # the generator advances
    a.reseed(0)
    assert np.array_equal(first, _positions(a(thin_box_observation)))
    assert np.array_equal(first, _positions(MAPPlanner(model6, seed=0, **TINY)(thin_box_observation)))
    other = _positions(MAPPlanner(model6, seed=1, **TINY)(thin_box_observation))
    assert other.shape != first.shape or not np.allclose(first, other)


def test_mle_objective_ranks_by_ratio(model6, thin_box_observation):
    planner = MAPPlanner(model6, seed=0, objective="ratio", **TINY)
    assert planner.name == "mle6"
    out = planner(thin_box_observation)
    lr = np.array([g.log_ratio for g in planner.last_plan.grasps])
    # Under the MLE objective the optimised value is the log ratio (flat prior on its support).
    assert np.allclose(np.log(out.scores), lr - lr.max(), atol=1e-5)


def test_empty_observation_gives_no_grasp(model6):
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    obs = Observation(np.full((1, 48, 64), 0.5, np.float32), K, np.eye(4)[None])  # nothing in the workspace
    planner = MAPPlanner(model6, seed=0, **TINY)
    out = planner(obs)
    assert len(out) == 0 and out.best is None and planner.last_plan is None


def test_planning_observation_drops_empty_views(thin_box_observation):
    obs = Observation(np.concatenate([thin_box_observation.depth, np.full_like(thin_box_observation.depth[:1], np.nan)]),
                      thin_box_observation.K[0],
                      np.concatenate([thin_box_observation.T_world_camera, np.eye(4)[None]]))
    p = planning_observation(obs)
    assert p.n_views == thin_box_observation.n_views
    assert np.allclose(p.T_world_camera, thin_box_observation.T_world_camera)
    assert planning_observation(thin_box_observation) is thin_box_observation


def test_bad_arguments(model6, thin_box_observation):
    with pytest.raises(TypeError, match="model"):
        MAPPlanner(object(), seed=0)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="seed"):
        MAPPlanner(model6, seed=None)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="seed"):
        MAPPlanner(model6, seed=-1)
    with pytest.raises(ValueError, match="objective"):
        MAPPlanner(model6, seed=0, objective="mle")
    with pytest.raises(TypeError, match="n_prio"):
        MAPPlanner(model6, seed=0, n_prio=10)
    with pytest.raises(ValueError, match="k"):
        MAPPlanner(model6, seed=0, n_prior=3, k=4)(thin_box_observation)
    with pytest.raises(TypeError, match="observation"):
        MAPPlanner(model6, seed=0)(np.zeros((4, 4)))  # type: ignore[arg-type]


def test_a_whole_benchmark_round_runs(model6, tmp_path):
    pytest.importorskip("pybullet")
    from bayesgrasp.benchmark.metrics import read_grasp_log, read_round_log
    from bayesgrasp.benchmark.rounds import RoundConfig, run_benchmark

    config = RoundConfig(scene="packed", n_objects=3, object_set="random_urdfs_test", image_scale=0.5)
    summaries = run_benchmark(lambda seed: MAPPlanner(model6, seed=seed, **TINY), config, [0], 1, tmp_path)
    rounds = read_round_log(tmp_path / "rounds.csv")
    assert [(r.planner, r.seed, r.round_id) for r in rounds] == [("map6", 0, 0)]
    assert rounds[0].n_objects >= 1 and rounds[0].n_attempts >= 1 and rounds[0].end_reason != "no_grasp"
    grasps = read_grasp_log(tmp_path / "grasps.csv")
    assert len(grasps) == rounds[0].n_attempts
    assert all(g.score == 1.0 and g.width == pytest.approx(model6.max_opening) for g in grasps)  # the MAP ran
    assert all(0.0 <= v <= 0.3 for g in grasps for v in (g.x, g.y))
    # Each executed grasp logs the model's p(S = 1 | h, obs), a probability (not the -1 of "none").
    assert all(0.0 <= g.p_success <= 1.0 for g in grasps)
    assert "map6" in summaries


def test_map6_fast_plans_through_its_head_and_refuses_another_model(model6, model4, thin_box_observation):
    import torch

    from bayesgrasp.planning.amortised import AmortisedHead, AmortisedModelMismatchError, model_fingerprint

    head = AmortisedHead(6, grid=(6, 6, 5), hidden=8, teacher_fingerprint=model_fingerprint(model6))
    planner = MAPPlanner(model6, seed=0, amortised=head, steps=2, n_cells=8, k=4)
    assert planner.name == "map6-fast"
    out = planner(thin_box_observation)
    assert isinstance(out, PlannerOutput) and 1 <= len(out) <= 4 and out.scores[0] == 1.0
    assert all(g.planner == "map6-fast" for g in out.grasps)
    # the head's 16 proposals and the 256 prior draws of p(S = 1 | obs), all candidate starts
    assert "head" in planner.last_plan.timing and planner.last_plan.prior_values.shape == (16 + 256,)
    # The same seed, the same grasps.
    again = MAPPlanner(model6, seed=0, amortised=head, steps=2, n_cells=8, k=4)(thin_box_observation)
    assert np.allclose(_positions(out), _positions(again))
    other = _model(model6.occupancy, 6)  # seeded initialisation: the same weights, the same fingerprint
    MAPPlanner(other, seed=0, amortised=head)
    with torch.no_grad():
        next(other.ratio.parameters()).mul_(1.01)
    with pytest.raises(AmortisedModelMismatchError):
        MAPPlanner(other, seed=0, amortised=head)
    with pytest.raises(AmortisedModelMismatchError, match="DoF"):
        MAPPlanner(model4, seed=0, amortised=head)
    with pytest.raises(ValueError, match="objective"):
        MAPPlanner(model6, seed=0, amortised=head, objective="ratio")


def test_remember_failures_moves_the_next_plan_off_the_failed_grasp(model6, thin_box_observation):
    from bayesgrasp.planning.planner import near_poses
    from bayesgrasp.rng import torch_generator

    sep = (0.02, 0.35)
    plain = MAPPlanner(model6, seed=0, **TINY)
    free = plain(thin_box_observation)
    first = free.best
    plain.report_outcome(first, False)  # without remember_failures an outcome changes nothing
    assert plain.failed == []
    free_T = np.stack([g.T_world_grasp for g in free.grasps])
    assert not near_poses(free_T, first.T_world_grasp[None], *sep).all()  # the plan holds another grasp to try
    memory = MAPPlanner(model6, seed=0, remember_failures=True, **TINY)
    assert np.array_equal(memory(thin_box_observation).best.T_world_grasp, first.T_world_grasp)  # nothing failed yet
    memory.report_outcome(first, True)
    assert memory.failed == []  # a success is not remembered
    memory.report_outcome(first, False)
    memory.generator = torch_generator(0)  # the same optimisation as the first plan, with the failure remembered
    out = memory(thin_box_observation)
    T = np.stack([g.T_world_grasp for g in out.grasps])
    near = near_poses(T, first.T_world_grasp[None], *sep)
    # The best grasp is the free plan's best grasp away from the failed one; the results near it come last, score 0.
    best_away = next(g for g, n in zip(free.grasps, near_poses(free_T, first.T_world_grasp[None], *sep)) if not n)
    assert not near[0] and np.allclose(out.best.T_world_grasp, best_away.T_world_grasp)
    assert not near.any() or near[np.argmax(near):].all()
    assert all(g.score == 0.0 for g, n in zip(out.grasps, near) if n) and out.grasps[0].score == 1.0
    memory.reseed(0)  # a new round forgets
    assert memory.failed == []
    with pytest.raises(TypeError, match="remember_failures"):
        MAPPlanner(model6, seed=0, remember_failures=1)
    with pytest.raises(ValueError, match="one or the other"):
        MAPPlanner(model6, seed=0, remember_failures=True, avoid=[np.eye(4)])


def test_near_poses_counts_the_jaws_turned_by_pi_as_the_same_grasp():
    from bayesgrasp.planning.planner import near_poses

    def pose(angle_z=0.0, angle_x=0.0, t=(0.0, 0.0, 0.0)):
        cz, sz, cx, sx = np.cos(angle_z), np.sin(angle_z), np.cos(angle_x), np.sin(angle_x)
        T = np.eye(4)
        T[:3, :3] = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        T[:3, 3] = t
        return T

    ref = pose()[None]
    cases = {"same": (pose(), True), "turned by pi": (pose(np.pi), True), "1 cm off": (pose(t=(0.01, 0, 0)), True),
             "3 cm off": (pose(t=(0.03, 0, 0)), False), "tilted 0.5 rad": (pose(angle_x=0.5), False),
             "turned pi/2": (pose(np.pi / 2), False), "pi + 0.1": (pose(np.pi + 0.1), True)}
    got = near_poses(np.stack([c[0] for c in cases.values()]), ref, 0.02, 0.35)
    assert dict(zip(cases, got.tolist())) == {k: v[1] for k, v in cases.items()}
