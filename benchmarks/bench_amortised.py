"""Amortised MAP against the full MAP planner, side by side in one process: not a test.

On ``--scenes`` held-out packed scenes (``bench_plan_speed.py``'s: 5 objects of
``random_urdfs_test``, one side view, dex depth noise; none of them, nor these objects, were
used to distil the heads), one torch thread, per DoF and per scene, in an order that alternates
between scenes so every variant sees the same load:

- ``cloud``: the observation's point cloud (each view's table fit, crop, voxel grid, 2048 points
  resampled): computed once per observation and cached by it, so the plan rows below do *not*
  include it (a plan from a fresh observation pays it once more);
- ``encode``: the occupancy encoder on the observation's point cloud (2048 points);
- ``head``: the amortised head's forward pass and proposals on those planes
  (:meth:`~bayesgrasp.planning.amortised.AmortisedHead.propose`, 32 cells);
- ``plan`` of the full planner (defaults) and ``plan(..., amortised=head, steps=s)`` for every
  ``s`` in ``--steps`` (total wall time of the plan, the encoding included, the table fit not: see
  ``cloud``).

Prints medians of each, wall and thread CPU time (``time.thread_time``: what a shared machine's
contention does not inflate; torch runs one thread here), the median per-scene ratio full / amortised (wall), and the quality of the
amortised plans against the full one on the same observation: the median gap of the best
grasp's log posterior (full - amortised; both get the same generator seed, hence the same point
cloud and posterior) and the median
p(S = 1 | h, obs) of each best grasp.

Usage:
    python benchmarks/bench_amortised.py [--scenes 30] [--dofs 4,6] [--steps 0,5] [--model6 grasp6_r1] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--dofs", default="4,6")
    ap.add_argument("--steps", default="0,5", help="refinement steps of the amortised plans, comma-separated")
    ap.add_argument("--model4", default=None, help="4-DoF grasp model (default the shipped one)")
    ap.add_argument("--model6", default="grasp6_r1", help="6-DoF grasp model (default grasp6_r1)")
    ap.add_argument("--head4", default=None, help="4-DoF head (default the shipped head of the model)")
    ap.add_argument("--head6", default=None, help="6-DoF head (default the shipped head of the model)")
    ap.add_argument("--bench-seed", type=int, default=900)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    from bench_plan_speed import make_observations

    from bayesgrasp.models import find_amortised_head, load_amortised_head, load_grasp_model
    from bayesgrasp.nre.grasp_estimators import planes_to_tensor
    from bayesgrasp.planning import plan
    from bayesgrasp.planning.amortised import model_fingerprint

    steps_list = [int(s) for s in args.steps.split(",")]
    observations = make_observations(args.scenes, args.bench_seed)
    report: dict[str, object] = {"scenes": args.scenes, "steps": steps_list}
    for dof in (int(d) for d in args.dofs.split(",")):
        model = load_grasp_model(dof, getattr(args, f"model{dof}"))
        head_stem = getattr(args, f"head{dof}") or find_amortised_head(model_fingerprint(model))
        if head_stem is None:
            raise SystemExit(f"no shipped amortised head for the {dof}-DoF model; pass --head{dof}")
        head = load_amortised_head(head_stem)
        variants = ["full"] + [f"amortised_{s}" for s in steps_list]
        times: dict[str, list[float]] = {v: [] for v in variants + ["cloud", "encode", "head"]}
        cpu: dict[str, list[float]] = {v: [] for v in variants + ["cloud", "encode", "head"]}
        best: dict[str, list[float]] = {v: [] for v in variants}
        prob: dict[str, list[float]] = {v: [] for v in variants}
        plan(observations[0].depth_views_only(), model, generator=0)  # warm-up
        plan(observations[0].depth_views_only(), model, generator=0, amortised=head)
        for i, obs in enumerate(observations):
            obs = obs.depth_views_only()
            t, c = time.perf_counter(), time.thread_time()
            points = torch.as_tensor(obs.point_cloud(model.n_points, rng=i), dtype=torch.float32)
            times["cloud"].append(time.perf_counter() - t)
            cpu["cloud"].append(time.thread_time() - c)
            t, c = time.perf_counter(), time.thread_time()
            with torch.no_grad():
                planes = model.occupancy.encode(points[None])
            times["encode"].append(time.perf_counter() - t)
            cpu["encode"].append(time.thread_time() - c)
            stacked = planes_to_tensor(planes)
            t, c = time.perf_counter(), time.thread_time()
            head.propose(stacked, 32)
            times["head"].append(time.perf_counter() - t)
            cpu["head"].append(time.thread_time() - c)
            order = variants if i % 2 == 0 else variants[::-1]
            for v in order:
                kw = {} if v == "full" else {"amortised": head, "steps": int(v.split("_")[1])}
                c = time.thread_time()
                result = plan(obs, model, generator=1000 + i, **kw)
                cpu[v].append(time.thread_time() - c)
                times[v].append(result.timing["total"])
                best[v].append(result.best.log_posterior)
                prob[v].append(result.best.success_probability)
        med = {k: statistics.median(v) for k, v in times.items()}
        rows = {"median_s": med, "median_cpu_s": {k: statistics.median(v) for k, v in cpu.items()}}
        for v in variants[1:]:
            rows[f"ratio_full_over_{v}"] = statistics.median(f / a for f, a in zip(times["full"], times[v]))
            rows[f"gap_{v}"] = statistics.median(f - a for f, a in zip(best["full"], best[v]))
            rows[f"scenes_within_1_{v}"] = sum(a >= f - 1.0 for f, a in zip(best["full"], best[v]))
        rows["median_p_success"] = {v: statistics.median(prob[v]) for v in variants}
        rows["median_best_log_posterior"] = {v: statistics.median(best[v]) for v in variants}
        report[f"dof{dof}"] = rows
        print(f"{dof}-DoF ({args.scenes} scenes, head {Path(str(head_stem)).name}):")
        for k, v in med.items():
            print(f"  median {k:14s} {v * 1000:8.1f} ms wall, {rows['median_cpu_s'][k] * 1000:8.1f} ms thread CPU")
        for k, v in rows.items():
            if k not in ("median_s", "median_cpu_s"):
                print(f"  {k}: {v}")
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
