"""Seeded clutter scenes (single object, packed, pile) and their records.

A scene is generated from ``(kind, seed, object set, mode)`` by simulation
and stored as a small JSON-serialisable :class:`SceneRecord`: the latents
(object count, table pose, finger torque, frictions) and the *settled* pose
of every object.  :meth:`SceneRecord.build` loads the objects at those poses,
so a rebuilt scene equals the generated one exactly, with no re-simulation.

Latents (the seed thesis, Chapters 9-10; every draw comes from one numpy
Generator in a fixed order, so the same seed gives the same scene):

- object count: ``N ~ Poisson(4) + 1`` in ``mode="train"``; 5 in
  ``mode="eval"``; 1 for ``kind="single"``; or the ``n_objects`` argument;
- table pose: ``x, y ~ N(0, 0.008^2)`` metres (0.008 read as a standard
  deviation), yaw ``~ U(-5, 5)`` degrees.  The table is an unbounded plane,
  so the jitter acts through the placement: object positions are sampled in
  the table frame (centred on the workspace) and mapped to the world;
- finger torque ``~ U(35, 40)`` (recorded here, applied by the lift test);
- lateral friction ``mu ~ U(1, 2)``; spinning friction ``gamma = eta * mu``,
  ``eta ~ N(0.002, 0.0001^2)``; both set on every object.

Placement (clutter protocol): *packed* makes up to 12 attempts, each a random
object at ``x, y ~ U[0.08, 0.22]`` (table frame), yaw ``~ U[0, 2 pi)``, scale
``~ U[0.7, 0.9]`` times the object's base scale, lowered so its AABB bottom is
2 mm above the table (the protocol's "z = 0.05 + half AABB height + 0.002"
for a body centred in its AABB), and removed if after one step it is within
1 mm of another object; then everything settles.  *pile* walls
the region ``[0.02, 0.28]^2`` (0.25 m high), drops objects with uniform SO(3)
orientation at ``xy ~ U[0.10, 0.20]``, ``z = 0.25``, scale ``~ U[0.8, 1.0]``,
settling after each drop, then removes the walls and settles.  *single* places
one object like *packed* at ``x, y ~ U[0.12, 0.18]``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pybullet

from bayesgrasp.rng import NumpySeedLike, numpy_rng
from bayesgrasp.sim.objects import ObjectSet
from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, PhysicsConfig, World

SCENE_KINDS = ("single", "packed", "pile")
MODES = ("train", "eval")
RECORD_VERSION = 1

PACKED_ATTEMPTS = 12
EVAL_OBJECTS = 5


class EmptySceneError(ValueError):
    """No object of the set could be placed: the scene would be an empty table."""


@dataclass(frozen=True)
class SceneLatents:
    """The scene's random physical parameters (see module docstring)."""

    n_objects: int
    table_offset_xy: tuple[float, float]
    table_yaw: float
    finger_torque: float
    lateral_friction: float
    spinning_friction: float


def sample_latents(
    rng: NumpySeedLike, *, mode: str = "train", kind: str = "packed", n_objects: int | None = None
) -> SceneLatents:
    """Draw the latents from their laws (no physics).

    Args:
        rng: numpy Generator or int seed.
        mode: ``"train"`` (``N ~ Poisson(4) + 1``) or ``"eval"`` (``N = 5``).
        kind: ``"single"`` forces ``N = 1``.
        n_objects: overrides the count when given (>= 1).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if kind not in SCENE_KINDS:
        raise ValueError(f"kind must be one of {SCENE_KINDS}, got {kind!r}")
    if n_objects is not None and (int(n_objects) != n_objects or n_objects < 1):
        raise ValueError(f"n_objects must be an integer >= 1, got {n_objects!r}")
    g = numpy_rng(rng)
    # Always draw the count so the later draws do not depend on mode / overrides.
    n_drawn = int(g.poisson(4.0)) + 1
    if n_objects is not None:
        n = int(n_objects)
    elif kind == "single":
        n = 1
    elif mode == "eval":
        n = EVAL_OBJECTS
    else:
        n = n_drawn
    offset = g.normal(0.0, 0.008, size=2)
    yaw = math.radians(float(g.uniform(-5.0, 5.0)))
    torque = float(g.uniform(35.0, 40.0))
    mu = float(g.uniform(1.0, 2.0))
    eta = float(g.normal(0.002, 0.0001))
    return SceneLatents(n, (float(offset[0]), float(offset[1])), yaw, torque, mu, eta * mu)


@dataclass
class PlacedObject:
    """One object of a scene: set entry ``name``, ``urdf`` path, total ``scale``, settled pose."""

    name: str
    urdf: str
    scale: float
    pos: list[float]
    quat_xyzw: list[float]


@dataclass
class SceneRecord:
    """A generated scene: enough to rebuild it exactly.  JSON via :meth:`to_json`.

    Attributes:
        seed: the generator seed.
        kind: ``"single"``, ``"packed"`` or ``"pile"``.
        mode: ``"train"`` or ``"eval"`` (the object-count law).
        object_set: the set's name.
        n_requested: objects asked for (placed objects may be fewer).
        objects: the objects at rest, in load order.
        lateral_friction, spinning_friction: set on every object.
        finger_torque: for the lift test (N m, as in the seed's U(35, 40)).
        table_offset_xy (2,), table_yaw: table pose relative to the workspace centre.
        settled: whether the last settle came to rest before its time-out.
    """

    seed: int
    kind: str
    mode: str
    object_set: str
    n_requested: int
    objects: list[PlacedObject]
    lateral_friction: float
    spinning_friction: float
    finger_torque: float
    table_offset_xy: list[float]
    table_yaw: float
    settled: bool = True
    version: int = RECORD_VERSION
    extra: dict = field(default_factory=dict)

    @property
    def config_name(self) -> str:
        """``"<kind>/<mode>"``, e.g. ``"packed/eval"``."""
        return f"{self.kind}/{self.mode}"

    @property
    def T_world_table(self) -> np.ndarray:
        """Table frame (centre of its top, z up) in the world, (4, 4) float64."""
        return _T_world_table(self.table_offset_xy, self.table_yaw)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        """JSON text; floats are written with full precision (exact round trip)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> SceneRecord:
        if data.get("version") != RECORD_VERSION:
            raise ValueError(
                f"scene record version {data.get('version')!r} is not {RECORD_VERSION}"
            )
        data = dict(data)
        data["objects"] = [PlacedObject(**o) for o in data["objects"]]
        return cls(**data)

    @classmethod
    def from_json(cls, text: str) -> SceneRecord:
        return cls.from_dict(json.loads(text))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> SceneRecord:
        return cls.from_json(Path(path).read_text())

    def build(self, world: World) -> list[int]:
        """Load the scene into an object-free ``world``; return body ids in record order."""
        if world.bodies:
            raise ValueError(f"world already holds objects {world.bodies}; build needs none")
        world.set_table_pose((*self.table_offset_xy, 0.0), self.table_yaw)
        ids = []
        for o in self.objects:
            body = world.load_urdf(o.urdf, o.pos, o.quat_xyzw, scale=o.scale)
            # loadURDF places the link frame; the recorded pose is the base
            # (inertial) frame that get_pose reports, so set that exactly.
            world.set_pose(body, o.pos, o.quat_xyzw)
            _set_friction(world, body, self.lateral_friction, self.spinning_friction)
            ids.append(body)
        return ids


def _T_world_table(offset_xy: list[float] | tuple[float, float], yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [WORKSPACE_SIZE / 2 + offset_xy[0], WORKSPACE_SIZE / 2 + offset_xy[1], TABLE_HEIGHT]
    return T


def _set_friction(world: World, body: int, mu: float, gamma: float) -> None:
    pybullet.changeDynamics(
        body, -1, lateralFriction=mu, spinningFriction=gamma, physicsClientId=world.client
    )


def _table_xy_to_world(T: np.ndarray, x: float, y: float) -> tuple[float, float]:
    # Sampling ranges are workspace coordinates of the nominal table; shift them
    # to the table centre, then apply the table's pose.
    p = T @ np.array([x - WORKSPACE_SIZE / 2, y - WORKSPACE_SIZE / 2, 0.0, 1.0])
    return float(p[0]), float(p[1])


def _yaw_quat(yaw: float, table_yaw: float) -> list[float]:
    return list(pybullet.getQuaternionFromEuler((0.0, 0.0, yaw + table_yaw)))


def _uniform_quat(g: np.random.Generator) -> list[float]:
    q = g.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


def _lower_onto_table(world: World, body: int, table_z: float) -> None:
    lo, _ = world.get_aabb(body)
    pos, quat = world.get_pose(body)
    pos[2] += table_z + 0.002 - lo[2]
    world.set_pose(body, pos, quat)


def _place_packed(
    world: World, g: np.random.Generator, objects: ObjectSet, lat: SceneLatents,
    T: np.ndarray, xy_range: tuple[float, float], attempts: int,
) -> dict[int, tuple[str, str, float]]:
    placed: dict[int, tuple[str, str, float]] = {}
    for _ in range(attempts):
        if len(placed) >= lat.n_objects:
            break
        entry = objects.sample(g)
        x, y = g.uniform(*xy_range, size=2)
        yaw = float(g.uniform(0.0, 2 * math.pi))
        scale = entry.scale * float(g.uniform(0.7, 0.9))
        wx, wy = _table_xy_to_world(T, float(x), float(y))
        body = world.load_urdf(entry.urdf, (wx, wy, 0.2), _yaw_quat(yaw, lat.table_yaw), scale=scale)
        _set_friction(world, body, lat.lateral_friction, lat.spinning_friction)
        _lower_onto_table(world, body, T[2, 3])
        world.step(1)
        # 1 mm rather than 0: after one step a neighbour can sit a hair apart yet
        # still overlap at rest once the newcomer drops its 2 mm.
        if world.is_touching(body, distance=0.001):
            world.remove_body(body)
        else:
            placed[body] = (entry.name, str(entry.urdf), scale)
    return placed


def _place_pile(
    world: World, g: np.random.Generator, objects: ObjectSet, lat: SceneLatents, T: np.ndarray
) -> dict[int, tuple[str, str, float]]:
    lo, hi, height, t = 0.02, 0.28, 0.25, 0.01
    c, half = (lo + hi) / 2, (hi - lo) / 2
    z = TABLE_HEIGHT + height / 2
    walls = []
    for dx, dy, hx, hy in ((-1, 0, t, half + 2 * t), (1, 0, t, half + 2 * t),
                           (0, -1, half, t), (0, 1, half, t)):
        wx, wy = _table_xy_to_world(T, c + dx * (half + t), c + dy * (half + t))
        walls.append(world.add_box((hx, hy, height / 2), (wx, wy, z),
                                   _yaw_quat(0.0, lat.table_yaw), rgba=(0.5, 0.5, 0.5, 0.3)))
    placed: dict[int, tuple[str, str, float]] = {}
    for _ in range(lat.n_objects):
        entry = objects.sample(g)
        quat = _uniform_quat(g)
        x, y = g.uniform(0.10, 0.20, size=2)
        scale = entry.scale * float(g.uniform(0.8, 1.0))
        wx, wy = _table_xy_to_world(T, float(x), float(y))
        body = world.load_urdf(entry.urdf, (wx, wy, 0.25), quat, scale=scale)
        _set_friction(world, body, lat.lateral_friction, lat.spinning_friction)
        placed[body] = (entry.name, str(entry.urdf), scale)
        world.settle()
    for w in walls:
        world.remove_body(w)
    return placed


def generate_scene(
    kind: str,
    seed: int,
    object_set: ObjectSet,
    *,
    mode: str = "train",
    n_objects: int | None = None,
    config: PhysicsConfig | None = None,
    world: World | None = None,
) -> SceneRecord:
    """Generate a scene by simulation and return its record.

    Args:
        kind: ``"single"``, ``"packed"`` or ``"pile"``.
        seed: int seed (recorded); same arguments give the same record.
        object_set: where objects are drawn from.
        mode: ``"train"`` or ``"eval"`` object-count law.
        n_objects: fixed object count (overrides the law).
        config: physics parameters (default: ``world.config`` or the protocol's).
        world: also build the scene into this object-free world (from the
            record, so exactly the recorded poses).  The simulation itself
            always runs in a fresh private world, so the result never depends
            on what ``world`` did before.

    Raises:
        EmptySceneError: no object is left once the scene settles (every one
            overlapped or left the workspace: objects too large, or broken
            geometry), rather than an empty scene a benchmark would count as cleared.
    """
    if kind not in SCENE_KINDS:
        raise ValueError(f"kind must be one of {SCENE_KINDS}, got {kind!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int (recorded in the scene), got {type(seed).__name__}")
    if not isinstance(object_set, ObjectSet):
        raise TypeError(f"object_set must be an ObjectSet, got {type(object_set).__name__}")
    if world is not None:
        if not isinstance(world, World):
            raise TypeError(f"world must be a World, got {type(world).__name__}")
        if world.bodies:
            raise ValueError(f"world already holds objects {world.bodies}; generate_scene needs none")
    g = numpy_rng(int(seed))
    lat = sample_latents(g, mode=mode, kind=kind, n_objects=n_objects)
    # Always simulate in a fresh world: PyBullet's results depend on a world's
    # history (body ids, broadphase order), so a reused world would break
    # "same seed, same scene".  A caller's world receives the exact result.
    with World(config if world is None else world.config) as w:
        w.set_table_pose((*lat.table_offset_xy, 0.0), lat.table_yaw)
        T = _T_world_table(lat.table_offset_xy, lat.table_yaw)
        if kind == "pile":
            placed = _place_pile(w, g, object_set, lat, T)
        elif kind == "packed":
            placed = _place_packed(w, g, object_set, lat, T, (0.08, 0.22), PACKED_ATTEMPTS)
        else:
            placed = _place_packed(w, g, object_set, lat, T, (0.12, 0.18), PACKED_ATTEMPTS)
        settled = w.settle()
        objects = []
        for body in w.bodies:
            if body not in placed:
                continue
            name, urdf, scale = placed[body]
            pos, quat = w.get_pose(body)
            objects.append(PlacedObject(name, urdf, scale, pos.tolist(), quat.tolist()))
    if not objects:
        tried = sorted({f"{name} ({urdf})" for name, urdf, _ in placed.values()})
        shown = "; ".join(tried[:3]) + (f"; and {len(tried) - 3} more" if len(tried) > 3 else "")
        raise EmptySceneError(
            f"{kind} scene seed {seed}: none of the {lat.n_objects} requested objects of set "
            f"{object_set.name!r} could be placed: all left the workspace or overlapped "
            f"(objects lost: {shown or 'none'}); check their size, scale and geometry"
        )
    record = SceneRecord(
        seed=int(seed), kind=kind, mode=mode, object_set=object_set.name,
        n_requested=lat.n_objects, objects=objects,
        lateral_friction=lat.lateral_friction, spinning_friction=lat.spinning_friction,
        finger_torque=lat.finger_torque, table_offset_xy=list(lat.table_offset_xy),
        table_yaw=lat.table_yaw, settled=bool(settled),
    )
    if world is not None:
        record.build(world)
    return record
