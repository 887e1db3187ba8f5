"""Table 1 from the attempt records: success rate, 95 % Wilson interval and attempts per row."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from bayesgrasp.experiments.ch7.strategies import STRATEGIES

__all__ = ["wilson_interval", "summarise", "markdown_table"]


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate k / n, as fractions (0, 1) when n = 0."""
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - half), min(1.0, c + half))


def summarise(attempts: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One dict per strategy and set: ``strategy``, ``set``, ``n``, ``k``, ``rate``, ``ci`` (percent),
    ``reasons`` (failure counts), ``grasp_types``, ``plan_s`` (mean planning time)."""
    out = []
    for s in STRATEGIES:
        for set_name in ("seen", "unseen"):
            rows = [a for a in attempts if a.get("strategy") == s.key and a["set"] == set_name]
            if not rows:
                continue
            n, k = len(rows), sum(bool(a["label"]) for a in rows)
            lo, hi = wilson_interval(k, n)
            reasons: dict[str, int] = {}
            types: dict[str, int] = {}
            for a in rows:
                reasons[a["reason"]] = reasons.get(a["reason"], 0) + 1
                types[a["grasp_type"]] = types.get(a["grasp_type"], 0) + 1
            out.append({"strategy": s.key, "set": set_name, "n": n, "k": k, "rate": 100.0 * k / n,
                        "ci": [100.0 * lo, 100.0 * hi], "reasons": reasons, "grasp_types": types,
                        "plan_s": sum(a["plan_s"] for a in rows) / n})
    return out


def _cell(summary: dict[str, Any] | None) -> str:
    if summary is None:
        return "-"
    return f"{summary['rate']:.1f} [{summary['ci'][0]:.1f}, {summary['ci'][1]:.1f}] (n={summary['n']})"


def markdown_table(summaries: Sequence[dict[str, Any]]) -> str:
    """Table 1 as Markdown: ours (seen, unseen: % [95 % CI] (attempts)) beside the seed's numbers."""
    by = {(s["strategy"], s["set"]): s for s in summaries}
    lines = ["| group | strategy | ours, seen objects | ours, unseen objects | seed, seen / unseen |",
             "|---|---|---|---|---|"]
    for s in STRATEGIES:
        thesis = "-" if s.thesis_seen is None else (
            f"{s.thesis_seen:g}" + ("" if s.thesis_unseen is None else f" / {s.thesis_unseen:g}"))
        label = s.label.replace("|", "\\|")  # a bar inside a cell would split it
        lines.append(f"| {s.group} | `{s.key}`: {label} | {_cell(by.get((s.key, 'seen')))} | "
                     f"{_cell(by.get((s.key, 'unseen')))} | {thesis} |")
    return "\n".join(lines) + "\n"
