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

Meshes (OBJ, STL, PLY, GLB / GLTF, read by trimesh) in a folder get a URDF
generated once (:func:`mesh_to_urdf`), cached under the cache directory
(``$BAYESGRASP_CACHE`` or ``~/.cache/bayesgrasp``) by content hash and settings:
geometry in metres (the folder's ``objects.json`` states the unit, e.g.
``{"units": "mm"}``; a mesh clearly not in metres is refused without it), a
convex decomposition (``pybullet.vhacd`` by default, CoACD as an option), and
the mass, centre of mass and inertia of the solid at scale 1.  Such a URDF is
marked (:data:`SOLID_MARKER`) so that :meth:`~bayesgrasp.sim.world.World.load_urdf`
makes its mass follow ``scale**3`` and its inertia ``scale**5``: PyBullet's
``globalScaling`` scales the geometry and the centre of mass but not the mass.
The scale is applied at load rather than baked into per-scale URDFs because
scenes multiply the base scale by a random factor at every placement.  URDFs
written by hand (random_urdfs, the standard sets) keep their masses as written.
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
        """Every URDF and mesh (OBJ, STL, PLY, GLB / GLTF) under ``path`` (recursively), sorted by path.

        Per-object scales come from an optional ``scales.json`` in ``path``
        (``{"name": scale}``, names are file stems) and / or the ``"scale"``
        of an object in an optional ``objects.json`` (:func:`read_folder_metadata`:
        the folder's unit, density, decomposition, and per-object scale, unit,
        density and mass), multiplied by ``scale``.  A mesh gets a generated URDF
        (:func:`mesh_to_urdf`: geometry in metres, mass and inertia of the solid)
        in ``cache`` (default :func:`cache_dir`), keyed by its content and settings.

        Raises:
            FileNotFoundError: ``path`` is not a folder.
            FileNotFoundError / ValueError: a URDF that is not well-formed or names a
                missing mesh (:func:`bayesgrasp.sim.world.check_urdf`).
            ValueError: nothing to load, a bad ``scales.json`` / ``objects.json`` (the
                message gives the line and column, or the entry), or a bad mesh
                (:class:`MeshError`, from :func:`mesh_to_urdf`, naming the file; a mesh
                clearly not in metres whose folder does not state its unit is one).
        """
        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"path: no folder at {root}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be finite and > 0, got {scale!r}")
        scales = _read_scales(root / "scales.json")
        meta = read_folder_metadata(root)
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
            if m.suffix.lower() in MESH_SUFFIXES
            and m.is_file()
            and m.resolve() not in referenced
            and not any(f"_{d}" in m.stem for d in DECOMPOSITIONS)
        )
        stems = {f.stem for f in urdfs} | {m.stem for m in meshes}
        for source, names in (("scales.json", scales), ("objects.json", meta.objects)):
            unknown = sorted(set(names) - stems)
            if unknown:
                raise ValueError(f"{root / source} names {unknown}, which {'is' if len(unknown) == 1 else 'are'} "
                                 f"not the stem of any URDF or mesh file under {root}")
        for n, o in meta.objects.items():
            if o.scale is not None and n in scales:
                raise ValueError(f"{root}: the scale of {n!r} is given twice, in scales.json and objects.json; "
                                 "keep one")

        def base_scale(stem: str) -> float:
            o = meta.objects.get(stem)
            own = o.scale if o is not None and o.scale is not None else scales.get(stem, 1.0)
            return scale * own

        cache_root = Path(cache) if cache is not None else cache_dir()
        entries = []
        from bayesgrasp.sim.world import check_urdf

        for f in urdfs:
            check_urdf(f)  # a garbage URDF or a missing mesh is named now, not mid-scene
            o = meta.objects.get(f.stem)
            if o is not None and (o.units, o.density, o.mass, o.decomposition) != (None,) * 4:
                raise ValueError(f"{root / 'objects.json'}: object {f.stem!r} is a URDF ({f}), which carries its "
                                 "own units, mass and collision shapes: only 'scale' applies to it")
            entries.append(ObjectEntry(f.stem, f.resolve(), base_scale(f.stem)))
        for m in meshes:
            o = meta.objects.get(m.stem, ObjectMetadata())
            units = o.units or meta.units
            s = base_scale(m.stem)
            urdf = mesh_to_urdf(
                m, cache_root, units=units, scale=s,
                density=o.density if o.density is not None else (meta.density or DENSITY),
                mass=o.mass,
                decomposition=o.decomposition or meta.decomposition or DEFAULT_DECOMPOSITION,
                folder_hint=root / "objects.json",
            )
            entries.append(ObjectEntry(m.stem, urdf, s))
        if not entries:
            raise ValueError(f"path: no .urdf or mesh ({', '.join(MESH_SUFFIXES)}) files under {root}")
        return cls(name or root.name, entries)


# ------------------------------------------------------------ folder metadata
#: Length units a folder or object may state, in metres per unit.
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
#: Convex decompositions :func:`mesh_to_urdf` offers (``"coacd"`` needs ``pip install bayesgrasp[coacd]``).
DECOMPOSITIONS: tuple[str, ...] = ("vhacd", "coacd")
#: The default decomposition (docs/BENCHMARKS.md, "Bring your own objects (issue 19)"): on 12 meshes
#: CoACD was more faithful (summed part volume 1.01 x the mesh against VHACD's 1.15, half the mean
#: surface distance) but ~10x slower (median 3.2 s against 0.3 s, 30 s for a torus), and the lift
#: labels agreed on 91% of 240 grasps.  VHACD stays the default because it ships with PyBullet
#: (CoACD is an optional extra, and a default that changed with what is installed would change
#: benchmark numbers silently); ``"decomposition": "coacd"`` in objects.json picks CoACD.
DEFAULT_DECOMPOSITION = "vhacd"
#: A mesh whose largest side (after its unit and scale) is outside this range, in metres, is refused
#: unless its unit is stated: it is almost surely in millimetres (or another unit), not metres.
PLAUSIBLE_SIZE = (0.001, 1.0)
#: Mesh files read through trimesh.
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf")
_FOLDER_KEYS = {"units", "density", "decomposition", "objects"}
_OBJECT_KEYS = {"scale", "units", "density", "mass", "decomposition"}


@dataclass(frozen=True)
class ObjectMetadata:
    """What ``objects.json`` says about one object (None: not stated, the folder's value applies).

    Attributes:
        scale: base scale (multiplies the mesh after its unit).
        units: the mesh's length unit, a key of :data:`UNITS`.
        density: kg/m^3.
        mass: kg *at the object's base scale*; a scene's random size factor ``f``
            makes it ``mass * f**3`` (the density implied by this mass is kept).
        decomposition: one of :data:`DECOMPOSITIONS`.
    """

    scale: float | None = None
    units: str | None = None
    density: float | None = None
    mass: float | None = None
    decomposition: str | None = None


@dataclass(frozen=True)
class FolderMetadata:
    """A folder's ``objects.json``: folder-wide ``units``, ``density``, ``decomposition`` and per-object entries."""

    units: str | None = None
    density: float | None = None
    decomposition: str | None = None
    objects: dict[str, ObjectMetadata] | None = None

    def __post_init__(self) -> None:
        if self.objects is None:
            object.__setattr__(self, "objects", {})


def _positive(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{where} must be a number > 0, got {value!r}")
    return float(value)


def _choice(value: object, options: Sequence[str], where: str) -> str:
    if value not in options:
        raise ValueError(f"{where} must be one of {list(options)}, got {value!r}")
    return str(value)


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}") from err
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason}), so not JSON") from None


def _read_scales(path: Path) -> dict[str, float]:
    # The historical format: {name: scale}; folder settings belong in objects.json.
    if not path.is_file():
        return {}
    raw = _read_json(path)
    if not isinstance(raw, dict):
        raise ValueError(f"{path} must hold a JSON object {{name: scale}}, got {type(raw).__name__}")
    scales = {}
    for k, v in raw.items():
        if k in _FOLDER_KEYS and not isinstance(v, (int, float)):
            raise ValueError(f"{path}: {k!r} is a folder setting, not an object: put it in objects.json beside it "
                             f"(e.g. {{\"{k}\": {json.dumps(v)}}}); scales.json holds only {{name: scale}}")
        scales[str(k)] = _positive(v, f"{path}: scale of {k!r}")
    return scales


def read_folder_metadata(path: str | os.PathLike[str]) -> FolderMetadata:
    """Read ``objects.json`` in the folder ``path`` (an empty :class:`FolderMetadata` when absent).

    The file is one JSON object, every key optional::

        {"units": "mm", "density": 700, "decomposition": "vhacd",
         "objects": {"mug": {"scale": 0.8, "density": 1100, "mass": 0.3, "units": "cm"}}}

    ``units`` is a key of :data:`UNITS` (the unit the mesh files are written in), ``density``
    kg/m^3 (default :data:`DENSITY`), ``decomposition`` one of :data:`DECOMPOSITIONS`; per object
    (by file stem) the same plus ``scale`` (like ``scales.json``) and ``mass`` (kg at the
    object's base scale, overriding the density).

    Raises:
        ValueError: invalid JSON (line and column), an unknown key, or a bad value; the message
            names the file and the entry.
    """
    file = Path(path) / "objects.json"
    if not file.is_file():
        return FolderMetadata()
    raw = _read_json(file)
    if not isinstance(raw, dict):
        raise ValueError(f"{file} must hold a JSON object, got {type(raw).__name__}")
    unknown = sorted(set(raw) - _FOLDER_KEYS)
    if unknown:
        raise ValueError(f"{file}: unknown key(s) {unknown}; expected {sorted(_FOLDER_KEYS)}")

    def settings(d: dict, where: str) -> dict:
        out: dict = {}
        if "units" in d:
            out["units"] = _choice(d["units"], list(UNITS), f"{where}: units")
        if "density" in d:
            out["density"] = _positive(d["density"], f"{where}: density (kg/m^3)")
        if "decomposition" in d:
            out["decomposition"] = _choice(d["decomposition"], DECOMPOSITIONS, f"{where}: decomposition")
        return out

    objects: dict[str, ObjectMetadata] = {}
    raw_objects = raw.get("objects", {})
    if not isinstance(raw_objects, dict):
        raise ValueError(f"{file}: 'objects' must be a JSON object {{name: {{...}}}}, got "
                         f"{type(raw_objects).__name__}")
    for name, d in raw_objects.items():
        where = f"{file}: object {name!r}"
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a JSON object, got {type(d).__name__}")
        bad = sorted(set(d) - _OBJECT_KEYS)
        if bad:
            raise ValueError(f"{where}: unknown key(s) {bad}; expected {sorted(_OBJECT_KEYS)}")
        kw = settings(d, where)
        if "scale" in d:
            kw["scale"] = _positive(d["scale"], f"{where}: scale")
        if "mass" in d:
            kw["mass"] = _positive(d["mass"], f"{where}: mass (kg)")
            if "density" in d:
                raise ValueError(f"{where}: give a mass or a density, not both")
        objects[str(name)] = ObjectMetadata(**kw)
    return FolderMetadata(objects=objects, **settings(raw, str(file)))


# ------------------------------------------------------------------- meshes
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
    # Blocks' URDF text (and so their cache paths, recorded in scenes) depends on this format: keep it.
    return (
        f'    <inertial>\n      <origin xyz="{com[0]:.6g} {com[1]:.6g} {com[2]:.6g}" rpy="0 0 0"/>\n'
        f'      <mass value="{mass:.6g}"/>\n'
        f'      <inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>\n'
        "    </inertial>\n"
    )


def _solid_inertial_xml(mass: float, moments: Sequence[float], com: Sequence[float]) -> str:
    # Full precision: the mass of a 5 cm cube must come back as 0.125 kg, not 0.125000 +- 5e-7.
    return (
        f'    <inertial>\n      <origin xyz="{com[0]:.12g} {com[1]:.12g} {com[2]:.12g}" rpy="0 0 0"/>\n'
        f'      <mass value="{mass:.12g}"/>\n'
        f'      <inertia ixx="{moments[0]:.12g}" ixy="0" ixz="0" iyy="{moments[1]:.12g}" iyz="0" '
        f'izz="{moments[2]:.12g}"/>\n'
        "    </inertial>\n"
    )


def _urdf(name: str, inertial: str, visual_geom: str, collision_geom: str, rgba: Sequence[float],
          extra: str = "") -> str:
    color = " ".join(f"{c:.3f}" for c in rgba)
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}">\n{extra}  <link name="{name}_link">\n'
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


def check_mesh_units(mesh_path: str | os.PathLike[str], extent: float, *, units: str | None, scale: float = 1.0,
                     folder_hint: str | os.PathLike[str] | None = None) -> None:
    """Refuse a mesh that is clearly not in metres when its unit is not stated.

    ``extent`` is the largest side of the mesh's bounding box in file units.  With ``units``
    None the file is read as metres, and a largest side at ``scale`` outside
    :data:`PLAUSIBLE_SIZE` (over a metre, or under a millimetre) is refused with a message that
    names the file and suggests the unit or scale.  A stated unit is trusted.

    Raises:
        MeshError: the unit is not stated and the size is implausible.
    """
    if units is not None:
        return
    size = extent * scale
    lo, hi = PLAUSIBLE_SIZE
    if lo <= size <= hi:
        return
    where = (f'{{"units": "..."}} in {folder_hint}' if folder_hint is not None
             else "units=... (or \"units\" in the folder's objects.json)")
    guesses = [u for u in ("mm", "cm", "in") if 0.01 <= size * UNITS[u] <= 0.5]
    if guesses:
        u = guesses[0]
        hint = (f"if it is in {'millimetres' if u == 'mm' else 'centimetres' if u == 'cm' else 'inches'}, state it "
                f"with {where.replace('...', u)} (it would then be {size * UNITS[u]:.3g} m across), or scale it by "
                f"{UNITS[u]:g} in scales.json")
    else:
        factor = 10.0 ** round(math.log10(0.1 / size))
        hint = f"state its unit with {where}, or scale it by about {factor:g} in scales.json"
    raise MeshError(
        f"mesh_path: {mesh_path} is {size:.4g} m across at scale {scale:g} if read as metres, which is not a "
        f"graspable object ({lo:g} to {hi:g} m expected): {hint}"
    )


def _load_solid(mesh_path: Path, factor: float):
    """The mesh in metres, repaired where trimesh can; returns (mesh, watertight_as_read, repaired)."""
    import trimesh

    mesh = trimesh.load(str(mesh_path), force="mesh")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise MeshError(f"mesh_path: {mesh_path} holds no faces once degenerate ones are removed")
    mesh.apply_scale(factor)
    watertight = bool(mesh.is_watertight)
    repaired = False
    if not watertight:
        mesh.merge_vertices()
        mesh.update_faces(mesh.nondegenerate_faces())
        mesh.update_faces(mesh.unique_faces())
        mesh.remove_unreferenced_vertices()
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_winding(mesh)
        repaired = bool(mesh.is_watertight)
    if mesh.is_watertight and mesh.volume < 0:
        trimesh.repair.fix_inversion(mesh)
    return mesh, watertight, repaired


def _decompose(mesh, method: str, visual: Path, out: Path, mesh_path: Path) -> list:
    """Convex parts of ``mesh`` by ``method``, written to ``out`` as one OBJ (one ``o`` group a part)."""
    import trimesh

    tmp = out.with_name(f".tmp_{os.getpid()}_{out.name}")
    if method == "vhacd":
        with _quiet_stdout():
            pybullet.vhacd(str(visual), str(tmp), str(out.parent / f".vhacd_{os.getpid()}.log"), resolution=100000)
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise MeshError(f"mesh_path: VHACD failed on {mesh_path}")
        parts = _obj_parts(tmp)
    elif method == "coacd":
        try:
            import coacd
        except ImportError as err:
            raise MeshError(f"mesh_path: decomposition 'coacd' for {mesh_path} needs the coacd package "
                            "(pip install 'bayesgrasp[coacd]')") from err
        coacd.set_log_level("error")
        result = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), seed=0)
        parts = [trimesh.Trimesh(np.asarray(v), np.asarray(f)) for v, f in result]
        if not parts:
            raise MeshError(f"mesh_path: CoACD returned no convex parts for {mesh_path}")
        lines, base = [], 1
        for i, p in enumerate(parts):
            lines.append(f"o convex_{i}")
            lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in p.vertices]
            lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in p.faces]
            base += len(p.vertices)
        _atomic_write(tmp, ("\n".join(lines) + "\n").encode())
    else:
        raise ValueError(f"decomposition must be one of {DECOMPOSITIONS}, got {method!r}")
    os.replace(tmp, out)
    return parts


def _obj_parts(path: Path) -> list:
    """The convex parts of a decomposition OBJ (one ``o`` group each), as trimesh meshes."""
    import trimesh

    parts, verts, faces = [], [], []
    offset = 0

    def close() -> None:
        nonlocal verts, faces, offset
        if faces:
            v = np.asarray(verts, dtype=np.float64)
            f = np.asarray(faces, dtype=np.int64) - 1 - offset
            parts.append(trimesh.Trimesh(v, f, process=False))
        offset += len(verts)
        verts, faces = [], []

    for line in path.read_text().splitlines():
        if line.startswith("o "):
            close()
        elif line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(x.split("/")[0]) for x in line.split()[1:4]])
    close()
    return parts


def _mass_properties(solid) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume (m^3), centre of mass (3,) and inertia tensor at density 1 about the COM (3, 3)."""
    return float(solid.volume), np.asarray(solid.center_mass, dtype=np.float64), np.asarray(
        solid.moment_inertia, dtype=np.float64)


def _axis_inertia(inertia: np.ndarray) -> np.ndarray:
    """The diagonal (3,) of an inertia tensor about the COM in the mesh's axes.

    The inertial frame is kept parallel to the mesh's axes and the products of inertia are
    dropped (zero for a mesh aligned with its principal axes, as symmetric CAD parts are):
    PyBullet bounds a body whose inertial frame is rotated by a box around the rotated box,
    so a principal-axes frame would make every AABB loose by up to ~40% and misplace
    objects lowered onto the table by their AABB.
    """
    return np.maximum(np.diag(inertia).astype(np.float64), 0.0)


@dataclass(frozen=True)
class MeshInfo:
    """What :func:`mesh_to_urdf` made of a mesh (stored beside the URDF; :func:`mesh_info`).

    All lengths in metres at scale 1 (the mesh after its unit); ``mass`` (kg) and the
    inertia follow ``scale**3`` and ``scale**5`` when the object is loaded at another scale.
    """

    source: str
    units: str
    unit_stated: bool
    extents: tuple[float, float, float]
    min_width: float
    watertight: bool
    repaired: bool
    mass_from: str
    volume: float
    density: float
    mass: float
    center_of_mass: tuple[float, float, float]
    decomposition: str
    convex_parts: int
    decomposition_seconds: float


def mesh_info(urdf: str | os.PathLike[str]) -> MeshInfo | None:
    """The :class:`MeshInfo` of a URDF generated by :func:`mesh_to_urdf` (None for any other URDF)."""
    side = Path(urdf).with_suffix(".info.json")
    if not side.is_file():
        return None
    d = json.loads(side.read_text())
    for k in ("extents", "center_of_mass"):
        d[k] = tuple(d[k])
    return MeshInfo(**d)


def _min_width(mesh) -> float:
    # Smallest width of the convex hull over its face normals (an upper bound on its true minimum
    # width, exact for boxes and prisms), never above the oriented bounding box's smallest side.
    hull = mesh.convex_hull
    proj = hull.vertices @ hull.face_normals.T
    widths = proj.max(axis=0) - proj.min(axis=0)
    return float(min(widths.min(), np.min(mesh.bounding_box_oriented.primitive.extents)))


#: Bumped when generated URDFs change for the same inputs (part of the cache key).
_MESH_URDF_VERSION = 2
#: The element that marks a generated URDF whose mass and inertia follow the load scale
#: (read by :meth:`bayesgrasp.sim.world.World.load_urdf`; PyBullet ignores unknown elements).
SOLID_MARKER = '  <bayesgrasp mass_follows_scale="true"/>\n'


def mesh_to_urdf(
    mesh_path: str | os.PathLike[str],
    cache: str | os.PathLike[str] | None = None,
    *,
    units: str | None = None,
    scale: float = 1.0,
    density: float = DENSITY,
    mass: float | None = None,
    decomposition: str = DEFAULT_DECOMPOSITION,
    folder_hint: str | os.PathLike[str] | None = None,
) -> Path:
    """Generate (once) a URDF for a mesh; return its path in the cache.

    The mesh (OBJ, STL, PLY, GLB / GLTF, read by trimesh) is converted to metres by ``units``
    (a key of :data:`UNITS`; None reads it as metres after :func:`check_mesh_units` has
    checked that its size at ``scale`` is plausible), repaired where trimesh can (merged
    vertices, filled holes, consistent winding), and written with a convex decomposition
    (``decomposition``: ``"vhacd"``, PyBullet's, or ``"coacd"``) as its collision geometry.

    Mass, centre of mass and inertia (about the COM, in the mesh's axes: :func:`_axis_inertia`)
    are those of the solid at scale 1 in metres: of the watertight (or repaired)
    mesh, else of the union of its convex parts (what PyBullet simulates).  ``density``
    is kg/m^3; ``mass`` (kg) overrides it and is the mass *at ``scale``*.  The URDF
    carries :data:`SOLID_MARKER`, so :meth:`~bayesgrasp.sim.world.World.load_urdf` at
    scale ``s`` sets mass ``m s^3`` and inertia ``I s^5`` (PyBullet's ``globalScaling``
    scales geometry and the COM but leaves the mass as written).  Scaling at load, not
    one URDF per scale, because scenes draw a random factor per placement.

    Keyed by the SHA-256 of the mesh bytes and these settings, so an edited mesh or a
    new setting gets a fresh URDF and an unchanged one is never redone.  What was made
    (watertight, repaired, parts, ...) is in :func:`mesh_info`.

    Raises:
        FileNotFoundError: no file at ``mesh_path``.
        ValueError: a bad ``units``, ``density``, ``mass``, ``scale`` or ``decomposition``.
        MeshError: the file is not a usable mesh (unreadable, no vertices or
            faces, NaN / infinite vertices, a face index out of range), clearly not in
            metres with no unit stated, or the decomposition fails; the message names the file.
    """
    import time

    import trimesh

    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise FileNotFoundError(f"mesh_path: no file at {mesh_path}")
    if units is not None:
        _choice(units, list(UNITS), "units")
    _positive(scale, "scale")
    _positive(density, "density (kg/m^3)")
    if mass is not None:
        _positive(mass, "mass (kg)")
    _choice(decomposition, DECOMPOSITIONS, "decomposition")
    factor = UNITS[units] if units is not None else 1.0
    mass1 = None if mass is None else mass / scale**3  # the mass at scale 1
    data = mesh_path.read_bytes()
    settings = json.dumps([_MESH_URDF_VERSION, factor, density, mass1, decomposition]).encode()
    digest = hashlib.sha256(data + b"\0" + settings).hexdigest()[:16]
    out_dir = (Path(cache) if cache is not None else cache_dir()) / "meshes" / f"{mesh_path.stem}_{digest}"
    urdf_path = out_dir / f"{mesh_path.stem}.urdf"
    if urdf_path.is_file() and urdf_path.with_suffix(".info.json").is_file():
        if units is None:  # a cached entry still refuses a scale that makes it implausible
            check_mesh_units(mesh_path, max(mesh_info(urdf_path).extents), units=None, scale=scale,
                             folder_hint=folder_hint)
        return urdf_path.resolve()
    _check_mesh(mesh_path)
    mesh, watertight, repaired = _load_solid(mesh_path, factor)
    check_mesh_units(mesh_path, float(np.max(mesh.extents)) / factor, units=units, scale=scale,
                     folder_hint=folder_hint)
    out_dir.mkdir(parents=True, exist_ok=True)
    visual = out_dir / f"{mesh_path.stem}_visual.obj"
    _atomic_write(visual, mesh.export(file_type="obj").encode())
    collision = out_dir / f"{mesh_path.stem}_{decomposition}.obj"
    t0 = time.perf_counter()
    parts = _decompose(mesh, decomposition, visual, collision, mesh_path)
    seconds = time.perf_counter() - t0
    if mesh.is_watertight and mesh.volume > 0:
        solid, mass_from = mesh, "mesh volume"
    else:
        solid, mass_from = trimesh.util.concatenate([p.convex_hull for p in parts]), "convex parts"
    volume, com, inertia1 = _mass_properties(solid)
    if not volume > 0:
        raise MeshError(f"mesh_path: {mesh_path} encloses no volume, even as convex parts")
    rho = density if mass1 is None else mass1 / volume
    m = rho * volume
    moments = _axis_inertia(inertia1 * rho)
    info = MeshInfo(
        source=str(mesh_path.resolve()), units=units or "m", unit_stated=units is not None,
        extents=tuple(float(e) for e in mesh.extents), min_width=_min_width(mesh), watertight=watertight,
        repaired=repaired, mass_from=mass_from, volume=volume, density=rho, mass=m,
        center_of_mass=tuple(float(c) for c in com), decomposition=decomposition, convex_parts=len(parts),
        decomposition_seconds=seconds,
    )
    text = _urdf(
        mesh_path.stem,
        _solid_inertial_xml(m, moments, com),
        f'<mesh filename="{visual.name}"/>',
        f'<mesh filename="{collision.name}"/>',
        (0.6, 0.6, 0.6, 1.0),
        extra=SOLID_MARKER,
    )
    _atomic_write(urdf_path.with_suffix(".info.json"), json.dumps(info.__dict__, indent=1).encode())
    _atomic_write(urdf_path, text.encode())
    return urdf_path.resolve()


@dataclass(frozen=True)
class ObjectReport:
    """What one object of a set is, as PyBullet simulates it at its base scale (:func:`inspect_objects`).

    Attributes:
        name, urdf, scale: the entry.
        size: (3,) metres: the mesh's bounding box for generated meshes, PyBullet's AABB (with
            its collision margin) for hand-written URDFs.
        min_width: metres: the narrowest the object gets across (convex hull widths for meshes,
            the smallest AABB side for URDFs); it fits a hand whose opening is at least this.
        mass: kg, read back from PyBullet (``getDynamicsInfo``) after loading at ``scale``.
        watertight: the mesh as read (None for a hand-written URDF); ``repaired``: trimesh
            closed it; ``mass_from``: ``"mesh volume"``, ``"convex parts"`` or ``"urdf"``.
        convex_parts: collision shapes of the body.
        decomposition: ``"vhacd"`` / ``"coacd"`` (None for a hand-written URDF).
        units: the unit its file was read in (``"m"`` for URDFs).
    """

    name: str
    urdf: str
    scale: float
    size: tuple[float, float, float]
    min_width: float
    mass: float
    watertight: bool | None
    repaired: bool
    mass_from: str
    convex_parts: int
    decomposition: str | None
    units: str

    def fits(self, opening: float) -> bool:
        """Whether the object fits a parallel-jaw opening of ``opening`` metres across its narrowest width."""
        return self.min_width <= opening


def inspect_objects(objects: ObjectSet) -> list[ObjectReport]:
    """Load every object of ``objects`` at its base scale into a fresh world and report it."""
    from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, World

    reports = []
    with World() as world:
        for e in objects:
            body = world.load_urdf(e.urdf, (WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT + 0.5),
                                   scale=e.scale)
            mass = float(pybullet.getDynamicsInfo(body, -1, physicsClientId=world.client)[0])
            n_parts = len(pybullet.getCollisionShapeData(body, -1, physicsClientId=world.client))
            info = mesh_info(e.urdf)
            if info is not None:
                size = tuple(float(x) * e.scale for x in info.extents)
                width = info.min_width * e.scale
                n_parts = info.convex_parts
            else:
                lo, hi = world.get_aabb(body)
                size = tuple(float(x) for x in hi - lo)
                width = min(size)
            world.remove_body(body)
            reports.append(ObjectReport(
                name=e.name, urdf=str(e.urdf), scale=e.scale, size=size, min_width=width, mass=mass,
                watertight=None if info is None else info.watertight,
                repaired=False if info is None else info.repaired,
                mass_from="urdf" if info is None else info.mass_from, convex_parts=n_parts,
                decomposition=None if info is None else info.decomposition,
                units="m" if info is None else info.units,
            ))
    return reports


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


def _household_procedural() -> ObjectSet:
    from bayesgrasp.sim.procedural_objects import household_procedural

    return household_procedural()


def get_object_set(spec: str | os.PathLike[str]) -> ObjectSet:
    """Resolve a name (``random_urdfs_train``, ``random_urdfs_test``, ``blocks``, ``household_procedural``
    (:mod:`bayesgrasp.sim.procedural_objects`: 40 procedural household objects of seed 0, written to the
    cache), a standard set of :data:`STANDARD_SETS` such as ``vgn_packed_test``) or a folder."""
    named = {"random_urdfs_train": random_urdfs_train, "random_urdfs_test": random_urdfs_test, "blocks": blocks,
             "household_procedural": _household_procedural}
    if isinstance(spec, str) and spec in named:
        return named[spec]()
    if isinstance(spec, str) and spec in STANDARD_SETS:
        return standard_set(spec)
    if Path(spec).is_dir():
        return ObjectSet.from_folder(spec)
    raise ValueError(
        f"objects must be one of {sorted(named) + sorted(STANDARD_SETS)} or an existing folder, got {str(spec)!r}"
    )
