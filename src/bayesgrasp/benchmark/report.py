"""Side-by-side Markdown report of clutter-removal runs and the published anchors.

:func:`write_report` reads several benchmark output folders (each with the
``grasps.csv`` and ``rounds.csv`` of :func:`bayesgrasp.benchmark.rounds.run_benchmark`)
and writes one Markdown document with two clearly separated tables:

- **this run (same scenes)**: GSR and DR (mean +- std over seeds) and the
  median planning time of every planner found, per setting
  (``packed-side-none`` ...), computed from the logs with
  :func:`~bayesgrasp.benchmark.metrics.summarize`. The report checks that the
  planners of one setting played the same scenes (the same ``(seed, round)``
  list with the same scene seeds) and says so, or says which differ;
- **published (same object sets, other simulator builds and scenes)**:
  :data:`PUBLISHED`, the figures gathered in ``docs/clutter-protocol.md``
  (VGN's own six-view figure, GPD, VGN, GIGA, IGD, EquiIGD in GIGA's setting,
  the seed's 4-DoF and 6-DoF methods).
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from bayesgrasp.benchmark.metrics import (
    GraspRecord,
    PlannerSummary,
    RoundRecord,
    read_grasp_log,
    read_round_log,
    summarize,
)

__all__ = ["PUBLISHED", "PublishedResult", "RunResult", "load_run", "render_report", "write_report"]


@dataclass(frozen=True)
class PublishedResult:
    """One published figure (percentages; std NaN where the source gives none)."""

    method: str
    setting: str
    gsr: float
    gsr_std: float
    dr: float
    dr_std: float
    source: str


_NA = float("nan")
_GIGA = "GIGA (Jiang et al., RSS 2021), 100 rounds x seeds 0-4"
_SEED = "seed thesis, Ch. 9/10 (its own simulator and objects)"
_VGN = "VGN (Breyer et al., CoRL 2020), threshold 0.95"
_EQUI = "Song et al. 2025 (EquiIGD), arXiv 2507.18847"
_SIDE_DEX = "packed, side view + dex noise"
_PILE_DEX = "pile, side view + dex noise"

#: Published figures of the clutter protocol (docs/clutter-protocol.md): 5 objects, 100 rounds a seed,
#: on the standard object sets the benchmark now uses (``vgn_packed_test`` / ``vgn_pile_test``),
#: measured in other builds of VGN's simulator; GIGA's setting is the side view with dex noise.
PUBLISHED: tuple[PublishedResult, ...] = (
    PublishedResult("VGN (public code)", "packed, six views, no noise", 91.5, _NA, 79.0, _NA, _VGN),
    PublishedResult("GPD", _SIDE_DEX, 35.4, 1.9, 30.7, 2.0, _GIGA),
    PublishedResult("VGN (retrained single view)", _SIDE_DEX, 74.5, 1.3, 79.2, 2.3, _GIGA),
    PublishedResult("GIGA", _SIDE_DEX, 83.5, 2.4, 84.3, 2.2, _GIGA),
    PublishedResult("GIGA (60^3 queries)", _SIDE_DEX, 87.9, 3.0, 86.0, 3.2, _GIGA),
    PublishedResult("IGD (re-run)", _SIDE_DEX, 92.9, _NA, 86.7, _NA, _EQUI),
    PublishedResult("EquiIGD", _SIDE_DEX, 97.4, _NA, 91.4, _NA, _EQUI),
    PublishedResult("Seed, 4-DoF", "packed, single side view", 91.1, _NA, 77.0, _NA, _SEED),
    PublishedResult("Seed, 6-DoF SNRE", "packed, single side view", 79.71, _NA, 58.56, _NA, _SEED),
    PublishedResult("VGN (retrained single view)", _PILE_DEX, 60.7, _NA, 44.0, _NA, _GIGA),
    PublishedResult("GIGA", _PILE_DEX, 69.8, _NA, 51.1, _NA, _GIGA),
    PublishedResult("EquiIGD", _PILE_DEX, 78.6, _NA, 78.0, _NA, _EQUI),
)


@dataclass(frozen=True)
class RunResult:
    """The logs of one benchmark folder and their summaries.

    Attributes:
        folder: the folder read.
        setting: the rounds' setting label (e.g. ``packed-side-none``).
        summaries: planner -> :class:`~bayesgrasp.benchmark.metrics.PlannerSummary`.
        scenes: planner -> {(seed, round_id): scene_seed} of the rounds played.
    """

    folder: Path
    setting: str
    summaries: dict[str, PlannerSummary]
    scenes: dict[str, dict[tuple[int, int], int]]


def load_run(folder: str | os.PathLike[str]) -> RunResult:
    """Read ``folder/rounds.csv`` (and ``grasps.csv`` if any attempt was made) and summarise it.

    Raises:
        FileNotFoundError: ``folder`` or its ``rounds.csv`` is missing.
        ValueError: the logs are empty, inconsistent, or mix several settings.
    """
    path = Path(folder)
    if not path.is_dir():
        raise FileNotFoundError(f"benchmark folder {path} does not exist")
    rounds: list[RoundRecord] = read_round_log(path / "rounds.csv")
    if not rounds:
        raise ValueError(f"{path / 'rounds.csv'} holds no rounds")
    grasps: list[GraspRecord] = read_grasp_log(path / "grasps.csv") if (path / "grasps.csv").exists() else []
    settings = sorted({r.scene for r in rounds})
    if len(settings) != 1:
        raise ValueError(f"{path} mixes settings {settings}: one folder must hold one setting")
    scenes: dict[str, dict[tuple[int, int], int]] = defaultdict(dict)
    for r in rounds:
        scenes[r.planner][(r.seed, r.round_id)] = r.scene_seed
    return RunResult(path, settings[0], summarize(grasps, rounds), dict(scenes))


def _pm(mean: float, std: float, digits: int = 1) -> str:
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:.{digits}f}" if not math.isfinite(std) else f"{mean:.{digits}f} +- {std:.{digits}f}"


def _time(t: float) -> str:
    if not math.isfinite(t):
        return "n/a"
    return f"{t * 1000:.0f} ms" if t < 1.0 else f"{t:.2f} s"


def _seed_list(keys: Sequence[tuple[int, int]]) -> str:
    seeds = sorted({s for s, _ in keys})
    rounds = sorted({r for _, r in keys})
    per = len(keys) // max(len(seeds), 1)
    return f"seeds {','.join(map(str, seeds))}; {per} round(s) each" if len(keys) == len(seeds) * len(rounds) else (
        f"seeds {','.join(map(str, seeds))}; {len(keys)} rounds in all"
    )


def render_report(runs: Sequence[RunResult], *, title: str = "Clutter removal benchmark") -> str:
    """The Markdown report of ``runs`` (see the module docstring)."""
    if not runs:
        raise ValueError("runs is empty: pass at least one benchmark folder")
    by_setting: dict[str, list[tuple[RunResult, str]]] = defaultdict(list)
    for run in runs:
        for planner in run.summaries:
            by_setting[run.setting].append((run, planner))
    lines = [f"# {title}", "", "## This run (same scenes)", ""]
    lines.append(
        "GSR = 100 successes / attempts, DR = 100 successes / objects placed, per seed, then mean +- std "
        "over seeds; planning time = median per grasp attempt. Computed from the logs in the listed folders."
    )
    lines.append("")
    for setting in sorted(by_setting):
        entries = by_setting[setting]
        lines += [f"### {setting}", ""]
        lines.append("| planner | seeds | rounds | attempts | GSR (%) | DR (%) | planning time (median) | folder |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for run, planner in entries:
            s = run.summaries[planner]
            lines.append(
                f"| {planner} | {s.n_seeds} | {s.n_rounds} | {s.n_attempts} | {_pm(s.gsr_mean, s.gsr_std)} | "
                f"{_pm(s.dr_mean, s.dr_std)} | {_time(s.median_planning_time_s)} | `{run.folder}` |"
            )
        lines.append("")
        played = [(planner, run.scenes[planner]) for run, planner in entries]
        ref_name, ref = played[0]
        differ = [name for name, sc in played[1:] if sc != ref]
        if differ:
            lines.append(
                f"**Not the same scenes**: {', '.join(differ)} played other rounds than {ref_name}; "
                "compare these rows with care."
            )
        else:
            lines.append(
                f"Scenes: every planner above played the same {len(ref)} rounds ({_seed_list(sorted(ref))}) "
                "with identical scene seeds."
            )
        lines.append("")
    lines += ["## Published (same object sets, other simulator builds and scenes; anchors)", ""]
    lines.append(
        "From docs/clutter-protocol.md: 5 objects a round, 100 rounds a seed, on the standard VGN / "
        "GIGA object sets (the benchmark's default sets), but in the authors' builds of VGN's "
        "simulator, on their own random scenes and with their grasp-selection rules. They are the "
        "figures to stand beside; only the rows above were played on identical scenes."
    )
    lines.append("")
    lines.append("| method | setting | GSR (%) | DR (%) | source |")
    lines.append("|---|---|---|---|---|")
    for p in PUBLISHED:
        digits = 2 if p.gsr != round(p.gsr, 1) or p.dr != round(p.dr, 1) else 1
        lines.append(f"| {p.method} | {p.setting} | {_pm(p.gsr, p.gsr_std, digits)} | {_pm(p.dr, p.dr_std, digits)} | {p.source} |")
    lines.append("")
    return "\n".join(lines)


def write_report(
    folders: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], *, title: str = "Clutter removal benchmark"
) -> str:
    """Read ``folders``, write the report to ``out`` and return its text."""
    if isinstance(folders, (str, os.PathLike)):
        raise TypeError("folders must be a sequence of folders, not one path")
    runs = [load_run(f) for f in folders]
    text = render_report(runs, title=title)
    Path(out).write_text(text)
    return text
