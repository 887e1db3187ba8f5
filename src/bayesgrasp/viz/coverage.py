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
