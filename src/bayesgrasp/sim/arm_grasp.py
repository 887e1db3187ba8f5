"""Execute a grasp through an arm: joint trajectories followed by the simulator's position control.

:func:`execute_grasp` plays a planned motion (``transit`` to the pre-grasp, ``approach`` to the
grasp, ``retreat`` away, each an (N, n) joint path; see
:mod:`bayesgrasp.planning.motion`) on an :class:`~bayesgrasp.sim.arm.Arm` and labels the grasp
with the lift test's criteria, so arm and free-hand results compare:

- transit at the arm's joint speed; the approach and retreat waypoints at the lift test's
  Cartesian speed (0.1 m/s: ``cartesian_step / 0.1`` s per waypoint);
- the approach stops where the hand first touches anything (the benchmark's evaluation mode);
- the fingers close for ``close_time`` (0.5 s) with the finger force;
- ``closed_on_nothing`` when the opening is at most the hand's ``min_width`` after closing,
  ``success`` when the hand touches an object and the opening is above ``min_width`` after the
  retreat, else ``slipped``; non-finite or runaway object motion -> ``physics_unstable``.

The world is not restored: the arm is left at the end of the retreat (call
:meth:`~bayesgrasp.sim.arm.Arm.home` before the next motion).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet

from bayesgrasp.sim.arm import Arm

__all__ = ["ArmGraspResult", "execute_grasp"]

#: Speed of the straight approach and retreat, m/s (the lift test's).
CARTESIAN_SPEED = 0.1


@dataclass(frozen=True)
class ArmGraspResult:
    """Outcome of :func:`execute_grasp`.

    Attributes:
        label: 1 = success.
        reason: ``"success"``, ``"closed_on_nothing"``, ``"slipped"`` or ``"physics_unstable"``.
        width: opening at the end, metres.
        object_id: body held (success) or None.
        n_steps: simulation steps.
        motion_time_s: simulated time of the executed motion, seconds.
        wall_time_s: wall-clock time of the execution, seconds.
    """

    label: int
    reason: str
    width: float
    object_id: int | None
    n_steps: int
    motion_time_s: float
    wall_time_s: float


def _stable(client: int, bodies: list[int]) -> bool:
    for b in bodies:
        pos, quat = pybullet.getBasePositionAndOrientation(b, physicsClientId=client)
        lin, ang = pybullet.getBaseVelocity(b, physicsClientId=client)
        vals = (*pos, *quat, *lin, *ang)
        if not all(math.isfinite(v) for v in vals) or sum(v * v for v in lin) > 25.0 or sum(v * v for v in ang) > 1e4:
            return False
    return True


def execute_grasp(
    arm: Arm,
    transit: np.ndarray,
    approach: np.ndarray,
    retreat: np.ndarray,
    *,
    cartesian_step: float = 0.005,
    finger_force: float | None = None,
    close_time: float = 0.5,
    on_step: Callable[[], None] | None = None,
) -> ArmGraspResult:
    """Execute a planned grasp motion on ``arm`` and label it (see the module docstring).

    Args:
        arm: the arm with its hand, at ``transit[0]``.
        transit: (N, n) joint path to the pre-grasp.
        approach: (M, n) straight approach, pre-grasp -> grasp.
        retreat: (K, n) straight retreat from the grasp.
        cartesian_step: spacing of the approach and retreat waypoints, metres.
        finger_force: closing effort (None = the hand's default).
        close_time: closing time, seconds.
        on_step: called after every simulation step (e.g. to record frames).
    """
    t0 = time.perf_counter()
    n = len(arm.joints)
    for name, P in (("transit", transit), ("approach", approach), ("retreat", retreat)):
        P = np.asarray(P)
        if P.ndim != 2 or P.shape[1] != n or len(P) < 1 or not np.isfinite(P).all():
            raise ValueError(f"{name} must be a finite (N, {n}) joint path, got shape {P.shape}")
    for name, v in (("cartesian_step", cartesian_step), ("close_time", close_time)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    world, hand, c = arm.world, arm.hand, arm.client
    objects = world.bodies
    dt = world.config.time_step
    seg = cartesian_step / CARTESIAN_SPEED
    steps = 0

    def done(label: int, reason: str, width: float, body: int | None = None) -> ArmGraspResult:
        return ArmGraspResult(label, reason, width, body, steps, steps * dt, time.perf_counter() - t0)

    if len(transit) > 1:
        steps += arm.follow(np.asarray(transit), step_hook=on_step)[0]
    if len(approach) > 1:
        k, _ = arm.follow(np.asarray(approach), segment_time=seg, stop_on_contact=True, step_hook=on_step)
        steps += k
    if not _stable(c, objects):
        return done(0, "physics_unstable", float("nan"))
    hand.close(finger_force)
    for _ in range(max(1, int(round(close_time / dt)))):
        hand.control_step()
        pybullet.stepSimulation(physicsClientId=c)
        steps += 1
        if on_step is not None:
            on_step()
    width = hand.width()
    if width <= hand.spec.min_width:
        return done(0, "closed_on_nothing", width)
    # Hold the grasp configuration the arm reached (the approach may have stopped short).
    q_now = arm.joint_values()
    up = np.asarray(retreat, dtype=np.float64).copy()
    up = up - up[0] + q_now if len(up) else up
    if len(up) > 1:
        steps += arm.follow(up, segment_time=seg, step_hook=on_step)[0]
    if not _stable(c, objects):
        return done(0, "physics_unstable", float("nan"))
    width = hand.width()
    held = [b for b in hand.contacts() if b in objects]
    if held and width > hand.spec.min_width:
        counts = {b: len(pybullet.getContactPoints(bodyA=hand.body, bodyB=b, physicsClientId=c)) for b in held}
        return done(1, "success", width, max(held, key=lambda b: (counts[b], -b)))
    return done(0, "slipped", width)
