"""Reliability diagram: observed success rate per bin of predicted probability, against the diagonal.

:func:`reliability_figure` draws a :class:`~bayesgrasp.inference.calibration.Reliability`
(from :func:`~bayesgrasp.inference.calibration.expected_calibration_error`):

- top panel: one bar per bin from its left to its right edge, height the
  observed rate (gid ``"observed"``); the dashed diagonal is perfect
  calibration; a dot per bin at (mean predicted, observed) shows where the
  bin's predictions lie; each bar is labelled with its count; empty bins
  have no bar;
- bottom panel: the counts per bin (log scale), so sparse bins are seen;
- the title carries the ECE and the number of samples.

Bars below the diagonal are over-confident bins, above it under-confident.
Built with :class:`matplotlib.figure.Figure` directly (no pyplot); saved when
given ``path``.  Several reliabilities (e.g. before / after a calibrator) are
drawn side by side by :func:`reliability_comparison`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from bayesgrasp.inference.calibration import Reliability
from bayesgrasp.viz.frames import save_figure

__all__ = ["draw_reliability", "reliability_comparison", "reliability_figure"]


def draw_reliability(ax: Axes, ax_counts: Axes | None, reliability: Reliability, *, title: str = "",
                     color: str = "tab:blue") -> None:
    """Draw ``reliability`` on ``ax`` (bars, diagonal, count labels) and its counts on ``ax_counts``."""
    if not isinstance(reliability, Reliability):
        raise TypeError(f"reliability must be a Reliability, got {type(reliability).__name__}")
    r = reliability
    left, width = r.edges[:-1], np.diff(r.edges)
    full = r.counts > 0
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="calibrated", zorder=1)
    ax.bar(left[full], r.observed_rate[full], width=width[full], align="edge", color=color, alpha=0.6,
           edgecolor="black", lw=0.6, label="observed rate", gid="observed", zorder=2)
    ax.plot(r.mean_predicted[full], r.observed_rate[full], "o", color="tab:red", ms=3.5,
            label="(mean predicted, observed)", zorder=3)
    for x, w, h, c in zip(left[full], width[full], r.observed_rate[full], r.counts[full]):
        ax.text(x + w / 2, min(h, 0.93) + 0.015, str(int(c)), ha="center", va="bottom", fontsize=6.5, zorder=4)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_aspect("equal")
    ax.set_ylabel("observed success rate")
    ax.set_title(f"{title + chr(10) if title else ''}ECE = {r.ece:.3f} ({r.n_bins} bins, n = {r.n})", fontsize=9)
    ax.legend(loc="upper left", fontsize=7, frameon=False)
    if ax_counts is None:
        ax.set_xlabel("predicted p(S = 1)")
        return
    ax.tick_params(labelbottom=False)
    ax_counts.bar(left, np.maximum(r.counts, 0), width=width, align="edge", color="gray", edgecolor="black",
                  lw=0.5, gid="counts")
    if full.any():
        ax_counts.set_yscale("log")
        ax_counts.set_ylim(0.8, max(float(r.counts.max()) * 2.0, 2.0))
    ax_counts.set_xlim(0, 1)
    ax_counts.set_xlabel("predicted p(S = 1)")
    ax_counts.set_ylabel("count", fontsize=8)


def reliability_figure(reliability: Reliability, *, title: str = "Reliability",
                       path: str | Path | None = None) -> Figure:
    """The reliability diagram of one :class:`Reliability` (module docstring); saved to ``path`` if given."""
    fig = Figure(figsize=(4.2, 5.4))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [4, 1]})
    draw_reliability(top, bottom, reliability, title=title)
    fig.tight_layout()
    save_figure(fig, path)
    return fig


def reliability_comparison(reliabilities: Sequence[Reliability], titles: Sequence[str], *,
                           path: str | Path | None = None) -> Figure:
    """Reliability diagrams side by side (e.g. raw, temperature, isotonic); saved to ``path`` if given."""
    if len(reliabilities) != len(titles) or not reliabilities:
        raise ValueError(f"need one title per reliability and at least one, got {len(reliabilities)} and {len(titles)}")
    n = len(reliabilities)
    fig = Figure(figsize=(4.0 * n, 5.4))
    axes = fig.subplots(2, n, sharex=True, gridspec_kw={"height_ratios": [4, 1]}, squeeze=False)
    for i, (r, t) in enumerate(zip(reliabilities, titles)):
        draw_reliability(axes[0, i], axes[1, i], r, title=t)
    fig.tight_layout()
    save_figure(fig, path)
    return fig
