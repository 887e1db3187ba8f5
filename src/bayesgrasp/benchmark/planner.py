"""The planner interface of the clutter benchmark: observation -> ranked grasps.

A planner is any callable ``planner(observation) -> PlannerOutput`` (or a
sequence of :class:`~bayesgrasp.planning.grasp.Grasp`, which :func:`run_planner`
ranks and times). The benchmark loop only talks to planners through
:func:`run_planner`, so this project's MAP and prior-sampling planners and the
baselines (the antipodal heuristic, VGN) all run on exactly the same
observations: :class:`~bayesgrasp.planning.observation.Observation` (the one
observation type; in the benchmark the world frame is the workspace frame) and
return the one grasp type, :class:`~bayesgrasp.planning.grasp.Grasp` (both
re-exported here).

Privileged simulator state (:class:`SimulatorState`: the world, the hand, the
scene record) is never part of an observation. Only planners marked
:func:`privileged` (scripted oracles in tests) are called as
``planner(observation, state)`` with it; every other planner sees the observation alone.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from bayesgrasp.planning.grasp import Grasp
from bayesgrasp.planning.observation import Observation

__all__ = [
    "Grasp",
    "Observation",
    "Planner",
    "PlannerOutput",
    "SimulatorState",
    "as_planner_output",
    "is_privileged",
    "planner_name",
    "privileged",
    "run_planner",
    "time_planner",
]

_F = TypeVar("_F")


@dataclass(frozen=True)
class SimulatorState:
    """Privileged simulator state of a benchmark round, for planners marked :func:`privileged` only.

    Attributes:
        world: the :class:`~bayesgrasp.sim.world.World` holding the scene.
        gripper: the round's :class:`~bayesgrasp.sim.gripper.Gripper` (parked).
        record: the scene's :class:`~bayesgrasp.sim.scenes.SceneRecord`.
    """

    world: Any
    gripper: Any
    record: Any


def privileged(planner: _F) -> _F:
    """Mark ``planner`` as allowed the simulator's state: it is called as ``planner(observation, state)``.

    For scripted oracle planners (tests); returns ``planner`` itself.
    """
    planner.privileged = True  # type: ignore[attr-defined]
    return planner


def is_privileged(planner: object) -> bool:
    """True for planners marked :func:`privileged`."""
    return getattr(planner, "privileged", False) is True


@dataclass(frozen=True)
class PlannerOutput:
    """Ranked grasps (best first) with their scores and the wall-clock planning time.

    Attributes:
        grasps: grasps sorted by non-increasing score.
        scores: ``(N,)`` float64, equal to ``[g.score for g in grasps]``.
        planning_time_s: time spent planning (s), >= 0.
    """

    grasps: tuple[Grasp, ...]
    scores: np.ndarray
    planning_time_s: float

    def __post_init__(self) -> None:
        grasps = tuple(self.grasps)
        for i, g in enumerate(grasps):
            if not isinstance(g, Grasp):
                raise TypeError(f"grasps[{i}] must be a Grasp, got {type(g).__name__}")
        s = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if s.shape[0] != len(grasps):
            raise ValueError(f"scores has {s.shape[0]} entries for {len(grasps)} grasps")
        if len(grasps) and not np.allclose(s, [g.score for g in grasps]):
            raise ValueError("scores must equal the grasps' scores")
        if np.any(np.diff(s) > 0):
            raise ValueError("grasps must be ranked by non-increasing score")
        t = self.planning_time_s
        if not (isinstance(t, (int, float, np.floating)) and math.isfinite(t) and t >= 0):
            raise ValueError(f"planning_time_s must be a finite number >= 0, got {t!r}")
        object.__setattr__(self, "grasps", grasps)
        object.__setattr__(self, "scores", s)
        object.__setattr__(self, "planning_time_s", float(t))

    def __len__(self) -> int:
        return len(self.grasps)

    @property
    def best(self) -> Grasp | None:
        """The top-ranked grasp, or None when the planner found none."""
        return self.grasps[0] if self.grasps else None


@runtime_checkable
class Planner(Protocol):
    """Anything callable on an observation that returns ranked grasps.

    Implementations should set ``name`` (used in logs); plain functions work too. A planner
    marked :func:`privileged` takes ``(observation, state)`` instead.
    """

    def __call__(self, observation: Observation) -> PlannerOutput | Sequence[Grasp]: ...


def as_planner_output(result: PlannerOutput | Sequence[Grasp], planning_time_s: float) -> PlannerOutput:
    """Normalise a planner's return value: rank a bare sequence of grasps by score."""
    if isinstance(result, PlannerOutput):
        return result
    if result is None:
        raise TypeError("a planner must return a PlannerOutput or a sequence of Grasp, got None")
    grasps = sorted(result, key=lambda g: -g.score) if len(result) else []
    return PlannerOutput(tuple(grasps), np.array([g.score for g in grasps]), planning_time_s)


def run_planner(
    planner: Callable[..., PlannerOutput | Sequence[Grasp]],
    observation: Observation,
    *,
    state: SimulatorState | None = None,
) -> PlannerOutput:
    """Call ``planner`` on ``observation``, timing it; always returns a ranked :class:`PlannerOutput`.

    A planner that reports its own ``planning_time_s`` keeps it (it may exclude
    work such as TSDF fusion shared by all planners); otherwise the wall clock
    of the call is used.

    Args:
        planner: the planner; one marked :func:`privileged` is called as
            ``planner(observation, state)``.
        observation: what every planner sees.
        state: the simulator's state, handed to privileged planners only.

    Raises:
        TypeError: ``planner`` is not callable, or is privileged and no ``state`` is given.
    """
    if not callable(planner):
        raise TypeError(f"planner must be callable, got {type(planner).__name__}")
    if is_privileged(planner) and state is None:
        raise TypeError(f"{planner_name(planner)} is a privileged planner: it needs the simulator state")
    t0 = time.perf_counter()
    result = planner(observation, state) if is_privileged(planner) else planner(observation)
    elapsed = time.perf_counter() - t0
    return as_planner_output(result, elapsed)


def time_planner(
    planner: Callable[[Observation], PlannerOutput | Sequence[Grasp]],
    observation: object,
    *,
    repeats: int = 20,
    warmup: int = 3,
) -> np.ndarray:
    """``(repeats,)`` planning times (s) of ``planner`` on one observation, after ``warmup`` calls.

    Each time is the planner's own ``planning_time_s`` (see :func:`run_planner`).
    Report the median and name the hardware: the numbers depend on the machine.
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0, got {repeats}, {warmup}")
    for _ in range(warmup):
        run_planner(planner, observation)  # type: ignore[arg-type]
    return np.array([run_planner(planner, observation).planning_time_s for _ in range(repeats)])  # type: ignore[arg-type]


def planner_name(planner: object) -> str:
    """A planner's ``name`` attribute, else its function / class name."""
    name = getattr(planner, "name", None)
    if isinstance(name, str) and name:
        return name
    return getattr(planner, "__name__", type(planner).__name__)
