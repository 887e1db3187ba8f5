"""Clutter-removal logs (per grasp, per round) as CSV, and the benchmark's metrics.

Metrics (the clutter protocol, VGN / GIGA):

- grasp success rate ``GSR = 100 * successes / attempts``;
- declutter rate ``DR = 100 * successes / objects placed``, summed over all
  rounds of a seed; rounds in which no grasp was attempted (empty
  observation, no grasp found) keep their objects in the denominator;
- both per seed, then mean +- std over seeds;
- median planning time per grasp attempt.

Two CSV files hold a run: one row per grasp attempt (:class:`GraspRecord`) and
one row per round (:class:`RoundRecord`). The round log is the source of the
denominator; the grasp log of the numerator, and the two are checked against
each other.
"""

from __future__ import annotations

import csv
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path

import numpy as np

__all__ = [
    "END_REASONS",
    "GraspRecord",
    "PlannerSummary",
    "RoundRecord",
    "SeedMetrics",
    "append_csv",
    "markdown_table",
    "read_grasp_log",
    "read_log",
    "read_round_log",
    "seed_metrics",
    "summarize",
    "write_csv",
]

#: Why a round ended.
#: Why a round ended.  ``nothing_placed``: the scene generator placed no object (every drawn
#: object overlapped or left the workspace); the round counts 0 objects and 0 attempts, as in
#: VGN's own loop, which plays such a round as an empty table.
END_REASONS = ("table_clear", "consecutive_failures", "no_grasp", "empty_observation", "max_attempts",
               "nothing_placed")


@dataclass(frozen=True)
class GraspRecord:
    """One executed grasp.

    ``label`` is 1 for a success, 0 for a failure; ``reason`` is the lift test's
    (e.g. ``success``, ``slipped``, ``collision_at_spawn``); ``object_id`` is the
    scene index of the removed object (-1 when none).
    """

    planner: str
    seed: int
    round_id: int
    attempt: int
    n_objects_left: int
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float
    width: float
    score: float
    label: int
    reason: str
    object_id: int
    planning_time_s: float
    #: The planner's p(S = 1 | h, obs) for this grasp in [0, 1]; -1 when it gives none (VGN,
    #: heuristics) and in logs written before the column existed (a number, so rows compare equal).
    p_success: float = -1.0


@dataclass(frozen=True)
class RoundRecord:
    """One round: the objects placed, what happened, why it ended."""

    planner: str
    seed: int
    round_id: int
    scene: str
    scene_seed: int
    n_objects: int
    n_attempts: int
    n_successes: int
    end_reason: str


def _convert(cls: type, row: dict[str, str], path: str, line: int) -> object:
    kwargs = {}
    for f in fields(cls):
        if f.name not in row and f.default is not MISSING:
            continue  # a column added later: older logs read with its default
        if f.name not in row:
            raise ValueError(f"{path}: column {f.name!r} missing (line {line})")
        raw = row[f.name]
        try:
            if f.type in ("int", int):
                kwargs[f.name] = int(raw)
            elif f.type in ("float", float):
                kwargs[f.name] = float(raw)
            else:
                kwargs[f.name] = raw
        except ValueError as exc:
            raise ValueError(f"{path}: line {line}, column {f.name!r}: cannot parse {raw!r}") from exc
    return cls(**kwargs)


def write_csv(path: str | os.PathLike[str], records: Sequence[GraspRecord | RoundRecord]) -> None:
    """Write records of one type to ``path`` (header + rows), replacing the file atomically."""
    records = list(records)
    if not records:
        raise ValueError("records is empty: pass the record type's rows (nothing to infer the header from)")
    cls = type(records[0])
    if any(type(r) is not cls for r in records):
        raise TypeError("records must all be of one type (GraspRecord or RoundRecord)")
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[f.name for f in fields(cls)])
        w.writeheader()
        for r in records:
            w.writerow(asdict(r))
    os.replace(tmp, p)


def append_csv(path: str | os.PathLike[str], records: Sequence[GraspRecord | RoundRecord], cls: type) -> None:
    """Append rows of type ``cls`` (header written if the file is new), flushed to disk.

    The benchmark appends a round's rows only once the round is complete, so a
    crash never leaves half a round in the logs (resuming re-runs that round).
    """
    p = Path(path)
    names = [f.name for f in fields(cls)]
    new = not p.exists() or p.stat().st_size == 0
    if not new:
        with open(p, newline="") as fh:
            header = next(csv.reader(fh), [])
        if header != names:
            # A log of an older format (a column added since): rewrite it in today's first,
            # so the appended rows line up with the header.
            old_rows = _read(p, cls)
            if old_rows:
                write_csv(p, old_rows)
            else:
                new = True
                p.unlink()
    with open(p, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        if new:
            w.writeheader()
        for r in records:
            if type(r) is not cls:
                raise TypeError(f"expected {cls.__name__} rows, got {type(r).__name__}")
            w.writerow(asdict(r))
        fh.flush()
        os.fsync(fh.fileno())


def _read(path: str | os.PathLike[str], cls: type) -> list:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no log at {p}")
    with open(p, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [f.name for f in fields(cls)
                   if f.name not in (reader.fieldnames or []) and f.default is MISSING]
        if missing:
            raise ValueError(f"{p} is not a {cls.__name__} log: columns {missing} missing")
        return [_convert(cls, row, str(p), i + 2) for i, row in enumerate(reader)]


def read_grasp_log(path: str | os.PathLike[str]) -> list[GraspRecord]:
    """Rows of a per-grasp CSV log."""
    return _read(path, GraspRecord)


def read_round_log(path: str | os.PathLike[str]) -> list[RoundRecord]:
    """Rows of a per-round CSV log."""
    return _read(path, RoundRecord)


def read_log(path: str | os.PathLike[str], cls: type) -> list:
    """Rows of a CSV log of the dataclass ``cls`` (e.g. the arm mode's ``ArmAttemptRecord``)."""
    return _read(path, cls)


@dataclass(frozen=True)
class SeedMetrics:
    """Metrics of one planner on one seed (all its rounds)."""

    planner: str
    seed: int
    n_rounds: int
    n_objects: int
    n_attempts: int
    n_successes: int
    gsr: float
    dr: float


def seed_metrics(grasps: Iterable[GraspRecord], rounds: Iterable[RoundRecord]) -> list[SeedMetrics]:
    """GSR and DR per (planner, seed) from the two logs.

    Raises:
        ValueError: a grasp row without its round, a round listed twice, or a
            round whose attempt / success counts disagree with the grasp log.
    """
    rounds = list(rounds)
    grasps = list(grasps)
    by_round: dict[tuple[str, int, int], RoundRecord] = {}
    for r in rounds:
        key = (r.planner, r.seed, r.round_id)
        if key in by_round:
            raise ValueError(f"round {key} appears twice in the round log")
        if r.n_objects < 0 or r.n_successes > r.n_objects:
            raise ValueError(f"round {key}: {r.n_successes} successes for {r.n_objects} objects")
        by_round[key] = r
    attempts: dict[tuple[str, int, int], int] = defaultdict(int)
    successes: dict[tuple[str, int, int], int] = defaultdict(int)
    for g in grasps:
        key = (g.planner, g.seed, g.round_id)
        if key not in by_round:
            raise ValueError(f"grasp row of round {key} has no row in the round log")
        if g.label not in (0, 1):
            raise ValueError(f"grasp label must be 0 or 1, got {g.label} (round {key})")
        attempts[key] += 1
        successes[key] += g.label
    for key, r in by_round.items():
        if attempts[key] != r.n_attempts or successes[key] != r.n_successes:
            raise ValueError(
                f"round {key}: round log says {r.n_attempts} attempts / {r.n_successes} successes, "
                f"grasp log has {attempts[key]} / {successes[key]}"
            )
    per_seed: dict[tuple[str, int], list[RoundRecord]] = defaultdict(list)
    for key, r in by_round.items():
        per_seed[(r.planner, r.seed)].append(r)
    out = []
    for (planner, seed), rs in sorted(per_seed.items()):
        n_obj = sum(r.n_objects for r in rs)
        n_att = sum(r.n_attempts for r in rs)
        n_succ = sum(r.n_successes for r in rs)
        gsr = 100.0 * n_succ / n_att if n_att else float("nan")
        dr = 100.0 * n_succ / n_obj if n_obj else float("nan")
        out.append(SeedMetrics(planner, seed, len(rs), n_obj, n_att, n_succ, gsr, dr))
    return out


@dataclass(frozen=True)
class PlannerSummary:
    """Mean +- std over seeds of one planner's GSR and DR, and its median planning time (s)."""

    planner: str
    n_seeds: int
    n_rounds: int
    n_attempts: int
    gsr_mean: float
    gsr_std: float
    dr_mean: float
    dr_std: float
    median_planning_time_s: float


def _mean_std(values: list[float], ddof: int) -> tuple[float, float]:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    std = float(v.std(ddof=ddof)) if v.size > ddof else 0.0
    return float(v.mean()), std


def summarize(
    grasps: Iterable[GraspRecord], rounds: Iterable[RoundRecord], *, ddof: int = 1
) -> dict[str, PlannerSummary]:
    """Per planner: GSR and DR mean +- std over seeds, and the median planning time per attempt.

    Args:
        ddof: delta degrees of freedom of the std over seeds (1: sample std;
            a single seed reports std 0).

    A seed in which nothing was attempted has no GSR and is left out of the GSR
    mean (its DR, 0, counts); with no attempt at all the planning time is NaN.
    """
    grasps = list(grasps)
    per_seed = seed_metrics(grasps, rounds)
    out = {}
    for planner in sorted({m.planner for m in per_seed}):
        ms = [m for m in per_seed if m.planner == planner]
        times = [g.planning_time_s for g in grasps if g.planner == planner]
        gsr_mean, gsr_std = _mean_std([m.gsr for m in ms], ddof)
        dr_mean, dr_std = _mean_std([m.dr for m in ms], ddof)
        out[planner] = PlannerSummary(
            planner=planner,
            n_seeds=len(ms),
            n_rounds=sum(m.n_rounds for m in ms),
            n_attempts=sum(m.n_attempts for m in ms),
            gsr_mean=gsr_mean,
            gsr_std=gsr_std,
            dr_mean=dr_mean,
            dr_std=dr_std,
            median_planning_time_s=float(np.median(times)) if times else float("nan"),
        )
    return out


def markdown_table(summaries: Iterable[PlannerSummary]) -> str:
    """A Markdown table: planner, seeds, rounds, attempts, GSR, DR (mean +- std), median planning time."""
    lines = [
        "| planner | seeds | rounds | attempts | GSR (%) | DR (%) | planning time (median, s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        lines.append(
            f"| {s.planner} | {s.n_seeds} | {s.n_rounds} | {s.n_attempts} | "
            f"{s.gsr_mean:.1f} +- {s.gsr_std:.1f} | {s.dr_mean:.1f} +- {s.dr_std:.1f} | "
            f"{s.median_planning_time_s:.3g} |"
        )
    return "\n".join(lines) + "\n"
