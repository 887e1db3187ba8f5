"""The benchmark's arm mode: each grasp attempt executed through an arm, failures split by cause.

With ``RoundConfig(arm="panda" | "ur5")`` a round loads the arm (with the Panda hand on its
flange) beside the workspace, and each attempt (:func:`attempt_with_arm`):

1. takes the planner's ranked grasps and finds the first the arm can execute
   (:func:`~bayesgrasp.planning.motion.first_reachable`: IK-unreachable grasps skipped, a failed
   motion moves on to the next grasp, at most 3 replans), collision checking against the
   simulated scene;
2. executes it (:func:`~bayesgrasp.sim.arm_grasp.execute_grasp`: joint trajectories followed by
   position control, labelled by the lift test's criteria), then sends the arm home
   (teleported: the way back is not simulated) and lets the scene settle.

An attempt whose every grasp is out of reach or has no path counts as a failed attempt
(``grasps.csv`` reason ``unreachable`` or ``no_path``; nothing moves, so the next observation
sees the same scene), so GSR and DR include planning failures; ``arm.csv`` holds one
:class:`ArmAttemptRecord` per attempt with the outcome class (``success``, ``grasp_failed``,
``unreachable``, ``no_path``) and the motion-planning and motion times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayesgrasp.benchmark.planner import Grasp, PlannerOutput

__all__ = ["ARM_OUTCOMES", "ArmAttempt", "ArmAttemptRecord", "arm_summary_table", "attempt_with_arm", "load_arm"]

#: Outcome classes of an arm attempt.
ARM_OUTCOMES = ("success", "grasp_failed", "unreachable", "no_path")


@dataclass(frozen=True)
class ArmAttemptRecord:
    """One arm attempt (a row of ``arm.csv``).

    ``grasp_rank``: index of the executed grasp in the planner's ranking (-1: none);
    ``n_candidates``: grasps the planner ranked; ``n_skipped``: skipped by IK; ``n_replans``:
    motions that failed after IK; times in seconds (``motion_time_s`` is simulated time).
    """

    planner: str
    seed: int
    round_id: int
    attempt: int
    outcome: str
    reason: str
    grasp_rank: int
    n_candidates: int
    n_skipped: int
    n_replans: int
    motion_planning_time_s: float
    path_time_s: float
    motion_time_s: float
    execution_wall_s: float


@dataclass(frozen=True)
class ArmAttempt:
    """What :func:`attempt_with_arm` did: the grasp executed (or the best one), its label and log row."""

    grasp: Grasp
    T_world_grasp: np.ndarray
    label: int
    reason: str
    object_id: int | None
    record: ArmAttemptRecord


def load_arm(world: object, name: str) -> object:
    """Load the shipped arm ``name`` with the Panda hand into ``world``; returns its motion planner."""
    from bayesgrasp.planning.motion import MotionPlanner
    from bayesgrasp.sim.arm import Arm, get_arm
    from bayesgrasp.sim.gripper import PandaHand

    return MotionPlanner(Arm(world, get_arm(name), PandaHand()))


def attempt_with_arm(
    motion_planner: object,
    out: PlannerOutput,
    *,
    seed: int,
    name: str,
    bench_seed: int,
    round_id: int,
    attempt: int,
    max_replans: int = 3,
) -> ArmAttempt:
    """Plan and execute one attempt of ``out``'s ranked grasps through the arm (see the module docstring).

    Args:
        motion_planner: a :class:`~bayesgrasp.planning.motion.MotionPlanner` (from :func:`load_arm`).
        out: the planner's ranked grasps (non-empty).
        seed: seeds IK restarts and OMPL for this attempt.
        name, bench_seed, round_id, attempt: the log row's keys.
        max_replans: failed motions allowed after the first.
    """
    from bayesgrasp.planning.motion import first_reachable
    from bayesgrasp.sim.arm_grasp import execute_grasp

    if not len(out):
        raise ValueError("out holds no grasp: an attempt needs at least one")
    arm = motion_planner.arm
    poses = [g.T_world_grasp for g in out.grasps]
    index, motion, log = first_reachable(motion_planner, poses, seed=seed, max_replans=max_replans)
    path_time = sum(f.planning_time_s for _, f in log.tried if f is not None and f.reason == "no_path")
    if motion is None:
        failures = [f for _, f in log.tried if f is not None]
        outcome = "no_path" if any(f.reason == "no_path" for f in failures) else "unreachable"
        detail = "; ".join(f"rank {i}: {f.reason} ({f.detail})" for i, f in log.tried if f is not None) \
            or f"no IK solution for any of {len(poses)} grasps"
        rec = ArmAttemptRecord(name, bench_seed, round_id, attempt, outcome, detail, -1, len(poses),
                               len(log.skipped_unreachable), log.n_replans, log.planning_time_s, path_time,
                               0.0, 0.0)
        return ArmAttempt(out.best, poses[0], 0, outcome, None, rec)
    result = execute_grasp(arm, motion.transit, motion.approach, motion.retreat,
                           cartesian_step=motion_planner.config.cartesian_step)
    success = bool(result.label) and result.object_id in arm.world.bodies
    if success:
        arm.world.remove_body(result.object_id)
    arm.home()
    arm.world.settle()
    reason = result.reason if success or result.reason != "success" else "object_not_held"
    rec = ArmAttemptRecord(name, bench_seed, round_id, attempt, "success" if success else "grasp_failed", reason,
                           int(index), len(poses), len(log.skipped_unreachable), log.n_replans,
                           log.planning_time_s, path_time + motion.path_time_s, result.motion_time_s,
                           result.wall_time_s)
    return ArmAttempt(out.grasps[index], motion.T_world_grasp, int(success), reason,
                      result.object_id if success else None, rec)


def arm_summary_table(rows: list[ArmAttemptRecord]) -> str:
    """A Markdown table per planner: attempts, the outcome split, median motion-planning / path / motion times."""
    lines = ["| planner | attempts | success | grasp failed | unreachable | no path | motion planning (median, s) "
             "| path (median, s) | motion (median, simulated s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for planner in sorted({r.planner for r in rows}):
        mine = [r for r in rows if r.planner == planner]
        count = {o: sum(r.outcome == o for r in mine) for o in ARM_OUTCOMES}
        executed = [r for r in mine if r.outcome in ("success", "grasp_failed")]

        def med(vals: list[float]) -> str:
            return f"{float(np.median(vals)):.3g}" if vals else "-"

        lines.append(
            f"| {planner} | {len(mine)} | {count['success']} | {count['grasp_failed']} | {count['unreachable']} "
            f"| {count['no_path']} | {med([r.motion_planning_time_s for r in mine])} "
            f"| {med([r.path_time_s for r in executed])} | {med([r.motion_time_s for r in executed])} |"
        )
    return "\n".join(lines) + "\n"
