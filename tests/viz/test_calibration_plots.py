"""Reliability diagram: the drawn bars are the computed bin rates, counts are shown, ECE in the title, PNG out."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.inference.calibration import expected_calibration_error
from bayesgrasp.viz.calibration import reliability_comparison, reliability_figure

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def overconfident(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 1.5, n)
    y = (rng.random(n) < 1 / (1 + np.exp(-z))).astype(int)
    return 1 / (1 + np.exp(-3 * z)), y


def bars(ax, gid: str):
    return [p for p in ax.patches if p.get_gid() == gid]


def test_bars_are_the_computed_bin_rates_and_counts_are_shown(tmp_path):
    p, y = overconfident(5000, seed=0)
    p = np.where((p > 0.3) & (p < 0.4), 0.45, p)  # bin 3 empty: no bar there
    r = expected_calibration_error(p, y)
    assert r.counts[3] == 0
    fig = reliability_figure(r, title="synthetic", path=tmp_path / "rel.png")
    top, bottom = fig.axes
    drawn = bars(top, "observed")
    full = np.nonzero(r.counts > 0)[0]
    assert len(drawn) == len(full) == 9
    assert np.allclose([b.get_height() for b in drawn], r.observed_rate[full], atol=1e-12)
    assert np.allclose([b.get_x() for b in drawn], r.edges[full], atol=1e-12)
    assert np.allclose([b.get_width() for b in drawn], 0.1, atol=1e-12)
    labels = [t.get_text() for t in top.texts]
    assert labels == [str(int(c)) for c in r.counts[full]]
    assert np.array_equal([b.get_height() for b in bars(bottom, "counts")], r.counts)
    assert f"ECE = {r.ece:.3f}" in top.get_title() and "synthetic" in top.get_title()
    assert (tmp_path / "rel.png").read_bytes()[:8] == PNG_MAGIC


def test_comparison_draws_one_diagram_per_reliability(tmp_path):
    p, y = overconfident(3000, seed=1)
    a, b = expected_calibration_error(p, y), expected_calibration_error(np.sqrt(p * (1 - p)), y)
    fig = reliability_comparison([a, b], ["raw", "other"], path=tmp_path / "cmp.png")
    tops = [ax for ax in fig.axes if bars(ax, "observed")]
    assert len(tops) == 2
    assert np.allclose([x.get_height() for x in bars(tops[1], "observed")], b.observed_rate[b.counts > 0])
    assert f"{b.ece:.3f}" in tops[1].get_title()
    with pytest.raises(ValueError, match="one title"):
        reliability_comparison([a], ["x", "y"])
    with pytest.raises(TypeError, match="Reliability"):
        reliability_figure(object())
