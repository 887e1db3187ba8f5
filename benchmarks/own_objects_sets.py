"""The issue-19 test folders: six meshes from trimesh primitives, written in millimetres and in metres.

``make_sets(root)`` writes ``root/mm`` (the files in millimetres, with ``objects.json``
stating ``{"units": "mm"}``) and ``root/m`` (the same meshes converted to metres
beforehand), one file format per object (OBJ, STL, PLY, GLB), deterministically.
Used by ``bench_own_objects.py`` and by the benchmark runs in docs/BENCHMARKS.md::

    python benchmarks/own_objects_sets.py runs/own_objects
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import trimesh

#: name -> (format, builder of the mesh in metres).  All fit the Panda's 8 cm opening.
SHAPES = {
    "box_50": ("obj", lambda: trimesh.creation.box((0.05, 0.05, 0.05))),
    "box_40x40x80": ("stl", lambda: trimesh.creation.box((0.04, 0.04, 0.08))),
    "cylinder_r20_l80": ("ply", lambda: trimesh.creation.cylinder(radius=0.02, height=0.08, sections=32)),
    "cylinder_r25_l50": ("glb", lambda: trimesh.creation.cylinder(radius=0.025, height=0.05, sections=32)),
    "capsule_r20_h40": ("obj", lambda: trimesh.creation.capsule(height=0.04, radius=0.02, count=(16, 16))),
    "ring_r15_30_h40": ("stl", lambda: trimesh.creation.annulus(r_min=0.015, r_max=0.03, height=0.04,
                                                                sections=32)),
}


def make_sets(root: str | Path) -> tuple[Path, Path]:
    """Write ``root/mm`` and ``root/m``; return both folders."""
    root = Path(root)
    mm, m = root / "mm", root / "m"
    for folder in (mm, m):
        folder.mkdir(parents=True, exist_ok=True)
    for name, (fmt, build) in SHAPES.items():
        mesh = build()
        mesh.export(m / f"{name}.{fmt}")
        mesh.apply_scale(1000.0)
        mesh.export(mm / f"{name}.{fmt}")
    (mm / "objects.json").write_text(json.dumps({"units": "mm"}) + "\n")
    return mm, m


if __name__ == "__main__":
    for f in make_sets(sys.argv[1] if len(sys.argv) > 1 else "runs/own_objects"):
        print(f)
