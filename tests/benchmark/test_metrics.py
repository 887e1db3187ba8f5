"""Benchmark metrics on hand-made logs with known GSR / DR, and the CSV round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bayesgrasp.benchmark.metrics import (
    GraspRecord,
    RoundRecord,
    append_csv,
    markdown_table,
    read_grasp_log,
    read_round_log,
    seed_metrics,
    summarize,
    write_csv,
)


def _grasp(planner: str, seed: int, round_id: int, attempt: int, label: int, t: float = 0.1) -> GraspRecord:
    return GraspRecord(
        planner=planner, seed=seed, round_id=round_id, attempt=attempt, n_objects_left=5 - attempt,
        x=0.15, y=0.15, z=0.1, qx=1.0, qy=0.0, qz=0.0, qw=0.0, width=0.04, score=0.9,
        label=label, reason="success" if label else "slipped", object_id=attempt if label else -1,
        planning_time_s=t,
    )


def _round(planner: str, seed: int, round_id: int, n_obj: int, labels: list[int], end: str) -> RoundRecord:
    return RoundRecord(planner, seed, round_id, "packed", 1000 * seed + round_id, n_obj, len(labels), sum(labels), end)


def _logs() -> tuple[list[GraspRecord], list[RoundRecord]]:
    """Two seeds of planner "a":

    seed 0: round 0, 5 objects, S S F S S S -> 5/6, clear; round 1, 4 objects, F F -> 0/2;
            round 2, 3 objects, no attempt (no grasp).  GSR 5/8, DR 5/12.
    seed 1: round 0, 5 objects, S S S S F F -> 4/6; round 1, 5 objects, no attempt (empty).
            GSR 4/6, DR 4/10.
    """
    plan = {
        (0, 0): (5, [1, 1, 0, 1, 1, 1], "table_clear"),
        (0, 1): (4, [0, 0], "consecutive_failures"),
        (0, 2): (3, [], "no_grasp"),
        (1, 0): (5, [1, 1, 1, 1, 0, 0], "consecutive_failures"),
        (1, 1): (5, [], "empty_observation"),
    }
    grasps, rounds = [], []
    times = iter(np.linspace(0.1, 1.4, 14))
    for (seed, rid), (n, labels, end) in plan.items():
        rounds.append(_round("a", seed, rid, n, labels, end))
        grasps += [_grasp("a", seed, rid, i, lab, float(next(times))) for i, lab in enumerate(labels)]
    return grasps, rounds


def test_seed_metrics_known_answer() -> None:
    grasps, rounds = _logs()
    m0, m1 = seed_metrics(grasps, rounds)
    assert (m0.seed, m0.n_rounds, m0.n_objects, m0.n_attempts, m0.n_successes) == (0, 3, 12, 8, 5)
    assert m0.gsr == pytest.approx(100 * 5 / 8) and m0.dr == pytest.approx(100 * 5 / 12)
    assert (m1.n_objects, m1.n_attempts, m1.n_successes) == (10, 6, 4)
    assert m1.gsr == pytest.approx(100 * 4 / 6) and m1.dr == pytest.approx(100 * 4 / 10)


def test_summary_mean_std_over_seeds_and_median_time() -> None:
    grasps, rounds = _logs()
    s = summarize(grasps, rounds)["a"]
    gsr = [100 * 5 / 8, 100 * 4 / 6]
    dr = [100 * 5 / 12, 100 * 4 / 10]
    assert s.n_seeds == 2 and s.n_rounds == 5 and s.n_attempts == 14
    assert s.gsr_mean == pytest.approx(np.mean(gsr)) and s.gsr_std == pytest.approx(np.std(gsr, ddof=1))
    assert s.dr_mean == pytest.approx(np.mean(dr)) and s.dr_std == pytest.approx(np.std(dr, ddof=1))
    assert s.median_planning_time_s == pytest.approx(np.median(np.linspace(0.1, 1.4, 14)))
    s0 = summarize(grasps, rounds, ddof=0)["a"]
    assert s0.gsr_std == pytest.approx(np.std(gsr))
    table = markdown_table([s])
    assert "| a | 2 | 5 | 14 |" in table and f"{np.mean(gsr):.1f} +- {np.std(gsr, ddof=1):.1f}" in table


def test_rounds_without_attempt_stay_in_the_denominator() -> None:
    grasps, rounds = _logs()
    without_empty = [r for r in rounds if r.n_attempts > 0]
    m_all = {m.seed: m for m in seed_metrics(grasps, rounds)}
    m_cut = {m.seed: m for m in seed_metrics(grasps, without_empty)}
    assert m_all[1].dr == pytest.approx(40.0) and m_cut[1].dr == pytest.approx(80.0)
    assert m_all[1].gsr == m_cut[1].gsr


def test_planners_are_kept_apart_and_a_seed_without_attempts() -> None:
    grasps, rounds = _logs()
    rounds.append(_round("b", 0, 0, 5, [], "no_grasp"))
    out = summarize(grasps, rounds)
    assert set(out) == {"a", "b"}
    assert out["b"].dr_mean == 0.0 and math.isnan(out["b"].gsr_mean) and math.isnan(out["b"].median_planning_time_s)


def test_inconsistent_logs_are_refused() -> None:
    grasps, rounds = _logs()
    with pytest.raises(ValueError, match="no row in the round log"):
        seed_metrics(grasps, rounds[1:])
    with pytest.raises(ValueError, match="attempts"):
        seed_metrics(grasps[1:], rounds)
    with pytest.raises(ValueError, match="twice"):
        seed_metrics(grasps, rounds + rounds[:1])


def test_csv_round_trip_and_append(tmp_path) -> None:
    grasps, rounds = _logs()
    write_csv(tmp_path / "grasps.csv", grasps)
    write_csv(tmp_path / "rounds.csv", rounds)
    assert read_grasp_log(tmp_path / "grasps.csv") == grasps
    assert read_round_log(tmp_path / "rounds.csv") == rounds
    append_csv(tmp_path / "r2.csv", rounds[:2], RoundRecord)
    append_csv(tmp_path / "r2.csv", rounds[2:], RoundRecord)
    assert read_round_log(tmp_path / "r2.csv") == rounds
    with pytest.raises(ValueError, match="columns"):
        read_grasp_log(tmp_path / "rounds.csv")
    with pytest.raises(TypeError, match="RoundRecord"):
        append_csv(tmp_path / "r2.csv", grasps[:1], RoundRecord)
    with pytest.raises(FileNotFoundError):
        read_round_log(tmp_path / "missing.csv")


def test_logs_without_the_p_success_column_still_read(tmp_path) -> None:
    # Logs written before p_success existed resume and report: the column reads as -1 (none).
    grasps, _ = _logs()
    write_csv(tmp_path / "grasps.csv", grasps)
    lines = (tmp_path / "grasps.csv").read_text().splitlines()
    header = lines[0].split(",")
    i = header.index("p_success")
    old = "\n".join(",".join(c for j, c in enumerate(line.split(",")) if j != i) for line in lines) + "\n"
    (tmp_path / "old.csv").write_text(old)
    assert read_grasp_log(tmp_path / "old.csv") == grasps
    assert all(g.p_success == -1.0 for g in read_grasp_log(tmp_path / "old.csv"))
    # A required column is still required.
    j = header.index("label")
    bad = "\n".join(",".join(c for k, c in enumerate(line.split(",")) if k != j) for line in lines) + "\n"
    (tmp_path / "bad.csv").write_text(bad)
    with pytest.raises(ValueError, match="label"):
        read_grasp_log(tmp_path / "bad.csv")


def test_appending_to_a_log_of_the_older_format_rewrites_it_first(tmp_path) -> None:
    grasps, _ = _logs()
    write_csv(tmp_path / "grasps.csv", grasps[:3])
    lines = (tmp_path / "grasps.csv").read_text().splitlines()
    i = lines[0].split(",").index("p_success")
    (tmp_path / "grasps.csv").write_text(
        "\n".join(",".join(c for j, c in enumerate(line.split(",")) if j != i) for line in lines) + "\n")
    from dataclasses import replace

    newer = [replace(g, p_success=0.25) for g in grasps[3:]]
    append_csv(tmp_path / "grasps.csv", newer, GraspRecord)
    back = read_grasp_log(tmp_path / "grasps.csv")
    assert back == grasps[:3] + newer
    assert (tmp_path / "grasps.csv").read_text().splitlines()[0].endswith("p_success")
