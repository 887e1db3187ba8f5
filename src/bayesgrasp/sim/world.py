"""A PyBullet world in the clutter benchmark's workspace frame.

The world frame *is* the workspace frame of the clutter-removal protocol: a
cube of side :data:`WORKSPACE_SIZE` (0.30 m) with its origin at a bottom
corner, the table top at ``z = TABLE_HEIGHT`` (0.05 m).  The table is
PyBullet's ``plane.urdf`` (a 200 m collision slab whose top face is the
plane) placed with its top at ``z = 0.05``; there is no second floor below it,
so nothing can fall under the table.

Every :class:`World` owns its own physics client (DIRECT unless ``gui=True``)
and passes ``physicsClientId`` on every call, so several worlds coexist in one
process.  Pass :attr:`World.client` as ``physicsClientId`` to any direct
PyBullet call.

Bodies are tracked by role: ``"object"`` bodies (what :attr:`World.bodies`
lists and what settling / workspace cleaning act on), ``"gripper"`` and
``"fixture"`` bodies (the hand, temporary walls), and the table.
"""

from __future__ import annotations

import math
import os
import pkgutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
import pybullet
import pybullet_data

#: Side of the cubic workspace (6 x the Panda's 5 cm finger depth), metres.
WORKSPACE_SIZE = 0.30
#: Height of the table top in the workspace frame, metres.
TABLE_HEIGHT = 0.05

_ROLES = ("object", "gripper", "fixture")
#: PyBullet's limits: shapes in one compound collision shape, links (base included) in one multibody.
_COMPOUND_MAX = 16
_LINKS_MAX = 128
_RENDERERS = ("tiny", "egl", "auto")


@dataclass(frozen=True)
class PhysicsConfig:
    """Physics and settling parameters (defaults: the clutter protocol).

    Attributes:
        time_step: simulation step, seconds.
        solver_iterations: constraint solver iterations per step.
        gravity: gravitational acceleration along world z, m/s^2.
        settle_min_steps: steps always taken before checking for rest.
        settle_velocity: a body is at rest when ``|v| + |omega|`` (m/s + rad/s)
            is at most this.
        settle_max_time: default time after which settling gives up, seconds.
    """

    time_step: float = 1.0 / 240.0
    solver_iterations: int = 150
    gravity: float = -9.81
    settle_min_steps: int = 60
    settle_velocity: float = 0.01
    settle_max_time: float = 2.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_step) and self.time_step > 0):
            raise ValueError(f"time_step must be finite and > 0, got {self.time_step!r}")
        if int(self.solver_iterations) != self.solver_iterations or self.solver_iterations < 1:
            raise ValueError(
                f"solver_iterations must be a positive integer, got {self.solver_iterations!r}"
            )
        if not math.isfinite(self.gravity):
            raise ValueError(f"gravity must be finite, got {self.gravity!r}")
        if int(self.settle_min_steps) != self.settle_min_steps or self.settle_min_steps < 0:
            raise ValueError(
                f"settle_min_steps must be a non-negative integer, got {self.settle_min_steps!r}"
            )
        if not (math.isfinite(self.settle_velocity) and self.settle_velocity > 0):
            raise ValueError(
                f"settle_velocity must be finite and > 0, got {self.settle_velocity!r}"
            )
        if not (math.isfinite(self.settle_max_time) and self.settle_max_time > 0):
            raise ValueError(
                f"settle_max_time must be finite and > 0, got {self.settle_max_time!r}"
            )


def _vec(value: Sequence[float], size: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds non-finite values: {arr.tolist()}")
    return arr


def _unit_quat(value: Sequence[float], name: str) -> np.ndarray:
    q = _vec(value, 4, name)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"{name} must be a unit quaternion (x, y, z, w), got norm {n:.6f}")
    # No renormalisation here: PyBullet renormalises itself, and doing it twice
    # would drift a recorded pose by more than the 1-ulp PyBullet leaves.
    return q


class URDFError(ValueError):
    """A URDF file that cannot be loaded; the message names the file and what is wrong."""


#: URDFs already checked by :func:`check_urdf`: (path, mtime_ns, size) -> whether the URDF
#: carries ``<bayesgrasp mass_follows_scale="true"/>`` (:func:`mass_follows_scale`).
_CHECKED_URDFS: dict[tuple[str, int, int], bool] = {}
#: How many folders up PyBullet looks for a relative mesh path (its UrdfFindMeshFile).
_MESH_SEARCH_UP = 5


def _find_mesh(urdf_dir: Path, filename: str) -> bool:
    # PyBullet drops package:// / model://, then tries the name beside the URDF
    # and up to five folders above it, and as given (absolute or from the cwd).
    for prefix in ("package://", "model://"):
        if filename.startswith(prefix):
            filename = filename[len(prefix):]
    name = Path(filename)
    if name.is_absolute():
        return name.is_file()
    candidates = [urdf_dir.joinpath(*([".."] * up), name) for up in range(_MESH_SEARCH_UP + 1)]
    candidates += [name, Path(pybullet_data.getDataPath()) / name]
    return any(c.is_file() for c in candidates)


def check_urdf(path: str | os.PathLike[str]) -> Path:
    """Check that ``path`` is a readable URDF whose mesh files exist; return it as a Path.

    The XML is parsed with :mod:`xml.etree.ElementTree` (so a syntax error is
    reported with its line and column) and every ``<mesh filename=...>`` is
    looked up where PyBullet would look.  A file that passed is remembered by
    (path, modification time, size), so loading it again costs one ``stat``.

    Raises:
        FileNotFoundError: no file at ``path``, or a mesh it names is missing.
        URDFError: not well-formed XML, or its root element is not ``<robot>``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: no URDF file at {path}")
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key in _CHECKED_URDFS:
        return path
    _CHECKED_URDFS[key] = _parse_urdf(path)
    return path


def mass_follows_scale(path: str | os.PathLike[str]) -> bool:
    """Whether the URDF at ``path`` is a solid whose mass and inertia follow its load scale.

    True for URDFs generated from meshes by :func:`bayesgrasp.sim.objects.mesh_to_urdf`
    (they carry ``<bayesgrasp mass_follows_scale="true"/>``); hand-written URDFs keep
    the mass they state at every scale, as PyBullet does.
    """
    path = check_urdf(path)
    st = path.stat()
    flag = _CHECKED_URDFS.get((str(path.resolve()), st.st_mtime_ns, st.st_size))
    return _parse_urdf(path) if flag is None else flag


def _parse_urdf(path: Path) -> bool:
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        from xml.parsers.expat import ErrorString

        line, col = err.position
        raise URDFError(
            f"{path} is not a valid URDF: XML {ErrorString(err.code)} at line {line}, column {col + 1}"
        ) from err
    except (OSError, UnicodeDecodeError) as err:
        raise URDFError(f"{path} could not be read as a URDF: {err}") from err
    if root.tag != "robot":
        raise URDFError(f"{path} is not a URDF: its root element is <{root.tag}>, not <robot>")
    for link in root.iter("link"):
        for mesh in link.iter("mesh"):
            filename = mesh.get("filename")
            if not filename:
                raise URDFError(f"{path}: link {link.get('name')!r} has a <mesh> without a filename")
            if not _find_mesh(path.parent, filename):
                raise FileNotFoundError(
                    f"{path}: link {link.get('name')!r} refers to mesh {filename!r}, which does not exist "
                    f"(looked beside the URDF, in {path.parent / filename})"
                )
    marker = root.find("bayesgrasp")
    return marker is not None and marker.get("mass_follows_scale") == "true"


class World:
    """One PyBullet simulation in the workspace frame, with its own client.

    Args:
        config: physics and settling parameters.
        gui: open the PyBullet GUI instead of a headless DIRECT client.
        renderer: ``"tiny"`` (TinyRenderer, always available), ``"egl"``
            (the EGL plugin; ValueError if it cannot load) or ``"auto"`` (EGL
            when it loads, else TinyRenderer).  The plugin must load before
            any body, hence here.  :attr:`renderer` says which one is in use.

    Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        config: PhysicsConfig | None = None,
        *,
        gui: bool = False,
        renderer: str = "tiny",
    ) -> None:
        if config is None:
            config = PhysicsConfig()
        if not isinstance(config, PhysicsConfig):
            raise TypeError(f"config must be a PhysicsConfig, got {type(config).__name__}")
        if renderer not in _RENDERERS:
            raise ValueError(f"renderer must be one of {_RENDERERS}, got {renderer!r}")
        self.config = config
        self.gui = bool(gui)
        self.client: int = int(pybullet.connect(pybullet.GUI if gui else pybullet.DIRECT))
        if self.client < 0:
            raise ValueError("could not connect to PyBullet (is a GUI already open?)")
        self._closed = False
        self._roles: dict[int, str] = {}
        self._states: dict[int, dict[int, str]] = {}
        self._egl_plugin: int | None = None
        self.renderer = "gui" if gui else "tiny"
        if not gui and renderer in ("egl", "auto"):
            self._egl_plugin = self._load_egl()
            if self._egl_plugin is not None:
                self.renderer = "egl"
            elif renderer == "egl":
                self.close()
                raise ValueError("renderer='egl' requested but the EGL plugin did not load")
        p = pybullet
        p.setTimeStep(config.time_step, physicsClientId=self.client)
        p.setPhysicsEngineParameter(
            numSolverIterations=int(config.solver_iterations), physicsClientId=self.client
        )
        p.setGravity(0.0, 0.0, config.gravity, physicsClientId=self.client)
        self.table_id: int = self._load_table((0.0, 0.0, 0.0), 0.0)

    # ------------------------------------------------------------------ setup
    def _load_egl(self) -> int | None:
        loader = pkgutil.get_loader("eglRenderer")
        if loader is None:
            return None
        plugin = pybullet.loadPlugin(
            loader.get_filename(), "_eglRendererPlugin", physicsClientId=self.client
        )
        return int(plugin) if plugin >= 0 else None

    def _load_table(self, offset_xyz: Sequence[float], yaw: float) -> int:
        pos = np.array([WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT]) + np.asarray(
            offset_xyz, dtype=np.float64
        )
        quat = pybullet.getQuaternionFromEuler((0.0, 0.0, float(yaw)))
        return int(
            pybullet.loadURDF(
                os.path.join(pybullet_data.getDataPath(), "plane.urdf"),
                pos.tolist(),
                quat,
                useFixedBase=True,
                physicsClientId=self.client,
            )
        )

    def set_table_pose(self, offset_xyz: Sequence[float], yaw: float) -> None:
        """Move the table: ``offset_xyz`` (3,) from its nominal centre, ``yaw`` rad.

        The table top stays at ``z = TABLE_HEIGHT + offset_xyz[2]``.
        """
        off = _vec(offset_xyz, 3, "offset_xyz")
        if not math.isfinite(yaw):
            raise ValueError(f"yaw must be finite, got {yaw!r}")
        pos = np.array([WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT]) + off
        quat = pybullet.getQuaternionFromEuler((0.0, 0.0, float(yaw)))
        pybullet.resetBasePositionAndOrientation(
            self.table_id, pos.tolist(), quat, physicsClientId=self.client
        )

    # ----------------------------------------------------------------- bodies
    def load_urdf(
        self,
        path: str | os.PathLike[str],
        pos: Sequence[float],
        quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        *,
        scale: float = 1.0,
        fixed: bool = False,
        role: str = "object",
    ) -> int:
        """Load a URDF at ``pos`` (3,) / ``quat_xyzw`` (4,) and return its body id.

        ``role`` is ``"object"`` (listed in :attr:`bodies`), ``"gripper"`` or
        ``"fixture"`` (neither listed nor removed by workspace cleaning).

        Raises:
            FileNotFoundError: no file at ``path``, or a mesh it refers to is missing.
            URDFError: ``path`` is not a well-formed URDF, or PyBullet fails to load it
                (the message names the file: :func:`check_urdf`).
        """
        self._check_open()
        path = check_urdf(path)
        if role not in _ROLES:
            raise ValueError(f"role must be one of {_ROLES}, got {role!r}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be finite and > 0, got {scale!r}")
        p = _vec(pos, 3, "pos")
        q = _unit_quat(quat_xyzw, "quat_xyzw")
        solid = mass_follows_scale(path)
        try:
            body = pybullet.loadURDF(
                str(path),
                p.tolist(),
                q.tolist(),
                useFixedBase=bool(fixed),
                globalScaling=float(scale),
                # A generated solid's inertia is the mesh's own (about its COM, in the mesh's axes);
                # for other URDFs PyBullet recomputes it from the collision shapes, as before.
                flags=pybullet.URDF_USE_INERTIA_FROM_FILE if solid else 0,
                physicsClientId=self.client,
            )
        except pybullet.error as err:  # "Cannot load URDF file.", without the file's name
            raise URDFError(f"{path}: PyBullet could not load this URDF ({err})") from err
        if body < 0:
            raise URDFError(f"{path}: PyBullet could not load this URDF")
        if solid and scale != 1.0 and not fixed:
            # globalScaling scales geometry and the inertial origin, not mass or inertia:
            # a solid of the same density weighs s^3 as much and its inertia goes as s^5.
            info = pybullet.getDynamicsInfo(int(body), -1, physicsClientId=self.client)
            pybullet.changeDynamics(
                int(body), -1, mass=float(info[0]) * scale**3,
                localInertiaDiagonal=[float(v) * scale**5 for v in info[2]],
                physicsClientId=self.client,
            )
        self._roles[int(body)] = role
        return int(body)

    def add_box(
        self,
        half_extents: Sequence[float],
        pos: Sequence[float],
        quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        *,
        mass: float = 0.0,
        role: str = "fixture",
        rgba: Sequence[float] = (0.6, 0.6, 0.6, 1.0),
    ) -> int:
        """Add a box of ``half_extents`` (3,) metres at ``pos`` / ``quat_xyzw``; return its id.

        ``mass = 0`` makes it static (walls, test targets).
        """
        self._check_open()
        he = _vec(half_extents, 3, "half_extents")
        if np.any(he <= 0):
            raise ValueError(f"half_extents must be > 0, got {he.tolist()}")
        if role not in _ROLES:
            raise ValueError(f"role must be one of {_ROLES}, got {role!r}")
        if not (math.isfinite(mass) and mass >= 0):
            raise ValueError(f"mass must be finite and >= 0, got {mass!r}")
        p = _vec(pos, 3, "pos")
        q = _unit_quat(quat_xyzw, "quat_xyzw")
        col = pybullet.createCollisionShape(
            pybullet.GEOM_BOX, halfExtents=he.tolist(), physicsClientId=self.client
        )
        vis = pybullet.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=he.tolist(), rgbaColor=list(rgba),
            physicsClientId=self.client,
        )
        body = int(
            pybullet.createMultiBody(
                baseMass=float(mass),
                baseCollisionShapeIndex=col,
                baseVisualShapeIndex=vis,
                basePosition=p.tolist(),
                baseOrientation=q.tolist(),
                physicsClientId=self.client,
            )
        )
        self._roles[body] = role
        return body

    def add_boxes(
        self,
        half_extents: np.ndarray,
        centres: np.ndarray,
        pos: Sequence[float] = (0.0, 0.0, 0.0),
        quat_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
        *,
        role: str = "fixture",
    ) -> list[int]:
        """Add M static boxes (collision only, no visual) in as few bodies as PyBullet allows; return their ids.

        PyBullet holds at most 16 shapes in one compound shape and 128 links in one multibody, so
        the boxes go 16 to a link and up to 2048 to a body, in the order given (give neighbours
        next to each other: a link's bounding box is what the broad phase sees).

        Args:
            half_extents: (M, 3) half sides, metres (> 0).
            centres: (M, 3) box centres in the bodies' frame.
            pos, quat_xyzw: the bodies' frame in the world.
            role: their role (default ``"fixture"``).
        """
        self._check_open()
        he = np.asarray(half_extents, dtype=np.float64)
        c = np.asarray(centres, dtype=np.float64)
        if he.ndim != 2 or he.shape[1] != 3 or he.shape != c.shape or he.shape[0] == 0:
            raise ValueError(f"half_extents and centres must both be (M, 3) with M >= 1, got {he.shape} and {c.shape}")
        if not (np.isfinite(he).all() and np.isfinite(c).all()) or np.any(he <= 0):
            raise ValueError("half_extents must be finite and > 0 and centres finite")
        if role not in _ROLES:
            raise ValueError(f"role must be one of {_ROLES}, got {role!r}")
        p = _vec(pos, 3, "pos")
        q = _unit_quat(quat_xyzw, "quat_xyzw")
        cl = self.client
        shapes = []
        for i in range(0, he.shape[0], _COMPOUND_MAX):
            k = min(_COMPOUND_MAX, he.shape[0] - i)
            shape = pybullet.createCollisionShapeArray(
                [pybullet.GEOM_BOX] * k, halfExtents=he[i:i + k].tolist(),
                collisionFramePositions=c[i:i + k].tolist(), physicsClientId=cl,
            )
            if shape < 0:
                raise ValueError(f"PyBullet could not build a compound shape of {k} boxes")
            shapes.append(shape)
        bodies = []
        for j in range(0, len(shapes), _LINKS_MAX):
            base, links = shapes[j], shapes[j + 1:j + _LINKS_MAX]
            n = len(links)
            body = int(pybullet.createMultiBody(
                baseMass=0.0, baseCollisionShapeIndex=base, basePosition=p.tolist(), baseOrientation=q.tolist(),
                linkMasses=[0.0] * n, linkCollisionShapeIndices=links, linkVisualShapeIndices=[-1] * n,
                linkPositions=[[0.0, 0.0, 0.0]] * n, linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
                linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n,
                linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n, linkParentIndices=[0] * n,
                linkJointTypes=[pybullet.JOINT_FIXED] * n, linkJointAxis=[[0.0, 0.0, 1.0]] * n,
                physicsClientId=cl,
            ))
            if body < 0:
                raise ValueError(f"PyBullet could not build a body of {n + 1} compound shapes")
            self._roles[body] = role
            bodies.append(body)
        return bodies

    def remove_body(self, body_id: int) -> None:
        """Remove a body (object, gripper or fixture) from the simulation."""
        self._check_open()
        if body_id not in self._roles:
            raise ValueError(f"body_id {body_id} is not a body loaded through this world")
        pybullet.removeBody(int(body_id), physicsClientId=self.client)
        del self._roles[body_id]

    @property
    def bodies(self) -> list[int]:
        """Ids of the object bodies in the scene (no table, gripper or fixtures)."""
        return sorted(b for b, r in self._roles.items() if r == "object")

    def role(self, body_id: int) -> str:
        """The role a body was loaded with (``"table"`` for the table)."""
        if body_id == self.table_id:
            return "table"
        if body_id not in self._roles:
            raise ValueError(f"body_id {body_id} is not in this world")
        return self._roles[body_id]

    def get_pose(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Base pose of a body: ``pos`` (3,) and ``quat_xyzw`` (4,), float64."""
        self._check_open()
        pos, quat = pybullet.getBasePositionAndOrientation(
            int(body_id), physicsClientId=self.client
        )
        return np.asarray(pos, dtype=np.float64), np.asarray(quat, dtype=np.float64)

    def set_pose(
        self, body_id: int, pos: Sequence[float], quat_xyzw: Sequence[float]
    ) -> None:
        """Teleport a body's base to ``pos`` (3,) / ``quat_xyzw`` (4,) and zero its velocity."""
        self._check_open()
        p = _vec(pos, 3, "pos")
        q = _unit_quat(quat_xyzw, "quat_xyzw")
        pybullet.resetBasePositionAndOrientation(
            int(body_id), p.tolist(), q.tolist(), physicsClientId=self.client
        )
        pybullet.resetBaseVelocity(
            int(body_id), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=self.client
        )

    def get_aabb(self, body_id: int) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounding box of a body's base: ``(lo (3,), hi (3,))``."""
        self._check_open()
        lo, hi = pybullet.getAABB(int(body_id), physicsClientId=self.client)
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

    def closest_points(
        self, body_a: int, body_b: int, distance: float = 0.0
    ) -> list[tuple]:
        """PyBullet closest points between two bodies within ``distance`` metres.

        Unlike ``getContactPoints`` this works right after a body is spawned
        (contact points only exist after the next step).
        """
        self._check_open()
        return list(
            pybullet.getClosestPoints(
                int(body_a), int(body_b), float(distance), physicsClientId=self.client
            )
        )

    def is_touching(
        self, body_id: int, *, distance: float = 0.0, include_table: bool = False
    ) -> bool:
        """Whether ``body_id`` is within ``distance`` of any other body.

        The table counts only with ``include_table=True`` (objects rest on it).
        """
        others = [b for b in self._roles if b != body_id]
        if include_table:
            others.append(self.table_id)
        return any(self.closest_points(body_id, b, distance) for b in others)

    # ---------------------------------------------------------------- stepping
    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` fixed time steps."""
        self._check_open()
        if int(n) != n or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        for _ in range(int(n)):
            pybullet.stepSimulation(physicsClientId=self.client)

    def _max_speed(self) -> float:
        speed = 0.0
        for b in self.bodies:
            lin, ang = pybullet.getBaseVelocity(b, physicsClientId=self.client)
            speed = max(speed, float(np.linalg.norm(lin) + np.linalg.norm(ang)))
        return speed

    def settle(self, max_time: float | None = None) -> bool:
        """Let the objects come to rest, then drop those outside the workspace.

        Steps :attr:`PhysicsConfig.settle_min_steps` times, then until every
        object's ``|v| + |omega|`` is at most ``settle_velocity``, giving up
        after ``max_time`` seconds of simulated time in all (default
        ``config.settle_max_time``).  Finally calls
        :meth:`remove_outside_workspace`.

        Returns:
            True if the objects came to rest, False on the time-out.
        """
        self._check_open()
        if max_time is None:
            max_time = self.config.settle_max_time
        if not (math.isfinite(max_time) and max_time > 0):
            raise ValueError(f"max_time must be finite and > 0, got {max_time!r}")
        max_steps = max(1, int(round(max_time / self.config.time_step)))
        steps = min(self.config.settle_min_steps, max_steps)
        self.step(steps)
        rested = self._max_speed() <= self.config.settle_velocity
        while not rested and steps < max_steps:
            self.step(1)
            steps += 1
            rested = self._max_speed() <= self.config.settle_velocity
        self.remove_outside_workspace()
        return rested

    def remove_outside_workspace(self) -> list[int]:
        """Remove the objects whose base position left ``[0, 0.3]^3``; return their ids."""
        self._check_open()
        gone = []
        for b in self.bodies:
            pos, _ = self.get_pose(b)
            if np.any(pos < 0.0) or np.any(pos > WORKSPACE_SIZE):
                self.remove_body(b)
                gone.append(b)
        return gone

    # ------------------------------------------------------------------ states
    def save_state(self) -> int:
        """Snapshot the simulation in memory; return a state id for :meth:`restore_state`."""
        self._check_open()
        sid = int(pybullet.saveState(physicsClientId=self.client))
        self._states[sid] = dict(self._roles)
        return sid

    def restore_state(self, state_id: int) -> None:
        """Restore a snapshot from :meth:`save_state`.

        PyBullet restores poses and velocities but never creates or deletes
        bodies, so the world must hold exactly the bodies it held at the
        snapshot (ValueError otherwise): load the gripper before saving.
        """
        self._check_open()
        if state_id not in self._states:
            raise ValueError(f"state_id {state_id} is not a live state of this world")
        saved = self._states[state_id]
        if set(saved) != set(self._roles):
            missing = sorted(set(saved) - set(self._roles))
            extra = sorted(set(self._roles) - set(saved))
            raise ValueError(
                f"state_id {state_id}: the bodies changed since the snapshot "
                f"(removed {missing}, added {extra}); PyBullet cannot restore it"
            )
        pybullet.restoreState(stateId=int(state_id), physicsClientId=self.client)

    def remove_state(self, state_id: int) -> None:
        """Free a snapshot."""
        self._check_open()
        if state_id not in self._states:
            raise ValueError(f"state_id {state_id} is not a live state of this world")
        pybullet.removeState(int(state_id), physicsClientId=self.client)
        del self._states[state_id]

    # ----------------------------------------------------------------- closing
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError("this World is closed")

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if not self._closed:
            self._closed = True
            try:
                if self._egl_plugin is not None:
                    pybullet.unloadPlugin(self._egl_plugin, physicsClientId=self.client)
                pybullet.disconnect(physicsClientId=self.client)
            except pybullet.error:
                pass

    def __enter__(self) -> World:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:
            pass
