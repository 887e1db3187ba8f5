"""Arms as configuration, and a loaded arm carrying a hand in a world.

An arm is an :class:`ArmSpec`: a URDF (fixed base), the names of its movable joints in order,
the flange link, the base pose ``T_world_base`` beside the 0.3 m workspace, the home
configuration, and ``T_flange_mount``: where a hand's flange frame (the root of any
:class:`~bayesgrasp.sim.gripper.GripperSpec`) sits in the arm's flange frame.  Two ship:

- :class:`PandaArm`: the Franka Emika Panda from ``pybullet_data`` (``franka_panda/panda.urdf``,
  meshes and limits as shipped there) with its hand links removed, so the benchmark's Panda hand
  (:class:`~bayesgrasp.sim.gripper.PandaHand`) mounts where the URDF's ``panda_hand`` link was:
  ``T_flange_mount`` = Rz(-pi/4) at ``panda_link8``.
- :class:`UR5Arm`: a UR5 authored for bayesgrasp from Universal Robots' published DH
  parameters (d1 0.089159, a2 -0.425, a3 -0.39225, d4 0.10915, d5 0.09465, d6 0.0823 m;
  alpha pi/2, 0, 0, pi/2, -pi/2, 0; ``assets/arms/ur5_dh.urdf``, primitive shapes on the DH
  segments, so its links are thinner than the real arm's offsets), with a tool flange
  (DH frame 6, z out of the flange) on which either hand mounts with no offset.

Both stand on the table at ``x = -0.30`` (UR5: ``-0.35``), ``y = 0.15`` (the workspace's
mid-line), facing +x, so the workspace lies in front of them and the benchmark's side view
(camera at ``y = -0.37``) sees past them.

An :class:`Arm` is one arm loaded into a :class:`~bayesgrasp.sim.world.World` (role
``"fixture"``) with a :class:`~bayesgrasp.sim.gripper.Gripper` fixed to its flange by a rigid
constraint (the hand's own floating constraint is switched off).  It teleports for collision
queries (:meth:`Arm.set_joints`, :meth:`Arm.in_collision`) and moves by the simulator's
position control when executing (:meth:`Arm.follow`).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pybullet
import pybullet_data
import torch

from bayesgrasp.geometry.kinematics import Joint, KinematicChain
from bayesgrasp.geometry.transforms import check_transform, invert_transform
from bayesgrasp.sim.gripper import Gripper, GripperSpec, matrix_to_pose, pose_to_matrix
from bayesgrasp.sim.world import TABLE_HEIGHT, World

__all__ = ["ARMS", "Arm", "ArmSpec", "PandaArm", "UR5Arm", "base_pose", "get_arm", "parse_chain"]


#: PyBullet link indices allowed to touch the table: the base and the first link (turning on it).
_ON_TABLE = (-1, 0)


def _cache_dir() -> Path:
    env = os.environ.get("BAYESGRASP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bayesgrasp"


def _rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF rpy (fixed axes x, then y, then z): R = Rz(yaw) Ry(pitch) Rx(roll), (3, 3)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _rz(angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rpy_matrix((0.0, 0.0, angle))
    return T


def _floats(text: str | None, n: int, default: float = 0.0) -> list[float]:
    if text is None:
        return [default] * n
    vals = [float(v) for v in text.split()]
    if len(vals) != n:
        raise ValueError(f"expected {n} numbers, got {text!r}")
    return vals


def parse_chain(urdf: str | os.PathLike[str], tip_link: str) -> KinematicChain:
    """The serial chain from a URDF's root link to ``tip_link`` (the root link's frame = the base frame).

    Reads joint origins (xyz, rpy), axes and limits; continuous joints get limits of +-2 pi.

    Raises:
        ValueError: ``tip_link`` is not in the URDF, or a joint kind is unsupported.
    """
    root = ET.parse(str(urdf)).getroot()
    by_child = {}
    for j in root.iter("joint"):
        by_child[j.find("child").get("link")] = j
    links = {lk.get("name") for lk in root.iter("link")}
    if tip_link not in links:
        raise ValueError(f"{urdf}: no link named {tip_link!r} (links: {sorted(links)})")
    joints: list[Joint] = []
    link = tip_link
    while link in by_child:
        j = by_child[link]
        origin = j.find("origin")
        xyz = _floats(origin.get("xyz") if origin is not None else None, 3)
        rpy = _floats(origin.get("rpy") if origin is not None else None, 3)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rpy_matrix(rpy), xyz
        kind = j.get("type")
        axis_el = j.find("axis")
        axis = tuple(_floats(axis_el.get("xyz") if axis_el is not None else None, 3)) if axis_el is not None else (
            1.0, 0.0, 0.0)
        if kind == "fixed":
            joints.append(Joint(j.get("name"), "fixed", T))
        elif kind in ("revolute", "continuous", "prismatic"):
            lim = j.find("limit")
            lo = float(lim.get("lower", -2 * math.pi)) if lim is not None and kind != "continuous" else -2 * math.pi
            hi = float(lim.get("upper", 2 * math.pi)) if lim is not None and kind != "continuous" else 2 * math.pi
            joints.append(Joint(j.get("name"), "prismatic" if kind == "prismatic" else "revolute", T, axis, lo, hi))
        else:
            raise ValueError(f"{urdf}: joint {j.get('name')!r} of type {kind!r} is not supported")
        link = j.find("parent").get("link")
    return KinematicChain(tuple(reversed(joints)))


@dataclass(frozen=True, eq=False)
class ArmSpec:
    """An arm as configuration.

    Attributes:
        name: short identifier (``"panda"``, ``"ur5"``).
        urdf: URDF path (fixed base; root link = base frame).
        joint_names: the movable joints in ``q`` order.
        flange_link: the link whose frame is the arm's flange.
        T_world_base: (4, 4) base frame in the world (workspace) frame.
        home: (n,) home configuration, rad: clear of the workspace and out of the side view.
        T_flange_mount: (4, 4) a hand's flange frame in the arm's flange frame.
        max_joint_speed: speed of executed trajectories, rad/s (every joint's limit is above it).
    """

    name: str
    urdf: Path
    joint_names: tuple[str, ...]
    flange_link: str
    T_world_base: np.ndarray
    home: tuple[float, ...]
    T_flange_mount: np.ndarray
    max_joint_speed: float = 1.0

    def __post_init__(self) -> None:
        for attr in ("T_world_base", "T_flange_mount"):
            T = check_transform(getattr(self, attr), attr).copy()
            T.setflags(write=False)
            object.__setattr__(self, attr, T)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "home", tuple(float(v) for v in self.home))
        if len(self.home) != len(self.joint_names):
            raise ValueError(f"home has {len(self.home)} values for {len(self.joint_names)} joints")
        if not (math.isfinite(self.max_joint_speed) and self.max_joint_speed > 0):
            raise ValueError(f"max_joint_speed must be finite and > 0, got {self.max_joint_speed!r}")

    def resolved_urdf(self) -> Path:
        """A URDF file PyBullet can load as is."""
        return Path(self.urdf)

    def chain(self) -> KinematicChain:
        """The kinematic chain base -> flange (movable joints in :attr:`joint_names` order)."""
        chain = parse_chain(self.resolved_urdf(), self.flange_link)
        if chain.names != self.joint_names:
            raise ValueError(f"{self.name}: the URDF's chain joints {chain.names} differ from {self.joint_names}")
        return chain

    def tcp_chain(self, hand: GripperSpec) -> KinematicChain:
        """The chain base -> the mounted ``hand``'s grasp frame (flange @ mount @ T_flange_tcp)."""
        return self.chain().with_tip(self.T_flange_mount @ hand.T_flange_tcp)


def base_pose(x: float, y: float = 0.15, yaw: float = 0.0) -> np.ndarray:
    """(4, 4) an arm base standing on the table at (x, y) (metres), turned by ``yaw`` (rad) about z."""
    T = _rz(yaw)
    T[:3, 3] = (x, y, TABLE_HEIGHT)
    return T


class PandaArm(ArmSpec):
    """The Franka Panda (7 joints) from ``pybullet_data``, hand links removed; base at (-0.30, 0.15, 0.05).

    Home: (0, -0.785, 0, -2.356, 0, 1.571, 0.785), the Panda's "ready" pose, hand pointing down
    at about x = 0.0, z = 0.64 (above the workspace's near edge, above the camera's lines of sight).
    """

    def __init__(self, *, T_world_base: np.ndarray | None = None) -> None:
        super().__init__(
            name="panda",
            urdf=Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf",
            joint_names=tuple(f"panda_joint{i}" for i in range(1, 8)),
            flange_link="panda_link8",
            T_world_base=base_pose(-0.30) if T_world_base is None else T_world_base,
            home=(0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785),
            T_flange_mount=_rz(-math.pi / 4),
        )

    def resolved_urdf(self) -> Path:
        """``panda.urdf`` without ``panda_hand``, the fingers and the grasp target; mesh paths absolute.

        Written once to ``$BAYESGRASP_CACHE`` (or ``~/.cache/bayesgrasp``) ``/arms/``, named by a
        hash of its content.
        """
        src = Path(self.urdf)
        root = ET.parse(str(src)).getroot()
        drop = {"panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_grasptarget"}
        for el in list(root):
            if el.tag == "link" and el.get("name") in drop:
                root.remove(el)
            elif el.tag == "joint" and el.find("child").get("link") in drop:
                root.remove(el)
        for mesh in root.iter("mesh"):
            fn = mesh.get("filename")
            if fn.startswith("package://"):
                mesh.set("filename", str(src.parent / fn[len("package://"):]))
        text = ET.tostring(root, encoding="unicode")
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        path = _cache_dir() / "arms" / f"panda_arm_{digest}.urdf"
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_panda_arm_")
            with os.fdopen(fd, "w") as fh:
                fh.write(text)
            os.replace(tmp, path)
        return path


class UR5Arm(ArmSpec):
    """A UR5 (6 joints) from the published DH parameters; base at (-0.35, 0.15, 0.05) turned by pi
    (its DH x axis, along which the upper arm points at q = 0, faces away from the workspace), no
    flange offset.

    Home: (-0.372, -1.984, 1.547, -1.134, -1.571, -1.943): the hand pointing down at about
    (-0.05, 0.15, 0.55), grasp-frame x along world x (solved by :func:`~bayesgrasp.geometry.kinematics.solve_ik`).
    """

    def __init__(self, *, T_world_base: np.ndarray | None = None) -> None:
        super().__init__(
            name="ur5",
            urdf=Path(str(resources.files("bayesgrasp") / "assets" / "arms" / "ur5_dh.urdf")),
            joint_names=("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                         "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"),
            flange_link="flange",
            T_world_base=base_pose(-0.35, yaw=math.pi) if T_world_base is None else T_world_base,
            home=(-0.372, -1.984, 1.547, -1.134, -1.571, -1.943),
            T_flange_mount=np.eye(4),
        )


#: Arms by name (the CLI's ``--arm``).
ARMS = {"panda": PandaArm, "ur5": UR5Arm}


def get_arm(name: str) -> ArmSpec:
    """A shipped arm by name (``"panda"`` or ``"ur5"``)."""
    if name not in ARMS:
        raise ValueError(f"arm must be one of {sorted(ARMS)}, got {name!r}")
    return ARMS[name]()


class Arm:
    """An arm loaded into a world with a hand fixed to its flange.

    Args:
        world: the world to load into (arm role ``"fixture"``, hand role ``"gripper"``).
        spec: the arm.
        hand: the hand to mount (a :class:`~bayesgrasp.sim.gripper.GripperSpec`).

    The arm starts at ``spec.home`` holding it by position control.
    """

    def __init__(self, world: World, spec: ArmSpec, hand: GripperSpec) -> None:
        if not isinstance(world, World):
            raise TypeError(f"world must be a bayesgrasp.sim.world.World, got {type(world).__name__}")
        if not isinstance(spec, ArmSpec):
            raise TypeError(f"spec must be an ArmSpec, got {type(spec).__name__}")
        if not isinstance(hand, GripperSpec):
            raise TypeError(f"hand must be a GripperSpec, got {type(hand).__name__}")
        self.world, self.spec, self.client = world, spec, world.client
        c = self.client
        pos, quat = matrix_to_pose(spec.T_world_base)
        self.body = world.load_urdf(spec.resolved_urdf(), pos, quat, fixed=True, role="fixture")
        info = [pybullet.getJointInfo(self.body, j, physicsClientId=c) for j in
                range(pybullet.getNumJoints(self.body, physicsClientId=c))]
        by_name = {i[1].decode(): i[0] for i in info}
        link_by_name = {i[12].decode(): i[0] for i in info}
        missing = [n for n in spec.joint_names if n not in by_name]
        if missing:
            raise ValueError(f"{spec.name}: the URDF lacks joints {missing}")
        if spec.flange_link not in link_by_name:
            raise ValueError(f"{spec.name}: the URDF has no link {spec.flange_link!r}")
        self.joints = [by_name[n] for n in spec.joint_names]
        self.flange = link_by_name[spec.flange_link]
        self.forces = [float(info[j][10]) for j in self.joints]
        self.links = [-1] + [i[0] for i in info]
        self.chain = spec.chain()
        self.hand = Gripper(world, hand)
        self.T_flange_hand = spec.T_flange_mount
        # The hand rides on the flange: a rigid constraint; its own floating constraint is released.
        mpos, mquat = matrix_to_pose(self.T_flange_hand)
        self.set_joints(np.asarray(spec.home))
        self.mount = pybullet.createConstraint(
            self.body, self.flange, self.hand.body, -1, pybullet.JOINT_FIXED, [0, 0, 0], mpos, [0, 0, 0],
            parentFrameOrientation=mquat, physicsClientId=c,
        )
        pybullet.changeConstraint(self.mount, maxForce=1e5, physicsClientId=c)
        self._release_hand()
        # The hand and the arm are one rigid tool at the mount: no contacts between them.
        for a in self.links:
            for h in [-1, *self.hand.links]:
                pybullet.setCollisionFilterPair(self.body, self.hand.body, a, h, 0, physicsClientId=c)
        self.self_pairs = self._self_collision_pairs()
        self.hand_pairs = self._hand_arm_pairs()
        self.hold(np.asarray(spec.home))

    # -------------------------------------------------------------- state
    def _release_hand(self) -> None:
        pybullet.changeConstraint(self.hand.constraint, maxForce=0.0, physicsClientId=self.client)

    @property
    def T_world_base(self) -> np.ndarray:
        """(4, 4) the base pose."""
        return self.spec.T_world_base.copy()

    def joint_values(self) -> np.ndarray:
        """(n,) current joint values, rad."""
        return np.array([pybullet.getJointState(self.body, j, physicsClientId=self.client)[0] for j in self.joints])

    def flange_pose(self) -> np.ndarray:
        """(4, 4) ``T_world_flange`` now (PyBullet's forward kinematics)."""
        st = pybullet.getLinkState(self.body, self.flange, computeForwardKinematics=True,
                                   physicsClientId=self.client)
        return pose_to_matrix(st[4], st[5])

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) ``T_world_grasp`` of the mounted hand's grasp frame, from the arm's flange."""
        return self.flange_pose() @ self.T_flange_hand @ self.hand.spec.T_flange_tcp

    def set_joints(self, q: np.ndarray) -> None:
        """Teleport the arm to ``q`` (n,) with zero velocity, the open hand on its flange (no stepping)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.joints),) or not np.isfinite(q).all():
            raise ValueError(f"q must be {len(self.joints)} finite joint values, got {q.tolist()}")
        for j, v in zip(self.joints, q):
            pybullet.resetJointState(self.body, j, float(v), 0.0, physicsClientId=self.client)
        self.hand.reset(self.flange_pose() @ self.T_flange_hand @ self.hand.spec.T_flange_tcp)
        if hasattr(self, "mount"):
            self._release_hand()

    def hold(self, q: np.ndarray) -> None:
        """Position-control every joint towards ``q`` (n,) (takes effect on stepping)."""
        pybullet.setJointMotorControlArray(
            self.body, self.joints, pybullet.POSITION_CONTROL, targetPositions=[float(v) for v in q],
            forces=self.forces, physicsClientId=self.client,
        )

    def home(self) -> None:
        """Teleport to the home configuration (open hand) and hold it."""
        self.set_joints(np.asarray(self.spec.home))
        self.hold(np.asarray(self.spec.home))

    # ---------------------------------------------------------- collisions
    def _rigid_group(self, link: int) -> int:
        """The movable link (or the base, -1) that ``link`` is welded to through fixed joints."""
        c = self.client
        while link >= 0:
            info = pybullet.getJointInfo(self.body, link, physicsClientId=c)
            if info[2] != pybullet.JOINT_FIXED:
                return link
            link = int(info[16])
        return -1

    def _parent_group(self, group: int) -> int | None:
        """The rigid group a movable link's joint hangs from (None for the base)."""
        if group < 0:
            return None
        parent = int(pybullet.getJointInfo(self.body, group, physicsClientId=self.client)[16])
        return self._rigid_group(parent)

    def _self_collision_pairs(self) -> list[tuple[int, int]]:
        """Arm link pairs checked against each other: not on one rigid part (links welded by fixed
        joints), not adjacent (one part hanging from the other by a joint), and clear of each other
        at home (the set-up the URDF was authored in)."""
        pairs = []
        c = self.client
        group = {a: self._rigid_group(a) for a in self.links}
        for a in self.links:
            for b in self.links:
                if b <= a:
                    continue
                ga, gb = group[a], group[b]
                if ga == gb or self._parent_group(ga) == gb or self._parent_group(gb) == ga:
                    continue
                if not pybullet.getClosestPoints(self.body, self.body, 0.0, a, b, physicsClientId=c):
                    pairs.append((a, b))
        return pairs

    def _hand_arm_pairs(self) -> list[tuple[int, int]]:
        """(arm link, hand link) pairs checked against each other: every hand link (palm ``-1`` and
        fingers) against every arm link except the rigid part carrying the flange (the hand is
        mounted on it), of those clear of each other at home with the hand open."""
        c = self.client
        mount = self._rigid_group(self.flange)
        pairs = []
        for a in self.links:
            if self._rigid_group(a) == mount:
                continue
            for h in [-1, *self.hand.links]:
                if not pybullet.getClosestPoints(self.body, self.hand.body, 0.0, a, h, physicsClientId=c):
                    pairs.append((a, h))
        return pairs

    def self_collision(self, q: np.ndarray | None = None) -> tuple[int, int, str] | None:
        """The first self-collision at ``q`` (n,) (None: where the arm is), or None when there is none.

        Checks the arm's own links against each other (:attr:`self_pairs`) and the open hand's links
        against the arm's (:attr:`hand_pairs`); returns ``(arm link, other link, "arm" or "hand")``
        (PyBullet link indices; -1 is a base).  Teleports the arm when ``q`` is given.
        """
        if q is not None:
            self.set_joints(q)
        c = self.client
        for a, b in self.self_pairs:
            if pybullet.getClosestPoints(self.body, self.body, 0.0, a, b, physicsClientId=c):
                return a, b, "arm"
        for a, h in self.hand_pairs:
            if pybullet.getClosestPoints(self.body, self.hand.body, 0.0, a, h, physicsClientId=c):
                return a, h, "hand"
        return None

    def obstacles(self) -> list[int]:
        """Bodies the arm and hand must not touch while moving: every body but the arm and its hand
        (objects, the table, fixtures)."""
        c = self.client
        ids = [pybullet.getBodyUniqueId(i, physicsClientId=c) for i in range(pybullet.getNumBodies(physicsClientId=c))]
        return [b for b in ids if b not in (self.body, self.hand.body)]

    def in_collision(self, q: np.ndarray, *, margin: float = 0.0, hand: bool = True,
                     obstacles: Sequence[int] | None = None) -> bool:
        """Whether the arm at ``q`` (n,) (and the open hand, if ``hand``) is within ``margin`` (m) of an obstacle.

        Teleports the arm (see :meth:`set_joints`).  The base link and the first link (it turns
        about the vertical axis on the base) may touch the table.  Self-collisions always count,
        whatever ``hand`` says (:meth:`self_collision`): the arm's non-adjacent links against each
        other (:attr:`self_pairs`) and the hand's links against the arm's links off the flange's
        rigid part (:attr:`hand_pairs`); the hand-arm mount filters only the simulated contacts.
        """
        self.set_joints(q)
        c, table = self.client, self.world.table_id
        obst = self.obstacles() if obstacles is None else list(obstacles)
        for o in obst:
            pts = pybullet.getClosestPoints(self.body, o, margin, physicsClientId=c)
            if any(not (o == table and p[3] in _ON_TABLE) for p in pts):
                return True
            if hand and pybullet.getClosestPoints(self.hand.body, o, margin, physicsClientId=c):
                return True
        return self.self_collision() is not None

    # ------------------------------------------------------------ execution
    def follow(self, path: np.ndarray, *, speed: float | None = None, segment_time: float | None = None,
               stop_on_contact: bool = False, step_hook: Callable[[], None] | None = None) -> tuple[int, bool]:
        """Follow the joint path ``path`` (N, n) by position control.

        The target moves along each segment with its fastest joint at ``speed`` (rad/s, None =
        the spec's ``max_joint_speed``), or in ``segment_time`` seconds per segment when given
        (never faster than ``speed``); after the last waypoint the arm gets 0.25 s to settle.  With ``stop_on_contact`` the motion stops (holding where
        it is) as soon as the hand touches anything.  ``step_hook()`` is called after every step.

        Returns:
            (steps simulated, whether the motion stopped on contact).
        """
        P = np.asarray(path, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != len(self.joints) or not np.isfinite(P).all():
            raise ValueError(f"path must be finite with shape (N, {len(self.joints)}), got {P.shape}")
        v = self.spec.max_joint_speed if speed is None else float(speed)
        dt = self.world.config.time_step
        steps = 0

        def tick() -> bool:
            nonlocal steps
            self.hand.control_step()
            pybullet.stepSimulation(physicsClientId=self.client)
            steps += 1
            if step_hook is not None:
                step_hook()
            return stop_on_contact and bool(self.hand.contacts())

        for a, b in zip(P[:-1], P[1:]):
            k = max(1, int(math.ceil(float(np.abs(b - a).max()) / (v * dt))))
            if segment_time is not None:
                k = max(k, int(round(segment_time / dt)))
            for i in range(1, k + 1):
                self.hold(a + (b - a) * i / k)
                if tick():
                    self.hold(self.joint_values())
                    return steps, True
        self.hold(P[-1])
        for _ in range(int(round(0.25 / dt))):
            if tick():
                self.hold(self.joint_values())
                return steps, True
        return steps, False

    def base_to_world(self, T_base: torch.Tensor) -> torch.Tensor:
        """(*, 4, 4) base-frame poses -> world frame."""
        return torch.tensor(np.array(self.spec.T_world_base), dtype=T_base.dtype) @ T_base

    def world_to_base(self, T_world: torch.Tensor) -> torch.Tensor:
        """(*, 4, 4) world-frame poses -> base frame."""
        return torch.tensor(invert_transform(self.spec.T_world_base), dtype=T_world.dtype) @ T_world
