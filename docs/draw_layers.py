"""Draw the package layers and the imports between them: docs/img/layers.png.

    python docs/draw_layers.py [OUT.png]

The layer order and the import scan are those of ``tests/test_architecture.py``
(``LAYERS``, ``import_edges``): the picture shows what the test checks.  One box
per subpackage, bottom to top, with the number of its modules; an arrow A -> B
for every pair where a module of A imports one of B (its width grows with the
number of import statements).  An upward arrow, which the test refuses, would be
drawn red.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _architecture_test():
    """The module ``tests/test_architecture.py``, loaded from its path."""
    spec = importlib.util.spec_from_file_location("_test_architecture", ROOT / "tests" / "test_architecture.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(module)
    return module


def draw_layers(out: str | Path) -> Path:
    """Draw the layers with the import edges between subpackages to ``out`` (PNG); returns ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    arch = _architecture_test()
    layers: tuple[str, ...] = arch.LAYERS
    edges: dict[tuple[str, str], list[str]] = arch.import_edges()
    package: Path = arch.PACKAGE
    rank = {name: i + 1 for i, name in enumerate(layers)}  # row 0: the top-level utility modules
    width, height = 1.7, 0.52
    fig, ax = plt.subplots(figsize=(8.0, 10.0))

    def box(row: int, label: str, colour: str) -> None:
        ax.add_patch(FancyBboxPatch((-width / 2, row - height / 2), width, height, boxstyle="round,pad=0.02",
                                    fc=colour, ec="#2b5d8a", lw=1.2, zorder=3))
        ax.text(0, row, label, ha="center", va="center", fontsize=10.5, zorder=4)

    utilities = sorted(p.stem for p in package.glob("*.py") if p.stem != "__init__")
    box(0, " ".join(utilities), "#eeeeee")
    for name, row in rank.items():
        n_modules = sum(1 for _ in (package / name).rglob("*.py"))
        box(row, f"{name}  ({n_modules})", "#dbe9f6")
    for (a, b), where in sorted(edges.items(), key=lambda e: rank[e[0][0]] - rank[e[0][1]]):
        span = rank[a] - rank[b]
        upward = span < 0
        if span == 1:
            start, end, rad = (0, rank[a] - height / 2), (0, rank[b] + height / 2), 0.0
        else:  # longer arrows bow out to the right (odd span) or to the left (even span)
            side = 1 if abs(span) % 2 else -1
            start, end = (side * width / 2, rank[a]), (side * width / 2, rank[b])
            rad = -side * min(0.45, 0.2 + 0.05 * abs(span)) * (1 if span > 0 else -1)
        ax.add_patch(FancyArrowPatch(start, end, connectionstyle=f"arc3,rad={rad}", arrowstyle="-|>",
                                     mutation_scale=9, lw=0.5 + 0.25 * min(len(where), 9) ** 0.5,
                                     color="#cc0000" if upward else "#555555", alpha=0.75, zorder=2))
    ax.set_xlim(-3.8, 3.8)
    ax.set_ylim(-0.7, len(layers) + 0.7)
    ax.set_axis_off()
    ax.set_title("bayesgrasp layers, bottom to top (modules per subpackage)\n"
                 "arrow A -> B: a module of A imports one of B; every subpackage may use the bottom row",
                 fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


if __name__ == "__main__":
    draw_layers(sys.argv[1] if len(sys.argv) > 1 else ROOT / "docs" / "img" / "layers.png")
