"""The lift test: execute one grasp in simulation and label it, exiting early when certain.

Execution (the clutter benchmark's protocol, see
``/work/shared/docs/clutter-protocol.md``): spawn the open hand
``pregrasp_distance`` (5 cm) back along the grasp frame's -z; contact at spawn
is a failure.  Approach in 2 mm waypoints at 0.1 m/s; contact on the approach
(checked after every step) is a failure when ``abort_on_contact`` (data
generation) and otherwise stops the approach (evaluation).  Close for 0.5 s with the finger effort; retreat
0.1 m, straight up if the approach is more than 60 deg from vertical, else back
along -approach.  Success: the hand touches an object and the opening is above
the gripper's ``min_width`` (8 mm) after the retreat.

Early exits (``early_exit=True``) decide trials whose outcome is certain
before any step, with collision queries (``getClosestPoints``, which, unlike
contact points, work right after a move):

1. the hand at the pre-grasp pose overlaps anything -> ``collision_at_spawn``
   (checked in both modes: it is the protocol's definition);
2. the hand penetrates anything by more than ``overlap_tolerance`` (0.5 mm)
   along the approach, at the pre-grasp + k cm and at the grasp pose queried
   ``grasp_query_offset`` (1.5 mm) short of it (the constraint-driven hand
   stops 1.39 mm short) -> ``contact_on_approach`` when aborting on contact;
3. nothing lies within ``closing_box_margin`` (3 mm) of the gripper's closing
   box at the grasp pose and the approach is free -> ``closed_on_nothing``.

Objects that blow up (non-finite poses, speeds above the bounds) make the
trial invalid (``valid=False``, reason ``physics_unstable``), never a success.
Every simulated trial starts from a saved state with PyBullet's contact
caches flushed, and restores the state afterwards, so a trial's outcome does
not depend on the trials before it (bit-exact) and the world is left as found.
The state is saved once and reused while the world is unchanged.

Checked against full simulation (Panda hand) on 12 packed scenes of
``random_urdfs`` objects (train and test sets, scene seeds 100-105, 720
grasps x 2 contact modes: uniform, top-down on objects, jittered): all 517
trials decided by the approach or closing-box queries agreed with full
simulation in label and in reason (``tests/sim/test_lift.py`` repeats this on
other scenes under ``-m slow``; 288 three-finger trials agreed too).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pybullet

from bayesgrasp.geometry.transforms import check_transform, translation
from bayesgrasp.sim.gripper import Gripper
from bayesgrasp.sim.world import World

#: Every reason a :class:`LiftResult` can give.
REASONS = (
    "collision_at_spawn",
    "contact_on_approach",
    "closed_on_nothing",
    "slipped",
    "success",
    "physics_unstable",
)


@dataclass(frozen=True)
class LiftConfig:
    """Parameters of the lift test (defaults: the clutter protocol and tuned early exits).

    Attributes:
        pregrasp_distance: spawn distance back along -z of the grasp, m.
        approach_step: approach waypoint spacing, m.
        approach_speed: approach speed, m/s.
        close_time: time the fingers close for, s.
        lift_distance: retreat distance, m.
        lift_step / lift_speed: retreat waypoint spacing (m) and speed (m/s).
        vertical_threshold: approaches more than this from vertical (rad)
            retreat straight up; others back along -approach.
        contact_tolerance: a contact point counts when its distance is at
            most this, m.
        grasp_query_offset: the early exit queries the hand this far short
            of the grasp (along -z), m.
        overlap_tolerance: the approach queries count a body as hit only
            when the hand penetrates it deeper than this, m (grazing contacts
            of < 0.1 mm were seen to go either way in full simulation).
        sweep_step: spacing of the extra approach queries, m.
        closing_box_margin: anything within this of the closing box counts
            as between the fingers, m.
        max_linear_speed / max_angular_speed: bodies faster than this
            (m/s, rad/s) mark the physics as unstable.
        close_settle_steps: 0 closes for the whole ``close_time``; k > 0
            ends the closing once every finger joint has moved slower than
            ``close_settle_speed`` (m/s or rad/s) for k consecutive steps,
            after at least ``min_close_time`` (s).
        success_clearance: None lifts the whole ``lift_distance``; a height
            (m) declares success once the held object has risen this far
            above where it started, touches nothing but the hand, and has
            done so for ``success_hold_waypoints`` consecutive retreat
            waypoints, with the opening above ``min_width``.
        early_slip: end the retreat as ``slipped`` as soon as the opening
            falls to ``min_width`` (position-driven fingers never reopen).

    :data:`FAST_LIFT` sets three of these; its label agreement with the full
    test is measured in ``benchmarks/bench_lift_fast.py`` (docs/BENCHMARKS.md, section 11.1).
    """

    pregrasp_distance: float = 0.05
    approach_step: float = 0.002
    approach_speed: float = 0.1
    close_time: float = 0.5
    lift_distance: float = 0.1
    lift_step: float = 0.002
    lift_speed: float = 0.1
    vertical_threshold: float = math.radians(60.0)
    contact_tolerance: float = 0.0
    grasp_query_offset: float = 0.0015
    overlap_tolerance: float = 0.0005
    sweep_step: float = 0.01
    closing_box_margin: float = 0.003
    max_linear_speed: float = 5.0
    max_angular_speed: float = 100.0
    close_settle_steps: int = 0
    close_settle_speed: float = 0.002
    min_close_time: float = 0.1
    success_clearance: float | None = None
    success_hold_waypoints: int = 2
    early_slip: bool = False

    def __post_init__(self) -> None:
        for name in ("pregrasp_distance", "approach_step", "approach_speed", "close_time", "lift_distance",
                     "lift_step", "lift_speed", "vertical_threshold", "sweep_step", "max_linear_speed",
                     "max_angular_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("contact_tolerance", "grasp_query_offset", "overlap_tolerance", "closing_box_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        for name in ("close_settle_steps", "success_hold_waypoints"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "close_settle_steps" else 1):
                raise ValueError(f"{name} must be an int >= {0 if name == 'close_settle_steps' else 1}, got {v!r}")
        for name in ("close_settle_speed", "min_close_time"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if self.success_clearance is not None and not (
                math.isfinite(self.success_clearance) and 0 < self.success_clearance <= self.lift_distance):
            raise ValueError(f"success_clearance must be None or in (0, lift_distance], got {self.success_clearance!r}")


#: The fast lift test for data generation: closing ends when the fingers stop,
#: success once the object is held 4 cm clear of where it lay (two waypoints in a
#: row), a slip as soon as the fingers close through.  Chosen on train-set scenes
#: (seeds 0-79: settling alone agreed on 300 of 300 labels, 2 cm clearance on 297,
#: skipping a free approach (tried, then removed) on only 266); the agreement with
#: :class:`LiftConfig` () on test-set scenes is in docs/BENCHMARKS.md, section 11.1.
FAST_LIFT = LiftConfig(close_settle_steps=8, success_clearance=0.04, early_slip=True)


@dataclass(frozen=True)
class LiftResult:
    """Outcome of one lift test.

    Attributes:
        label: True iff the grasp succeeded (never True when not ``valid``).
        width: opening after the last phase run, m (the open width for trials
            decided without stepping).
        reason: one of :data:`REASONS`.
        n_steps: physics steps simulated (0 for early exits).
        time_s: wall-clock seconds the trial took.
        valid: False when the physics blew up (reason ``physics_unstable``).
        object_id: the object held on success (else the first body hit, if any, or None).
        early_exit: True when decided by the queries, without stepping.
    """

    label: bool
    width: float
    reason: str
    n_steps: int
    time_s: float
    valid: bool = True
    object_id: int | None = None
    early_exit: bool = False


class _Unstable(Exception):
    pass


def _waypoint_steps(step: float, speed: float, dt: float) -> int:
    # VGN-style: whole steps per waypoint (0.002 m at 0.1 m/s, 1/240 s -> 4).
    return max(1, int(step / speed / dt + 1e-9))


def lift_test(
    world: World,
    gripper: Gripper,
    T_world_grasp: np.ndarray,
    *,
    grasp_type: str | None = None,
    finger_force: float | None = None,
    abort_on_contact: bool = True,
    early_exit: bool = True,
    restore: bool = True,
    config: LiftConfig | None = None,
) -> LiftResult:
    """Execute the grasp ``T_world_grasp`` (4, 4, grasp frame in the world) and label it.

    Args:
        world: the scene (objects settled).
        gripper: a hand loaded into ``world`` (:class:`~bayesgrasp.sim.gripper.Gripper`).
        T_world_grasp: (4, 4) rigid transform of the gripper's grasp frame.
        grasp_type: one of ``gripper.spec.grasp_types`` (None = the default).
        finger_force: closing effort per finger joint (N or N m; None = the
            spec's default); the scene's finger-torque latent goes here.
        abort_on_contact: contact on the approach is a failure (data
            generation); False lets the approach stop there and close (evaluation).
        early_exit: decide certain outcomes by collision queries, without stepping.
        restore: restore the world to its state before the trial (True);
            False leaves the hand (and a lifted object) where the trial ended.
        config: execution and early-exit parameters.

    Returns:
        A :class:`LiftResult`.
    """
    t0 = time.perf_counter()
    if not isinstance(world, World):
        raise TypeError(f"world must be a bayesgrasp.sim.world.World, got {type(world).__name__}")
    if not isinstance(gripper, Gripper):
        raise TypeError(
            f"gripper must be a loaded bayesgrasp.sim.gripper.Gripper (load it once with "
            f"Gripper(world, spec)), got {type(gripper).__name__}"
        )
    if gripper.world is not world:
        raise ValueError("gripper was loaded into a different world")
    if config is None:
        config = LiftConfig()
    if not isinstance(config, LiftConfig):
        raise TypeError(f"config must be a LiftConfig, got {type(config).__name__}")
    T = check_transform(T_world_grasp, "T_world_grasp")
    spec = gripper.spec
    gt = spec.check_grasp_type(grasp_type)
    if finger_force is not None and not (math.isfinite(finger_force) and finger_force > 0):
        raise ValueError(f"finger_force must be finite and > 0, got {finger_force!r}")

    c = world.client
    n_bodies = pybullet.getNumBodies(physicsClientId=c)
    everything = [pybullet.getBodyUniqueId(i, physicsClientId=c) for i in range(n_bodies)]
    others = [b for b in everything if b != gripper.body]
    objects = world.bodies
    T_pre = T @ translation((0.0, 0.0, -config.pregrasp_distance))

    def done(reason: str, n_steps: int, width: float, object_id: int | None = None, *,
             valid: bool = True, early: bool = False) -> LiftResult:
        return LiftResult(
            label=(reason == "success"), width=float(width), reason=reason, n_steps=n_steps,
            time_s=time.perf_counter() - t0, valid=valid, object_id=object_id, early_exit=early,
        )

    gripper._place_open(T_pre, gt)
    aabb_pre = gripper.aabb()
    hit = gripper._overlapping(gripper.candidates(*aabb_pre, others), 0.0)
    if hit:
        gripper.park()
        return done("collision_at_spawn", 0, spec.max_opening, hit[0], early=True)

    if early_exit:
        decided = _early_exit(gripper, T, others, gt, abort_on_contact, config, aabb_pre)
        gripper.park()
        if decided is not None:
            reason, body = decided
            return done(reason, 0, spec.max_opening, body, early=True)

    gripper.park()
    state = _trial_state(world, gripper, others)
    n_steps = 0
    try:
        gripper.reset(T_pre, gt)
        dt = world.config.time_step

        def run(k: int, watch_contacts: bool = False) -> list[int]:
            nonlocal n_steps
            for _ in range(k):
                gripper.control_step()
                pybullet.stepSimulation(physicsClientId=c)
                n_steps += 1
                # Every step, not every waypoint: a light object knocked by the
                # hand can be clear again within a waypoint's 4 steps.
                touched = gripper.contacts(config.contact_tolerance) if watch_contacts else []
                if touched:
                    _check_stable(c, objects + [gripper.body], config)
                    return touched
            _check_stable(c, objects + [gripper.body], config)
            return []

        try:
            # Approach.
            k = _waypoint_steps(config.approach_step, config.approach_speed, dt)
            n_wp = max(1, int(round(config.pregrasp_distance / config.approach_step)))
            for i in range(1, n_wp + 1):
                gripper.move_to(T_pre @ translation((0.0, 0.0, config.pregrasp_distance * i / n_wp)))
                touched = run(k, watch_contacts=True)
                if touched:
                    if abort_on_contact:
                        return done("contact_on_approach", n_steps, gripper.width(), touched[0])
                    break
            # Close.
            gripper.close(finger_force)
            n_close = max(1, int(round(config.close_time / dt)))
            if config.close_settle_steps:
                n_min = int(round(config.min_close_time / dt))
                still, j = 0, 0
                while j < n_close:
                    run(1)
                    j += 1
                    still = still + 1 if gripper.finger_speed() < config.close_settle_speed else 0
                    if j >= n_min and still >= config.close_settle_steps:
                        break
            else:
                run(n_close)
            width = gripper.width()
            if width <= spec.min_width:
                return done("closed_on_nothing", n_steps, width)
            # Retreat.
            approach = T[:3, 2]
            from_vertical = math.acos(float(np.clip(-approach[2], -1.0, 1.0)))
            direction = np.array([0.0, 0.0, 1.0]) if from_vertical > config.vertical_threshold else -approach
            T_start = gripper.grasp_pose()
            k = _waypoint_steps(config.lift_step, config.lift_speed, dt)
            n_wp = max(1, int(round(config.lift_distance / config.lift_step)))
            z0 = {b: pybullet.getAABB(b, physicsClientId=c)[0][2] for b in objects} \
                if config.success_clearance is not None else {}
            clear = 0
            for i in range(1, n_wp + 1):
                gripper.move_to(translation(direction * config.lift_distance * i / n_wp) @ T_start)
                run(k)
                if config.early_slip or config.success_clearance is not None:
                    width = gripper.width()
                    if width <= spec.min_width:
                        if config.early_slip:
                            return done("slipped", n_steps, width)
                        clear = 0
                        continue
                if config.success_clearance is not None:
                    held = _held_clear(c, gripper.body, objects, z0, config.success_clearance, config.contact_tolerance)
                    clear = clear + 1 if held is not None else 0
                    if clear >= config.success_hold_waypoints:
                        return done("success", n_steps, width, held)
            width = gripper.width()
            held = [b for b in gripper.contacts(config.contact_tolerance) if b in objects]
            if held and width > spec.min_width:
                return done("success", n_steps, width, _most_contacts(c, gripper.body, held))
            return done("slipped", n_steps, width)
        except _Unstable:
            return done("physics_unstable", n_steps, float("nan"), valid=False)
    finally:
        if restore:
            world.restore_state(state)
        # The restored (or final) configuration is not the open hand the next
        # placement may assume: force a full reset then.
        gripper._open = False


def _early_exit(
    gripper: Gripper, T: np.ndarray, others: list[int], grasp_type: str, abort_on_contact: bool,
    config: LiftConfig, aabb_pre: tuple[np.ndarray, np.ndarray],
) -> tuple[str, int | None] | None:
    """``(reason, body)`` when the outcome is certain without simulating, else None."""
    # The approach ends just short of the grasp (the driven hand stops ~1.4 mm short).
    end = config.pregrasp_distance - config.grasp_query_offset
    gripper._place_open(T @ translation((0.0, 0.0, -config.grasp_query_offset)), grasp_type)
    lo, hi = gripper.aabb()
    # A translating hand's AABB stays inside the union of its end AABBs: only
    # bodies overlapping that union can be hit anywhere along the approach.
    near = gripper.candidates(np.minimum(lo, aabb_pre[0]), np.maximum(hi, aabb_pre[1]), others)
    tol = -config.overlap_tolerance
    hit = gripper._overlapping(near, tol) if near else []
    if near and not hit:
        for s in np.arange(config.sweep_step, end, config.sweep_step):
            gripper._place_open(T @ translation((0.0, 0.0, float(s) - config.pregrasp_distance)), grasp_type)
            hit = gripper._overlapping(near, tol)
            if hit:
                break
    if hit:
        # Contact on the approach is certain; it only decides the trial when it aborts.
        return ("contact_on_approach", hit[0]) if abort_on_contact else None
    if not gripper._box_occupied(T, others, config.closing_box_margin, grasp_type):
        return ("closed_on_nothing", None)
    return None


def _held_clear(client: int, hand: int, objects: list[int], z0: dict[int, float], clearance: float,
                tolerance: float) -> int | None:
    """The object the hand holds clear of everything else, risen ``clearance`` above its start, or None."""
    touched = {int(p[2]) for p in pybullet.getContactPoints(bodyA=hand, physicsClientId=client)
               if p[8] <= tolerance} & set(objects)
    if not touched:
        return None
    b = _most_contacts(client, hand, sorted(touched))
    if pybullet.getAABB(b, physicsClientId=client)[0][2] - z0[b] < clearance:
        return None
    for p in pybullet.getContactPoints(bodyA=b, physicsClientId=client):
        if int(p[2]) != hand and p[8] <= tolerance:
            return None
    return b


def _fingerprint(client: int, bodies: list[int]) -> tuple:
    out = []
    for b in bodies:
        out.append((b, pybullet.getBasePositionAndOrientation(b, physicsClientId=client),
                    pybullet.getBaseVelocity(b, physicsClientId=client)))
    return tuple(out)


def _trial_state(world: World, gripper: Gripper, others: list[int]) -> int:
    """A saved state equal to the world now (hand parked), restored so the trial starts from it.

    saveState costs 2-14 ms, restoreState ~0.1 ms: the state is saved once
    and reused while the world (every body's pose and velocity) is unchanged,
    which is the case between restored trials on one scene.  Restoring it
    before each trial also resets PyBullet's contact caches, so a trial never
    depends on the trials before it.
    """
    fp = _fingerprint(world.client, others)
    saved = gripper._saved_state
    gripper._saved_state = None
    state = None
    if saved is not None:
        try:
            if saved[0] == fp:
                state = saved[1]
            else:
                world.remove_state(saved[1])
        except ValueError:
            pass  # the state was freed or the bodies changed: save afresh
    if state is None:
        state = world.save_state()
    _clear_contact_caches(world.client, others + [gripper.body])
    world.restore_state(state)
    gripper._saved_state = (fp, state)
    return state


#: Collision-detection passes that flush the broad phase (it drops ~10 % of stale pairs a pass).
_FLUSH_PASSES = 40


def _clear_contact_caches(client: int, bodies: list[int]) -> None:
    """Drop every broad-phase pair and contact manifold, so no trial inherits solver state.

    restoreState restores poses and velocities, and the cached contact points
    of manifolds that still exist; but pairs and manifolds made since persist,
    and their order and warm-start impulses change the solver's result after
    different trials (~0.04 % of labels flip).  Moving the bodies 1 km apart
    (the table is a 200 m slab) and running collision detection until the
    broad phase has dropped every pair frees all manifolds; the caller then
    restores the state, and every trial starts from the same empty caches,
    whose pairs PyBullet re-creates in sorted order (deterministicOverlappingPairs).
    """
    for i, b in enumerate(bodies):
        pybullet.resetBasePositionAndOrientation(b, [1000.0 * (i + 1), -1000.0 * (i + 1), 1000.0], [0, 0, 0, 1],
                                                 physicsClientId=client)
    for _ in range(_FLUSH_PASSES):
        pybullet.performCollisionDetection(physicsClientId=client)


def _check_stable(client: int, bodies: list[int], config: LiftConfig) -> None:
    # Plain floats: this runs after every waypoint, numpy's overhead would show.
    v2, w2 = config.max_linear_speed ** 2, config.max_angular_speed ** 2
    for b in bodies:
        pos, quat = pybullet.getBasePositionAndOrientation(b, physicsClientId=client)
        lin, ang = pybullet.getBaseVelocity(b, physicsClientId=client)
        if not all(math.isfinite(x) for x in (*pos, *quat, *lin, *ang)):
            raise _Unstable
        if lin[0] ** 2 + lin[1] ** 2 + lin[2] ** 2 > v2 or ang[0] ** 2 + ang[1] ** 2 + ang[2] ** 2 > w2:
            raise _Unstable


def _most_contacts(client: int, hand: int, bodies: list[int]) -> int:
    counts = {b: len(pybullet.getContactPoints(bodyA=hand, bodyB=b, physicsClientId=client)) for b in bodies}
    return max(bodies, key=lambda b: (counts[b], -b))
