"""Lift-test fidelity: replay grasps whose outcome a reference simulator recorded, and compare labels.

The clutter benchmark's published figures come from VGN's simulator.  Our lift
test must label grasps as that simulator does, or every number moves (a
velocity-controlled closing lost 13 GSR points in GIGA's setting).  The
reference file (``shared/baselines/vgn_executor_reference.json``, 222 grasps on
37 packed scenes of the standard test objects, each run by the original VGN
executor with its own hand) embeds each scene's :class:`SceneRecord` and the
grasp's seven numbers; :func:`replay_reference` rebuilds every scene in a fresh
world, runs our lift test on each grasp in entry order, as the benchmark does
(contact on the approach allowed, the world restored after each trial), and
returns one :class:`ReplayRow` per grasp; :func:`agreement` summarises them.

The reference file is data the project reads where it lies and never ships;
:func:`default_reference_path` finds it in the shared folder or at
``$BAYESGRASP_VGN_REFERENCE``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from bayesgrasp._shared import shared_path

__all__ = [
    "ReplayRow",
    "agreement",
    "default_reference_path",
    "load_reference",
    "replay_reference",
]


@dataclass(frozen=True)
class ReplayRow:
    """One replayed grasp: the entry ``id``, its ``source`` (``vgn_top``, ``shift``, ...), both labels."""

    id: str
    scene_id: int
    source: str
    reference_label: int
    label: int
    reason: str
    reference_reason: str


def default_reference_path() -> Path:
    """``$BAYESGRASP_VGN_REFERENCE``, else ``baselines/vgn_executor_reference.json`` in the shared
    folder (:func:`bayesgrasp._shared.shared_root`); the file may not exist."""
    env = os.environ.get("BAYESGRASP_VGN_REFERENCE")
    return Path(env) if env else shared_path("baselines", "vgn_executor_reference.json")


def load_reference(path: str | os.PathLike[str]) -> dict:
    """The reference file as ``{"header": ..., "entries": [...]}``, checked for the fields replay needs."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"path: no reference file at {p}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from exc
    entries = data.get("entries") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{p}: expected {{'header', 'entries': [...]}} with at least one entry")
    for i, e in enumerate(entries):
        for key in ("id", "scene_id", "scene_record", "grasp", "reference_label"):
            if key not in e:
                raise ValueError(f"{p}: entry {i} lacks {key!r}")
    return data


def replay_reference(
    path: str | os.PathLike[str],
    objects_root: str | os.PathLike[str],
    *,
    make_spec: Callable[[], object] | None = None,
    entries: Iterable[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[ReplayRow]:
    """Run our lift test on the reference grasps; one :class:`ReplayRow` per grasp, in file order.

    Args:
        path: the reference JSON.
        objects_root: the standard object sets' folder (``shared/objects/vgn``); each
            record's object URDF is looked up by name in ``<root>/<kind>/<set>``.
        make_spec: returns the gripper spec to test (default ``PandaHand()``, the benchmark's hand).
        entries: only these entry ids (default all).
        progress: ``progress(done, total)`` after each grasp.
    """
    from bayesgrasp.sim import World
    from bayesgrasp.sim.gripper import Gripper, PandaHand, pose_to_matrix
    from bayesgrasp.sim.lift import lift_test
    from bayesgrasp.sim.objects import get_object_set
    from bayesgrasp.sim.scenes import SceneRecord

    data = load_reference(path)
    wanted = None if entries is None else set(entries)
    rows_in = [e for e in data["entries"] if wanted is None or e["id"] in wanted]
    make_spec = PandaHand if make_spec is None else make_spec
    root = Path(objects_root)
    sets: dict[str, object] = {}
    by_scene: dict[int, list[dict]] = {}
    for e in rows_in:
        by_scene.setdefault(int(e["scene_id"]), []).append(e)
    out: list[ReplayRow] = []
    total = len(rows_in)
    for scene_id, group in by_scene.items():  # scenes in file order
        rec = dict(group[0]["scene_record"])
        folder = root / rec["kind"] / rec["object_set"]
        if str(folder) not in sets:
            sets[str(folder)] = get_object_set(folder)
        oset = sets[str(folder)]
        rec["objects"] = [dict(o, urdf=str(oset[o["name"]].urdf)) for o in rec["objects"]]
        record = SceneRecord.from_dict(rec)
        with World() as world:
            record.build(world)
            gripper = Gripper(world, make_spec())
            for e in group:
                g = e["grasp"]
                T = pose_to_matrix(g["position"], g["quat_xyzw"])
                r = lift_test(world, gripper, T, abort_on_contact=False, restore=True)
                src = g.get("source", {})
                out.append(ReplayRow(
                    id=str(e["id"]), scene_id=scene_id,
                    source=str(src.get("source", "")) if isinstance(src, dict) else str(src),
                    reference_label=int(e["reference_label"]), label=int(r.label), reason=r.reason,
                    reference_reason=str(e.get("reference_reason", "")),
                ))
                if progress is not None:
                    progress(len(out), total)
    return out


def agreement(rows: Iterable[ReplayRow], source: str | None = None) -> dict[str, float | int]:
    """Counts and the fraction of identical labels (``source`` filters by grasp source).

    Returns ``{"n", "agree", "rate", "ref_success_ours_fail", "ref_fail_ours_success", "ours_successes",
    "ref_successes"}``.
    """
    rows = [r for r in rows if source is None or r.source == source]
    n = len(rows)
    agree = sum(r.label == r.reference_label for r in rows)
    return {
        "n": n,
        "agree": agree,
        "rate": agree / n if n else float("nan"),
        "ref_success_ours_fail": sum(r.reference_label == 1 and r.label == 0 for r in rows),
        "ref_fail_ours_success": sum(r.reference_label == 0 and r.label == 1 for r in rows),
        "ours_successes": sum(r.label for r in rows),
        "ref_successes": sum(r.reference_label for r in rows),
    }
