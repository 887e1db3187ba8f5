"""From a grasp to an arm motion: IK for the pre-grasp, grasp and retreat, and a collision-free path there.

For a grasp ``T_world_grasp`` (4, 4) and an :class:`~bayesgrasp.sim.arm.Arm` in a world,
:meth:`MotionPlanner.plan` returns a :class:`GraspMotion` or a :class:`MotionFailure`:

1. **IK** (:func:`~bayesgrasp.geometry.kinematics.solve_ik`, batched): the grasp pose, for a
   hand symmetric under a pi turn about its approach axis (the Panda hand) also the turned
   pose, from the arm's current configuration plus random restarts; then the straight
   approach from the pre-grasp (``pregrasp_distance`` back along -z, as the lift test) and the
   straight retreat (``retreat_distance`` up, or back along -approach for approaches within
   ``vertical_threshold`` of vertical, as the lift test), as Cartesian waypoints every
   ``cartesian_step`` solved from the grasp configuration so the joint path is continuous.
   Any pose out of reach, a joint jump above ``max_joint_jump`` between waypoints, the arm or
   the hand in collision at the pre-grasp (the hand's case is the free-hand lift test's
   ``collision_at_spawn``) or an arm link (the hand excluded: it touches what it grasps) in
   collision on the approach or retreat -> ``"unreachable"``.
2. **Path** home -> pre-grasp with OMPL's RRT-Connect in joint space (bounds = joint limits),
   every state and every motion (at ``check_resolution`` rad) checked against the simulated
   scene (arm + open hand vs every object and the table, within ``collision_margin``, and the
   arm's own links), then shortcut with OMPL's path simplifier (``reduceVertices`` then
   ``partialShortcutPath``, fixed step counts) -> no path within ``planning_time`` ->
   ``"no_path"``.

Collision checking uses the arm's world as it is; the arm is teleported for queries and put
back where it was.  In simulation that world holds the scene.  For real use, where there is no
simulated scene, :meth:`MotionPlanner.from_observation` builds the world from what the cameras
saw (:class:`~bayesgrasp.planning.collision_map.CollisionMap`: the observed cloud voxelised into
padded static boxes, optionally the unseen space of a TSDF as occupied, and the table plane) in a
fresh PyBullet world that holds only the arm and its hand.  Every check also counts
self-collisions (:meth:`~bayesgrasp.sim.arm.Arm.self_collision`): the arm's non-adjacent links
against each other and the hand's links against the arm's links off the flange it is mounted on.

Randomness: the IK restarts draw from a torch generator and OMPL's samplers from OMPL's
process-wide seed generator, which this module reseeds (``ompl.util.RNG.setSeed``) before
every plan, so a plan is a function of (scene, grasp, seed). OMPL's log output is silenced
while planning (the library never prints) and its level restored afterwards.

:func:`first_reachable` walks ranked grasps: grasps whose IK fails are skipped (filtered,
cheaply, in one batch), the others are tried in rank order and a failed motion moves on to the
next, up to ``max_replans`` times after the first try (the thesis' real-robot protocol
replanned up to 3 times).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from bayesgrasp.geometry.kinematics import interpolate_joints, solve_ik
from bayesgrasp.geometry.transforms import check_transform, translation
from bayesgrasp.planning.collision_map import DEFAULT_HIGH, DEFAULT_LOW, CollisionMap
from bayesgrasp.planning.observation import Observation
from bayesgrasp.rng import NumpySeedLike, numpy_rng
from bayesgrasp.sim.arm import Arm, ArmSpec
from bayesgrasp.sim.gripper import GripperSpec
from bayesgrasp.sim.world import World

__all__ = ["GraspMotion", "MotionConfig", "MotionFailure", "MotionPlanner", "ReachabilityLog", "first_reachable"]

#: What a failed motion reports: IK / approach / retreat impossible, or no collision-free path found.
FAILURES = ("unreachable", "no_path")


@dataclass(frozen=True)
class MotionConfig:
    """Motion-planning settings (distances in metres, angles in radians, times in seconds).

    Attributes:
        pregrasp_distance: pre-grasp offset back along the grasp's -z (the lift test's 0.05).
        retreat_distance: retreat length (the lift test's 0.1).
        vertical_threshold: approaches further than this from vertical retreat straight up.
        cartesian_step: waypoint spacing of the straight approach and retreat.
        max_joint_jump: largest joint change allowed between two Cartesian waypoints.
        ik_restarts: random IK restarts per pose (one more starts from the current configuration).
        planning_time: OMPL's time limit per path.
        collision_margin: clearance required on the path home -> pre-grasp.
        check_resolution: joint-space spacing of collision checks along motions.
        shortcut_steps: path-simplifier steps (vertex reduction and partial shortcuts each).
    """

    pregrasp_distance: float = 0.05
    retreat_distance: float = 0.10
    vertical_threshold: float = math.radians(60.0)
    cartesian_step: float = 0.005
    max_joint_jump: float = 0.2
    ik_restarts: int = 8
    planning_time: float = 2.0
    collision_margin: float = 0.005
    check_resolution: float = 0.02
    shortcut_steps: int = 60

    def __post_init__(self) -> None:
        for name in ("pregrasp_distance", "retreat_distance", "vertical_threshold", "cartesian_step",
                     "max_joint_jump", "planning_time", "check_resolution"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.collision_margin) and self.collision_margin >= 0):
            raise ValueError(f"collision_margin must be finite and >= 0, got {self.collision_margin!r}")
        for name in ("ik_restarts", "shortcut_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")


@dataclass(frozen=True)
class GraspMotion:
    """A planned grasp motion (joint values in the arm's ``joint_names`` order, rad).

    Attributes:
        T_world_grasp: (4, 4) the grasp pose executed (the planned one, or it turned by pi about z).
        transit: (N, n) path from the start configuration to the pre-grasp (collision-free).
        approach: (M, n) straight approach pre-grasp -> grasp.
        retreat: (K, n) straight retreat from the grasp.
        planning_time_s: IK + path + shortcutting, seconds.
        ik_time_s, path_time_s: the IK and the OMPL (+ shortcutting) parts of it.
    """

    T_world_grasp: np.ndarray
    transit: np.ndarray
    approach: np.ndarray
    retreat: np.ndarray
    planning_time_s: float
    ik_time_s: float
    path_time_s: float

    @property
    def q_pregrasp(self) -> np.ndarray:
        """(n,) the pre-grasp configuration."""
        return self.approach[0]

    @property
    def q_grasp(self) -> np.ndarray:
        """(n,) the grasp configuration."""
        return self.approach[-1]


@dataclass(frozen=True)
class MotionFailure:
    """Why a grasp got no motion: ``reason`` in :data:`FAILURES`, ``detail`` in words, time spent (s)."""

    reason: str
    detail: str
    planning_time_s: float


@dataclass
class ReachabilityLog:
    """What :func:`first_reachable` did: grasps skipped for IK, per tried grasp index its failure
    (None: the one chosen), the time, and which grasps have an IK solution at all (every one checked)."""

    skipped_unreachable: list[int] = field(default_factory=list)
    tried: list[tuple[int, MotionFailure | None]] = field(default_factory=list)
    planning_time_s: float = 0.0
    ik_reachable: list[bool] = field(default_factory=list)

    @property
    def n_replans(self) -> int:
        """Motions that failed after IK succeeded."""
        return sum(1 for _, f in self.tried if f is not None)


def _flip_z() -> np.ndarray:
    T = np.eye(4)
    T[0, 0] = T[1, 1] = -1.0
    return T


def _symmetric(arm: Arm) -> bool:
    """A parallel jaw is the same grasp turned by pi about its approach axis."""
    return arm.hand.spec.controller == "parallel_jaw"


class MotionPlanner:
    """Plans grasp motions for one arm in its world.

    Args:
        arm: the arm (with its hand) loaded in the world whose scene it must avoid.
        config: settings.
    """

    def __init__(self, arm: Arm, config: MotionConfig | None = None) -> None:
        if not isinstance(arm, Arm):
            raise TypeError(f"arm must be a bayesgrasp.sim.arm.Arm, got {type(arm).__name__}")
        self.arm = arm
        self.config = MotionConfig() if config is None else config
        if not isinstance(self.config, MotionConfig):
            raise TypeError(f"config must be a MotionConfig, got {type(self.config).__name__}")
        self.chain = arm.spec.tcp_chain(arm.hand.spec)
        lo, hi = self.chain.limits()
        self.lower, self.upper = lo.numpy(), hi.numpy()
        #: The observed geometry the world was built from (None: the arm's world as given).
        self.collision_map: CollisionMap | None = None
        self._owned_world: World | None = None

    @classmethod
    def from_collision_map(cls, collision_map: CollisionMap, arm: ArmSpec, hand: GripperSpec,
                           config: MotionConfig | None = None) -> MotionPlanner:
        """A planner in a fresh world holding only ``arm`` (at home) with ``hand`` and ``collision_map``.

        The world belongs to the planner: :meth:`close` it (or use the planner as a context manager).
        """
        if not isinstance(collision_map, CollisionMap):
            raise TypeError(f"collision_map must be a CollisionMap, got {type(collision_map).__name__}")
        _check_specs(arm, hand)
        world = World()
        try:
            loaded = Arm(world, arm, hand)
            return cls._in_world(collision_map, loaded, config)
        except BaseException:
            world.close()
            raise

    @classmethod
    def _in_world(cls, collision_map: CollisionMap, loaded: Arm, config: MotionConfig | None) -> MotionPlanner:
        """Add ``collision_map`` to the fresh world of ``loaded`` (at home) and plan there."""
        collision_map.add_to(loaded.world)
        if loaded.in_collision(np.asarray(loaded.spec.home), hand=True):
            raise ValueError(f"{loaded.spec.name}: the arm at home is in collision with the observed scene "
                             f"({collision_map.n_boxes} boxes); is the arm itself in the cloud? Shrink the crop "
                             f"or pass q_observed")
        planner = cls(loaded, config)
        planner.collision_map = collision_map
        planner._owned_world = loaded.world
        return planner

    @classmethod
    def from_observation(
        cls,
        observation: Observation,
        arm: ArmSpec,
        hand: GripperSpec,
        *,
        config: MotionConfig | None = None,
        voxel_size: float = 0.01,
        padding: float = 0.005,
        low: Sequence[float] = DEFAULT_LOW,
        high: Sequence[float] = DEFAULT_HIGH,
        unknown: str = "free",
        table_seed: int | None = None,
        q_observed: np.ndarray | None = None,
        robot_clearance: float = 0.02,
    ) -> MotionPlanner:
        """A planner for a real robot: its collision world built from the observation alone.

        The observed points above the table become static boxes (``voxel_size`` grid in the
        workspace frame, each grown by ``padding``), the table the plane z = 0.05 of the
        workspace frame, ``unknown="occupied"`` adds the unseen space of a TSDF; see
        :class:`~bayesgrasp.planning.collision_map.CollisionMap` for why ``"free"`` is the default.
        The world holds nothing else (no simulated scene): ``arm.T_world_base`` must be in the
        observation's world frame.  Then ``plan(observation, model, arm=planner)``.

        Args:
            observation: the depth views.
            arm, hand: the arm and the hand on it.
            config: motion settings.
            voxel_size, padding, low, high, unknown, table_seed: see
                :meth:`CollisionMap.from_observation <bayesgrasp.planning.collision_map.CollisionMap.from_observation>`.
            q_observed: (n,) the arm's configuration when the views were taken, where the cameras
                may have seen it: observed voxels within ``robot_clearance`` (m) of the arm and
                hand there are dropped.  None (default): nothing is dropped (keep the arm out of the crop).

        Raises:
            TypeError: wrong argument types.
            ValueError: bad sizes or crop, or the arm at home touches the observed boxes.
        """
        if not isinstance(observation, Observation):
            raise TypeError(f"observation must be a bayesgrasp.planning.Observation, got {type(observation).__name__}")
        _check_specs(arm, hand)
        world = World()
        try:
            loaded = Arm(world, arm, hand)
            if q_observed is not None:
                loaded.set_joints(np.asarray(q_observed, dtype=np.float64))
            cmap = CollisionMap.from_observation(
                observation, voxel_size=voxel_size, padding=padding, low=low, high=high,
                unknown=unknown, table_seed=table_seed,  # type: ignore[arg-type]
                robot=None if q_observed is None else loaded, robot_clearance=robot_clearance)
            loaded.home()
            return cls._in_world(cmap, loaded, config)
        except BaseException:
            world.close()
            raise

    def close(self) -> None:
        """Close the world :meth:`from_observation` built (nothing for a planner given an arm)."""
        if self._owned_world is not None:
            self._owned_world.close()
            self._owned_world = None

    def __enter__(self) -> MotionPlanner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def state_valid(self, q: np.ndarray) -> bool:
        """The path's validity check of one configuration (n,): the arm and the open hand clear of every
        obstacle by ``collision_margin`` and free of self-collision (arm-arm and hand-arm)."""
        return not self.arm.in_collision(np.asarray(q, dtype=np.float64), margin=self.config.collision_margin,
                                         hand=True)

    # ------------------------------------------------------------- helpers
    def _candidates(self, T: np.ndarray) -> list[np.ndarray]:
        return [T, T @ _flip_z()] if _symmetric(self.arm) else [T]

    def _retreat_direction(self, T: np.ndarray) -> np.ndarray:
        approach = T[:3, 2]
        from_vertical = math.acos(float(np.clip(-approach[2], -1.0, 1.0)))
        return np.array([0.0, 0.0, 1.0]) if from_vertical > self.config.vertical_threshold else -approach

    def _ik(self, T_world: np.ndarray, q_init: np.ndarray, seed: int, restarts: int):
        Tb = self.arm.world_to_base(torch.tensor(np.asarray(T_world), dtype=torch.float64))
        return solve_ik(self.chain, Tb, generator=seed, q_init=torch.tensor(q_init, dtype=torch.float64),
                        n_restarts=restarts)

    def reachable(self, T_world_grasps: Sequence[np.ndarray], *, seed: int, q_start: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Which grasps have an IK solution (either symmetric pose), all solved in one batch.

        Args:
            T_world_grasps: B grasp poses (4, 4).
            seed: the IK restarts' seed.
            q_start: (n,) configuration the solutions start from (None: the arm's current one).

        Returns:
            ``(ok (B,) bool, q (B, n))``: the grasp configuration of the first pose that reached.
        """
        Ts = [check_transform(T, f"T_world_grasps[{i}]") for i, T in enumerate(T_world_grasps)]
        if not Ts:
            return np.zeros(0, dtype=bool), np.zeros((0, self.chain.n_dof))
        q0 = self.arm.joint_values() if q_start is None else np.asarray(q_start, dtype=np.float64)
        poses = [c for T in Ts for c in self._candidates(T)]
        res = self._ik(np.stack(poses), q0, seed, self.config.ik_restarts)
        k = len(poses) // len(Ts)
        ok = res.success.numpy().reshape(len(Ts), k)
        q = res.q.numpy().reshape(len(Ts), k, -1)
        first = ok.argmax(1)
        return ok.any(1), q[np.arange(len(Ts)), first]

    def _line(self, T_from: np.ndarray, offset: np.ndarray, q_from: np.ndarray, seed: int,
              ) -> np.ndarray | None:
        """Joint waypoints (W + 1, n) along ``T_from`` translated by t * offset, t in [0, 1]; None if broken."""
        n = max(1, int(math.ceil(float(np.linalg.norm(offset)) / self.config.cartesian_step)))
        poses = np.stack([translation(offset * i / n) @ T_from for i in range(1, n + 1)])
        # All waypoints in one batch from the grasp configuration; a jump between neighbours
        # (another IK branch) breaks the line.
        res = self._ik(poses, q_from, seed, 1)
        if not bool(res.success.all()):
            return None
        q = np.concatenate([q_from[None], res.q.numpy()])
        if np.abs(np.diff(q, axis=0)).max() > self.config.max_joint_jump:
            return None
        return q

    def _segment_free(self, path: np.ndarray, *, hand: bool, margin: float) -> bool:
        dense = interpolate_joints(torch.tensor(path), self.config.check_resolution).numpy()
        return not any(self.arm.in_collision(q, margin=margin, hand=hand) for q in dense)

    # ---------------------------------------------------------------- plan
    def plan(self, T_world_grasp: np.ndarray, *, seed: int, q_start: np.ndarray | None = None
             ) -> GraspMotion | MotionFailure:
        """Plan the motion for one grasp (see the module docstring); the arm is left where it was.

        Args:
            T_world_grasp: (4, 4) the grasp frame in the world.
            seed: int >= 0, seeds the IK restarts and OMPL's samplers.
            q_start: (n,) start configuration (None: the arm's current one).
        """
        T = check_transform(T_world_grasp, "T_world_grasp")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {seed!r}")
        t0 = time.perf_counter()
        arm, cfg = self.arm, self.config
        q_now = arm.joint_values()
        start = q_now if q_start is None else np.asarray(q_start, dtype=np.float64)
        try:
            found = None
            reasons = []
            for cand in self._candidates(T):
                res = self._ik(cand, start, seed, cfg.ik_restarts)
                if not bool(res.success[0]):
                    reasons.append("grasp pose out of reach")
                    continue
                q_grasp = res.q[0].numpy()
                back = self._line(cand, -cand[:3, 2] * cfg.pregrasp_distance, q_grasp, seed)
                if back is None:
                    reasons.append("no continuous approach")
                    continue
                up = self._line(cand, self._retreat_direction(cand) * cfg.retreat_distance, q_grasp, seed)
                if up is None:
                    reasons.append("no continuous retreat")
                    continue
                approach = back[::-1].copy()
                if arm.in_collision(approach[0], margin=0.0, hand=False):
                    reasons.append("arm in collision at the pre-grasp")
                    continue
                if arm.in_collision(approach[0], margin=0.0, hand=True):
                    reasons.append("hand in collision at the pre-grasp (the free hand's collision_at_spawn)")
                    continue
                if not (self._segment_free(approach, hand=False, margin=0.0)
                        and self._segment_free(up, hand=False, margin=0.0)):
                    reasons.append("arm in collision on the approach or retreat")
                    continue
                found = (cand, approach, up)
                break
            t_ik = time.perf_counter() - t0
            if found is None:
                return MotionFailure("unreachable", "; ".join(dict.fromkeys(reasons)), time.perf_counter() - t0)
            cand, approach, up = found
            t1 = time.perf_counter()
            transit = self._path(start, approach[0], seed)
            t_path = time.perf_counter() - t1
            if transit is None:
                return MotionFailure("no_path", f"RRT-Connect found no path within {cfg.planning_time} s",
                                     time.perf_counter() - t0)
            return GraspMotion(cand.copy(), transit, approach, up, time.perf_counter() - t0, t_ik, t_path)
        finally:
            arm.set_joints(q_now)

    def _path(self, q_from: np.ndarray, q_to: np.ndarray, seed: int) -> np.ndarray | None:
        """A collision-free joint path (N, n) from ``q_from`` to ``q_to`` (RRT-Connect + shortcuts), or None."""
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        cfg, arm = self.config, self.arm

        def valid(state) -> bool:
            return self.state_valid(np.array([state[i] for i in range(n)]))

        n = self.chain.n_dof
        if arm.in_collision(q_from, margin=cfg.collision_margin) or arm.in_collision(q_to, margin=cfg.collision_margin):
            return None
        straight = np.stack([q_from, q_to])
        if self._segment_free(straight, hand=True, margin=cfg.collision_margin):
            return straight
        level = ou.getLogLevel()
        ou.setLogLevel(ou.LOG_NONE)
        try:
            # OMPL draws every RNG's seed from one process-wide generator: reseed it per plan.
            ou.RNG.setSeed(int(seed) % (2**31 - 2) + 1)
            space = ob.RealVectorStateSpace(n)
            bounds = ob.RealVectorBounds(n)
            for i in range(n):
                bounds.setLow(i, float(self.lower[i]))
                bounds.setHigh(i, float(self.upper[i]))
            space.setBounds(bounds)
            ss = og.SimpleSetup(space)
            ss.setStateValidityChecker(valid)
            si = ss.getSpaceInformation()
            si.setStateValidityCheckingResolution(cfg.check_resolution / space.getMaximumExtent())
            s, g = space.allocState(), space.allocState()
            for i in range(n):
                s[i], g[i] = float(q_from[i]), float(q_to[i])
            ss.setStartAndGoalStates(s, g)
            ss.setPlanner(og.RRTConnect(si))
            status = ss.solve(cfg.planning_time)
            if not (bool(status) and ss.haveExactSolutionPath()):
                return None
            path = ss.getSolutionPath()
            simplifier = og.PathSimplifier(si)
            simplifier.reduceVertices(path, cfg.shortcut_steps)
            simplifier.partialShortcutPath(path, cfg.shortcut_steps)
            out = np.array([[path.getState(k)[i] for i in range(n)] for k in range(path.getStateCount())])
        finally:
            ou.setLogLevel(level)
        if np.abs(out[0] - q_from).max() > 1e-9 or np.abs(out[-1] - q_to).max() > 1e-6:
            return None
        return out


def _check_specs(arm: object, hand: object) -> None:
    if not isinstance(arm, ArmSpec):
        raise TypeError(f"arm must be an ArmSpec (e.g. bayesgrasp.sim.arm.UR5Arm()), got {type(arm).__name__}")
    if not isinstance(hand, GripperSpec):
        raise TypeError(f"hand must be a GripperSpec (e.g. PandaHand()), got {type(hand).__name__}")


def first_reachable(
    planner: MotionPlanner,
    T_world_grasps: Sequence[np.ndarray],
    *,
    seed: NumpySeedLike,
    max_replans: int = 3,
) -> tuple[int | None, GraspMotion | None, ReachabilityLog]:
    """The first ranked grasp the arm can execute, and its motion.

    Grasps without an IK solution are skipped; the others are planned in rank order, moving on
    when a motion fails, at most ``max_replans`` times after the first try.

    Args:
        planner: the arm's motion planner.
        T_world_grasps: ranked grasp poses (4, 4), best first.
        seed: int or numpy Generator; per-grasp seeds are drawn from it.
        max_replans: motions that may fail before giving up (>= 0).

    Returns:
        ``(index into T_world_grasps or None, motion or None, log)``.
    """
    if isinstance(max_replans, bool) or not isinstance(max_replans, int) or max_replans < 0:
        raise ValueError(f"max_replans must be an int >= 0, got {max_replans!r}")
    rng = numpy_rng(seed)
    t0 = time.perf_counter()
    log = ReachabilityLog()
    ok, _ = planner.reachable(T_world_grasps, seed=int(rng.integers(2**31)))
    log.ik_reachable = [bool(v) for v in ok]
    for i, T in enumerate(T_world_grasps):
        if not ok[i]:
            log.skipped_unreachable.append(i)
            continue
        out = planner.plan(T, seed=int(rng.integers(2**31)))
        if isinstance(out, GraspMotion):
            log.tried.append((i, None))
            log.planning_time_s = time.perf_counter() - t0
            return i, out, log
        log.tried.append((i, out))
        if log.n_replans > max_replans:
            break
    log.planning_time_s = time.perf_counter() - t0
    return None, None, log
