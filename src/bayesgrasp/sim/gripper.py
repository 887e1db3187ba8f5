"""Grippers as configuration, and a loaded hand that the lift test drives.

A gripper is a :class:`GripperSpec`: a URDF, the TCP offset ``T_flange_tcp``
(flange = the URDF's root link frame, TCP = the *grasp frame*), the maximum
opening, the finger depth, the closing controller, its grasp types and, per
grasp type, the *closing box*: a box in the grasp frame covering the region the
fingers sweep while closing (the lift test's "anything between the fingers?"
check).  Two grippers ship (frames drawn in ``docs/grippers.md``):

- :class:`PandaHand`: the Franka Panda hand from the ``pybullet_data`` meshes,
  matching the clutter benchmark's hand: opening 0.08 m, finger depth 0.05 m,
  grasp frame at the palm centre between the finger bases, +z = approach,
  y = closing axis, fingertips at z = +0.05.  Parallel-jaw controller.
- :class:`ThreeFingerHand`: an underactuated three-finger hand in the spirit
  of the Robotiq 3-finger gripper (the seed's Ch. 7), built from boxes, with
  grasp types ``"basic"``, ``"wide"`` and ``"pinch"`` (the spread of fingers
  B and C, opposite the thumb).  Each finger closes its proximal joint under
  a torque limit until that finger touches something (or the joint reaches
  its limit), then its distal joint.

A :class:`Gripper` is one hand loaded into a :class:`~bayesgrasp.sim.world.World`
(role ``"gripper"``): it is loaded once and reset between trials, because
loading a hand costs ~9 ms and a reset well under 1 ms.  It floats freely,
held by a fixed world constraint of limited force (300 N) whose target the
lift test moves; while unused it is parked far above the workspace.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pybullet
import pybullet_data

from bayesgrasp.geometry.hand import (
    PANDA_FINGER_BASE_Z,
    PANDA_FINGER_DEPTH,
    PANDA_FINGER_HALF_WIDTH,
    PANDA_FINGER_LENGTH,
    PANDA_MAX_OPENING,
    PANDA_PALM_Z,
)
from bayesgrasp.geometry.transforms import check_transform, invert_transform, matrix_to_quat_xyzw_np, translation
from bayesgrasp.sim.world import World

#: Controllers a :class:`GripperSpec` may name.
CONTROLLERS = ("parallel_jaw", "underactuated")

#: How a parallel jaw closes (:attr:`GripperSpec.closing`): ``"position"`` drives both finger
#: joints by position control towards 0 under the finger force, as the clutter benchmark's
#: reference simulator (VGN) does; ``"velocity"`` drives them at -0.1 m/s under the same
#: force limit (bayesgrasp <= 0.1's lift test, kept to relabel or reproduce data made with it:
#: it loses grasps the reference keeps, 15 of 153 reference successes on the standard packed set).
CLOSINGS = ("position", "velocity")

#: Joints the underactuated controller drives (fingers B and C with a spread
#: joint, the thumb A without).
UNDERACTUATED_JOINTS = (
    "spread_b", "proximal_b", "distal_b",
    "spread_c", "proximal_c", "distal_c",
    "proximal_a", "distal_a",
)

#: Where an unused hand waits: far above the workspace, out of every scene
#: (each hand of a world 1 m further along x, so parked hands never touch).
PARK_POSITION = (0.15, 0.15, 10.0)


def _asset(name: str) -> Path:
    return Path(str(resources.files("bayesgrasp") / "assets" / "grippers" / name))


def _cache_dir() -> Path:
    env = os.environ.get("BAYESGRASP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bayesgrasp"


def pose_to_matrix(pos: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """(4, 4) transform from a position (3,) and a unit quaternion ``quat_xyzw`` (4,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(pybullet.getMatrixFromQuaternion(list(quat_xyzw)), dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(pos, dtype=np.float64)
    return T


def matrix_to_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    """Position (3,) and ``quat_xyzw`` (4,) lists of a (4, 4) rigid transform: what PyBullet is given.

    The quaternion is :func:`bayesgrasp.geometry.transforms.matrix_to_quat_xyzw_np` with
    ``canonical=False``: the branch rule and sign the simulator has always been fed, so
    that lift outcomes stay bit for bit what they were (see there).
    """
    return T[:3, 3].tolist(), matrix_to_quat_xyzw_np(T[:3, :3], canonical=False).tolist()


@dataclass(frozen=True)
class ClosingBox:
    """An axis-aligned box in the grasp frame: ``center`` (3,), ``half_extents`` (3,), metres."""

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=np.float64)
        h = np.asarray(self.half_extents, dtype=np.float64)
        if c.shape != (3,) or not np.isfinite(c).all():
            raise ValueError(f"center must be 3 finite numbers, got {self.center!r}")
        if h.shape != (3,) or not np.isfinite(h).all() or not (h > 0).all():
            raise ValueError(f"half_extents must be 3 finite numbers > 0, got {self.half_extents!r}")

    @classmethod
    def from_bounds(cls, lo: Sequence[float], hi: Sequence[float]) -> ClosingBox:
        """The box with corners ``lo`` (3,) and ``hi`` (3,)."""
        lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        return cls(tuple((0.5 * (lo_a + hi_a)).tolist()), tuple((0.5 * (hi_a - lo_a)).tolist()))


@dataclass(frozen=True, eq=False)
class GripperSpec:
    """A gripper as configuration.

    Attributes:
        name: short identifier (``"panda"``, ``"three_finger"``).
        urdf: path of the URDF (root link = flange frame; its inertial origin
            must be the link origin so PyBullet's base frame is the flange).
        T_flange_tcp: (4, 4) grasp (TCP) frame in the flange frame.
        max_opening: distance between the open fingers' inner faces, metres.
        finger_depth: fingertip z in the grasp frame, metres.
        controller: one of :data:`CONTROLLERS`.
        grasp_types: the grasp types the hand executes (first = default).
        closing_boxes: per grasp type, the :class:`ClosingBox` (grasp frame)
            swept by the fingers while they close.
        finger_force: default closing effort per finger joint: N for a
            parallel jaw, N m for an underactuated hand.
        min_width: a grasp holds something when :meth:`Gripper.width` exceeds
            this after the retreat, metres.
        hand_max_force: force limit of the constraint moving the hand, N.
        joint_names: the URDF joints the controller drives: two prismatic
            finger joints for ``"parallel_jaw"``; :data:`UNDERACTUATED_JOINTS`
            for ``"underactuated"``.
        closing: how a parallel jaw closes, one of :data:`CLOSINGS`
            (ignored by the underactuated controller).
    """

    name: str
    urdf: Path
    T_flange_tcp: np.ndarray
    max_opening: float
    finger_depth: float
    controller: str
    grasp_types: tuple[str, ...]
    closing_boxes: Mapping[str, ClosingBox]
    finger_force: float
    min_width: float = 0.008
    hand_max_force: float = 300.0
    joint_names: tuple[str, ...] = ()
    closing: str = "position"

    def __post_init__(self) -> None:
        T = check_transform(self.T_flange_tcp, "T_flange_tcp").copy()
        T.setflags(write=False)
        object.__setattr__(self, "T_flange_tcp", T)
        object.__setattr__(self, "_T_tcp_flange", invert_transform(self.T_flange_tcp))
        for attr in ("max_opening", "finger_depth", "finger_force", "min_width", "hand_max_force"):
            v = getattr(self, attr)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{attr} must be finite and > 0, got {v!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.closing not in CLOSINGS:
            raise ValueError(f"closing must be one of {CLOSINGS}, got {self.closing!r}")
        if not self.grasp_types:
            raise ValueError("grasp_types must name at least one grasp type")
        missing = [t for t in self.grasp_types if t not in self.closing_boxes]
        if missing:
            raise ValueError(f"closing_boxes lacks a box for grasp type(s) {missing}")
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        if self.controller == "parallel_jaw" and len(self.joint_names) != 2:
            raise ValueError(f"joint_names must name 2 finger joints for a parallel jaw, got {self.joint_names}")
        if self.controller == "underactuated" and set(self.joint_names) != set(UNDERACTUATED_JOINTS):
            raise ValueError(f"joint_names must be {UNDERACTUATED_JOINTS} for an underactuated hand, "
                             f"got {self.joint_names}")

    @property
    def default_grasp_type(self) -> str:
        """The grasp type used when none is given."""
        return self.grasp_types[0]

    @property
    def T_tcp_flange(self) -> np.ndarray:
        """(4, 4) inverse of :attr:`T_flange_tcp`."""
        return self._T_tcp_flange.copy()

    def check_grasp_type(self, grasp_type: str | None) -> str:
        """Return ``grasp_type`` (None = the default) or raise ValueError."""
        if grasp_type is None:
            return self.default_grasp_type
        if grasp_type not in self.grasp_types:
            raise ValueError(
                f"grasp_type must be one of {self.grasp_types} for the {self.name} gripper, got {grasp_type!r}"
            )
        return grasp_type

    def resolved_urdf(self) -> Path:
        """A URDF file PyBullet can load as is (mesh paths made absolute if needed)."""
        return Path(self.urdf)


# ----------------------------------------------------------------------- Panda
# The hand's numbers (finger base and length, half-width, palm face, collision
# margin, opening, finger depth) live in bayesgrasp.geometry.hand.


class PandaHand(GripperSpec):
    """The Franka Panda hand (benchmark hand): opening 0.08 m, finger depth 0.05 m.

    Grasp frame: ``T_flange_tcp`` = translation (0, 0, 0.0622): the palm centre
    between the finger bases (the finger joints sit at z = -0.0038 and the
    palm face at z = +0.0038 in it), +z approach, y closing axis (left finger
    at +y), fingertips at z = +0.05.  Symmetric under a pi rotation about z.

    Meshes from ``pybullet_data``; finger contacts (soft: stiffness 30000,
    damping 1000; spinning friction 0.1), effort (20 N) and the position-
    controlled closing are those of the clutter benchmark's reference hand
    (VGN's simulator), so labels agree with it (``docs/BENCHMARKS.md``,
    lift-test fidelity).

    Args:
        finger_force: closing force per finger, N (default 20 N: the
            reference hand's finger effort).
        closing: ``"position"`` (the reference's closing, default) or
            ``"velocity"`` (the earlier lift test's; see :data:`CLOSINGS`).
    """

    def __init__(self, *, finger_force: float = 20.0, closing: str = "position") -> None:
        tcp_z = PANDA_FINGER_BASE_Z + PANDA_FINGER_LENGTH - PANDA_FINGER_DEPTH
        half_open = PANDA_MAX_OPENING / 2
        lo = (-PANDA_FINGER_HALF_WIDTH, -half_open, PANDA_PALM_Z - tcp_z)
        hi = (PANDA_FINGER_HALF_WIDTH, half_open, PANDA_FINGER_DEPTH)
        super().__init__(
            name="panda",
            urdf=_asset("panda_hand.urdf"),
            T_flange_tcp=translation((0.0, 0.0, tcp_z)),
            max_opening=2 * half_open,
            finger_depth=PANDA_FINGER_DEPTH,
            controller="parallel_jaw",
            grasp_types=("parallel",),
            closing_boxes={"parallel": ClosingBox.from_bounds(lo, hi)},
            finger_force=finger_force,
            joint_names=("panda_finger_joint1", "panda_finger_joint2"),
            closing=closing,
        )

    def resolved_urdf(self) -> Path:
        """The shipped URDF with its mesh paths pointed into ``pybullet_data``.

        Written once to the cache directory (``$BAYESGRASP_CACHE`` or
        ``~/.cache/bayesgrasp``), named by a hash of its content.
        """
        data = pybullet_data.getDataPath()
        text = Path(self.urdf).read_text()
        text = text.replace('filename="franka_panda/', f'filename="{data}/franka_panda/')
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        path = _cache_dir() / "grippers" / f"panda_hand_{digest}.urdf"
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            # Concurrent test processes may write it at once: never expose half a file.
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_panda_")
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, path)
        return path


# ------------------------------------------------------------ three fingers
#: Geometry of three_finger_hand.urdf (mirrored there; tests check both agree).
TF_PALM_THICKNESS = 0.05
TF_FINGER_Y = 0.05          # |y| of the finger joints (thumb at -y, B and C at +y)
TF_FINGER_X = 0.035         # |x| of fingers B and C
TF_FINGER_WIDTH = 0.022     # along x
TF_FINGER_THICKNESS = 0.016  # along y
TF_PROXIMAL_LENGTH = 0.05
TF_DISTAL_LENGTH = 0.04
#: Joint limits: a fully closed finger's tip stays above the palm face.
TF_PROXIMAL_LIMIT = 1.0
TF_DISTAL_LIMIT = 1.0
#: Closing speed of each underactuated joint, rad/s: the proximal joint reaches
#: its limit in 0.2 s, leaving the distal joint time to close within 0.5 s.
TF_CLOSING_SPEED = 5.0
#: Spread of fingers B and C per grasp type, radians (positive = outwards).
TF_SPREAD = {"basic": 0.0, "wide": 0.30, "pinch": -0.45}


def _three_finger_box(spread: float) -> ClosingBox:
    length = TF_PROXIMAL_LENGTH + TF_DISTAL_LENGTH
    half_w = 0.5 * TF_FINGER_WIDTH
    # A finger turned outwards by `spread` sweeps out to |x| = x0 + w/2 + L sin(spread).
    x_out = TF_FINGER_X + half_w + max(0.0, math.sin(spread)) * length + abs(math.sin(spread)) * TF_FINGER_THICKNESS
    inner = TF_FINGER_Y - 0.5 * TF_FINGER_THICKNESS
    return ClosingBox.from_bounds((-x_out, -inner, 0.0), (x_out, inner, length))


class ThreeFingerHand(GripperSpec):
    """An underactuated three-finger hand (Robotiq-like), from primitives.

    Grasp frame: the palm face centre (``T_flange_tcp`` = translation
    (0, 0, 0.05)), +z approach, y closing axis from the thumb (finger A,
    y = -0.05) to fingers B (x = +0.035) and C (x = -0.035) at y = +0.05.
    Open fingers are straight (finger depth 0.09 m, opening 0.084 m).
    Grasp types set the spread of B and C: ``"basic"`` 0, ``"wide"`` 0.30
    rad outwards, ``"pinch"`` 0.45 rad inwards.

    Args:
        finger_force: torque limit of each proximal and distal joint, N m.
    """

    def __init__(self, *, finger_force: float = 1.5) -> None:
        super().__init__(
            name="three_finger",
            urdf=_asset("three_finger_hand.urdf"),
            T_flange_tcp=translation((0.0, 0.0, TF_PALM_THICKNESS)),
            max_opening=2 * TF_FINGER_Y - TF_FINGER_THICKNESS,
            finger_depth=TF_PROXIMAL_LENGTH + TF_DISTAL_LENGTH,
            controller="underactuated",
            grasp_types=tuple(TF_SPREAD),
            closing_boxes={t: _three_finger_box(s) for t, s in TF_SPREAD.items()},
            finger_force=finger_force,
            joint_names=UNDERACTUATED_JOINTS,
        )


# ---------------------------------------------------------------- loaded hand
class Gripper:
    """A hand loaded once into a world and reset between trials.

    Args:
        world: the world to load into (the hand gets role ``"gripper"``).
        spec: the gripper's configuration.

    The hand is parked at :data:`PARK_POSITION` until :meth:`reset`.
    Poses passed in are grasp-frame poses ``T_world_grasp`` (4, 4).
    """

    def __init__(self, world: World, spec: GripperSpec) -> None:
        if not isinstance(world, World):
            raise TypeError(f"world must be a bayesgrasp.sim.world.World, got {type(world).__name__}")
        if not isinstance(spec, GripperSpec):
            raise TypeError(f"spec must be a GripperSpec, got {type(spec).__name__}")
        self.world = world
        self.spec = spec
        self.client = world.client
        pos, quat = list(PARK_POSITION), [0.0, 0.0, 0.0, 1.0]
        self.body = world.load_urdf(spec.resolved_urdf(), pos, quat, role="gripper")
        self.park_position = (PARK_POSITION[0] + 1.0 * self.body, PARK_POSITION[1], PARK_POSITION[2])
        c = self.client
        # Sort overlapping pairs so a trial's outcome never depends on the trials
        # before it (PyBullet otherwise keeps pairs in insertion order; see
        # simulator-costs.md: ~0.04 % of labels flipped without it).
        pybullet.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        names = {
            pybullet.getJointInfo(self.body, j, physicsClientId=c)[1].decode(): j
            for j in range(pybullet.getNumJoints(self.body, physicsClientId=c))
        }
        missing = [n for n in spec.joint_names if n not in names]
        if missing:
            raise ValueError(f"spec: the URDF {spec.urdf} lacks joints {missing}")
        self.joints = {n: names[n] for n in spec.joint_names}
        self.links = list(range(pybullet.getNumJoints(self.body, physicsClientId=c)))
        for j in self.links:
            # Joint damping would slow the fingers; the motors alone set their speed.
            pybullet.changeDynamics(self.body, j, linearDamping=0.0, angularDamping=0.0,
                                    jointDamping=0.0, physicsClientId=c)
        pybullet.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        self.constraint = pybullet.createConstraint(
            self.body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, childFrameOrientation=quat,
            physicsClientId=c,
        )
        pybullet.changeConstraint(self.constraint, pos, quat, maxForce=spec.hand_max_force, physicsClientId=c)
        self._phase: dict[str, int] = {}
        self._force = spec.finger_force
        self._closing = False
        self._grasp_type = spec.default_grasp_type
        if spec.controller == "parallel_jaw":
            j1, j2 = (self.joints[n] for n in spec.joint_names)
            # Couple the fingers: q1 - q2 = 0 (their axes are mirrored in the URDF).
            gear = pybullet.createConstraint(
                self.body, j1, self.body, j2, pybullet.JOINT_GEAR, [0, 1, 0], [0, 0, 0], [0, 0, 0],
                physicsClientId=c,
            )
            pybullet.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=c)
        self._shape_cache: dict[str, int] = {}
        # (fingerprint of the world, state id): the lift test's reusable snapshot.
        self._saved_state: tuple[tuple, int] | None = None
        self._open = False
        self.park()

    # -------------------------------------------------------------- placing
    def _flange_pose(self, T_world_grasp: np.ndarray) -> tuple[list[float], list[float]]:
        return matrix_to_pose(T_world_grasp @ self.spec._T_tcp_flange)

    def reset(self, T_world_grasp: np.ndarray, grasp_type: str | None = None) -> None:
        """Teleport the open hand to ``T_world_grasp`` (4, 4), zero velocity, no stepping."""
        self._reset(check_transform(T_world_grasp, "T_world_grasp"), self.spec.check_grasp_type(grasp_type))

    def _reset(self, T: np.ndarray, grasp_type: str) -> None:
        self._grasp_type = grasp_type
        pos, quat = self._flange_pose(T)
        c = self.client
        pybullet.resetBasePositionAndOrientation(self.body, pos, quat, physicsClientId=c)
        pybullet.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        pybullet.changeConstraint(self.constraint, pos, quat, maxForce=self.spec.hand_max_force, physicsClientId=c)
        self._closing = False
        self._phase = {}
        self._open = True
        for name, q in self._open_configuration().items():
            pybullet.resetJointState(self.body, self.joints[name], q, 0.0, physicsClientId=c)
        self._hold_open()

    def park(self) -> None:
        """Move the open hand to :data:`PARK_POSITION`, out of every scene."""
        self.reset(translation(self.park_position), self.spec.default_grasp_type)

    def move_to(self, T_world_grasp: np.ndarray) -> None:
        """Set the hand constraint's target to ``T_world_grasp`` (4, 4) (takes effect on stepping)."""
        pos, quat = self._flange_pose(T_world_grasp)
        pybullet.changeConstraint(self.constraint, pos, quat, maxForce=self.spec.hand_max_force,
                                  physicsClientId=self.client)

    def grasp_pose(self) -> np.ndarray:
        """The hand's current grasp-frame pose ``T_world_grasp`` (4, 4)."""
        pos, quat = pybullet.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return pose_to_matrix(pos, quat) @ self.spec.T_flange_tcp

    # ------------------------------------------------------------- fingers
    def _open_configuration(self) -> dict[str, float]:
        if self.spec.controller == "parallel_jaw":
            return {n: 0.5 * self.spec.max_opening for n in self.spec.joint_names}
        spread = TF_SPREAD[self._grasp_type]
        return {n: (spread if n.startswith("spread") else 0.0) for n in self.spec.joint_names}

    def _hold_open(self) -> None:
        c = self.client
        for name, q in self._open_configuration().items():
            force = 10.0 * self.spec.finger_force if name.startswith("spread") else self.spec.finger_force
            pybullet.setJointMotorControl2(self.body, self.joints[name], pybullet.POSITION_CONTROL,
                                           targetPosition=q, force=force, physicsClientId=c)

    def close(self, finger_force: float | None = None) -> None:
        """Start closing the fingers with ``finger_force`` (None = the spec's default).

        Call :meth:`control_step` before every simulation step while closing.
        """
        force = self.spec.finger_force if finger_force is None else float(finger_force)
        if not (math.isfinite(force) and force > 0):
            raise ValueError(f"finger_force must be finite and > 0, got {finger_force!r}")
        self._force = force
        self._closing = True
        self._open = False
        c = self.client
        if self.spec.controller == "parallel_jaw":
            for name in self.spec.joint_names:
                if self.spec.closing == "position":
                    # The reference simulator's closing: position control towards fully
                    # closed, the motor force capped at `force` (it saturates on contact).
                    pybullet.setJointMotorControl2(self.body, self.joints[name], pybullet.POSITION_CONTROL,
                                                   targetPosition=0.0, force=force, physicsClientId=c)
                else:
                    # Velocity control under a force limit: the finger stalls at contact
                    # pressing with exactly `force`.
                    pybullet.setJointMotorControl2(self.body, self.joints[name], pybullet.VELOCITY_CONTROL,
                                                   targetVelocity=-0.1, force=force, physicsClientId=c)
            return
        self._phase = {f: 0 for f in "abc"}
        for f in "abc":
            pybullet.setJointMotorControl2(self.body, self.joints[f"proximal_{f}"], pybullet.VELOCITY_CONTROL,
                                           targetVelocity=TF_CLOSING_SPEED, force=force, physicsClientId=c)
            # The distal joint stays straight (stiffly) until its proximal joint stops.
            pybullet.setJointMotorControl2(self.body, self.joints[f"distal_{f}"], pybullet.POSITION_CONTROL,
                                           targetPosition=0.0, force=4.0 * force, physicsClientId=c)

    def control_step(self) -> None:
        """Per-step controller update (the underactuated proximal-then-distal switch)."""
        if not self._closing or self.spec.controller != "underactuated":
            return
        c = self.client
        for f in "abc":
            if self._phase[f]:
                continue
            prox, dist = self.joints[f"proximal_{f}"], self.joints[f"distal_{f}"]
            q = pybullet.getJointState(self.body, prox, physicsClientId=c)[0]
            touching = bool(pybullet.getContactPoints(bodyA=self.body, linkIndexA=prox, physicsClientId=c)) or bool(
                pybullet.getContactPoints(bodyA=self.body, linkIndexA=dist, physicsClientId=c)
            )
            if touching or q >= TF_PROXIMAL_LIMIT - 0.02:
                self._phase[f] = 1
                pybullet.setJointMotorControl2(self.body, dist, pybullet.VELOCITY_CONTROL,
                                               targetVelocity=TF_CLOSING_SPEED, force=self._force, physicsClientId=c)

    def width(self) -> float:
        """Current opening, metres.

        Parallel jaw: the distance between the finger pads.  Underactuated:
        the grasp-frame y distance from the thumb's fingertip to the mean of
        B's and C's, less one finger thickness (the open hand gives
        :attr:`GripperSpec.max_opening`; crossed fingers give a negative width).
        """
        c = self.client
        if self.spec.controller == "parallel_jaw":
            return float(sum(pybullet.getJointState(self.body, self.joints[n], physicsClientId=c)[0]
                             for n in self.spec.joint_names))
        T_grasp_world = invert_transform(self.grasp_pose())
        tip_y = {}
        for f in "abc":
            pos, quat = pybullet.getLinkState(self.body, self.joints[f"distal_{f}"],
                                              computeForwardKinematics=True, physicsClientId=c)[4:6]
            tip = pose_to_matrix(pos, quat) @ np.array([0.0, 0.0, TF_DISTAL_LENGTH, 1.0])
            tip_y[f] = float((T_grasp_world @ tip)[1])
        return 0.5 * (tip_y["b"] + tip_y["c"]) - tip_y["a"] - TF_FINGER_THICKNESS

    def finger_speed(self) -> float:
        """Largest absolute speed of the finger joints now (m/s prismatic, rad/s revolute)."""
        states = pybullet.getJointStates(self.body, [self.joints[n] for n in self.spec.joint_names],
                                         physicsClientId=self.client)
        return max(abs(float(st[1])) for st in states)

    # --------------------------------------------------------------- queries
    def contacts(self, tolerance: float = 0.0) -> list[int]:
        """Ids of the bodies the hand touches now (contact distance <= ``tolerance``), sorted.

        Uses the contact points of the last step (none before the first step).
        """
        pts = pybullet.getContactPoints(bodyA=self.body, physicsClientId=self.client)
        return sorted({int(p[2]) for p in pts if p[2] != self.body and p[8] <= tolerance})

    def place_open(self, T_world_grasp: np.ndarray, grasp_type: str | None = None) -> None:
        """Teleport the open hand to ``T_world_grasp`` (4, 4) for collision queries (no stepping).

        Like :meth:`reset`, but the fingers are only reset when they are not open already.
        """
        T = check_transform(T_world_grasp, "T_world_grasp")
        self._place_open(T, self.spec.check_grasp_type(grasp_type))

    def _place_open(self, T: np.ndarray, grasp_type: str) -> None:
        if not self._open or grasp_type != self._grasp_type:
            self._reset(T, grasp_type)
            return
        c = self.client
        pos, quat = self._flange_pose(T)
        pybullet.resetBasePositionAndOrientation(self.body, pos, quat, physicsClientId=c)
        # The joints too: a restoreState may have put back another configuration.
        for name, q in self._open_configuration().items():
            pybullet.resetJointState(self.body, self.joints[name], q, 0.0, physicsClientId=c)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World AABB of the whole hand at its current pose: ``(lo (3,), hi (3,))``."""
        c = self.client
        boxes = [pybullet.getAABB(self.body, link, physicsClientId=c) for link in [-1, *self.links]]
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        return lo, hi

    def candidates(self, lo: np.ndarray, hi: np.ndarray, bodies: Sequence[int]) -> list[int]:
        """Those of ``bodies`` with a link whose AABB overlaps the box ``lo`` (3,) .. ``hi`` (3,).

        Uses ``getAABB`` (current poses), not the broad phase, whose boxes
        are stale after ``restoreState`` until the next step.
        """
        c = self.client
        out = []
        for b in bodies:
            for link in range(-1, pybullet.getNumJoints(b, physicsClientId=c)):
                blo, bhi = pybullet.getAABB(b, link, physicsClientId=c)
                if (blo[0] <= hi[0] and blo[1] <= hi[1] and blo[2] <= hi[2]
                        and bhi[0] >= lo[0] and bhi[1] >= lo[1] and bhi[2] >= lo[2]):
                    out.append(b)
                    break
        return out

    def overlaps(self, T_world_grasp: np.ndarray, bodies: Sequence[int], distance: float = 0.0,
                 grasp_type: str | None = None) -> list[int]:
        """Bodies within ``distance`` of the open hand placed at ``T_world_grasp`` (4, 4).

        A negative ``distance`` asks for bodies the hand penetrates deeper than ``-distance``.

        Teleports the hand (:meth:`place_open`; no stepping) and queries
        ``getClosestPoints``, which, unlike contact points, works right after a move.
        """
        self.place_open(T_world_grasp, grasp_type)
        return self._overlapping(bodies, distance)

    def _overlapping(self, bodies: Sequence[int], distance: float) -> list[int]:
        # A negative distance asks for penetration deeper than -distance.
        c, query = self.client, max(distance, 0.0)
        return [b for b in bodies
                if any(pt[8] <= distance for pt in pybullet.getClosestPoints(self.body, b, query, physicsClientId=c))]

    def _box_shape(self, grasp_type: str) -> int:
        if grasp_type not in self._shape_cache:
            box = self.spec.closing_boxes[grasp_type]
            self._shape_cache[grasp_type] = pybullet.createCollisionShape(
                pybullet.GEOM_BOX, halfExtents=list(box.half_extents), physicsClientId=self.client
            )
        return self._shape_cache[grasp_type]

    def closing_box_occupied(self, T_world_grasp: np.ndarray, bodies: Sequence[int], margin: float = 0.003,
                             grasp_type: str | None = None) -> list[int]:
        """Bodies within ``margin`` of the closing box placed at ``T_world_grasp`` (4, 4).

        Queries a bare collision shape (no body), so it never takes part in the simulation.
        """
        gt = self.spec.check_grasp_type(grasp_type)
        return self._box_occupied(check_transform(T_world_grasp, "T_world_grasp"), bodies, margin, gt)

    def _box_occupied(self, T: np.ndarray, bodies: Sequence[int], margin: float, grasp_type: str) -> list[int]:
        box = self.spec.closing_boxes[grasp_type]
        T_box = T @ translation(box.center)
        pos, quat = matrix_to_pose(T_box)
        # Broad phase first: the box's world AABB, grown by the margin.
        half = np.abs(T_box[:3, :3]) @ np.asarray(box.half_extents) + margin
        near = self.candidates(T_box[:3, 3] - half, T_box[:3, 3] + half, bodies)
        shape = self._box_shape(grasp_type)
        c = self.client
        return [b for b in near
                if pybullet.getClosestPoints(bodyA=-1, bodyB=b, distance=margin, collisionShapeA=shape,
                                             collisionShapePositionA=pos, collisionShapeOrientationA=quat,
                                             physicsClientId=c)]
