"""The benchmark's arm mode: rounds executed through an arm, failures split by cause, the default untouched."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("ompl")

from bayesgrasp.benchmark.arm_execution import ArmAttemptRecord, arm_summary_table  # noqa: E402
from bayesgrasp.benchmark.metrics import read_log  # noqa: E402
from bayesgrasp.benchmark.planner import Grasp, Observation, SimulatorState, privileged  # noqa: E402
from bayesgrasp.benchmark.rounds import RoundConfig, run_benchmark, run_round  # noqa: E402

CONFIG = RoundConfig(n_objects=3, object_set="blocks", image_scale=0.25, arm="ur5")


@privileged
def top_of_first_block(observation: Observation, state: SimulatorState) -> list[Grasp]:
    """A top-down grasp on the first block from the true pose (fingertips 3 cm below its top), then one out of reach."""
    world = state.world
    body = world.bodies[0]
    pos, _ = world.get_pose(body)
    lo, hi = world.get_aabb(body)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (pos[0], pos[1], hi[2] + 0.02)
    far = T.copy()
    far[0, 3] = 1.5
    return [Grasp(far, 0.08, 0.9, "top"), Grasp(T, 0.08, 0.5, "top")]


top_of_first_block.name = "top"  # type: ignore[attr-defined]


def out_of_reach(observation: Observation) -> list[Grasp]:
    return [Grasp.from_pose([1.5, 0.15, 0.1], [1.0, 0.0, 0.0, 0.0], 0.08, 0.5, "far")]


out_of_reach.name = "far"  # type: ignore[attr-defined]


def test_default_config_is_the_free_hand():
    assert RoundConfig().arm is None and RoundConfig().name == "packed-side-none"
    assert CONFIG.name == "packed-side-none-arm-ur5"
    with pytest.raises(ValueError, match="kuka"):
        RoundConfig(arm="kuka")
    with pytest.raises(ValueError, match="max_replans"):
        RoundConfig(arm="ur5", max_replans=-1)


def test_unreachable_grasps_are_skipped_and_failures_split(tmp_path):
    rows: list = []
    rnd, grasps = run_round(top_of_first_block, CONFIG, 0, 0, arm_records=rows)
    assert len(rows) == len(grasps) >= 1
    first = rows[0]
    assert first.grasp_rank == 1 and first.n_skipped == 1  # the far grasp was skipped for the reachable one
    assert first.outcome in ("success", "grasp_failed") and first.motion_time_s > 0
    assert {r.outcome for r in rows} <= {"success", "grasp_failed", "unreachable", "no_path"}
    assert sum(g.label for g in grasps) == sum(r.outcome == "success" for r in rows)

    summary = run_benchmark(lambda s: out_of_reach, CONFIG, [0], 1, tmp_path / "far")
    assert summary["far"].n_attempts == 2 and summary["far"].gsr_mean == 0.0
    logged = read_log(tmp_path / "far" / "arm.csv", ArmAttemptRecord)
    assert [r.outcome for r in logged] == ["unreachable", "unreachable"]
    table = arm_summary_table(logged)
    assert "| far | 2 | 0 | 0 | 2 | 0 |" in table
    # A fresh run over the same folder replaces the arm log with the round's rows only.
    run_benchmark(lambda s: out_of_reach, CONFIG, [0], 1, tmp_path / "far", resume=False)
    assert len(read_log(tmp_path / "far" / "arm.csv", ArmAttemptRecord)) == 2
    with pytest.raises(ValueError, match="setting"):
        run_benchmark(lambda s: out_of_reach, dataclasses.replace(CONFIG, arm=None), [0], 1, tmp_path / "far")
