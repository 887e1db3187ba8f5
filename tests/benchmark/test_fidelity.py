"""Lift-test fidelity against the reference simulator's recorded outcomes (VGN's executor, its real hand).

The reference file and the standard objects are shared data: these tests skip cleanly where they are
absent.  Thresholds leave a point or two of margin below what was measured (PyBullet labels are fragile).
"""

from __future__ import annotations

import pytest

from bayesgrasp._shared import shared_path
from bayesgrasp.benchmark.fidelity import agreement, default_reference_path, load_reference, replay_reference
from bayesgrasp.sim.gripper import PandaHand

REFERENCE = default_reference_path()
OBJECTS = shared_path("objects", "vgn")
needs_reference = pytest.mark.skipif(
    not (REFERENCE.is_file() and (OBJECTS / "packed" / "test").is_dir()),
    reason="shared/baselines/vgn_executor_reference.json or shared/objects/vgn is absent",
)


@pytest.fixture(scope="module")
def top_ids() -> list[str]:
    data = load_reference(REFERENCE)
    return [e["id"] for e in data["entries"] if e["grasp"]["source"]["source"] == "vgn_top"]


@needs_reference
def test_default_hand_agrees_with_the_reference_on_vgn_top_grasps(top_ids):
    """96 grasps VGN itself would execute: the default lift test (position closing, reference contacts)
    labels them as the reference does (measured 94 / 96; the earlier velocity closing gave 90 / 96)."""
    rows = replay_reference(REFERENCE, OBJECTS, entries=top_ids)
    a = agreement(rows)
    assert a["n"] == 96
    assert a["rate"] >= 0.96, a
    # Not one-sided: our hand neither drops nor invents many of the reference's successes.
    assert a["ref_success_ours_fail"] <= 2 and a["ref_fail_ours_success"] <= 2, a


@needs_reference
@pytest.mark.slow
def test_all_reference_grasps_and_the_velocity_closing_is_worse():
    """All 222 grasps (96 top, 126 perturbed): position closing agrees on >= 94 % (measured 95.9 %),
    the velocity closing, kept as an option, on fewer and mostly by losing the reference's successes."""
    pos = agreement(replay_reference(REFERENCE, OBJECTS))
    vel = agreement(replay_reference(REFERENCE, OBJECTS, make_spec=lambda: PandaHand(closing="velocity")))
    assert pos["n"] == vel["n"] == 222
    assert pos["rate"] >= 0.94, pos
    assert vel["rate"] < pos["rate"], (vel, pos)
    assert vel["ref_success_ours_fail"] > pos["ref_success_ours_fail"] + 5, (vel, pos)


def test_load_reference_refuses_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="no reference file"):
        load_reference(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not valid JSON"):
        load_reference(bad)
    bad.write_text('{"entries": [{"id": "a"}]}')
    with pytest.raises(ValueError, match="entry 0 lacks 'scene_id'"):
        load_reference(bad)
