"""``bayesgrasp benchmark`` and ``bayesgrasp benchmark-report``: the clutter-removal benchmark.

``benchmark`` plays rounds of the clutter protocol with one planner on the
fixed evaluation scene list (``bayesgrasp.benchmark.rounds``), appending the
per-grasp and per-round logs to ``--out`` after each round, so a rerun with the
same arguments continues where the last one stopped; it writes
``summary.md`` and prints the metrics. ``benchmark-report`` puts several such
folders side by side with the published figures
(``bayesgrasp.benchmark.report``).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bayesgrasp.planning.posterior import GraspModel

#: Planners the CLI knows.
PLANNERS: tuple[str, ...] = ("vgn", "vgn-random", "antipodal", "uniform", "occupancy4", "occupancy6", "map4", "map6",
                             "map4-fast", "map6-fast")
#: Planners of a grasp model (``--model``, ``--plan-options``).
_MAP_PLANNERS: tuple[str, ...] = ("map4", "map6", "map4-fast", "map6-fast")
#: Planners listed but not runnable in this version (name -> why); none at present.
UNAVAILABLE: dict[str, str] = {}


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,5"`` -> [0, 2, 5]; ``"3"`` -> [3]; ranges and lists mix."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise ValueError(f"--seeds must look like 0-4 or 0,1,2 (ints >= 0), got {text!r}") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds must list distinct ints >= 0, got {text!r}")
    return seeds


def load_grasp_model(dof: int, stem: str | os.PathLike[str] | None = None, *, option: str = "--model") -> GraspModel:
    """The grasp model of ``dof`` (:func:`bayesgrasp.models.load_grasp_model`; ``option`` names the flag in errors)."""
    from bayesgrasp.models import load_grasp_model as load

    return load(dof, stem, option=option)


def make_planner_factory(name: str, model: str | os.PathLike[str] | None = None,
                         plan_options: dict[str, Any] | None = None,
                         head: str | os.PathLike[str] | None = None) -> Callable[[int], object]:
    """``round_seed -> planner`` for the CLI's planner ``name`` (heavy models are loaded once).

    Args:
        name: one of :data:`PLANNERS`.
        model: checkpoint stem of the grasp model for map4 / map6 (default the shipped one).
        plan_options: map4 / map6: keyword options of :func:`bayesgrasp.planning.plan`
            (e.g. ``{"steps": 25}``, ``{"prior_sampler": "rejection"}``); map4-fast / map6-fast:
            of :func:`bayesgrasp.planning.planner.plan_amortised` (e.g. ``{"steps": 0}``).
        head: map4-fast / map6-fast: the amortised head's checkpoint stem or shipped name (default:
            the shipped head distilled from the grasp model; none shipped for it is an error).

    Raises:
        ValueError: unknown planner, one that is not available, or ``model`` with a planner that takes none.
        FileNotFoundError: VGN's weights or the grasp model are missing.
    """
    if name in UNAVAILABLE:
        raise ValueError(UNAVAILABLE[name])
    if model is not None and name not in _MAP_PLANNERS:
        raise ValueError(f"--model only applies to {' / '.join(_MAP_PLANNERS)}, not --planner {name}")
    if plan_options and name not in _MAP_PLANNERS:
        raise ValueError(f"--plan-options only applies to {' / '.join(_MAP_PLANNERS)}, not --planner {name}")
    if head is not None and not name.endswith("-fast"):
        raise ValueError(f"--head only applies to map4-fast / map6-fast, not --planner {name}")
    if name in ("map4-fast", "map6-fast"):
        from bayesgrasp.benchmark.map_planner import MAPPlanner
        from bayesgrasp.models import find_amortised_head, load_amortised_head
        from bayesgrasp.planning.amortised import model_fingerprint

        grasp_model = load_grasp_model(int(name[3]), model)
        if head is None:
            fingerprint = model_fingerprint(grasp_model)
            found = find_amortised_head(fingerprint)
            if found is None:
                raise ValueError(f"no shipped amortised head was distilled from this {name[3]}-DoF grasp model "
                                 f"({model or 'the shipped default'}); pass --head STEM (bayesgrasp train-amortised)")
            head = found
        amortised = load_amortised_head(head)
        options = dict(plan_options or {})
        MAPPlanner(grasp_model, seed=0, amortised=amortised, **options)  # refuses a mismatched head, unknown options
        return lambda seed: MAPPlanner(grasp_model, seed=seed, amortised=amortised, **options)
    if name in ("map4", "map6"):
        from bayesgrasp.benchmark.map_planner import MAPPlanner

        grasp_model = load_grasp_model(int(name[-1]), model)
        options = dict(plan_options or {})
        MAPPlanner(grasp_model, seed=0, **options)  # refuses unknown options before any round runs
        return lambda seed: MAPPlanner(grasp_model, seed=seed, **options)
    if name == "vgn":
        from bayesgrasp.benchmark.vgn import VGNPlanner

        vgn = VGNPlanner()  # deterministic: one instance serves every round
        return lambda seed: vgn
    if name == "vgn-random":
        from bayesgrasp.benchmark.vgn import VGNPlanner, load_vgn_weights

        net = load_vgn_weights()
        return lambda seed: VGNPlanner(net, selection="random", seed=seed)
    if name == "antipodal":
        from bayesgrasp.benchmark.heuristic import AntipodalHeuristicPlanner

        return lambda seed: AntipodalHeuristicPlanner(seed)
    if name == "uniform":
        from bayesgrasp.benchmark.prior_planner import UniformPriorPlanner

        return lambda seed: UniformPriorPlanner(seed, dof=6)
    if name in ("occupancy4", "occupancy6"):
        from bayesgrasp.benchmark.prior_planner import OccupancyPriorPlanner
        from bayesgrasp.models import load_default_occupancy

        net = load_default_occupancy()
        dof = int(name[-1])
        return lambda seed: OccupancyPriorPlanner(seed, network=net, dof=dof)
    raise ValueError(f"--planner must be one of {', '.join(PLANNERS)}, got {name!r}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "benchmark",
        help="run the clutter-removal benchmark with one planner (resumable by round)",
        description="Clutter removal (VGN / GIGA protocol) on the fixed evaluation scenes. Logs go to "
        "OUT/grasps.csv and OUT/rounds.csv after every round; rerunning the same command continues. "
        "Example: bayesgrasp benchmark --scene packed --planner vgn --rounds 100 --seeds 0-4 --out runs/vgn",
    )
    p.add_argument("--scene", choices=("packed", "pile"), default="packed", help="scene kind (default packed)")
    p.add_argument("--planner", choices=PLANNERS, required=True,
                   help="vgn (best peak), vgn-random (a random peak >= 0.9, VGN's own rule), antipodal (heuristic), uniform (uniform prior sample, 6-DoF), occupancy4 / "
                   "occupancy6 (occupancy prior sample), map4 / map6 (MAP of the grasp posterior), map4-fast / "
                   "map6-fast (amortised MAP: a head distilled from the model's own plans)")
    p.add_argument("--views", choices=("side", "six"), default="side",
                   help="GIGA's single side view (default) or VGN's six views")
    p.add_argument("--noise", choices=("none", "dex"), default="none", help="depth noise (default none)")
    p.add_argument("--rounds", type=int, default=100, help="rounds per seed (default 100)")
    p.add_argument("--seeds", default="0-4", help="benchmark seeds, e.g. 0-4 (default) or 0,1")
    p.add_argument("--out", type=Path, required=True, help="output folder (logs, summary.md)")
    p.add_argument("--objects", default=None,
                   help="object set name or folder (default: the protocol's test set of the scene kind, "
                        "vgn_packed_test / vgn_pile_test, read from the shared folder)")
    p.add_argument("--n-objects", type=int, default=5, help="objects per round (default 5)")
    p.add_argument("--image-scale", type=float, default=1.0,
                   help="render at this fraction of 640x480 (default 1.0, the protocol)")
    p.add_argument("--model", default=None, metavar="STEM",
                   help="map4 / map6 / map4-fast / map6-fast: grasp model checkpoint stem (STEM.pt + STEM.json) or "
                        "shipped name (default the shipped model)")
    p.add_argument("--plan-options", default=None, metavar="JSON",
                   help='map4 / map6: options of bayesgrasp.planning.plan as a JSON object, e.g. \'{"steps": 25}\'; '
                        "map4-fast / map6-fast: of bayesgrasp.planning.plan_amortised, e.g. '{\"steps\": 0}' "
                        "(default: plan's defaults)")
    p.add_argument("--head", default=None, metavar="STEM",
                   help="map4-fast / map6-fast: amortised head checkpoint stem or shipped name (default the shipped "
                        "head distilled from --model)")
    p.add_argument("--arm", choices=("panda", "ur5"), default=None,
                   help="execute every grasp through this arm (IK, an OMPL path, position control) instead of the "
                        "free-floating hand; failures are split into unreachable / no path / grasp failed in OUT/arm.csv")
    p.add_argument("--max-replans", type=int, default=3,
                   help="--arm: failed motions allowed per attempt before giving up (default 3)")
    p.add_argument("--fresh", action="store_true", help="discard existing logs in --out instead of resuming")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)

    r = sub.add_parser(
        "benchmark-report",
        help="put several benchmark folders side by side with the published figures",
        description="Read benchmark output folders and write one Markdown report: this run's planners "
        "(same scenes) and, separately, the published anchors. "
        "Example: bayesgrasp benchmark-report runs/vgn runs/antipodal --out report.md",
    )
    r.add_argument("folders", nargs="+", type=Path, help="benchmark output folders")
    r.add_argument("--out", type=Path, required=True, help="Markdown file to write")
    r.add_argument("--title", default="Clutter removal benchmark", help="report title")
    r.set_defaults(func=run_report)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from bayesgrasp.benchmark.metrics import markdown_table
    from bayesgrasp.benchmark.rounds import RoundConfig, run_benchmark
    from bayesgrasp.cli._common import json_object, output_dir

    output_dir(args.out)
    seeds = parse_seeds(args.seeds)
    if args.rounds < 1:
        raise ValueError(f"--rounds must be >= 1, got {args.rounds}")
    config = RoundConfig(scene=args.scene, n_objects=args.n_objects, object_set=args.objects,
                         views=args.views, noise=args.noise, image_scale=args.image_scale,
                         **({} if args.arm is None else {"arm": args.arm, "max_replans": args.max_replans}))
    factory = make_planner_factory(args.planner, args.model, json_object(args.plan_options, "--plan-options"), args.head)
    bar = tqdm(total=len(seeds) * args.rounds, unit="round", disable=args.no_progress, file=sys.stderr,
               desc=f"{args.planner} {config.name}", dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    summaries = run_benchmark(factory, config, seeds, args.rounds, args.out, resume=not args.fresh,
                              progress=progress)
    bar.close()
    print(f"{config.name}, {config.n_objects} objects, seeds {args.seeds}, {args.rounds} rounds per seed "
          f"-> {args.out}")
    print(markdown_table(summaries.values()), end="")
    if args.arm is not None:
        from bayesgrasp.benchmark.arm_execution import ArmAttemptRecord, arm_summary_table
        from bayesgrasp.benchmark.metrics import read_log

        path = args.out / "arm.csv"
        rows = read_log(path, ArmAttemptRecord) if path.exists() else []
        print(arm_summary_table(rows), end="")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from bayesgrasp.benchmark.report import write_report
    from bayesgrasp.cli._common import output_file

    output_file(args.out)
    write_report(args.folders, args.out, title=args.title)
    print(f"wrote {args.out} ({len(args.folders)} folder(s))")
    return 0
