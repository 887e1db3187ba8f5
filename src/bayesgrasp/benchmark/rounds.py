"""The clutter-removal round loop: every planner on the same seeded scenes, logged per grasp and per round.

A *round* (the clutter protocol): a packed or pile scene of ``n_objects``
objects from the fixed evaluation scene list; repeatedly observe, plan,
execute the best grasp with the lift test (contact on the approach allowed)
and remove the object on success, until

- the table is clear (``table_clear``),
- two grasps in a row failed (``consecutive_failures``),
- the planner returns no grasp (``no_grasp``),
- the observation is empty (``empty_observation``), or
- a safety cap on attempts is reached (``max_attempts``; not in the protocol).

After every attempt a planner with a ``report_outcome(grasp, success)`` method is told the
executed grasp's outcome (:class:`~bayesgrasp.benchmark.map_planner.MAPPlanner` with
``remember_failures=True`` uses it; the published planners see only their observations).

A scene in which no object could be placed (rare with the standard packed set: every
drawn object overlapped or left the workspace) is logged as a round of 0 objects ending
``nothing_placed`` (it adds nothing to GSR or DR, as in VGN's loop); a run in which *no* round
placed anything (a broken object set) is refused with a message instead of "completing".

Scene seeds come from :func:`scene_seed` ``(seed, round)`` in their own
SeedSequence domain, so the evaluation list never coincides with the small
consecutive seeds used for training scenes. Each round runs in a fresh
:class:`~bayesgrasp.sim.world.World` (PyBullet results depend on a world's
history), so a round's outcome depends only on ``(config, seed, round)`` and
the planner: runs are reproducible and resumable by round.

Logs: ``grasps.csv`` (one :class:`~bayesgrasp.benchmark.metrics.GraspRecord`
per attempt) and ``rounds.csv`` (one
:class:`~bayesgrasp.benchmark.metrics.RoundRecord` per round), appended once
a round is complete; ``summary.md`` holds the metrics table. With
``RoundConfig(arm=...)`` every grasp is executed through an arm instead of the free
hand (:mod:`bayesgrasp.benchmark.arm_execution`) and ``arm.csv`` holds one
``ArmAttemptRecord`` per attempt (failures split into unreachable / no path / grasp failed).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bayesgrasp.benchmark.metrics import (
    GraspRecord,
    PlannerSummary,
    RoundRecord,
    append_csv,
    markdown_table,
    read_grasp_log,
    read_log,
    read_round_log,
    summarize,
    write_csv,
)
from bayesgrasp.benchmark.planner import Observation, Planner, SimulatorState, planner_name, run_planner
from bayesgrasp.rng import NumpySeedLike, numpy_rng

if TYPE_CHECKING:  # the simulator is imported lazily: the metrics and planners work without it
    from bayesgrasp.sim.world import World

__all__ = [
    "RoundConfig",
    "observe",
    "run_benchmark",
    "run_round",
    "scene_seed",
]

#: SeedSequence domain of the evaluation scene list (distinct from training seeds).
EVAL_DOMAIN = 0x7E57_5CE7
_STREAM_NOISE = 1
_STREAM_ARM = 3


def _derive(*keys: int) -> int:
    state = np.random.SeedSequence([int(k) for k in keys]).generate_state(1, dtype=np.uint64)[0]
    return int(state) & ((1 << 63) - 1)


def scene_seed(seed: int, round_id: int) -> int:
    """Seed of round ``round_id`` of benchmark seed ``seed`` in the fixed evaluation scene list."""
    for name, v in (("seed", seed), ("round_id", round_id)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be an int >= 0, got {v!r}")
    return _derive(EVAL_DOMAIN, seed, round_id)


@dataclass(frozen=True)
class RoundConfig:
    """Benchmark settings (defaults: the protocol's packed / single side view / 5 objects).

    Attributes:
        scene: ``"packed"`` or ``"pile"``.
        n_objects: objects requested per round (a packed round may hold fewer).
        object_set: object set name or folder (``bayesgrasp.sim.get_object_set``);
            None (the default) = the protocol's test set of the scene kind
            (``vgn_packed_test`` / ``vgn_pile_test``, read from the shared folder).
        views: ``"side"`` (GIGA's single side view) or ``"six"`` (VGN's six views).
        noise: ``"none"`` or ``"dex"`` (GIGA's depth noise, drawn per view and attempt).
        image_scale: render at this fraction of 640 x 480 (1.0 for the protocol).
        max_consecutive_failures: a round ends after this many failures in a row.
        max_attempts: safety cap on attempts per round.
        min_points: fewer observed points above the table = empty observation.
        arm: None (the default: the free-floating hand executes, as the protocol) or a shipped
            arm (``"panda"``, ``"ur5"``) that executes each grasp through IK, a collision-free
            path and position control (:mod:`bayesgrasp.benchmark.arm_execution`; rounds
            then also log ``arm.csv``).
        max_replans: arm mode: failed motions allowed per attempt after the first.
    """

    scene: str = "packed"
    n_objects: int = 5
    object_set: str | None = None
    views: str = "side"
    noise: str = "none"
    image_scale: float = 1.0
    max_consecutive_failures: int = 2
    max_attempts: int = 20
    min_points: int = 10
    arm: str | None = None
    max_replans: int = 3

    def __post_init__(self) -> None:
        if self.scene not in ("packed", "pile"):
            raise ValueError(f"scene must be 'packed' or 'pile', got {self.scene!r}")
        if self.object_set is None:
            object.__setattr__(self, "object_set", f"vgn_{self.scene}_test")
        elif not isinstance(self.object_set, str) or not self.object_set:
            raise ValueError(f"object_set must be a set name or a folder, got {self.object_set!r}")
        if self.views not in ("side", "six"):
            raise ValueError(f"views must be 'side' or 'six', got {self.views!r}")
        if self.noise not in ("none", "dex"):
            raise ValueError(f"noise must be 'none' or 'dex', got {self.noise!r}")
        for name in ("n_objects", "max_consecutive_failures", "max_attempts", "min_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if not (np.isfinite(self.image_scale) and 0 < self.image_scale <= 1.0):
            raise ValueError(f"image_scale must be in (0, 1], got {self.image_scale!r}")
        if self.arm is not None and self.arm not in ("panda", "ur5"):
            raise ValueError(f"arm must be None, 'panda' or 'ur5', got {self.arm!r}")
        if isinstance(self.max_replans, bool) or not isinstance(self.max_replans, int) or self.max_replans < 0:
            raise ValueError(f"max_replans must be an int >= 0, got {self.max_replans!r}")

    @property
    def name(self) -> str:
        """Short label, e.g. ``packed-side-none`` (``packed-side-none-arm-panda`` in arm mode)."""
        base = f"{self.scene}-{self.views}-{self.noise}"
        return base if self.arm is None else f"{base}-arm-{self.arm}"


def observe(world: World, config: RoundConfig, rng: NumpySeedLike) -> Observation:
    """Render the configured views of ``world`` (with optional dex noise) into an :class:`Observation`."""
    from bayesgrasp.sim.camera import CameraIntrinsics, benchmark_views, render, side_view
    from bayesgrasp.sim.noise import dex

    gen = numpy_rng(rng)
    intr = CameraIntrinsics.benchmark()
    if config.image_scale != 1.0:
        intr = intr.scaled(config.image_scale)
    views = [side_view()] if config.views == "side" else list(benchmark_views())
    depths = []
    for T in views:
        depth = render(world, intr, T).depth
        if config.noise == "dex":
            depth = dex(depth, gen)
        depths.append(depth)
    return Observation(np.stack(depths), intr.K, np.stack(views))


def run_round(
    planner: Callable[[Observation], object],
    config: RoundConfig,
    seed: int,
    round_id: int,
    *,
    name: str | None = None,
    object_set: object | None = None,
    arm_records: list | None = None,
) -> tuple[RoundRecord, list[GraspRecord]]:
    """Play one round; return its round record and its grasp records.

    Args:
        planner: observation -> ranked grasps (see :mod:`bayesgrasp.benchmark.planner`).
        config: benchmark settings.
        seed, round_id: pick the scene :func:`scene_seed` ``(seed, round_id)``.
        name: planner name in the logs (default :func:`planner_name`).
        object_set: an already loaded ``ObjectSet`` (default: ``config.object_set``).
        arm_records: arm mode: the round's :class:`~bayesgrasp.benchmark.arm_execution.ArmAttemptRecord`
            rows are appended here.

    Planners marked :func:`~bayesgrasp.benchmark.planner.privileged` (scripted oracles) are
    also handed the :class:`~bayesgrasp.benchmark.planner.SimulatorState` (world, gripper, record).
    """
    from bayesgrasp.sim import World, generate_scene, get_object_set
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test
    from bayesgrasp.sim.scenes import EmptySceneError

    name = planner_name(planner) if name is None else name
    objects = get_object_set(config.object_set) if object_set is None else object_set
    sseed = scene_seed(seed, round_id)
    grasps: list[GraspRecord] = []
    with World() as world:
        try:
            record = generate_scene(config.scene, sseed, objects, mode="eval", n_objects=config.n_objects,
                                    world=world)
        except EmptySceneError:
            return RoundRecord(name, seed, round_id, config.name, sseed, 0, 0, 0, "nothing_placed"), []
        index = {body: i for i, body in enumerate(world.bodies)}  # record order
        n_placed = len(index)
        gripper = Gripper(world, PandaHand())
        if config.arm is not None:
            from bayesgrasp.benchmark.arm_execution import attempt_with_arm, load_arm

            # The free hand stays parked: oracle planners may still test grasps with it.
            motion_planner = load_arm(world, config.arm)
        failures = 0
        end = ""
        while not end:
            if not world.bodies:
                end = "table_clear"
                break
            attempt = len(grasps)
            if attempt >= config.max_attempts:
                end = "max_attempts"
                break
            obs = observe(world, config, _derive(sseed, _STREAM_NOISE, attempt))
            if obs.is_empty(config.min_points):
                end = "empty_observation"
                break
            out = run_planner(planner, obs, state=SimulatorState(world, gripper, record))
            if not len(out):
                end = "no_grasp"
                break
            g = out.best
            n_left = len(world.bodies)
            if config.arm is None:
                result = lift_test(world, gripper, g.T_world_grasp, abort_on_contact=False, restore=False)
                success = bool(result.label) and result.object_id in world.bodies
                if success:
                    world.remove_body(result.object_id)
                gripper.park()
                world.settle()
                reason = result.reason if success or result.reason != "success" else "object_not_held"
                held = result.object_id
            else:
                done_arm = attempt_with_arm(motion_planner, out, seed=_derive(sseed, _STREAM_ARM, attempt), name=name,
                                            bench_seed=seed, round_id=round_id, attempt=attempt,
                                            max_replans=config.max_replans)
                if arm_records is not None:
                    arm_records.append(done_arm.record)
                g, success, reason, held = done_arm.grasp, bool(done_arm.label), done_arm.reason, done_arm.object_id
            grasps.append(
                GraspRecord(
                    planner=name, seed=seed, round_id=round_id, attempt=attempt, n_objects_left=n_left,
                    x=float(g.position[0]), y=float(g.position[1]), z=float(g.position[2]),
                    qx=float(g.quat_xyzw[0]), qy=float(g.quat_xyzw[1]), qz=float(g.quat_xyzw[2]),
                    qw=float(g.quat_xyzw[3]), width=g.width, score=g.score, label=int(success),
                    reason=reason,
                    object_id=index.get(held, -1) if success else -1,
                    planning_time_s=out.planning_time_s,
                    p_success=-1.0 if math.isnan(g.success_probability) else g.success_probability,
                )
            )
            report = getattr(planner, "report_outcome", None)
            if callable(report):  # a planner that learns within the round (MAPPlanner(remember_failures=True))
                report(g, success)
            failures = 0 if success else failures + 1
            if failures >= config.max_consecutive_failures:
                end = "consecutive_failures"
    n_succ = sum(g.label for g in grasps)
    rnd = RoundRecord(name, seed, round_id, config.name, sseed, n_placed, len(grasps), n_succ, end)
    return rnd, grasps


def _parse_done(out_dir: Path, resume: bool, setting: str) -> set[tuple[str, int, int]]:
    gpath, rpath, apath = out_dir / "grasps.csv", out_dir / "rounds.csv", out_dir / "arm.csv"
    if not resume:
        for p in (gpath, rpath, apath):
            if p.exists():
                p.unlink()
        return set()
    rows_done = read_round_log(rpath) if rpath.exists() else []
    other = sorted({r.scene for r in rows_done} - {setting})
    if other:
        raise ValueError(
            f"{rpath} holds rounds of setting(s) {other}, not {setting!r}: use another out_dir or resume=False"
        )
    done = {(r.planner, r.seed, r.round_id) for r in rows_done}
    if gpath.exists():
        # Grasp rows of a round whose round row never landed (interrupted run) are dropped: it is re-run.
        rows = read_grasp_log(gpath)
        keep = [g for g in rows if (g.planner, g.seed, g.round_id) in done]
        if len(keep) != len(rows):
            if keep:
                write_csv(gpath, keep)
            else:
                gpath.unlink()
    if apath.exists():
        from bayesgrasp.benchmark.arm_execution import ArmAttemptRecord

        rows = read_log(apath, ArmAttemptRecord)
        keep = [a for a in rows if (a.planner, a.seed, a.round_id) in done]
        if len(keep) != len(rows):
            if keep:
                write_csv(apath, keep)
            else:
                apath.unlink()
    return done


def run_benchmark(
    make_planner: Callable[[int], Planner],
    config: RoundConfig,
    seeds: Iterable[int],
    n_rounds: int,
    out_dir: str | os.PathLike[str],
    *,
    name: str | None = None,
    resume: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, PlannerSummary]:
    """Run ``n_rounds`` rounds per seed, appending to the logs in ``out_dir``; return the summaries.

    Args:
        make_planner: ``round_seed -> planner``, called once per round, so a
            stochastic planner is seeded per round and a resumed run replays
            exactly what a fresh one would (return a shared instance for a
            deterministic planner).
        config: benchmark settings.
        seeds: benchmark seeds (GIGA: 0..4).
        n_rounds: rounds per seed (protocol: 100).
        out_dir: folder of ``grasps.csv``, ``rounds.csv`` and ``summary.md``.
        name: planner name in the logs (default: the planner's own).
        resume: skip rounds already in ``rounds.csv`` (False starts afresh).
        progress: called as ``progress(rounds_done, rounds_total)`` after each round.

    Returns:
        :func:`~bayesgrasp.benchmark.metrics.summarize` of the whole log, per planner.
    """
    seeds = [int(s) for s in seeds]
    if isinstance(n_rounds, bool) or not isinstance(n_rounds, int) or n_rounds < 1:
        raise ValueError(f"n_rounds must be an int >= 1, got {n_rounds!r}")
    if not callable(make_planner):
        raise TypeError("make_planner must be callable: round_seed -> planner")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = _parse_done(out, resume, config.name)
    from bayesgrasp.sim import get_object_set

    objects = get_object_set(config.object_set)
    total = len(seeds) * n_rounds
    count = 0
    for seed in seeds:
        for round_id in range(n_rounds):
            planner = make_planner(_derive(scene_seed(seed, round_id), 2))
            label = planner_name(planner) if name is None else name
            if (label, seed, round_id) not in done:
                arm_rows: list = []
                rnd, grasps = run_round(planner, config, seed, round_id, name=label, object_set=objects,
                                        arm_records=arm_rows)
                if arm_rows:
                    from bayesgrasp.benchmark.arm_execution import ArmAttemptRecord

                    append_csv(out / "arm.csv", arm_rows, ArmAttemptRecord)
                if grasps:
                    append_csv(out / "grasps.csv", grasps, GraspRecord)
                append_csv(out / "rounds.csv", [rnd], RoundRecord)
            count += 1
            if progress is not None:
                progress(count, total)
    grasp_rows = read_grasp_log(out / "grasps.csv") if (out / "grasps.csv").exists() else []
    round_rows = read_round_log(out / "rounds.csv")
    if round_rows and all(r.end_reason == "nothing_placed" for r in round_rows):
        raise ValueError(
            f"object set {config.object_set!r}: no object could be placed in any of the {len(round_rows)} "
            f"rounds in {out} (each overlapped or left the workspace): check the set's sizes, scales and meshes"
        )
    summaries = summarize(grasp_rows, round_rows)
    (out / "summary.md").write_text(
        f"Clutter removal, {config.name}, {config.n_objects} objects, set {config.object_set}\n\n"
        + markdown_table(summaries.values())
    )
    return summaries
