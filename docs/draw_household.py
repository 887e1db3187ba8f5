"""Draw a sample of the procedural household family: docs/img/household_procedural.png.

    python docs/draw_household.py [OUT.png] [--seed S] [--n N]

The first ``N`` objects (default 16: two of each kind) of the family of seed ``S`` (default 0,
the registered ``household_procedural``), built by :mod:`bayesgrasp.sim.procedural_objects`
and drawn with matplotlib's 3-D axes (no display, no simulator), each tile at the same
scale with its size and mass in the title.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def draw(out: Path, seed: int = 0, n: int = 16, columns: int = 8) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from bayesgrasp.sim.procedural_objects import household_objects

    objects = household_objects(seed, n)
    rows = math.ceil(n / columns)
    fig = plt.figure(figsize=(2.0 * columns, 2.3 * rows))
    half = max(float(np.max(o.mesh.extents)) for o in objects) / 2
    light = np.array([0.4, -0.5, 0.75])
    light /= np.linalg.norm(light)
    for k, o in enumerate(objects):
        ax = fig.add_subplot(rows, columns, k + 1, projection="3d")
        m = o.mesh
        shade = 0.35 + 0.65 * np.clip(m.face_normals @ light, 0, 1)
        base = np.array(plt.get_cmap("tab10")(k % 8)[:3])
        colours = np.clip(shade[:, None] * base[None, :], 0, 1)
        ax.add_collection3d(Poly3DCollection(m.triangles, facecolors=colours, edgecolors="none"))
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_zlim(0, 2 * half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=28, azim=-60)
        ax.set_axis_off()
        size = " x ".join(f"{x * 100:.1f}" for x in m.extents)
        ax.set_title(f"{o.name}\n{size} cm, {m.volume * o.density * 1000:.0f} g", fontsize=7)
    fig.suptitle(f"household_procedural, seed {seed}: objects 0-{n - 1} (all tiles at one scale)", fontsize=9)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.88, wspace=0, hspace=0.15)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", type=Path, default=ROOT / "docs" / "img" / "household_procedural.png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=16)
    args = p.parse_args()
    draw(args.out, args.seed, args.n)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
