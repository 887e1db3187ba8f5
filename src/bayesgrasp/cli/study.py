"""``bayesgrasp study``: the seed's single-object studies, one command each.

``bayesgrasp study ch7 --out DIR [--budget tiny|reduced|full]`` generates the
data, trains the factorised ratio, evaluates every row of the seed's Ch. 7
Table 1 on seen and unseen objects, and writes ``DIR/table.md``,
``DIR/results.json`` and ``DIR/table1.png``.  It resumes: run it again and the
kept stages are skipped.

``bayesgrasp study ch8 --out DIR [--budget tiny|reduced|full]`` is the seed's Ch. 8
(scene-conditioned 6-DoF grasping of one object from a TSDF, the Panda hand): data,
the 3D-CNN ratio ensemble, MAP against MLE on seen and unseen objects, and
``DIR/table.md``, ``DIR/results.json``, ``DIR/ch8.png``; resumable the same way.

``bayesgrasp study coverage --out DIR [--budget tiny|reduced]`` is the expected
coverage of learned grasp posteriors (NRE and balanced NRE) against a
posterior computed by brute force in the simulator (issue 15): it writes
``DIR/report.md``, ``DIR/results.json`` and ``DIR/coverage.png``, and resumes
from the simulated chunks and training checkpoints it finds.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study",
        help="regenerate the seed's single-object studies (ch7: multi-fingered grasping; ch8: scene-conditioned 6-DoF)",
        description="Regenerate a study of the seed end to end: data, training, evaluation, table and figure. "
        "Resumable: each stage's output is kept in --out and skipped when present and valid.",
    )
    studies = p.add_subparsers(dest="study", metavar="STUDY")
    c = studies.add_parser(
        "ch7",
        help="Ch. 7: three-finger hand, depth image, factorised ratio, Table 1",
        description="Ch. 7: single object on a table, one depth image, the three-finger hand with grasp "
        "types basic/wide/pinch; r(S | h) r(i | S=1, h); MAP by Riemannian CG per grasp type.",
    )
    c.add_argument("--out", type=Path, required=True, help="study folder (created; resumed when it exists)")
    c.add_argument("--budget", choices=("tiny", "reduced", "full"), default="reduced",
                   help="reduced (default: about 32 CPU-minutes on one core), full (the seed's 1,000 attempts per "
                   "row, about 8 CPU-hours, estimated), tiny (a smoke test; its numbers mean nothing)")
    c.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    c.add_argument("--eval-scenes", type=int, default=None,
                   help="override the evaluation scenes per set (= attempts per row)")
    c.add_argument("--stages", default="data,train,eval,report",
                   help="comma-separated stages to run (default all: data,train,eval,report)")
    c.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    c.add_argument("--ship", type=Path, default=None, metavar="STEM",
                   help="also write the trained three-finger planner (MultiFingerModel) as STEM.pt + STEM.json, "
                   "usable with bayesgrasp.planning.plan()")
    c.set_defaults(func=run_ch7_cli)
    e = studies.add_parser(
        "ch8",
        help="Ch. 8: one object anywhere on the table, a TSDF, 6-DoF Panda grasps, MAP vs MLE",
        description="Ch. 8: a single object anywhere on the table, a 40^3 TSDF from a short view trajectory, "
        "the box-conditioned position prior and the 20-mode orientation prior (kappa 8), an ensemble of 4 "
        "3D-CNN ratios; MAP and MLE by 300 steps of Riemannian gradient ascent, up to 3 replans.",
    )
    e.add_argument("--out", type=Path, required=True, help="study folder (created; resumed when it exists)")
    e.add_argument("--budget", choices=("tiny", "reduced", "full"), default="reduced",
                   help="reduced (default: 600 training scenes, 1,000 seen + 1,000 unseen evaluation scenes, about 35 "
                   "CPU-minutes on one core), full (5,000 training scenes, estimated), tiny (a smoke test)")
    e.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    e.add_argument("--eval-scenes", type=int, default=None,
                   help="override the evaluation scenes per set (= attempts per row)")
    e.add_argument("--stages", default="data,train,eval,report",
                   help="comma-separated stages to run (default all: data,train,eval,report)")
    e.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    e.add_argument("--ship", type=Path, default=None, metavar="STEM",
                   help="also write the trained planner (Scene6Model) as STEM.pt + STEM.json, usable with "
                   "bayesgrasp.planning.plan()")
    e.set_defaults(func=run_ch8_cli)
    v = studies.add_parser(
        "coverage",
        help="expected coverage of NRE and balanced NRE grasp posteriors against brute-force simulation",
        description="One block on the table, top-down grasps h = (x, y, yaw) at a fixed height, nuisances = the "
        "scene latents; the true p(h | S) on a grid from repeated lift tests per cell, NRE and BNRE trained on "
        "separate simulations, expected coverage of their grid posteriors. Resumable.",
    )
    v.add_argument("--out", type=Path, required=True, help="study folder (created; resumed when it exists)")
    v.add_argument("--budget", choices=("tiny", "reduced"), default="reduced",
                   help="reduced (default: 16 x 24 x 12 cells x 6 repeats and 20,000 training simulations, about "
                   "12 CPU-minutes, 21 min wall on a shared core) or tiny (seconds; a smoke test whose numbers mean nothing)")
    v.add_argument("--seed", type=int, default=0, help="master seed (default 0)")
    v.add_argument("--repeats", type=int, default=None, help="override the simulations per grid cell")
    v.add_argument("--n-train", type=int, default=None, help="override the training simulations")
    v.add_argument("--epochs", type=int, default=None, help="override the training epochs")
    v.add_argument("--hidden", default=None, metavar="W,W,...",
                   help="override the ratio MLP's hidden widths (default 64,64,64)")
    v.add_argument("--train-seeds", type=int, default=None,
                   help="training replicates per loss on the same simulations (default 1); may grow in a kept folder")
    v.add_argument("--stages", default="fidelity,grid,train,evaluate",
                   help="comma-separated stages (default all: fidelity,grid,train,evaluate)")
    v.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    v.set_defaults(func=run_coverage_cli)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _single_object_study_args(args: argparse.Namespace,
                              stages_known: tuple[str, ...]) -> tuple[Path, tuple[str, ...], dict]:
    """The ch7 / ch8 commands' shared checks: output folder, --ship stem, --threads, --stages, --eval-scenes.

    Returns the output folder, the stages to run and the budget overrides (seed, evaluation sizes).
    """
    from bayesgrasp.cli._common import output_dir, output_stem

    out = output_dir(args.out)
    if args.ship is not None:
        output_stem(args.ship, "--ship")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    bad = [s for s in stages if s not in stages_known]
    if bad or not stages:
        raise ValueError(f"--stages must name some of {','.join(stages_known)}, got {args.stages!r}")
    overrides: dict = {"seed": args.seed}
    if args.eval_scenes is not None:
        if args.eval_scenes < 1:
            raise ValueError(f"--eval-scenes must be >= 1, got {args.eval_scenes}")
        overrides.update(eval_scenes_seen=args.eval_scenes, eval_scenes_unseen=args.eval_scenes)
    return out, stages, overrides


def run_ch7_cli(args: argparse.Namespace) -> int:
    import time

    import torch

    from bayesgrasp.cli._common import StageBars
    from bayesgrasp.experiments.ch7 import STAGES, budget_config, run_ch7

    out, stages, overrides = _single_object_study_args(args, STAGES)
    cfg = budget_config(args.budget, **overrides)
    torch.set_num_threads(args.threads)
    print(f"study ch7, budget {cfg.budget}: {cfg.train_scenes} training scenes x {cfg.grasps_per_scene} prior "
          f"grasps ({cfg.objects_seen}); {cfg.eval_scenes_seen} seen ({cfg.objects_seen}) and "
          f"{cfg.eval_scenes_unseen} unseen ({cfg.objects_unseen}) evaluation scenes, one attempt per row "
          f"each; seed {cfg.seed}; out {out}")
    t0 = time.perf_counter()
    with StageBars(lambda stage: "scene" if stage.startswith(("data", "eval")) else "it") as progress:
        results = run_ch7(cfg, out, stages=stages, progress=progress)
    if "report" in stages:
        from bayesgrasp.experiments.ch7.strategies import STRATEGIES
        from bayesgrasp.viz.study import plot_ch7_table

        plot_ch7_table(results["rows"], out / "table1.png", STRATEGIES)
        print()
        print((out / "table.md").read_text())
        cost = results["cost"]
        print(f"CPU seconds (the whole study, kept work included): data {cost['data']['cpu_s']}, train "
              f"{cost['train_cpu_s']}, eval {cost['eval_cpu_s']} ({cost['eval_scenes']} scenes); this run "
              f"{time.perf_counter() - t0:.0f} s wall")
        print(f"wrote {out / 'table.md'}, {out / 'results.json'} and {out / 'table1.png'}")
    if args.ship is not None:
        from bayesgrasp.experiments.ch7 import export_planner

        print(f"wrote the three-finger planner {export_planner(cfg, out, args.ship)}")
    return 0


def run_ch8_cli(args: argparse.Namespace) -> int:
    import time

    import torch

    from bayesgrasp.cli._common import StageBars
    from bayesgrasp.experiments.ch8 import STAGES, budget_config, run_ch8

    out, stages, overrides = _single_object_study_args(args, STAGES)
    cfg = budget_config(args.budget, **overrides)
    torch.set_num_threads(args.threads)
    print(f"study ch8, budget {cfg.budget}: {cfg.train_scenes} training scenes x {cfg.grasps_per_scene} prior "
          f"grasps ({cfg.objects_seen}), an ensemble of {cfg.ensemble}; {cfg.eval_scenes_seen} seen and "
          f"{cfg.eval_scenes_unseen} unseen ({cfg.objects_unseen}) evaluation scenes, one attempt per row each; "
          f"seed {cfg.seed}; out {out}")
    t0 = time.perf_counter()
    with StageBars(lambda stage: "scene" if stage.startswith(("data", "eval")) else "it") as progress:
        results = run_ch8(cfg, out, stages=stages, progress=progress)
    if "report" in stages:
        from bayesgrasp.experiments.ch8.evaluate import STRATEGIES
        from bayesgrasp.viz.study import plot_ch8_table

        plot_ch8_table(results["rows"], out / "ch8.png", STRATEGIES)
        print()
        print((out / "table.md").read_text())
        cost = results["cost"]
        print(f"paired MAP / MLE outcomes per set: {results['paired_map_mle']}")
        print(f"CPU seconds (the whole study, kept work included): data {cost['data']['cpu_s']}, train "
              f"{cost['train_cpu_s']}, eval {cost['eval_cpu_s']} ({cost['eval_scenes']} scenes); this run "
              f"{time.perf_counter() - t0:.0f} s wall")
        print(f"wrote {out / 'table.md'}, {out / 'results.json'} and {out / 'ch8.png'}")
    if args.ship is not None:
        from bayesgrasp.experiments.ch8 import export_planner

        print(f"wrote the Ch. 8 planner {export_planner(cfg, out, args.ship)}")
    return 0


def run_coverage_cli(args: argparse.Namespace) -> int:
    import time

    import torch

    from bayesgrasp.cli._common import StageBars, output_dir
    from bayesgrasp.experiments.coverage import STAGES, budget_config, run_coverage

    out = output_dir(args.out)
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    stages = tuple(s.strip() for s in args.stages.split(",") if s.strip())
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        raise ValueError(f"--stages must name some of {','.join(STAGES)}, got {args.stages!r}")
    overrides: dict = {"seed": args.seed}
    for opt, key in (("repeats", "repeats"), ("n_train", "n_train"), ("epochs", "epochs"),
                     ("train_seeds", "train_seeds")):
        value = getattr(args, opt)
        if value is not None:
            if value < 1:
                raise ValueError(f"--{opt.replace('_', '-')} must be >= 1, got {value}")
            overrides[key] = value
    if args.hidden is not None:
        try:
            hidden = tuple(int(w) for w in args.hidden.split(","))
        except ValueError:
            hidden = ()
        if not hidden or min(hidden) < 1:
            raise ValueError(f"--hidden must be comma-separated widths >= 1, got {args.hidden!r}")
        overrides["hidden"] = hidden
    cfg = budget_config(args.budget, **overrides)
    torch.set_num_threads(args.threads)
    print(f"study coverage, budget {cfg.budget}: {cfg.object_name} at {cfg.center}, grid {'x'.join(map(str, cfg.grid))} "
          f"cells x {cfg.repeats} repeats ({cfg.n_grid_rows} lift tests), {cfg.n_train} training simulations, "
          f"{cfg.epochs} epochs, MLP {cfg.hidden}, BNRE lambda {cfg.lmbda:g}; {'fast' if cfg.fast_lift else 'full'} lift test; "
          f"seed {cfg.seed}; out {out}")
    t0 = time.perf_counter()
    with StageBars(lambda stage: "epoch" if stage.startswith("train ") else "test") as progress:
        result = run_coverage(cfg, out, stages=stages, progress=progress)
    if "evaluate" in stages:
        from bayesgrasp.viz.coverage import plot_coverage_panels

        ev = result.evaluation
        # Replicate 0 of each loss; the others are in the report's tables.
        panels = [{"title": f"pairs {name} (n = {ev['coverage'][name]['n'].get('nre', 0)})",
                   "curves": {k: c for k, c in ev["coverage"][name]["curves"].items() if "_r" not in k},
                   "band": ev["coverage"][name].get("band")}
                  for name in ("all", "S=1", "S=0")]
        plot_coverage_panels(ev["levels"], panels, out / "coverage.png")
        import numpy as np

        from bayesgrasp.viz.coverage import plot_grid_marginals

        grid = cfg.grid
        maps = {"brute force": np.asarray(ev["truth"][1]).reshape(grid).sum(2)}
        maps.update({name: np.asarray(m[1]).reshape(grid).sum(2) for name, m in ev["learned"].items() if "_r" not in name})
        plot_grid_marginals(maps, (cfg.low[0], cfg.high[0], cfg.low[1], cfg.high[1]), out / "posterior_xy.png",
                            suptitle="p(x, y | S = 1), summed over yaw")
        print()
        print((out / "report.md").read_text())
        print(f"this run {time.perf_counter() - t0:.0f} s wall")
        print(f"wrote {out / 'report.md'}, {out / 'results.json'}, {out / 'coverage.png'} and {out / 'posterior_xy.png'}")
    return 0
