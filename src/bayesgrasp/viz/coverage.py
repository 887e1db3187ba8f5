"""Expected-coverage plot (Hermans et al. 2022): empirical vs nominal credibility."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


def plot_coverage(levels: Sequence[float], coverage: Sequence[float], path: str | Path,
                  title: str = "Expected coverage") -> Path:
    """Write a PNG of the coverage curve; the diagonal is calibration, above is
    conservative, below is overconfident.  Returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4, 4), dpi=120)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated")
    ax.plot(list(levels), list(coverage), "o-", color="tab:blue", label="estimate")
    ax.set_xlabel("credibility level 1 - alpha")
    ax.set_ylabel("empirical coverage")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title)
    ax.text(0.05, 0.9, "conservative", fontsize=8, color="gray")
    ax.text(0.6, 0.04, "overconfident", fontsize=8, color="gray")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, 0.88), fontsize=8, frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_coverage_panels(levels: Sequence[float], panels: Sequence[dict], path: str | Path) -> Path:
    """Several coverage plots side by side, each with curves and a Monte Carlo band.

    Args:
        levels: (L,) credibility levels shared by all curves.
        panels: one dict per panel: ``title`` (str), ``curves`` (name -> (L,)
            coverage), optional ``band`` ((L,) low, (L,) high: where a calibrated
            posterior's coverage falls, e.g. 95 % binomial).
        path: the PNG to write.

    Returns:
        The path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    if not panels:
        raise ValueError("panels must hold at least one panel")
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.8), dpi=120, squeeze=False)
    lv = list(levels)
    for ax, panel in zip(axes[0], panels):
        ax.plot([0, 1], [0, 1], "k--", lw=1)
        if panel.get("band") is not None:
            lo, hi = panel["band"]
            ax.fill_between(lv, list(lo), list(hi), color="gray", alpha=0.3, lw=0, label="95 % MC band")
        for k, (name, cov) in enumerate(panel["curves"].items()):
            ax.plot(lv, list(cov), "-", marker="o", ms=2.5, lw=1.2, color=colours[k % len(colours)], label=name)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.set_xlabel("credibility level")
        ax.set_ylabel("empirical coverage")
        ax.set_title(panel.get("title", ""), fontsize=9)
        ax.text(0.04, 0.93, "conservative", fontsize=7, color="gray")
        ax.text(0.55, 0.03, "overconfident", fontsize=7, color="gray")
        ax.legend(loc="lower right", bbox_to_anchor=(1.0, 0.08), fontsize=6.5, frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_grid_marginals(maps: dict, extent: Sequence[float], path: str | Path, *, xlabel: str = "x (m)",
                        ylabel: str = "y (m)", suptitle: str = "") -> Path:
    """Heat maps side by side, one per named 2-D marginal, on one colour scale.

    Args:
        maps: name -> (nx, ny) array of masses (first axis along x).
        extent: (x_min, x_max, y_min, y_max) of the grid.
        path: the PNG to write.

    Returns:
        The path.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    if not maps:
        raise ValueError("maps must hold at least one map")
    arrays = {k: np.asarray(v, dtype=float) for k, v in maps.items()}
    vmax = max(float(a.max()) for a in arrays.values())
    fig, axes = plt.subplots(1, len(arrays), figsize=(2.6 * len(arrays) + 0.8, 3.6), dpi=120, squeeze=False)
    im = None
    for ax, (name, a) in zip(axes[0], arrays.items()):
        im = ax.imshow(a.T, origin="lower", extent=tuple(extent), vmin=0.0, vmax=vmax, cmap="viridis",
                       aspect="equal", interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel(ylabel, fontsize=8)
    fig.colorbar(im, ax=list(axes[0]), shrink=0.8, label="mass per cell")
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
