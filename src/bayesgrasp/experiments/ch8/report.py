"""The Ch. 8 table from the attempt records: success rate, 95 % Wilson interval, attempts, and the
paired MAP-against-MLE comparison (scenes where only one of them succeeded)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from bayesgrasp.experiments.ch7.report import wilson_interval
from bayesgrasp.experiments.ch8.evaluate import STRATEGIES

__all__ = ["wilson_interval", "summarise", "paired", "markdown_table"]


def summarise(attempts: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One dict per strategy and set: ``strategy``, ``set``, ``n``, ``k``, ``rate``, ``ci`` (percent),
    ``reasons`` (final outcome counts), ``replans`` (attempts that replanned), ``plan_s`` (mean)."""
    out = []
    for s in STRATEGIES:
        for set_name in ("seen", "unseen"):
            rows = [a for a in attempts if a.get("strategy") == s.key and a["set"] == set_name]
            if not rows:
                continue
            n, k = len(rows), sum(bool(a["label"]) for a in rows)
            lo, hi = wilson_interval(k, n)
            reasons: dict[str, int] = {}
            for a in rows:
                reasons[a["reason"]] = reasons.get(a["reason"], 0) + 1
            out.append({"strategy": s.key, "set": set_name, "n": n, "k": k, "rate": 100.0 * k / n,
                        "ci": [100.0 * lo, 100.0 * hi], "reasons": reasons,
                        "replans": sum(a["replans"] > 0 for a in rows),
                        "plan_s": sum(a["plan_s"] for a in rows) / n})
    return out


def paired(attempts: Sequence[dict[str, Any]], a: str = "map", b: str = "mle") -> dict[str, dict[str, int]]:
    """Per set, the scenes where both, only ``a``, only ``b`` or neither succeeded."""
    out: dict[str, dict[str, int]] = {}
    for set_name in ("seen", "unseen"):
        by: dict[int, dict[str, bool]] = {}
        for r in attempts:
            if r.get("strategy") in (a, b) and r["set"] == set_name:
                by.setdefault(r["scene_seed"], {})[r["strategy"]] = bool(r["label"])
        both = [v for v in by.values() if a in v and b in v]
        if both:
            out[set_name] = {"both": sum(v[a] and v[b] for v in both), f"only_{a}": sum(v[a] and not v[b] for v in both),
                             f"only_{b}": sum(v[b] and not v[a] for v in both),
                             "neither": sum(not v[a] and not v[b] for v in both)}
    return out


def _cell(summary: dict[str, Any] | None) -> str:
    if summary is None:
        return "-"
    return f"{summary['rate']:.1f} [{summary['ci'][0]:.1f}, {summary['ci'][1]:.1f}] (n={summary['n']})"


def markdown_table(summaries: Sequence[dict[str, Any]]) -> str:
    """The table as Markdown: ours (seen, unseen: % [95 % CI] (attempts)) beside the seed's rates."""
    by = {(s["strategy"], s["set"]): s for s in summaries}
    lines = ["| strategy | ours, seen objects | ours, unseen objects | seed |", "|---|---|---|---|"]
    for s in STRATEGIES:
        label = s.label.replace("|", "\\|")
        thesis = "-" if s.thesis is None else f"{s.thesis:g}"
        lines.append(f"| `{s.key}`: {label} | {_cell(by.get((s.key, 'seen')))} | {_cell(by.get((s.key, 'unseen')))} "
                     f"| {thesis} |")
    return "\n".join(lines) + "\n"
