"""Posterior pictures: a corner plot of the position, the orientation on the sphere.

- :func:`corner_plot`: marginals of x in R^3 (histograms on the diagonal, 2-D
  histograms with highest-density contours below it, upper triangle hidden).
- :func:`orientation_plot`: the approach direction (grasp +z rotated by q, in
  world coordinates) on a Mollweide map, coloured by sample density, plus
  per-component histograms of q after canonicalising to ``w >= 0`` (q and -q
  are one rotation, so histograms of raw samples would mix two mirror images;
  ``canonical="mean"`` aligns signs with the antipodal mean instead).
- :func:`angle_plot`: the planar angle of 4-DoF grasps on a polar histogram,
  with its pi-symmetrised version (a parallel-jaw grasp at angle a is the same
  as at a + pi).
- :func:`posterior_figure`: both halves of a grasp posterior in one figure.

Figures are built with :class:`matplotlib.figure.Figure` directly (no pyplot,
so no global figure registry and no display); each function returns it and
writes it to ``path`` when given. Inputs may be numpy arrays or torch tensors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from matplotlib.figure import Figure, FigureBase

from bayesgrasp.viz.frames import (
    approach_directions,
    as_array,
    canonicalize_quat_xyzw,
    check_unit_rows,
    direction_to_lonlat,
    spherical_kde,
    save_figure,
)

__all__ = [
    "corner_plot",
    "orientation_plot",
    "angle_plot",
    "posterior_figure",
    "credible_thresholds",
    "antipodal_mean_axis",
]

_MAX_SCATTER = 5000


def credible_thresholds(hist: np.ndarray, levels: Sequence[float]) -> np.ndarray:
    """Density thresholds whose super-level sets hold ``levels`` of the mass of ``hist``.

    For each level m the threshold t is the largest value with
    ``sum(hist[hist >= t]) >= m * sum(hist)`` (a highest-density region).

    Args:
        hist: non-negative array of any shape with a positive sum.
        levels: masses in (0, 1).

    Returns:
        ``(len(levels),)`` thresholds, in the order of ``levels``.
    """
    h = np.asarray(hist, dtype=np.float64).ravel()
    if (h < 0).any() or h.sum() <= 0:
        raise ValueError("hist must be non-negative with a positive sum")
    for m in levels:
        if not 0.0 < m < 1.0:
            raise ValueError(f"levels must lie in (0, 1), got {m!r}")
    s = np.sort(h)[::-1]
    cum = np.cumsum(s) / s.sum()
    idx = np.minimum(np.searchsorted(cum, np.asarray(levels, dtype=np.float64)), len(s) - 1)
    return s[idx]


def antipodal_mean_axis(quat_xyzw: np.ndarray) -> np.ndarray:
    """Unit principal eigenvector ``(4,)`` of ``sum_i q_i q_i^T`` for ``(N, 4)`` quaternions.

    It is unchanged by flipping any q_i to -q_i, so it is a mean of the
    rotations that ignores the double cover; its own sign is fixed by making
    its largest-magnitude entry positive.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    _, vecs = np.linalg.eigh(q.T @ q)
    m = vecs[:, -1]
    return m * (1.0 if m[np.argmax(np.abs(m))] >= 0 else -1.0)


def _ranges(x: np.ndarray, ranges: Sequence[tuple[float, float]] | None) -> list[tuple[float, float]]:
    d = x.shape[1]
    if ranges is None:
        out = []
        for k in range(d):
            lo, hi = float(x[:, k].min()), float(x[:, k].max())
            pad = 0.05 * (hi - lo) if hi > lo else max(1e-3, 1e-3 * abs(lo))
            out.append((lo - pad, hi + pad))
        return out
    if len(ranges) != d:
        raise ValueError(f"ranges must hold {d} (low, high) pairs, got {len(ranges)}")
    out = []
    for k, r in enumerate(ranges):
        lo, hi = (float(v) for v in r)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"ranges[{k}] must be finite with low < high, got {r!r}")
        out.append((lo, hi))
    return out


def _new_figure(fig: FigureBase | None, figsize: tuple[float, float]) -> FigureBase:
    if fig is None:
        return Figure(figsize=figsize, layout="constrained")
    if not isinstance(fig, FigureBase):
        raise TypeError(f"fig must be a matplotlib Figure or SubFigure, got {type(fig).__name__}")
    return fig


def _check_bins(bins: int) -> int:
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or bins < 2:
        raise ValueError(f"bins must be an integer >= 2, got {bins!r}")
    return int(bins)


def corner_plot(
    x_samples: object,
    *,
    truths: object | None = None,
    labels: Sequence[str] = ("x [m]", "y [m]", "z [m]"),
    bins: int = 30,
    ranges: Sequence[tuple[float, float]] | None = None,
    levels: Sequence[float] = (0.393, 0.865),
    title: str | None = "Position marginals",
    fig: FigureBase | None = None,
    path: str | Path | None = None,
) -> FigureBase:
    """Corner plot of position samples.

    Diagonal: the marginal density of each coordinate (histogram, with mean
    +- std in the title). Below: 2-D histograms of each pair with contours of
    the highest-density regions holding ``levels`` of the mass (default the
    1- and 2-sigma masses of a 2-D Gaussian). The upper triangle is hidden.

    Args:
        x_samples: ``(N, D)`` samples (``D = 3`` for grasp positions, metres).
        truths: ``(D,)`` reference point drawn as lines, or None.
        labels: ``D`` axis labels.
        bins: histogram bins per axis (>= 2).
        ranges: ``D`` (low, high) pairs; default the samples' range + 5 %.
        levels: contour masses in (0, 1).
        title: figure title or None.
        fig: draw into this Figure/SubFigure (a new Figure when None).
        path: also save there (PNG/PDF/SVG by suffix).

    Returns:
        The figure drawn into; its axes are a ``D x D`` grid (row-major in
        ``fig.axes``), the upper triangle invisible.

    Raises:
        ValueError: bad shapes, non-finite values, mismatched labels/truths/ranges.
    """
    x = as_array(x_samples, "x_samples", ndim=2)
    n, d = x.shape
    if len(labels) != d:
        raise ValueError(f"labels must hold {d} names, got {len(labels)}")
    t = None if truths is None else as_array(truths, "truths", ndim=1)
    if t is not None and t.shape != (d,):
        raise ValueError(f"truths must have shape ({d},), got {t.shape}")
    bins = _check_bins(bins)
    rng = _ranges(x, ranges)
    fig = _new_figure(fig, (2.3 * d, 2.3 * d))
    axes = fig.subplots(d, d, squeeze=False)
    edges = [np.linspace(lo, hi, bins + 1) for lo, hi in rng]
    for i in range(d):
        for j in range(d):
            ax = axes[i, j]
            if j > i:
                ax.set_visible(False)
                continue
            if i == j:
                ax.hist(x[:, i], bins=edges[i], density=True, color="tab:blue", alpha=0.75,
                        histtype="stepfilled", edgecolor="tab:blue")
                mu, sd = x[:, i].mean(), x[:, i].std()
                ax.set_title(f"{labels[i].split(' ')[0]} = {mu:.4g} $\\pm$ {sd:.2g}", fontsize=9)
                ax.set_yticks([])
                if t is not None:
                    ax.axvline(t[i], color="tab:red", lw=1.2)
            else:
                H, _, _ = np.histogram2d(x[:, j], x[:, i], bins=(edges[j], edges[i]))
                ax.pcolormesh(edges[j], edges[i], np.ma.masked_equal(H.T, 0), cmap="Blues",
                              shading="flat", rasterized=True)
                if n >= 20 and np.count_nonzero(H) > 3:
                    thr = np.unique(credible_thresholds(H, levels))
                    if thr.size and thr.min() > 0:
                        cx = 0.5 * (edges[j][1:] + edges[j][:-1])
                        cy = 0.5 * (edges[i][1:] + edges[i][:-1])
                        ax.contour(cx, cy, H.T, levels=np.sort(thr), colors="k", linewidths=0.8)
                if t is not None:
                    ax.axvline(t[j], color="tab:red", lw=1.0)
                    ax.axhline(t[i], color="tab:red", lw=1.0)
                    ax.plot(t[j], t[i], "s", color="tab:red", ms=4)
                ax.set_ylim(*rng[i])
                if j == 0:
                    ax.set_ylabel(labels[i])
                else:
                    ax.set_yticklabels([])
            ax.set_xlim(*rng[j])
            if i == d - 1:
                ax.set_xlabel(labels[j])
                ax.tick_params(axis="x", labelrotation=45, labelsize=8)
            else:
                ax.set_xticklabels([])
            ax.tick_params(axis="y", labelsize=8)
    if title:
        fig.suptitle(f"{title} (N = {n})")
    save_figure(fig, path)
    return fig


def orientation_plot(
    quat_xyzw: object,
    approach_axis: str = "z",
    *,
    truths: object | None = None,
    bins: int = 30,
    bandwidth_deg: float = 8.0,
    canonical: Literal["w", "mean"] = "w",
    title: str | None = "Orientation marginals",
    fig: FigureBase | None = None,
    path: str | Path | None = None,
) -> FigureBase:
    """Orientation samples: approach direction on a Mollweide map + histograms of q.

    Top: the grasp frame's ``approach_axis`` rotated by each q, in world
    coordinates, as longitude ``atan2(y, x)`` and latitude ``asin(z)``; a
    top-down approach (world -z) sits at latitude -90 deg. Points are coloured
    by a von Mises-Fisher kernel density estimate (1/sr). Bottom: histograms
    of the components x, y, z, w of q after choosing one of each pair q, -q
    (one rotation): ``canonical="w"`` takes ``w >= 0``; ``"mean"`` takes the
    sign with ``q . m >= 0`` for the principal axis m of ``sum q q^T`` (the
    antipodal mean), which avoids the split histograms ``w >= 0`` gives when
    samples have w near 0, as top-down grasps do.

    Args:
        quat_xyzw: ``(N, 4)`` unit quaternions (x, y, z, w).
        approach_axis: grasp-frame axis that points along the approach ("z").
        truths: ``(4,)`` or ``(K, 4)`` reference orientations (stars, lines), or None.
        bins: bins of the component histograms.
        bandwidth_deg: kernel width of the density colouring, degrees.
        canonical: sign convention of the histograms, ``"w"`` or ``"mean"``.
        title: figure title or None.
        fig: draw into this Figure/SubFigure (a new Figure when None).
        path: also save there.

    Returns:
        The figure; ``fig.axes[0]`` is the Mollweide map, ``fig.axes[1:5]``
        the q_x, q_y, q_z, q_w histograms (then the colour bar).

    Raises:
        ValueError: bad shapes, non-finite or non-unit quaternions, bad axis.
    """
    dirs = approach_directions(quat_xyzw, approach_axis)
    if canonical not in ("w", "mean"):
        raise ValueError(f"canonical must be 'w' or 'mean', got {canonical!r}")
    q = check_unit_rows(as_array(quat_xyzw, "quat_xyzw", 4, 2), "quat_xyzw")
    tq = None
    if truths is not None:
        tq = check_unit_rows(as_array(truths, "truths", last_dim=4).reshape(-1, 4), "truths")
    if canonical == "w":
        q = canonicalize_quat_xyzw(q)
        tq = None if tq is None else canonicalize_quat_xyzw(tq)
        note, lo_w = "w >= 0", 0.0
    else:
        m = antipodal_mean_axis(q)
        q = q * np.where(q @ m < 0, -1.0, 1.0)[:, None]
        tq = None if tq is None else tq * np.where(tq @ m < 0, -1.0, 1.0)[:, None]
        note, lo_w = "q . mean >= 0", -1.0
    bins = _check_bins(bins)
    n = q.shape[0]
    lon, lat = direction_to_lonlat(dirs)
    dens = spherical_kde(dirs, bandwidth=math.radians(bandwidth_deg))

    fig = _new_figure(fig, (8.0, 6.5))
    gs = fig.add_gridspec(2, 4, height_ratios=(2.2, 1.0))
    ax_map = fig.add_subplot(gs[0, :], projection="mollweide")
    # Deterministic thinning keeps huge sample sets drawable; density uses all.
    keep = np.unique(np.linspace(0, n - 1, min(n, _MAX_SCATTER)).astype(int))
    order = keep[np.argsort(dens[keep])]  # dense points drawn last, on top
    sc = ax_map.scatter(lon[order], lat[order], c=dens[order], s=6, cmap="viridis",
                        edgecolors="none", rasterized=True)
    if tq is not None:
        tl, tb = direction_to_lonlat(approach_directions(tq, approach_axis))
        ax_map.plot(tl, tb, "*", color="tab:red", ms=12, mec="k", mew=0.6, label="truth", ls="none")
        ax_map.legend(loc="lower right", fontsize=8)
    ax_map.grid(True, alpha=0.4)
    ax_map.tick_params(axis="both", labelsize=8)
    ax_map.set_xlabel("longitude atan2(d_y, d_x)", fontsize=8)
    ax_map.set_ylabel("latitude asin(d_z)", fontsize=8)
    ax_map.set_title(
        f"approach direction d = R(q) e_{approach_axis} (world); lat -90° = top-down", fontsize=9,
        pad=14,
    )
    comp_axes = []
    names = ("q_x", "q_y", "q_z", "q_w")
    for k in range(4):
        ax = fig.add_subplot(gs[1, k])
        lo = lo_w if k == 3 else -1.0
        ax.hist(q[:, k], bins=np.linspace(lo, 1.0, bins + 1), density=True, color="tab:purple",
                alpha=0.75, histtype="stepfilled", edgecolor="tab:purple")
        if tq is not None:
            for row in tq:
                ax.axvline(row[k], color="tab:red", lw=1.2)
        ax.set_xlim(lo, 1.0)
        ax.set_yticks([])
        ax.set_xlabel(names[k])
        ax.tick_params(axis="x", labelsize=8)
        comp_axes.append(ax)
    comp_axes[0].set_ylabel(f"density\n(q ~ -q: {note})", fontsize=8)
    fig.colorbar(sc, ax=ax_map, shrink=0.75, label="density [1/sr]")
    if title:
        fig.suptitle(f"{title} (N = {n})")
    save_figure(fig, path)
    return fig


def angle_plot(
    s1_samples: object,
    *,
    truths: object | None = None,
    bins: int = 36,
    title: str | None = "Grasp angle (4-DoF)",
    fig: FigureBase | None = None,
    path: str | Path | None = None,
) -> FigureBase:
    """Polar histogram of planar grasp angles given as unit complex numbers.

    Sample ``(cos a, sin a)`` is the top-down grasp whose x axis is
    ``(cos a, sin a, 0)`` (``bayesgrasp.geometry.rotations``); the polar
    axes are the world xy plane seen from above (0 along +x, counter-clockwise).
    Bars: the density of a (1/rad). Line: the pi-symmetrised density
    ``(p(a) + p(a + pi)) / 2``, since a parallel-jaw grasp at a and a + pi
    is the same grasp.

    Args:
        s1_samples: ``(N, 2)`` points on S^1.
        truths: ``(2,)`` or ``(K, 2)`` reference angles (drawn at a and a + pi), or None.
        bins: an even number of angular bins (so a + pi falls on a bin).
        title: axes title or None.
        fig: draw into this Figure/SubFigure (a new Figure when None).
        path: also save there.

    Returns:
        The figure; ``fig.axes[0]`` is the polar axes.

    Raises:
        ValueError: bad shapes, non-finite or non-unit rows, odd ``bins``.
    """
    z = check_unit_rows(as_array(s1_samples, "s1_samples", last_dim=2, ndim=2), "s1_samples")
    bins = _check_bins(bins)
    if bins % 2:
        raise ValueError(f"bins must be even so that a + pi falls on a bin, got {bins}")
    tz = None
    if truths is not None:
        tz = check_unit_rows(as_array(truths, "truths", last_dim=2).reshape(-1, 2), "truths")
    a = np.arctan2(z[:, 1], z[:, 0])
    edges = np.linspace(-math.pi, math.pi, bins + 1)
    dens, _ = np.histogram(a, bins=edges, density=True)
    sym = 0.5 * (dens + np.roll(dens, bins // 2))
    centres = 0.5 * (edges[1:] + edges[:-1])

    fig = _new_figure(fig, (5.0, 5.0))
    ax = fig.add_subplot(projection="polar")
    ax.bar(centres, dens, width=2 * math.pi / bins, color="tab:blue", alpha=0.6,
           edgecolor="tab:blue", label="p(a)")
    closed = np.append(centres, centres[0])
    ax.plot(closed, np.append(sym, sym[0]), color="k", lw=1.2, label="(p(a) + p(a+π)) / 2")
    if tz is not None:
        ta = np.arctan2(tz[:, 1], tz[:, 0])
        top = max(float(dens.max()), 1e-9)
        for k, v in enumerate(ta):
            ax.plot([v, v], [0, top], color="tab:red", lw=1.5, label="truth" if k == 0 else None)
            ax.plot([v + math.pi] * 2, [0, top], color="tab:red", lw=1.0, ls="--",
                    label="truth + π (same grasp)" if k == 0 else None)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=7)
    ax.tick_params(labelsize=8)
    if title:
        ax.set_title(f"{title} (N = {len(a)}): density of a [1/rad]\n"
                     "a = angle of the grasp x axis in world xy; a ≡ a + π (parallel jaws)",
                     fontsize=9, pad=14)
    save_figure(fig, path)
    return fig


def posterior_figure(
    samples: object,
    manifold_kind: Literal["r3s3", "r3s1"] = "r3s3",
    *,
    truths: object | None = None,
    bins: int = 30,
    labels: Sequence[str] = ("x [m]", "y [m]", "z [m]"),
    ranges: Sequence[tuple[float, float]] | None = None,
    canonical: Literal["w", "mean"] = "w",
    title: str | None = "Grasp posterior",
    path: str | Path | None = None,
) -> Figure:
    """Corner plot of the position beside the orientation picture of grasp samples.

    Args:
        samples: ``(N, 7)`` points of R^3 x S^3 (x, y, z, q_x, q_y, q_z, q_w)
            for ``"r3s3"``, or ``(N, 5)`` points of R^3 x S^1 (x, y, z, cos a,
            sin a) for ``"r3s1"``.
        manifold_kind: ``"r3s3"`` (6-DoF) or ``"r3s1"`` (4-DoF, top-down).
        truths: one reference point ``(7,)`` / ``(5,)``, or None.
        bins: histogram bins of the corner plot and the q components.
        labels, ranges: passed to :func:`corner_plot`.
        canonical: sign convention of the q histograms (:func:`orientation_plot`).
        title: figure title or None.
        path: also save there.

    Returns:
        A new Figure holding two SubFigures (position, orientation).

    Raises:
        ValueError: unknown ``manifold_kind``, bad shapes, off-manifold samples.
    """
    sizes = {"r3s3": 7, "r3s1": 5}
    if manifold_kind not in sizes:
        raise ValueError(f"manifold_kind must be 'r3s3' or 'r3s1', got {manifold_kind!r}")
    h = as_array(samples, "samples", last_dim=sizes[manifold_kind], ndim=2)
    t = None
    if truths is not None:
        t = as_array(truths, "truths", ndim=1)
        if t.shape != (sizes[manifold_kind],):
            raise ValueError(f"truths must have shape ({sizes[manifold_kind]},), got {t.shape}")
    fig = Figure(figsize=(14.0, 6.8), layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=(1.0, 1.25))
    corner_plot(h[:, :3], truths=None if t is None else t[:3], labels=labels, bins=bins,
                ranges=ranges, title="position x", fig=left)
    if manifold_kind == "r3s3":
        orientation_plot(h[:, 3:], truths=None if t is None else t[3:], bins=bins,
                         canonical=canonical, title="orientation q", fig=right)
    else:
        angle_plot(h[:, 3:], truths=None if t is None else t[3:], bins=36, title="angle", fig=right)
    if title:
        fig.suptitle(f"{title} on {'R^3 x S^3' if manifold_kind == 'r3s3' else 'R^3 x S^1'}")
    save_figure(fig, path)
    return fig
