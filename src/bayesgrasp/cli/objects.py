"""``bayesgrasp objects``: load a folder of objects and report what was loaded.

Per object: size in metres, mass (as PyBullet simulates it), watertight or not
(and whether trimesh repaired it), where the mass came from, the number of
convex parts, and whether it fits the Panda's 8 cm opening; with ``--out``, a
grid of renders (``objects.png``) with an 8 cm bar in each tile and the report
as JSON (``objects.json``), so mistakes (wrong unit, a mesh that is not closed)
show before a benchmark does.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bayesgrasp.geometry.hand import PANDA_MAX_OPENING as PANDA_OPENING  # the gripper spec's opening, metres


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "objects",
        help="load a folder of meshes / URDFs and report sizes, masses, convex parts; render the set",
        description="Load a folder of objects (URDF, OBJ, STL, PLY, GLB / GLTF; units, densities and masses "
        "from an optional objects.json, scales from scales.json) and report each object. "
        "A set's name works too (bayesgrasp objects household_procedural). "
        "Example: bayesgrasp objects my_meshes --out runs/my_meshes",
    )
    p.add_argument("folder", type=Path,
                   help="folder of objects, or an object set's name (e.g. household_procedural, random_urdfs_test)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for objects.png (a grid of renders) and objects.json (the report)")
    p.add_argument("--columns", type=int, default=4, help="tiles per row in objects.png (default 4)")
    p.set_defaults(func=run)


def _table(reports: list) -> str:
    head = ("object", "size (m)", "min width (m)", "mass (kg)", "watertight", "mass from", "parts",
            f"fits {PANDA_OPENING * 100:.0f} cm")
    rows = []
    for r in reports:
        wt = "urdf" if r.watertight is None else ("yes" if r.watertight else
                                                  "repaired" if r.repaired else "NO")
        rows.append((r.name, " x ".join(f"{x:.3f}" for x in r.size), f"{r.min_width:.3f}", f"{r.mass:.4g}", wt,
                     r.mass_from, str(r.convex_parts), "yes" if r.fits(PANDA_OPENING) else "NO"))
    widths = [max(len(str(c)) for c in col) for col in zip(head, *rows)]
    line = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(r) for r in rows])


def render_objects(objects, reports: list, path: Path, columns: int = 4) -> None:
    """Write a grid of renders of ``objects`` (one tile each, at its base scale, resting on the table).

    Each tile is framed to its object and shows an 8 cm bar (the Panda's opening) in front of it,
    so a mesh in the wrong unit stands out however it is framed.
    """
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from bayesgrasp.sim.camera import CameraIntrinsics, render, spherical_view
    from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, World
    from bayesgrasp.viz.frames import save_figure
    from bayesgrasp.viz.scene import project_points

    n = len(reports)
    cols = max(1, min(columns, n))
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 3.3 * rows), squeeze=False)
    size_px = 240
    f = size_px / (2 * math.tan(math.radians(20)))
    for ax, entry, rep in zip(axes.flat, objects, reports):
        with World() as world:
            c = (WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2)
            body = world.load_urdf(entry.urdf, (*c, TABLE_HEIGHT + 0.5), scale=entry.scale)
            lo, hi = world.get_aabb(body)
            pos, quat = world.get_pose(body)
            pos[2] += TABLE_HEIGHT + 0.001 - lo[2]
            world.set_pose(body, pos, quat)
            lo, hi = world.get_aabb(body)
            centre = (lo + hi) / 2
            extent = float(max(np.max(hi - lo), PANDA_OPENING))
            radius = 1.6 * extent / math.tan(math.radians(20))
            K = CameraIntrinsics(size_px, size_px, f, f, size_px / 2, size_px / 2,
                                 near=radius / 50, far=radius * 4)
            T = spherical_view(centre, radius, math.radians(55), math.radians(-60))
            frame = render(world, K, T)
        ax.imshow(frame.rgb)
        # The 8 cm bar on the table in front of the object.
        y0 = lo[1] - 0.1 * extent
        bar = np.array([[centre[0] - PANDA_OPENING / 2, y0, TABLE_HEIGHT], [centre[0] + PANDA_OPENING / 2, y0,
                                                                             TABLE_HEIGHT]])
        uv, _ = project_points(bar, K.K, T)
        ax.plot(uv[:, 0], uv[:, 1], color="red", lw=2)
        ax.text(uv[:, 0].mean(), uv[:, 1].mean() + 6, "8 cm", color="red", ha="center", va="top", fontsize=7)
        ax.set_title(f"{rep.name}\n{' x '.join(f'{x * 100:.1f}' for x in rep.size)} cm, {rep.mass * 1000:.0f} g"
                     f"{'' if rep.fits(PANDA_OPENING) else ', too wide'}", fontsize=8)
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from bayesgrasp.cli._common import output_dir

    out = output_dir(args.out) if args.out is not None else None
    if args.columns < 1:
        raise ValueError(f"--columns must be >= 1, got {args.columns}")
    from bayesgrasp.sim.objects import ObjectSet, get_object_set, inspect_objects

    objects = ObjectSet.from_folder(args.folder) if args.folder.is_dir() else get_object_set(str(args.folder))
    reports = inspect_objects(objects)
    print(f"{objects.name}: {len(objects)} objects from {args.folder}")
    print(_table(reports))
    too_wide = [r.name for r in reports if not r.fits(PANDA_OPENING)]
    if too_wide:
        print(f"too wide for the Panda's {PANDA_OPENING * 100:.0f} cm opening at base scale: {', '.join(too_wide)}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "objects.json").write_text(json.dumps([r.__dict__ for r in reports], indent=1) + "\n")
        render_objects(objects, reports, out / "objects.png", args.columns)
        print(f"wrote {out / 'objects.png'} and {out / 'objects.json'}")
    return 0
