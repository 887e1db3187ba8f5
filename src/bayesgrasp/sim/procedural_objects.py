"""A procedural family of household-like objects, written deterministically from a seed.

The family (issue 13's unseen object family) is never used in training: the models were
trained on ``random_urdfs_train`` and the VGN / GIGA training sets, so the benchmark on this
family measures generalisation to shapes the models never saw.  Eight kinds, drawn in turn
(object ``i`` is of kind ``KINDS[i % 8]``, so 40 objects hold five of each):

- ``mug``: an open cylindrical cup (wall and bottom of the thicknesses drawn) with a
  C-shaped handle of rectangular section;
- ``bowl``: a revolved profile, a flat foot flaring to the rim, open top;
- ``bottle``: a solid revolved body, a shoulder, a neck and a cap (a closed bottle: solid);
- ``ring``: an annulus lying flat;
- ``l_block``, ``t_block``, ``cross``: extruded L, T and plus shapes;
- ``wedge``: a door-stop wedge (an extruded trapezoid).

Sizes and proportions are drawn uniformly per object from :data:`PARAMETER_RANGES` (metres, at
base scale 1; scenes multiply by their own factor, packed U[0.7, 0.9]).  Every object has a
graspable width of at most 7 cm across at least one direction at scale 1 (the Panda opens
8 cm): a mug's or bottle's diameter, a bowl's or ring's height (grasped over the rim or the
ring's wall), a block's thickness.  Masses come from the densities of :data:`DENSITIES`
(kg/m^3) applied to the mesh volume by :func:`~bayesgrasp.sim.objects.mesh_to_urdf`.

Meshes are built without boolean operations (no boolean backend is installed): by
:func:`trimesh.creation.revolve` of closed profiles and by extruding simple polygons, each a
closed (watertight) surface.  The mug is the one exception to a single manifold: its cup and
its handle are two closed shells that overlap inside the cup's wall (the handle's ends stop at
mid-wall), so the union is watertight in trimesh's sense (every edge shared by two faces) and
its volume counts the overlap twice (under 1% of the mug's volume).

Collision shapes: like every mesh folder, the family goes through
:func:`~bayesgrasp.sim.objects.mesh_to_urdf`, which writes a convex decomposition (VHACD at
100k voxels) as the collision geometry, never the mesh's convex hull: the mug's and bowl's
cavities stay open (tests/sim/test_procedural_objects.py checks that no convex part fills
the mug's cavity).  The VGN / GIGA standard objects carry their own collision OBJs, also
convex decompositions.

Randomness: object ``i`` of seed ``s`` is drawn from ``numpy.random.default_rng([s, i])``, so an
object does not depend on how many objects are made, and the same seed writes the same bytes
(OBJs formatted by this module, not trimesh's exporter, which stamps a version header).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bayesgrasp.sim.objects import ObjectSet, _atomic_write, cache_dir

#: The kinds of object, drawn in this order (object ``i`` is ``KINDS[i % len(KINDS)]``).
KINDS: tuple[str, ...] = ("mug", "bowl", "bottle", "ring", "l_block", "t_block", "cross", "wedge")
#: Name of the registered set (:func:`bayesgrasp.sim.objects.get_object_set`).
SET_NAME = "household_procedural"
#: The registered set's seed and number of objects.
DEFAULT_SEED = 0
DEFAULT_COUNT = 40
#: Bumped when the meshes change for the same seed (part of the cache folder's name).
FAMILY_VERSION = 1
#: Densities, kg/m^3: mugs and bowls a thin ceramic / hard plastic, the solid bottle a half-full
#: plastic bottle, rings rubber, blocks and wedges wood.
DENSITIES: dict[str, float] = {
    "mug": 1200.0, "bowl": 1200.0, "bottle": 500.0, "ring": 900.0,
    "l_block": 600.0, "t_block": 600.0, "cross": 600.0, "wedge": 600.0,
}
#: Uniform ranges (low, high) of every drawn parameter, metres unless named otherwise.
PARAMETER_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "mug": {
        "outer_radius": (0.027, 0.035), "height": (0.07, 0.10), "wall": (0.003, 0.005),
        "bottom": (0.004, 0.007), "handle_reach": (0.018, 0.028),
        "handle_span": (0.55, 0.75),  # fraction of the height
        "handle_bar": (0.006, 0.009), "handle_width": (0.008, 0.013),
    },
    "bowl": {
        "rim_radius": (0.045, 0.065), "height": (0.035, 0.055), "wall": (0.003, 0.005),
        "bottom": (0.004, 0.007), "foot": (0.45, 0.7),  # foot radius / rim radius
        "flare": (0.5, 0.9),  # profile exponent: r(z) = foot + (rim - foot) (z / h) ** flare
    },
    "bottle": {
        "body_radius": (0.022, 0.033), "body_height": (0.07, 0.12), "shoulder_height": (0.02, 0.04),
        "neck_radius": (0.009, 0.014), "neck_height": (0.015, 0.03), "cap_height": (0.008, 0.015),
        "cap_extra": (0.001, 0.003),  # cap radius - neck radius
    },
    "ring": {"outer_radius": (0.03, 0.05), "radial_width": (0.01, 0.02), "height": (0.012, 0.035)},
    "l_block": {"long_arm": (0.06, 0.11), "short_arm": (0.045, 0.08), "arm_width": (0.02, 0.035),
                "thickness": (0.02, 0.04)},
    "t_block": {"bar": (0.07, 0.11), "bar_width": (0.02, 0.03), "stem": (0.04, 0.07),
                "stem_width": (0.02, 0.03), "thickness": (0.02, 0.04)},
    "cross": {"span": (0.07, 0.10), "arm_width": (0.02, 0.03), "thickness": (0.02, 0.035)},
    "wedge": {"length": (0.06, 0.10), "width": (0.03, 0.06), "height": (0.03, 0.06),
              "tip": (0.004, 0.01)},
}
#: Facets around the axis of revolved shapes.
SECTIONS = 48


@dataclass
class ProceduralObject:
    """One object of the family: ``name`` (``"07_wedge"``), ``kind``, its drawn ``params``
    (metres; see :data:`PARAMETER_RANGES`), its ``density`` (kg/m^3) and ``mesh`` (a
    ``trimesh.Trimesh`` in metres, resting on z = 0, centred on its bounding box in x, y)."""

    name: str
    kind: str
    params: dict[str, float]
    density: float
    mesh: object = field(repr=False)


# ------------------------------------------------------------------ primitives
def _triangulate(poly: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear-clipping triangulation of a simple counter-clockwise polygon (n, 2)."""
    idx = list(range(len(poly)))
    tris: list[tuple[int, int, int]] = []

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    while len(idx) > 3:
        for k in range(len(idx)):
            i, j, m = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly[i], poly[j], poly[m]
            if cross(a, b, c) <= 1e-15:
                continue  # reflex or flat corner: not an ear
            # No other vertex inside or on the candidate triangle.
            if any(cross(a, b, poly[q]) >= 0 and cross(b, c, poly[q]) >= 0 and cross(c, a, poly[q]) >= 0
                   for q in idx if q not in (i, j, m)):
                continue
            tris.append((i, j, m))
            idx.pop(k)
            break
        else:  # pragma: no cover - the family's polygons are simple
            raise ValueError("polygon could not be triangulated (not simple or not counter-clockwise)")
    tris.append((idx[0], idx[1], idx[2]))
    return tris


def _oriented(vertices: np.ndarray, faces: np.ndarray):
    """A processed trimesh with outward normals (positive volume)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _extrude(poly: Sequence[Sequence[float]], height: float):
    """A closed prism: the counter-clockwise polygon ``poly`` (n, 2) in x, y, from z = 0 to ``height``."""
    p = np.asarray(poly, dtype=np.float64)
    n = len(p)
    verts = np.vstack([np.column_stack([p, np.zeros(n)]), np.column_stack([p, np.full(n, height)])])
    faces = []
    for a, b, c in _triangulate(p):
        faces.append((a, c, b))  # bottom, facing down
        faces.append((a + n, b + n, c + n))  # top, facing up
    for i in range(n):
        j = (i + 1) % n
        faces.append((i, j, j + n))
        faces.append((i, j + n, i + n))
    return _oriented(verts, np.asarray(faces, dtype=np.int64))


def _swap_yz(mesh):
    """``mesh`` with its y and z axes exchanged (a polygon drawn in x, z and extruded along y)."""
    return _oriented(np.asarray(mesh.vertices)[:, [0, 2, 1]], np.asarray(mesh.faces))


def _revolve(profile: Sequence[Sequence[float]]):
    """A closed solid of revolution about z: ``profile`` (n, 2) of (radius, z), from the axis back to it."""
    import trimesh

    mesh = trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=SECTIONS)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


# ------------------------------------------------------------------ the kinds
def _mug(p: dict[str, float]):
    import trimesh

    r, h, t, tb = p["outer_radius"], p["height"], p["wall"], p["bottom"]
    cup = _revolve([(0, 0), (r, 0), (r, h), (r - t, h), (r - t, tb), (0, tb)])
    x0, x1 = r - t / 2, r + p["handle_reach"]  # the handle's ends stop at mid-wall
    span = p["handle_span"] * h
    z0 = (h - span) / 2 + 0.1 * h
    z1, b = z0 + span, p["handle_bar"]
    c = 0.7 * b  # chamfer of the outer corners
    poly = [(x0, z0), (x1 - c, z0), (x1, z0 + c), (x1, z1 - c), (x1 - c, z1), (x0, z1), (x0, z1 - b),
            (x1 - b, z1 - b), (x1 - b, z0 + b), (x0, z0 + b)]
    handle = _swap_yz(_extrude(poly, p["handle_width"]))
    handle.apply_translation((0, -p["handle_width"] / 2, 0))
    return trimesh.util.concatenate([cup, handle])


def _bowl(p: dict[str, float]):
    R, h, t, tb = p["rim_radius"], p["height"], p["wall"], p["bottom"]
    rf = p["foot"] * R
    zs = np.linspace(0, h, 9)[1:]
    outer = [(rf + (R - rf) * (z / h) ** p["flare"], z) for z in zs]
    inner = [(rf + (R - rf) * (z / h) ** p["flare"] - t, z) for z in zs[::-1] if z > tb]
    return _revolve([(0, 0), (rf, 0), *outer, *inner, (rf + (R - rf) * (tb / h) ** p["flare"] - t, tb), (0, tb)])


def _bottle(p: dict[str, float]):
    R, hb, hs = p["body_radius"], p["body_height"], p["shoulder_height"]
    rn, hn, hc = p["neck_radius"], p["neck_height"], p["cap_height"]
    rc = rn + p["cap_extra"]
    shoulder = [(rn + (R - rn) * (0.5 + 0.5 * math.cos(math.pi * s)), hb + s * hs) for s in np.linspace(0, 1, 7)[1:]]
    top = hb + hs + hn
    return _revolve([(0, 0), (R, 0), (R, hb), *shoulder, (rn, top), (rc, top), (rc, top + hc), (0, top + hc)])


def _ring(p: dict[str, float]):
    ro, w, h = p["outer_radius"], p["radial_width"], p["height"]
    ri = ro - w
    return _revolve([(ri, 0), (ro, 0), (ro, h), (ri, h), (ri, 0)])


def _l_block(p: dict[str, float]):
    a, b, w = p["long_arm"], p["short_arm"], p["arm_width"]
    return _extrude([(0, 0), (a, 0), (a, w), (w, w), (w, b), (0, b)], p["thickness"])


def _t_block(p: dict[str, float]):
    bar, bw, stem, sw = p["bar"], p["bar_width"], p["stem"], p["stem_width"]
    x0, x1 = (bar - sw) / 2, (bar + sw) / 2
    return _extrude([(x0, 0), (x1, 0), (x1, stem), (bar, stem), (bar, stem + bw), (0, stem + bw), (0, stem),
                     (x0, stem)], p["thickness"])


def _cross(p: dict[str, float]):
    s, w = p["span"] / 2, p["arm_width"] / 2
    return _extrude([(w, -s), (w, -w), (s, -w), (s, w), (w, w), (w, s), (-w, s), (-w, w), (-s, w), (-s, -w),
                     (-w, -w), (-w, -s)], p["thickness"])


def _wedge(p: dict[str, float]):
    L, H, tip = p["length"], p["height"], p["tip"]
    return _swap_yz(_extrude([(0, 0), (L, 0), (L, tip), (0, H)], p["width"]))


_BUILDERS: dict[str, Callable[[dict[str, float]], object]] = {
    "mug": _mug, "bowl": _bowl, "bottle": _bottle, "ring": _ring, "l_block": _l_block, "t_block": _t_block,
    "cross": _cross, "wedge": _wedge,
}


# ------------------------------------------------------------------ the family
def make_object(kind: str, rng: np.random.Generator, name: str | None = None) -> ProceduralObject:
    """One object of ``kind`` (a :data:`KINDS`), its parameters drawn from :data:`PARAMETER_RANGES` with ``rng``.

    The mesh is in metres, resting on z = 0 and centred on its bounding box in x and y.

    Raises:
        ValueError: an unknown ``kind``.
    """
    if kind not in _BUILDERS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    params = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PARAMETER_RANGES[kind].items()}
    mesh = _BUILDERS[kind](params)
    lo, hi = mesh.bounds
    mesh.apply_translation((-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]))
    return ProceduralObject(name or kind, kind, params, DENSITIES[kind], mesh)


def household_objects(seed: int = DEFAULT_SEED, n: int = DEFAULT_COUNT) -> list[ProceduralObject]:
    """The first ``n`` objects of the family of ``seed``: object ``i`` is of kind ``KINDS[i % 8]``,
    drawn from ``numpy.random.default_rng([seed, i])`` (independent of ``n``)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    out = []
    for i in range(int(n)):
        kind = KINDS[i % len(KINDS)]
        out.append(make_object(kind, np.random.default_rng([int(seed), i]), f"{i:02d}_{kind}"))
    return out


def obj_text(mesh) -> str:
    """``mesh`` as Wavefront OBJ text, vertices in metres to 0.1 micrometre (deterministic bytes)."""
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(mesh.vertices)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(mesh.faces)]
    return "\n".join(lines) + "\n"


def write_household(folder: str | os.PathLike[str], seed: int = DEFAULT_SEED, n: int = DEFAULT_COUNT) -> Path:
    """Write the family of ``seed`` (``n`` objects) into ``folder``; return the folder.

    The folder gets one OBJ per object (``00_mug.obj``, ...), ``objects.json`` (units and
    each object's density, read by :meth:`~bayesgrasp.sim.objects.ObjectSet.from_folder`) and
    ``family.json`` (the seed, the version and every object's kind and parameters), written
    last.  The same seed writes the same bytes; a folder whose ``family.json`` already records
    this seed, count and version is left as it is.
    """
    root = Path(folder)
    manifest = root / "family.json"
    key = {"family": SET_NAME, "version": FAMILY_VERSION, "seed": int(seed), "n": int(n)}
    if manifest.is_file():
        try:
            if {k: json.loads(manifest.read_text()).get(k) for k in key} == key:
                return root
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass
    objects = household_objects(seed, n)
    for o in objects:
        _atomic_write(root / f"{o.name}.obj", obj_text(o.mesh).encode())
    meta = {"units": "m", "objects": {o.name: {"density": o.density} for o in objects}}
    _atomic_write(root / "objects.json", (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
    record = dict(key, objects=[{"name": o.name, "kind": o.kind, "density": o.density,
                                 "params": {k: round(v, 7) for k, v in o.params.items()}} for o in objects])
    _atomic_write(manifest, (json.dumps(record, indent=1, sort_keys=True) + "\n").encode())
    return root


def household_folder(seed: int = DEFAULT_SEED, n: int = DEFAULT_COUNT,
                     cache: str | os.PathLike[str] | None = None) -> Path:
    """The cache folder of the family of ``seed`` and ``n`` (under ``cache``, default
    :func:`~bayesgrasp.sim.objects.cache_dir`), written there if it is not yet."""
    base = Path(cache) if cache is not None else cache_dir()
    return write_household(base / SET_NAME / f"v{FAMILY_VERSION}_seed{int(seed)}_n{int(n)}", seed, n)


def household_procedural(seed: int = DEFAULT_SEED, n: int = DEFAULT_COUNT,
                         cache: str | os.PathLike[str] | None = None) -> ObjectSet:
    """The procedural household family as an :class:`~bayesgrasp.sim.objects.ObjectSet` (base scale 1).

    Written under the cache (:func:`household_folder`) and loaded through
    :meth:`~bayesgrasp.sim.objects.ObjectSet.from_folder` (URDFs with VHACD collision shapes,
    generated once per mesh).  Named ``household_procedural`` for the default seed and count,
    else ``household_procedural_seed{seed}_n{n}``.
    """
    folder = household_folder(seed, n, cache)
    name = SET_NAME if (seed, n) == (DEFAULT_SEED, DEFAULT_COUNT) else f"{SET_NAME}_seed{seed}_n{n}"
    return ObjectSet.from_folder(folder, name=name, cache=cache)
