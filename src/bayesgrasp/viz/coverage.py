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
