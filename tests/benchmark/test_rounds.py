"""The round loop with scripted planners: an oracle from the true poses and one that always fails."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("pybullet")

from bayesgrasp.benchmark.metrics import read_grasp_log, read_round_log, write_csv  # noqa: E402
from bayesgrasp.benchmark.planner import Grasp, Observation, SimulatorState, privileged  # noqa: E402
from bayesgrasp.benchmark.rounds import RoundConfig, run_benchmark, run_round, scene_seed  # noqa: E402

#: Three blocks per round, low-resolution side view: the loop's logic, not the camera, is under test.
CONFIG = RoundConfig(n_objects=3, object_set="blocks", image_scale=0.25)


@privileged
def oracle(observation: Observation, state: SimulatorState) -> list[Grasp]:
    """Top-down grasps from the true object poses, each checked by a (restored) lift test first.

    Candidates close along the horizontal projection of each body axis, fingertips up to 3 cm below
    the object's top; the first one the simulator confirms is returned (none: no grasp).
    """
    from bayesgrasp.sim.gripper import pose_to_matrix
    from bayesgrasp.sim.lift import lift_test

    world, gripper = state.world, state.gripper
    for body in world.bodies:
        pos, quat = world.get_pose(body)
        R = pose_to_matrix(pos, quat)[:3, :3]
        lo, hi = world.get_aabb(body)
        for k in range(3):
            h = R[:, k].copy()
            h[2] = 0.0
            if np.linalg.norm(h) < 0.7:
                continue
            y = h / np.linalg.norm(h)
            z = np.array([0.0, 0.0, -1.0])
            T = np.eye(4)
            T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
            T[:3, 3] = [pos[0], pos[1], hi[2] + 0.05 - min(0.03, hi[2] - lo[2] - 0.01)]
            if lift_test(world, gripper, T, abort_on_contact=False).label:
                return [Grasp(T, 0.08, 1.0, "oracle")]
    return []


oracle.name = "oracle"  # type: ignore[attr-defined]


def always_fails(observation: Observation) -> list[Grasp]:
    """A top-down grasp in empty air above a table corner: closes on nothing."""
    return [Grasp.from_pose([0.03, 0.03, 0.25], [1.0, 0.0, 0.0, 0.0], 0.08, 0.5, "fails")]


always_fails.name = "fails"  # type: ignore[attr-defined]


def no_grasp(observation: Observation) -> list[Grasp]:
    return []


def test_scene_seeds_are_fixed_and_distinct() -> None:
    seeds = {scene_seed(s, r) for s in range(5) for r in range(100)}
    assert len(seeds) == 500 and min(seeds) > 10**6  # never the small training seeds
    assert scene_seed(0, 0) == scene_seed(0, 0)
    with pytest.raises(ValueError, match="round_id"):
        scene_seed(0, -1)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="scene"):
        RoundConfig(scene="heap")
    with pytest.raises(ValueError, match="views"):
        RoundConfig(views="top")
    with pytest.raises(ValueError, match="image_scale"):
        RoundConfig(image_scale=0.0)


def test_oracle_clears_the_table() -> None:
    rnd, grasps = run_round(oracle, CONFIG, 0, 0)
    assert rnd.n_objects == 3 and rnd.end_reason == "table_clear"
    assert rnd.n_attempts == rnd.n_successes == 3
    assert [g.label for g in grasps] == [1, 1, 1]
    assert sorted(g.object_id for g in grasps) == [0, 1, 2]
    assert [g.n_objects_left for g in grasps] == [3, 2, 1]


def test_always_failing_and_empty_planners_end_the_round() -> None:
    rnd, grasps = run_round(always_fails, CONFIG, 0, 1)
    assert rnd.end_reason == "consecutive_failures" and rnd.n_attempts == 2 and rnd.n_successes == 0
    assert all(g.reason == "closed_on_nothing" and g.label == 0 for g in grasps)
    rnd, grasps = run_round(no_grasp, CONFIG, 0, 1)
    assert rnd.end_reason == "no_grasp" and rnd.n_attempts == 0 and not grasps and rnd.n_objects >= 1


def test_a_scene_that_places_nothing_is_a_zero_object_round(tmp_path, monkeypatch) -> None:
    """Round 1's scene places no object (the generator's EmptySceneError): it is logged as 0 objects,
    0 attempts, ``nothing_placed``, and the other rounds' metrics are unchanged by it."""
    import bayesgrasp.sim as sim
    from bayesgrasp.benchmark.metrics import summarize
    from bayesgrasp.sim.scenes import EmptySceneError

    real = sim.generate_scene
    bad = scene_seed(0, 1)

    def generate(kind, seed, *args, **kwargs):
        if seed == bad:
            raise EmptySceneError(f"packed scene seed {seed}: none placed")
        return real(kind, seed, *args, **kwargs)

    monkeypatch.setattr(sim, "generate_scene", generate)
    rnd, grasps = run_round(oracle, CONFIG, 0, 1)
    assert (rnd.n_objects, rnd.n_attempts, rnd.n_successes, rnd.end_reason, grasps) == (0, 0, 0, "nothing_placed", [])
    run_benchmark(lambda seed: oracle, CONFIG, [0], 2, tmp_path)
    rounds = read_round_log(tmp_path / "rounds.csv")
    assert [r.end_reason for r in rounds] == ["table_clear", "nothing_placed"]
    s = summarize(read_grasp_log(tmp_path / "grasps.csv"), rounds)["oracle"]
    assert s.dr_mean == pytest.approx(100.0) and s.gsr_mean == pytest.approx(100.0)


def _without_time(rows: list) -> list:
    return [dataclasses.replace(r, planning_time_s=0.0) if hasattr(r, "planning_time_s") else r for r in rows]


def test_benchmark_metrics_reproducibility_and_resume(tmp_path) -> None:
    # Oracle: GSR = DR = 100 over two seeds; the failing planner: 0 / 0 with 2 attempts a round.
    summary = run_benchmark(lambda s: oracle, CONFIG, [0, 1], 1, tmp_path / "a")
    s = summary["oracle"]
    assert s.n_seeds == 2 and s.n_rounds == 2
    assert s.gsr_mean == 100.0 and s.dr_mean == 100.0 and s.gsr_std == 0.0
    assert "| oracle | 2 | 2 |" in (tmp_path / "a" / "summary.md").read_text()

    ticks = []
    summary = run_benchmark(lambda s: always_fails, CONFIG, [0], 2, tmp_path / "f", progress=lambda i, n: ticks.append((i, n)))
    f = summary["fails"]
    assert f.gsr_mean == 0.0 and f.dr_mean == 0.0 and f.n_attempts == 4
    assert ticks == [(1, 2), (2, 2)]
    with pytest.raises(ValueError, match="setting"):
        run_benchmark(lambda s: always_fails, dataclasses.replace(CONFIG, views="six"), [0], 1, tmp_path / "f")

    # Same seeds, fresh folder: identical logs (up to wall-clock planning times).
    run_benchmark(lambda s: oracle, CONFIG, [0, 1], 1, tmp_path / "b")
    for log, read in (("grasps.csv", read_grasp_log), ("rounds.csv", read_round_log)):
        assert _without_time(read(tmp_path / "a" / log)) == _without_time(read(tmp_path / "b" / log))

    # Interrupted run: the last round row is lost, its grasp rows remain; resuming re-runs that round only.
    rounds = read_round_log(tmp_path / "b" / "rounds.csv")
    write_csv(tmp_path / "b" / "rounds.csv", rounds[:1])
    calls = []

    @privileged
    def counting(observation: Observation, state: SimulatorState) -> list[Grasp]:
        calls.append(1)
        return oracle(observation, state)

    counting.name = "oracle"  # type: ignore[attr-defined]
    run_benchmark(lambda s: counting, CONFIG, [0, 1], 1, tmp_path / "b")
    assert len(calls) == rounds[1].n_attempts  # only the lost round was played again
    assert read_round_log(tmp_path / "b" / "rounds.csv") == rounds
    assert _without_time(read_grasp_log(tmp_path / "b" / "grasps.csv")) == _without_time(
        read_grasp_log(tmp_path / "a" / "grasps.csv")
    )


def test_a_planner_with_report_outcome_hears_every_attempt():
    pytest.importorskip("pybullet")
    from bayesgrasp.benchmark.rounds import RoundConfig, run_round
    from bayesgrasp.planning.grasp import Grasp

    class Listening:
        name = "listening"

        def __init__(self) -> None:
            self.heard: list[tuple[np.ndarray, bool]] = []

        def __call__(self, observation):
            T = np.eye(4)
            T[:3, 3] = (0.15, 0.15, 0.5)  # far above everything: closes on nothing, every time
            return [Grasp(T, 0.08, 1.0, "listening")]

        def report_outcome(self, grasp, success: bool) -> None:
            self.heard.append((grasp.T_world_grasp, success))

    planner = Listening()
    config = RoundConfig(scene="packed", n_objects=2, object_set="random_urdfs_test", image_scale=0.5)
    rnd, grasps = run_round(planner, config, 0, 0)
    assert rnd.n_attempts == len(grasps) == len(planner.heard) == 2 and rnd.end_reason == "consecutive_failures"
    assert [s for _, s in planner.heard] == [bool(g.label) for g in grasps] == [False, False]
    assert np.allclose(planner.heard[0][0][:3, 3], (0.15, 0.15, 0.5))
