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
        """
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"path: no folder at {root}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be finite and > 0, got {scale!r}")
        scales: dict[str, float] = {}
        if (root / "scales.json").is_file():
            scales = {str(k): float(v) for k, v in json.loads((root / "scales.json").read_text()).items()}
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
        for f in urdfs:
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


def mesh_to_urdf(mesh_path: str | os.PathLike[str], cache: str | os.PathLike[str] | None = None) -> Path:
    """Generate (once) a URDF for a mesh; return its path in the cache.

    The collision geometry is a VHACD convex decomposition; mass and inertia
    follow from :data:`DENSITY` (from the mesh volume when it is watertight,
    else from its bounding box).  Keyed by the SHA-256 of the mesh bytes, so
    an edited mesh gets a fresh URDF and an unchanged one is never redone.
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
    mesh = trimesh.load(str(mesh_path), force="mesh")
    if len(mesh.vertices) == 0:
        raise ValueError(f"mesh_path: {mesh_path} holds no vertices")
    out_dir.mkdir(parents=True, exist_ok=True)
    visual = out_dir / f"{mesh_path.stem}_visual.obj"
    _atomic_write(visual, mesh.export(file_type="obj").encode())
    collision = out_dir / f"{mesh_path.stem}_vhacd.obj"
    tmp_col = out_dir / f".tmp_{os.getpid()}_vhacd.obj"
    with _quiet_stdout():
        pybullet.vhacd(str(visual), str(tmp_col), str(out_dir / f".vhacd_{os.getpid()}.log"),
                       resolution=100000)
    if not tmp_col.is_file() or tmp_col.stat().st_size == 0:
        raise ValueError(f"mesh_path: VHACD failed on {mesh_path}")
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


def get_object_set(spec: str | os.PathLike[str]) -> ObjectSet:
    """Resolve a name (``random_urdfs_train``, ``random_urdfs_test``, ``blocks``) or a folder."""
    named = {"random_urdfs_train": random_urdfs_train, "random_urdfs_test": random_urdfs_test, "blocks": blocks}
    if isinstance(spec, str) and spec in named:
        return named[spec]()
    if Path(spec).is_dir():
        return ObjectSet.from_folder(spec)
    raise ValueError(
        f"objects must be one of {sorted(named)} or an existing folder, got {str(spec)!r}"
    )
