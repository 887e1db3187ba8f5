"""Figures of the single-object studies: Table 1 of Ch. 7 and the Ch. 8 rows as bars with 95 % intervals beside the seed."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

__all__ = ["StrategyRow", "Ch8Row", "plot_ch7_table", "plot_ch8_table"]


class StrategyRow(Protocol):
    """What the plot reads of a strategy (``bayesgrasp.experiments.ch7.strategies.Strategy`` is one)."""

    key: str
    thesis_seen: float | None
    thesis_unseen: float | None


class Ch8Row(Protocol):
    """What the Ch. 8 plot reads of a strategy (``bayesgrasp.experiments.ch8.evaluate.Strategy`` is one)."""

    key: str
    thesis: float | None


def plot_ch7_table(rows: Sequence[dict[str, Any]], path: str | Path, strategies: Sequence[StrategyRow]) -> Path:
    """Bar chart of every Table-1 row: ours on seen and unseen objects (95 % Wilson intervals, n in
    the legend) and the seed's numbers as markers.

    Args:
        rows: ``results.json``'s ``rows`` (``strategy``, ``set``, ``rate``, ``ci``, ``n``).
        path: the image to write.
        strategies: the bars in order, with the seed's rates (the study's
            ``STRATEGIES``; passed in, so that this layer imports no experiment).

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    by = {(r["strategy"], r["set"]): r for r in rows}
    keys = [s.key for s in strategies]
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(9, 4), dpi=120)
    for off, set_name, color in ((-0.2, "seen", "tab:blue"), (0.2, "unseen", "tab:orange")):
        vals = [by[(k, set_name)]["rate"] if (k, set_name) in by else np.nan for k in keys]
        lo = [v - by[(k, set_name)]["ci"][0] if (k, set_name) in by else 0 for k, v in zip(keys, vals)]
        hi = [by[(k, set_name)]["ci"][1] - v if (k, set_name) in by else 0 for k, v in zip(keys, vals)]
        ns = sorted({by[(k, set_name)]["n"] for k in keys if (k, set_name) in by})
        label = f"ours, {set_name} objects (n = {', '.join(map(str, ns)) or '-'})"
        ax.bar(x + off, vals, 0.38, yerr=[lo, hi], color=color, alpha=0.8, capsize=2, label=label)
    seen = [s.thesis_seen if s.thesis_seen is not None else np.nan for s in strategies]
    unseen = [s.thesis_unseen if s.thesis_unseen is not None else np.nan for s in strategies]
    ax.plot(x - 0.2, seen, "k_", ms=18, mew=2, label="seed, seen (Table 1)")
    ax.plot(x + 0.2, unseen, "r_", ms=18, mew=2, label="seed, unseen")
    ax.set_xticks(x)
    ax.set_xticklabels([s.key for s in strategies], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("grasp success, %")
    ax.set_ylim(0, 100)
    ax.set_title("Ch. 7 Table 1: three-finger hand, single object, depth image")
    ax.legend(fontsize=7, loc="upper left", frameon=False)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_ch8_table(rows: Sequence[dict[str, Any]], path: str | Path, strategies: Sequence[Ch8Row]) -> Path:
    """Bar chart of the Ch. 8 rows: ours on seen and unseen objects (95 % Wilson intervals, n in the
    legend) and the seed's MAP / MLE rates as markers.

    Args:
        rows: ``results.json``'s ``rows`` (``strategy``, ``set``, ``rate``, ``ci``, ``n``).
        path: the image to write.
        strategies: the bars in order, with the seed's rates (passed in: this layer imports no experiment).

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    import numpy as np

    by = {(r["strategy"], r["set"]): r for r in rows}
    keys = [s.key for s in strategies]
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for off, set_name, color in ((-0.2, "seen", "tab:blue"), (0.2, "unseen", "tab:orange")):
        vals = [by[(k, set_name)]["rate"] if (k, set_name) in by else np.nan for k in keys]
        lo = [v - by[(k, set_name)]["ci"][0] if (k, set_name) in by else 0 for k, v in zip(keys, vals)]
        hi = [by[(k, set_name)]["ci"][1] - v if (k, set_name) in by else 0 for k, v in zip(keys, vals)]
        ns = sorted({by[(k, set_name)]["n"] for k in keys if (k, set_name) in by})
        ax.bar(x + off, vals, 0.38, yerr=[lo, hi], color=color, alpha=0.8, capsize=3,
               label=f"ours, {set_name} objects (n = {', '.join(map(str, ns)) or '-'})")
    thesis = [s.thesis if s.thesis is not None else np.nan for s in strategies]
    ax.plot(x, thesis, "k_", ms=30, mew=2, label="seed (Ch. 8)")
    ax.set_xticks(x)
    ax.set_xticklabels(keys, fontsize=9)
    ax.set_ylabel("grasp success, %")
    ax.set_ylim(0, 100)
    ax.set_title("Ch. 8: one object anywhere on the table, TSDF, 6-DoF (Panda hand)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", frameon=False)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
