"""The side-by-side report: metrics recomputed from logs, same-scene check, published anchors kept apart."""

from __future__ import annotations

import pytest

from bayesgrasp.benchmark.metrics import GraspRecord, RoundRecord, write_csv
from bayesgrasp.benchmark.report import PUBLISHED, load_run, render_report, write_report
from bayesgrasp.benchmark.rounds import scene_seed


def _grasp(planner: str, seed: int, round_id: int, attempt: int, label: int, t: float) -> GraspRecord:
    return GraspRecord(planner, seed, round_id, attempt, 5 - attempt, 0.15, 0.15, 0.1, 1.0, 0.0, 0.0, 0.0,
                       0.08, 0.5, label, "success" if label else "slipped", attempt if label else -1, t)


def _write_run(folder, planner: str, labels: dict[tuple[int, int], list[int]], *, setting="packed-side-none",
               t: float = 0.02, shift_scene: bool = False) -> None:
    """Logs of ``planner``: labels[(seed, round)] = outcome per attempt; 5 objects a round."""
    folder.mkdir(parents=True)
    grasps, rounds = [], []
    for (seed, rid), ls in labels.items():
        grasps += [_grasp(planner, seed, rid, i, label, t * (i + 1)) for i, label in enumerate(ls)]
        sseed = scene_seed(seed, rid) + (1 if shift_scene else 0)
        rounds.append(RoundRecord(planner, seed, rid, setting, sseed, 5, len(ls), sum(ls),
                                  "consecutive_failures" if ls else "no_grasp"))
    if grasps:
        write_csv(folder / "grasps.csv", grasps)
    write_csv(folder / "rounds.csv", rounds)


def test_report_recomputes_metrics_and_separates_published(tmp_path):
    # Planner a: seed 0 -> 3/4 successes (GSR 75, DR 30 over 10 objects); seed 1 -> 1/2 (GSR 50, DR 10).
    _write_run(tmp_path / "a", "a", {(0, 0): [1, 1, 0, 1], (0, 1): [], (1, 0): [1, 0], (1, 1): []}, t=0.02)
    # Planner b: never succeeds; its times are > 1 s (reported in seconds).
    _write_run(tmp_path / "b", "b", {(0, 0): [0, 0], (0, 1): [0, 0], (1, 0): [0, 0], (1, 1): [0, 0]}, t=2.0)
    out = tmp_path / "report.md"
    text = write_report([tmp_path / "a", tmp_path / "b"], out)
    assert out.read_text() == text
    this_run = text.index("## This run (same scenes)")
    published = text.index("## Published (same object sets, other simulator builds and scenes; anchors)")
    assert this_run < published
    body = text[this_run:published]
    row_a = next(line for line in body.splitlines() if line.startswith("| a |"))
    # Mean +- sample std over seeds: GSR (75, 50) -> 62.5 +- 17.7; DR (30, 10) -> 20.0 +- 14.1.
    assert "| 2 | 4 | 6 | 62.5 +- 17.7 | 20.0 +- 14.1 |" in row_a
    assert "| 40 ms |" in row_a  # median of 20, 40, 60, 80, 20, 40 ms
    row_b = next(line for line in body.splitlines() if line.startswith("| b |"))
    assert "0.0 +- 0.0 | 0.0 +- 0.0 | 3.00 s" in row_b
    assert "same 4 rounds" in body and "Not the same scenes" not in body
    tail = text[published:]
    for p in PUBLISHED:
        assert p.method in tail
    assert "35.4 +- 1.9 | 30.7 +- 2.0" in tail and "79.71 | 58.56" in tail and "| 91.1 | 77.0 |" in tail
    assert "| a |" not in tail


def test_report_flags_different_scenes_and_groups_settings(tmp_path):
    _write_run(tmp_path / "a", "a", {(0, 0): [1]})
    _write_run(tmp_path / "b", "b", {(0, 0): [1]}, shift_scene=True)
    _write_run(tmp_path / "c", "c", {(0, 0): [1]}, setting="packed-six-none")
    text = render_report([load_run(tmp_path / x) for x in "abc"])
    assert "**Not the same scenes**: b" in text
    assert text.index("### packed-side-none") < text.index("### packed-six-none")


def test_report_bad_input(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_run(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="rounds.csv"):
        load_run(tmp_path / "empty")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    write_csv(mixed / "rounds.csv", [RoundRecord("a", 0, 0, "packed-side-none", 1, 5, 0, 0, "no_grasp"),
                                     RoundRecord("a", 0, 1, "pile-side-none", 2, 5, 0, 0, "no_grasp")])
    with pytest.raises(ValueError, match="mixes settings"):
        load_run(mixed)
    with pytest.raises(ValueError, match="runs is empty"):
        render_report([])
    with pytest.raises(TypeError, match="sequence"):
        write_report(str(tmp_path / "a"), tmp_path / "r.md")
