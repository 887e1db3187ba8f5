"""Object sets as data: a folder of URDFs or meshes, each with a scale.

An :class:`ObjectSet` is an ordered list of :class:`ObjectEntry` (a name, a
URDF path and a base scale).  Scenes multiply the base scale by their own
random factor (packed: U[0.7, 0.9], pile: U[0.8, 1.0]).

Shipped sets:

- :func:`random_urdfs_train` / :func:`random_urdfs_test`: PyBullet's 1000
  ``random_urdfs`` objects, split 900 / 100 by a seeded permutation whose
  result is committed in ``assets/objects/random_urdfs_split.json`` (so the
  split never changes).  At their own scale those objects measure about
  4 x 10 x 13 cm (median sorted AABB sides; the largest smallest side is
  9.9 cm), too big for the Panda's 8 cm opening.  Their base scale is
  :data:`RANDOM_URDFS_BASE_SCALE` = 0.6: the median object becomes
  2.3 x 5.9 x 7.6 cm and even the widest object's smallest side
  (9.9 cm x 0.6 x 0.9 = 5.4 cm at the largest packed factor) fits the hand.
- :func:`blocks`: boxes and cylinders of sizes that fit the hand, written as
  URDFs to the cache deterministically.

The clutter benchmark's standard sets (VGN / GIGA packed and pile, train and
test: :data:`STANDARD_SETS`, e.g. ``vgn_packed_test``) are third-party data read
where they lie (the shared folder, :mod:`bayesgrasp._shared`), never shipped.

Meshes (``.obj`` / ``.stl``) in a folder get a URDF generated once, with a
convex decomposition by ``pybullet.vhacd``, cached under the cache directory
(``$BAYESGRASP_CACHE`` or ``~/.cache/bayesgrasp``) by content hash.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pybullet
import pybullet_data

from bayesgrasp.rng import NumpySeedLike, numpy_rng

#: Base scale applied to every ``random_urdfs`` object (see module docstring).
RANDOM_URDFS_BASE_SCALE = 0.6
#: Density of generated objects (blocks, meshes), kg/m^3: light wood / plastic.
DENSITY = 400.0

_MESH_SUFFIXES = (".obj", ".stl")
_SPLIT_FILE = "random_urdfs_split.json"


def cache_dir() -> Path:
    """The cache directory: ``$BAYESGRASP_CACHE`` or ``~/.cache/bayesgrasp``."""
    env = os.environ.get("BAYESGRASP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bayesgrasp"


@dataclass(frozen=True)
class ObjectEntry:
    """One object: ``name``, absolute ``urdf`` path and base ``scale``."""

    name: str
    urdf: Path
    scale: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale of object {self.name!r} must be finite and > 0, got {self.scale!r}")


class ObjectSet:
    """An ordered, named collection of objects.

    Args:
        name: the set's name (recorded in scenes).
        entries: the objects; names must be unique.
    """

    def __init__(self, name: str, entries: Sequence[ObjectEntry]) -> None:
        entries = list(entries)
        if not entries:
            raise ValueError(f"object set {name!r} has no objects")
        names = [e.name for e in entries]
        if len(set(names)) != len(names):
            raise ValueError(f"object set {name!r} has duplicate object names")
        self.name = name
        self.entries: tuple[ObjectEntry, ...] = tuple(entries)
        self._by_name = {e.name: e for e in entries}

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[ObjectEntry]:
        return iter(self.entries)

    def __getitem__(self, key: int | str) -> ObjectEntry:
        if isinstance(key, str):
            if key not in self._by_name:
                raise KeyError(f"object set {self.name!r} has no object {key!r}")
            return self._by_name[key]
        return self.entries[key]

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.entries]

    def sample(self, rng: NumpySeedLike) -> ObjectEntry:
        """One object drawn uniformly with ``rng`` (numpy Generator or int seed)."""
        return self.entries[int(numpy_rng(rng).integers(len(self.entries)))]

    def __repr__(self) -> str:
        return f"ObjectSet({self.name!r}, {len(self)} objects)"

    @classmethod
    def from_folder(
        cls,
        path: str | os.PathLike[str],
        *,
        scale: float = 1.0,
        name: str | None = None,
        cache: str | os.PathLike[str] | None = None,
    ) -> ObjectSet:
        """Every URDF / OBJ / STL file under ``path`` (recursively), sorted by path.

        Per-object scales come from an optional ``scales.json`` in ``path``
        (``{"name": scale}``, names are file stems), multiplied by ``scale``.
        A mesh gets a generated URDF (VHACD collision, uniform density) in
        ``cache`` (default :func:`cache_dir`), keyed by its content hash.

        Raises:
            FileNotFoundError: ``path`` is not a folder.
            FileNotFoundError / ValueError: a URDF that is not well-formed or names a
                missing mesh (:func:`bayesgrasp.sim.world.check_urdf`).
            ValueError: nothing to load, a bad ``scales.json`` (the message gives
                the line and column, or the entry), or a bad mesh (:class:`MeshError`,
                from :func:`mesh_to_urdf`, naming the file).
        """
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"path: no folder at {root}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be finite and > 0, got {scale!r}")
        scales: dict[str, float] = {}
        scales_file = root / "scales.json"
        if scales_file.is_file():
            try:
                raw = json.loads(scales_file.read_text())
            except json.JSONDecodeError as err:
                raise ValueError(f"{scales_file}: invalid JSON at line {err.lineno}, column {err.colno}: "
                                 f"{err.msg}") from err
            if not isinstance(raw, dict):
                raise ValueError(f"{scales_file} must hold a JSON object {{name: scale}}, got {type(raw).__name__}")
            for k, v in raw.items():
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                    raise ValueError(f"{scales_file}: scale of {k!r} must be a number > 0, got {v!r}")
                scales[str(k)] = float(v)
        urdfs = sorted(root.rglob("*.urdf"))
        # Meshes a URDF refers to are its geometry, not objects of their own.
        referenced = {
            (u.parent / ref).resolve()
            for u in urdfs
            for ref in re.findall(r'filename\s*=\s*"([^"]+)"', u.read_text(errors="replace"))
        }
        meshes = sorted(
            m
            for m in root.rglob("*")
            if m.suffix.lower() in _MESH_SUFFIXES
            and m.resolve() not in referenced
            and "_vhacd" not in m.stem
        )
        cache_root = Path(cache) if cache is not None else cache_dir()
        entries = []
        from bayesgrasp.sim.world import check_urdf

        for f in urdfs:
            check_urdf(f)  # a garbage URDF or a missing mesh is named now, not mid-scene
            entries.append(ObjectEntry(f.stem, f.resolve(), scale * scales.get(f.stem, 1.0)))
        for m in meshes:
            entries.append(
                ObjectEntry(m.stem, mesh_to_urdf(m, cache_root), scale * scales.get(m.stem, 1.0))
            )
        if not entries:
            raise ValueError(f"path: no .urdf, .obj or .stl files under {root}")
        return cls(name or root.name, entries)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    # VHACD writes its progress to the C-level stdout; the library never prints.
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _atomic_write(path: Path, data: bytes) -> None:
    # Several test processes may fill the cache at once: never expose half a file.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_" + path.name)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _inertial_xml(mass: float, ixx: float, iyy: float, izz: float, com: Sequence[float] = (0, 0, 0)) -> str:
    return (
        f'    <inertial>\n      <origin xyz="{com[0]:.6g} {com[1]:.6g} {com[2]:.6g}" rpy="0 0 0"/>\n'
        f'      <mass value="{mass:.6g}"/>\n'
        f'      <inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>\n'
        "    </inertial>\n"
    )


def _urdf(name: str, inertial: str, visual_geom: str, collision_geom: str, rgba: Sequence[float]) -> str:
    color = " ".join(f"{c:.3f}" for c in rgba)
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}">\n  <link name="{name}_link">\n'
        '    <contact>\n      <lateral_friction value="1.0"/>\n'
        '      <rolling_friction value="0.0"/>\n    </contact>\n'
        f"{inertial}"
        f'    <visual>\n      <geometry>{visual_geom}</geometry>\n'
        f'      <material name="{name}_mat"><color rgba="{color}"/></material>\n    </visual>\n'
        f"    <collision>\n      <geometry>{collision_geom}</geometry>\n    </collision>\n"
        "  </link>\n</robot>\n"
    )


class MeshError(ValueError):
    """A mesh file that cannot become an object; the message names the file and what is wrong."""


def _check_mesh(mesh_path: Path) -> None:
    # Read the file as written (trimesh's processing silently drops NaN vertices
    # and the faces using them, and a bad face index is a bare IndexError).
    import trimesh

    try:
        raw = trimesh.load(str(mesh_path), force="mesh", process=False)
    except IndexError as err:
        # numpy's "index 8 is out of bounds for axis 0 with size 4": say it in the file's terms.
        m = re.search(r"index (-?\d+) is out of bounds for axis 0 with size (\d+)", str(err))
        detail = f"a face uses vertex {int(m[1]) + 1} but only {m[2]} are defined" if m else str(err)
        raise MeshError(f"mesh_path: {mesh_path} has a face whose vertex index is out of range ({detail})") from err
    except Exception as err:  # trimesh's loaders raise anything from KeyError to struct.error
        raise MeshError(f"mesh_path: {mesh_path} could not be read as a mesh ({type(err).__name__}: {err})") from err
    vertices = np.asarray(getattr(raw, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(raw, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshError(f"mesh_path: {mesh_path} holds no vertices")
    bad = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if bad.size:
        raise MeshError(
            f"mesh_path: {mesh_path} has {bad.size} {'vertex' if bad.size == 1 else 'vertices'} with NaN or "
            "infinite coordinates "
            f"(first: vertex {bad[0] + 1} of {len(vertices)}, {vertices[bad[0]].tolist()})"
        )
    if len(faces) == 0:
        raise MeshError(f"mesh_path: {mesh_path} holds no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(
            f"mesh_path: {mesh_path} has a face whose vertex index is out of range "
            f"({faces.min()}..{faces.max()} for {len(vertices)} vertices, counted from 0)"
        )


def mesh_to_urdf(mesh_path: str | os.PathLike[str], cache: str | os.PathLike[str] | None = None) -> Path:
    """Generate (once) a URDF for a mesh; return its path in the cache.

    The collision geometry is a VHACD convex decomposition; mass and inertia
    follow from :data:`DENSITY` (from the mesh volume when it is watertight,
    else from its bounding box).  Keyed by the SHA-256 of the mesh bytes, so
    an edited mesh gets a fresh URDF and an unchanged one is never redone.

    Raises:
        FileNotFoundError: no file at ``mesh_path``.
        MeshError: the file is not a usable mesh (unreadable, no vertices or
            faces, NaN / infinite vertices, a face index out of range), or
            VHACD fails on it; the message names the file.
    """
    import trimesh

    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise FileNotFoundError(f"mesh_path: no file at {mesh_path}")
    data = mesh_path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()[:16]
    out_dir = (Path(cache) if cache is not None else cache_dir()) / "meshes" / f"{mesh_path.stem}_{digest}"
    urdf_path = out_dir / f"{mesh_path.stem}.urdf"
    if urdf_path.is_file():
        return urdf_path.resolve()
    _check_mesh(mesh_path)
    mesh = trimesh.load(str(mesh_path), force="mesh")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise MeshError(f"mesh_path: {mesh_path} holds no faces once degenerate ones are removed")
    out_dir.mkdir(parents=True, exist_ok=True)
    visual = out_dir / f"{mesh_path.stem}_visual.obj"
    _atomic_write(visual, mesh.export(file_type="obj").encode())
    collision = out_dir / f"{mesh_path.stem}_vhacd.obj"
    tmp_col = out_dir / f".tmp_{os.getpid()}_vhacd.obj"
    with _quiet_stdout():
        pybullet.vhacd(str(visual), str(tmp_col), str(out_dir / f".vhacd_{os.getpid()}.log"),
                       resolution=100000)
    if not tmp_col.is_file() or tmp_col.stat().st_size == 0:
        raise MeshError(f"mesh_path: VHACD failed on {mesh_path}")
    os.replace(tmp_col, collision)
    if mesh.is_watertight and mesh.volume > 0:
        mass = DENSITY * float(mesh.volume)
        inertia = np.asarray(mesh.moment_inertia) * DENSITY
        com = mesh.center_mass
        ixx, iyy, izz = (float(inertia[i, i]) for i in range(3))
    else:
        ext = mesh.bounding_box.extents
        mass = DENSITY * float(np.prod(ext))
        ixx = mass * (ext[1] ** 2 + ext[2] ** 2) / 12
        iyy = mass * (ext[0] ** 2 + ext[2] ** 2) / 12
        izz = mass * (ext[0] ** 2 + ext[1] ** 2) / 12
        com = mesh.bounding_box.centroid
    text = _urdf(
        mesh_path.stem,
        _inertial_xml(mass, ixx, iyy, izz, com),
        f'<mesh filename="{visual.name}"/>',
        f'<mesh filename="{collision.name}"/>',
        (0.6, 0.6, 0.6, 1.0),
    )
    _atomic_write(urdf_path, text.encode())
    return urdf_path.resolve()


# ----------------------------------------------------------------- shipped sets
def _split() -> dict:
    text = resources.files("bayesgrasp").joinpath("assets", "objects", _SPLIT_FILE).read_text()
    return json.loads(text)


def _random_urdfs(names: Sequence[str], set_name: str) -> ObjectSet:
    root = Path(pybullet_data.getDataPath()) / "random_urdfs"
    return ObjectSet(
        set_name,
        [ObjectEntry(n, (root / n / f"{n}.urdf").resolve(), RANDOM_URDFS_BASE_SCALE) for n in names],
    )


def random_urdfs_train() -> ObjectSet:
    """The 900 training objects of PyBullet's ``random_urdfs`` (committed split)."""
    return _random_urdfs(_split()["train"], "random_urdfs_train")


def random_urdfs_test() -> ObjectSet:
    """The 100 test objects of PyBullet's ``random_urdfs`` (committed split)."""
    return _random_urdfs(_split()["test"], "random_urdfs_test")


#: Block shapes: ("box", sx, sy, sz) or ("cylinder", radius, length), metres.
#: Every box has a side <= 6 cm and every cylinder a diameter <= 6 cm, so each
#: block fits the 8 cm Panda opening across at least one axis.
BLOCK_SHAPES: tuple[tuple, ...] = (
    ("box", 0.05, 0.05, 0.05),
    ("box", 0.04, 0.04, 0.08),
    ("box", 0.03, 0.06, 0.04),
    ("box", 0.06, 0.06, 0.03),
    ("box", 0.025, 0.10, 0.04),
    ("box", 0.035, 0.05, 0.10),
    ("box", 0.045, 0.045, 0.06),
    ("box", 0.03, 0.03, 0.03),
    ("cylinder", 0.02, 0.08),
    ("cylinder", 0.025, 0.05),
    ("cylinder", 0.03, 0.04),
    ("cylinder", 0.015, 0.10),
    ("cylinder", 0.0225, 0.06),
    ("cylinder", 0.03, 0.10),
)


def _block_urdf(i: int, shape: tuple) -> tuple[str, str]:
    # Colours from a fixed hue wheel so renders tell blocks apart.
    hue = (i * 0.618034) % 1.0
    rgba = (0.5 + 0.5 * math.cos(2 * math.pi * hue), 0.5 + 0.5 * math.cos(2 * math.pi * (hue - 1 / 3)),
            0.5 + 0.5 * math.cos(2 * math.pi * (hue - 2 / 3)), 1.0)
    if shape[0] == "box":
        _, sx, sy, sz = shape
        mass = DENSITY * sx * sy * sz
        inertial = _inertial_xml(
            mass, mass * (sy**2 + sz**2) / 12, mass * (sx**2 + sz**2) / 12, mass * (sx**2 + sy**2) / 12
        )
        geom = f'<box size="{sx:g} {sy:g} {sz:g}"/>'
        name = f"box_{sx * 1000:.0f}x{sy * 1000:.0f}x{sz * 1000:.0f}"
    elif shape[0] == "cylinder":
        _, r, length = shape
        mass = DENSITY * math.pi * r**2 * length
        ixx = mass * (3 * r**2 + length**2) / 12
        inertial = _inertial_xml(mass, ixx, ixx, mass * r**2 / 2)
        geom = f'<cylinder radius="{r:g}" length="{length:g}"/>'
        name = f"cylinder_r{r * 1000:g}_l{length * 1000:.0f}".replace(".", "p")
    else:  # pragma: no cover - BLOCK_SHAPES is fixed
        raise ValueError(f"unknown block shape {shape[0]!r}")
    return name, _urdf(name, inertial, geom, geom, rgba)


def blocks(cache: str | os.PathLike[str] | None = None) -> ObjectSet:
    """Procedural boxes and cylinders (:data:`BLOCK_SHAPES`) as cached URDFs, scale 1."""
    root = (Path(cache) if cache is not None else cache_dir()) / "blocks"
    entries = []
    for i, shape in enumerate(BLOCK_SHAPES):
        name, text = _block_urdf(i, shape)
        digest = hashlib.sha256(text.encode()).hexdigest()[:12]
        path = root / f"{name}_{digest}.urdf"
        if not path.is_file():
            _atomic_write(path, text.encode())
        entries.append(ObjectEntry(name, path.resolve(), 1.0))
    return ObjectSet("blocks", entries)


def block_shape(entry: ObjectEntry) -> tuple:
    """The :data:`BLOCK_SHAPES` row of a block from :func:`blocks` (for tests and tools)."""
    for i, shape in enumerate(BLOCK_SHAPES):
        if _block_urdf(i, shape)[0] == entry.name:
            return shape
    raise ValueError(f"entry {entry.name!r} is not a block")


#: The clutter benchmark's standard object sets (VGN / GIGA; README in ``shared/objects/vgn``):
#: name -> (folder under ``objects/vgn`` of the shared folder, base scale).  The meshes are at
#: natural size; scenes multiply by the protocol's scale law (packed U[0.7, 0.9], pile U[0.8, 1.0]).
#: VGN scales its primitive blocks by 1.67.
STANDARD_SETS: dict[str, tuple[str, float]] = {
    "vgn_packed_train": ("packed/train", 1.0),
    "vgn_packed_test": ("packed/test", 1.0),
    "vgn_pile_train": ("pile/train", 1.0),
    "vgn_pile_test": ("pile/test", 1.0),
    "vgn_blocks": ("blocks", 1.67),
}


def standard_set_path(name: str) -> Path:
    """Folder of the standard set ``name`` (:data:`STANDARD_SETS`) in the shared folder (may not exist)."""
    from bayesgrasp._shared import shared_path

    if name not in STANDARD_SETS:
        raise ValueError(f"name must be one of {sorted(STANDARD_SETS)}, got {name!r}")
    return shared_path("objects", "vgn", *STANDARD_SETS[name][0].split("/"))


def standard_set_available(name: str) -> bool:
    """Whether the standard set ``name`` can be read here (its folder holds URDFs)."""
    folder = standard_set_path(name)
    return folder.is_dir() and any(folder.glob("*.urdf"))


def standard_set(name: str) -> ObjectSet:
    """The standard object set ``name`` (:data:`STANDARD_SETS`), read where it lies.

    Raises:
        FileNotFoundError: the shared folder does not hold it (set ``$BAYESGRASP_SHARED``).
    """
    folder = standard_set_path(name)
    if not standard_set_available(name):
        raise FileNotFoundError(
            f"the standard object set {name!r} is not at {folder}: point $BAYESGRASP_SHARED at the folder "
            "holding objects/vgn (the VGN / GIGA benchmark objects), or use a shipped set such as "
            "'random_urdfs_test'"
        )
    return ObjectSet.from_folder(folder, scale=STANDARD_SETS[name][1], name=name)


def get_object_set(spec: str | os.PathLike[str]) -> ObjectSet:
    """Resolve a name (``random_urdfs_train``, ``random_urdfs_test``, ``blocks``, a standard set of
    :data:`STANDARD_SETS` such as ``vgn_packed_test``) or a folder."""
    named = {"random_urdfs_train": random_urdfs_train, "random_urdfs_test": random_urdfs_test, "blocks": blocks}
    if isinstance(spec, str) and spec in named:
        return named[spec]()
    if isinstance(spec, str) and spec in STANDARD_SETS:
        return standard_set(spec)
    if Path(spec).is_dir():
        return ObjectSet.from_folder(spec)
    raise ValueError(
        f"objects must be one of {sorted(named) + sorted(STANDARD_SETS)} or an existing folder, got {str(spec)!r}"
    )
