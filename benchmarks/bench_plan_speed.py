"""MAP planning time, old code against new, side by side on one machine: not a test.

Times :func:`bayesgrasp.planning.plan` (default settings: 1000 prior draws,
10 starts, 50 Riemannian Adam steps) with the shipped models on ``--scenes``
held-out packed scenes (the setting of ``bench_grasp_planning.py``: 5
objects of ``random_urdfs_test``, one side view, dex depth noise, scene i
seeded ``scene_seed(900, i)``), one torch thread, for two source trees: the
checkout's ``src`` ("new") and ``--base-src`` ("old", e.g. a git worktree of
an earlier commit). Each tree runs in its own worker process (its own
``PYTHONPATH``; the model is loaded once per worker); the driver sends the
observations alternately, the order of the two swapped on every scene, so
both see the same load on a busy machine. Report ratios, not absolute times,
when the machine is shared.

Per DoF it prints the median total planning time (``GraspPlan.timing["total"]``,
which includes the point cloud and the encoding) of each tree, the median thread CPU time of the
whole ``plan`` call (``time.thread_time``: what other processes on a shared machine do not
inflate), the thread CPU of each worker's first (warm-up, untimed otherwise) plan, the median of
the per-scene ratios old / new, the median of every stage, and whether the
two trees planned the same grasps (max |h_old - h_new| of the best grasp over
the scenes, and on how many scenes the starts ranked in the same order), so
one run is also an equivalence check on real scenes.

``--base-options`` / ``--new-options`` (JSON keyword arguments of ``plan()``) compare planner
settings instead of (or beside) code: ``--base-src src --new-options '{"steps": 15}'`` times the
checkout against itself with fewer optimiser steps; the table then also gives the best grasp's log
posterior under each (the same posterior: the same generator seeds the same point cloud), the
median per-scene difference new - old, and on how many scenes new is within 0.1 nat of old.

Usage:
    python benchmarks/bench_plan_speed.py --base-src /tmp/base16/src [--scenes 30] [--dofs 4,6] [--json out.json]
        [--base-options JSON] [--new-options JSON]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
SRC = HERE.parent / "src"
STAGES = ("posterior", "init", "optimise", "total", "thread_cpu")


def make_observations(n: int, bench_seed: int) -> list[Any]:
    """Benchmark observations of held-out scenes 0..n-1 (as ``bench_grasp_planning.py`` renders them)."""
    sys.path.insert(0, str(HERE))
    from bench_grasp_planning import _STREAM_NOISE, SETTING, derive

    from bayesgrasp.benchmark.rounds import RoundConfig, observe, scene_seed
    from bayesgrasp.sim import World, generate_scene, get_object_set

    objects = get_object_set(SETTING["object_set"])
    config = RoundConfig(scene=SETTING["scene"], n_objects=SETTING["n_objects"], object_set=SETTING["object_set"],
                         views=SETTING["views"], noise=SETTING["noise"])
    out = []
    for i in range(n):
        seed = scene_seed(bench_seed, i)
        with World() as world:
            generate_scene(config.scene, seed, objects, mode="eval", n_objects=config.n_objects, world=world)
            out.append(observe(world, config, derive(seed, _STREAM_NOISE, 0)))
    return out


def observation_arrays(obs: Any) -> dict[str, Any]:
    """The code-independent content of an observation (depths, K, poses, table flag) as arrays,
    so each tree builds its own :class:`~bayesgrasp.planning.observation.Observation`."""
    depth = getattr(obs, "depths", None)
    if depth is None:
        depth = obs.depth
    T = getattr(obs, "T_world_cameras", None)
    if T is None:
        T = obs.T_world_camera  # the benchmark's world is the workspace frame
    return {"depth": np.asarray(depth), "K": np.asarray(obs.K), "T": np.asarray(T),
            "estimate_table": bool(getattr(obs, "estimate_table", True))}


def planning_observation_from(arrays: dict[str, Any]) -> Any:
    """This tree's planning observation from :func:`observation_arrays` (views without depth dropped)."""
    from bayesgrasp.planning.observation import Observation

    d, K, T = arrays["depth"], arrays["K"], arrays["T"]
    seen = (np.isfinite(d) & (d > 0)).reshape(d.shape[0], -1).any(axis=1)
    K = K if K.ndim == 2 else K[seen]
    return Observation(d[seen], K, T[seen], estimate_table=arrays["estimate_table"])


def worker(obs_path: str, dof: int, options: dict[str, Any]) -> None:
    """Read scene indices on stdin, plan each, answer one JSON line per scene on stdout."""
    import torch

    torch.set_num_threads(1)
    from bayesgrasp.models import load_default_grasp_model
    from bayesgrasp.planning import plan

    observations = [planning_observation_from(a) for a in pickle.loads(Path(obs_path).read_bytes())]
    model = load_default_grasp_model(dof)
    c = time.thread_time()
    plan(observations[0], model, generator=0, **options)  # warm-up: the first plan of a process (lazy imports, first kernels)
    print(json.dumps({"ready": True, "first_plan_cpu": time.thread_time() - c}), flush=True)
    for line in sys.stdin:
        i = int(line)
        t, c = time.perf_counter(), time.thread_time()
        result = plan(observations[i], model, generator=i, **options)
        wall, cpu = time.perf_counter() - t, time.thread_time() - c
        print(json.dumps({
            "wall": wall, "timing": {**result.timing, "thread_cpu": cpu},
            "h": result.best.h.tolist(), "start_index": result.map_result.start_index.tolist(),
            "log_posterior": float(result.best.log_posterior),
        }), flush=True)


class Worker:
    def __init__(self, src: Path, obs_path: str, dof: int, options: str = "{}") -> None:
        env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", obs_path, "--dof", str(dof),
                                      "--options", options],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        ready = json.loads(self._read())
        assert ready["ready"]
        self.first_plan_cpu = float(ready.get("first_plan_cpu", float("nan")))

    def _read(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker exited with {self.proc.wait()}")
        return line

    def plan(self, i: int) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{i}\n")
        self.proc.stdin.flush()
        return json.loads(self._read())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base-src", type=Path, help="src folder of the old tree")
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--dofs", default="4,6")
    ap.add_argument("--bench-seed", type=int, default=900)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--base-options", default="{}", help="JSON keyword arguments of plan() for the old tree")
    ap.add_argument("--new-options", default="{}", help="JSON keyword arguments of plan() for the new tree")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--options", default="{}", help=argparse.SUPPRESS)
    ap.add_argument("--dof", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.worker, args.dof, json.loads(args.options))
        return
    for name in ("base_options", "new_options"):
        try:
            if not isinstance(json.loads(getattr(args, name)), dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            ap.error(f"--{name.replace('_', '-')} must be a JSON object of plan() keyword arguments: {e}")
    if args.base_src is None or not (args.base_src / "bayesgrasp").is_dir():
        ap.error("--base-src must be the src folder of the old tree (holding bayesgrasp/)")
    from _common import cpu_name

    observations = make_observations(args.scenes, args.bench_seed)
    with tempfile.NamedTemporaryFile(suffix=".pkl", delete=False) as fh:
        fh.write(pickle.dumps([observation_arrays(o) for o in observations]))
    load = os.getloadavg()
    print(f"# {cpu_name()}, {os.cpu_count()} cores, load average at start {load[0]:.2f}; one torch thread per worker")
    print(f"# old: {args.base_src} {args.base_options}  new: {SRC} {args.new_options}  scenes: {args.scenes} "
          f"(scene_seed({args.bench_seed}, i))")
    summary: dict[str, Any] = {"cpu": cpu_name(), "load_at_start": load[0], "scenes": args.scenes, "dofs": {}}
    rows = []
    for dof in (int(d) for d in args.dofs.split(",")):
        trees = {"old": Worker(args.base_src, fh.name, dof, args.base_options),
                 "new": Worker(SRC, fh.name, dof, args.new_options)}
        res: dict[str, list[dict[str, Any]]] = {"old": [], "new": []}
        for i in range(args.scenes):
            order = ("old", "new") if i % 2 == 0 else ("new", "old")
            for name in order:
                res[name].append(trees[name].plan(i))
        for w in trees.values():
            w.close()
        med = {name: {s: statistics.median(r["timing"].get(s, 0.0) for r in res[name]) for s in STAGES} for name in res}
        ratios = [o["timing"]["total"] / n["timing"]["total"] for o, n in zip(res["old"], res["new"])]
        dh = max(float(np.abs(np.subtract(o["h"], n["h"])).max()) for o, n in zip(res["old"], res["new"]))
        same_rank = sum(o["start_index"] == n["start_index"] for o, n in zip(res["old"], res["new"]))
        same_best = sum(o["start_index"][0] == n["start_index"][0] for o, n in zip(res["old"], res["new"]))
        close = sum(float(np.abs(np.subtract(o["h"], n["h"])).max()) < 1e-4 for o, n in zip(res["old"], res["new"]))
        first = {name: w.first_plan_cpu for name, w in trees.items()}
        dlp = [n["log_posterior"] - o["log_posterior"] for o, n in zip(res["old"], res["new"])]
        lp = {"median_new_minus_old": statistics.median(dlp), "within_0.1": sum(d > -0.1 for d in dlp),
              "min_new_minus_old": min(dlp)}
        summary["dofs"][dof] = {"median": med, "ratio_of_medians": med["old"]["total"] / med["new"]["total"],
                                "first_plan_cpu": first,
                                "median_ratio": statistics.median(ratios), "max_dh_best": dh,
                                "same_rank_order": same_rank, "same_best_start": same_best, "best_h_within_1e-4": close,
                                "best_log_posterior": lp}
        rows.append((dof, med, statistics.median(ratios), dh, same_rank, same_best, close, first, lp))
    print("\n| DoF | stage | old median (s) | new median (s) | old / new |")
    print("|---|---|---:|---:|---:|")
    for dof, med, *_ in rows:
        for s in STAGES:
            o, n = med["old"][s], med["new"][s]
            print(f"| {dof} | {s} | {o:.3f} | {n:.3f} | {o / n:.2f} |")
    print("\n| DoF | scenes | median of per-scene ratios old / new (total) | max abs diff of best h "
          "| best h within 1e-4 | same best start | same rank order of all starts |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for dof, _, ratio, dh, same, best, close, *_ in rows:
        print(f"| {dof} | {args.scenes} | {ratio:.2f} | {dh:.2e} | {close} / {args.scenes} | {best} / {args.scenes} "
              f"| {same} / {args.scenes} |")
    print("\n| DoF | first plan of a process, thread CPU (s): old | new |")
    print("|---|---:|---:|")
    for dof, *_, first, _lp in rows:
        print(f"| {dof} | {first['old']:.3f} | {first['new']:.3f} |")
    print("\n| DoF | best grasp's log posterior, new - old: median | worst | scenes within 0.1 nat |")
    print("|---|---:|---:|---:|")
    for dof, *_, lp in rows:
        print(f"| {dof} | {lp['median_new_minus_old']:+.3f} | {lp['min_new_minus_old']:+.3f} | "
              f"{lp['within_0.1']} / {args.scenes} |")
    os.unlink(fh.name)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
