"""Issue 16: the per-view table stage, old code against new, in one process: not a test.

"old" is the pipeline before the speed-up, kept verbatim in ``tests/perception/_table_reference.py``
(``table_points``, ``Observation.point_cloud`` and what they call); "new" is the library. On each
observation (the benchmark's pickled observations, ``--obs``, as ``bench_plan_speed.py`` builds
them; else ``--scenes`` held-out packed scenes rendered as that script renders them: one side
view, dex noise) it times, in thread CPU (``time.thread_time``: what other processes on a shared
machine do not inflate), alternating old / new and swapping their order every time:

- ``point_cloud``: ``Observation.point_cloud(2048, rng=1)`` on a fresh observation (the
  observation caches its table views), i.e. the table fit, the correction, the crop, the table
  removal, the object check and the resampling;
- ``plan`` (``--dofs``, e.g. ``4,6``): a full ``plan(obs, model, generator=i)`` with the shipped
  model, on a fresh observation.

"old" runs with ``bayesgrasp.planning.observation.table_points`` and ``Observation.point_cloud``
(which voxel-downsamples) replaced by the reference's. Every
timed call is also an identity check: the clouds, each view's points and every ``TableEstimate``
field must be bit for bit equal (and the plans' ranked grasps' ``h``, prior values and start
ranking); the script exits
with status 1 otherwise. It prints the medians over observations x ``--repeats``.

Run:  PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/bench_table_speed.py \\
          --obs /root/runs/s4/obs.pkl --repeats 5 --dofs 4,6
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pickle
import statistics
import sys
import time
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REFERENCE = HERE.parent / "tests" / "perception" / "_table_reference.py"


def load_reference() -> Any:
    """The old pipeline (``tests/perception/_table_reference.py``) as a module."""
    spec = importlib.util.spec_from_file_location("_table_reference", REFERENCE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def same_estimate(a: Any, b: Any) -> bool:
    """Every field of two TableEstimates equal (arrays: values and dtype; nan equals nan)."""
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (type(x) is type(y) and x.dtype == y.dtype and np.array_equal(x, y)):
                return False
        elif not (type(x) is type(y) and (x == y or (x != x and y != y))):
            return False
    return True


def same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and bool(np.array_equal(a, b))


def exact(a: Any, b: Any) -> bool:
    """Two tensors / arrays equal bit for bit (values, dtype, shape)."""
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    return same_array(np.asarray(a), np.asarray(b))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obs", type=Path, help="pickled observation arrays (bench_plan_speed.observation_arrays)")
    ap.add_argument("--scenes", type=int, default=8, help="scenes to render when --obs is not given")
    ap.add_argument("--bench-seed", type=int, default=900)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dofs", default="", help="also time plan() for these DoFs, e.g. 4,6")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    import bench_plan_speed as bps
    from _common import cpu_name

    from bayesgrasp.planning import observation as obs_mod

    old = load_reference()
    impls = {"old": old.table_points, "new": obs_mod.table_points}
    clouds = {"old": old.point_cloud, "new": obs_mod.Observation.point_cloud}
    if args.obs is not None:
        arrays = pickle.loads(args.obs.read_bytes())
    else:
        arrays = [bps.observation_arrays(o) for o in bps.make_observations(args.scenes, args.bench_seed)]
    print(f"# {cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"{len(arrays)} observations x {args.repeats} repeats, thread CPU medians (ms)")

    def run(name: str, i: int, call: Any) -> tuple[float, Any]:
        obs_mod.table_points = impls[name]
        obs_mod.Observation.point_cloud = clouds[name]
        try:
            o = bps.planning_observation_from(arrays[i])
            c = time.thread_time()
            out = call(o)
            return time.thread_time() - c, (out, o.table_views())
        finally:
            obs_mod.table_points = impls["new"]
            obs_mod.Observation.point_cloud = clouds["new"]

    def cloud(o: Any) -> Any:
        try:
            return o.point_cloud(2048, rng=1)
        except obs_mod.EmptyObservationError as e:
            return e.reason

    def views_equal(a: Any, b: Any) -> bool:
        (pa, ta), (pb, tb) = a, b
        return len(pa) == len(pb) and all(same_array(x, y) for x, y in zip(pa, pb)) and all(
            same_estimate(x, y) for x, y in zip(ta, tb))

    ok = True
    rows = []
    times: dict[str, list[float]] = {"old": [], "new": []}
    for r in range(args.repeats):
        for i in range(len(arrays)):
            order = ("old", "new") if (r + i) % 2 == 0 else ("new", "old")
            res = {name: run(name, i, cloud) for name in order}
            for name in order:
                times[name].append(res[name][0])
            (ca, va), (cb, vb) = res["old"][1], res["new"][1]
            same = (ca == cb) if isinstance(ca, str) else (not isinstance(cb, str) and same_array(ca, cb))
            if not (same and views_equal(va, vb)):
                ok = False
                print(f"MISMATCH point_cloud observation {i}")
    rows.append(("point_cloud(2048)", times))

    if args.dofs:
        from bayesgrasp.models import load_default_grasp_model
        from bayesgrasp.planning import plan

        for dof in (int(d) for d in args.dofs.split(",")):
            model = load_default_grasp_model(dof)
            run("new", 0, lambda o: plan(o, model, generator=0))  # warm-up (lazy imports, first kernels)
            times = {"old": [], "new": []}
            for r in range(max(1, args.repeats // 2)):
                for i in range(len(arrays)):
                    order = ("old", "new") if (r + i) % 2 == 0 else ("new", "old")
                    res = {name: run(name, i, lambda o: plan(o, model, generator=i)) for name in order}
                    for name in order:
                        times[name].append(res[name][0])
                    (pa, va), (pb, vb) = res["old"][1], res["new"][1]
                    same = len(pa.grasps) == len(pb.grasps) and all(exact(x.h, y.h) for x, y in zip(pa.grasps, pb.grasps))
                    same = same and exact(pa.prior_values, pb.prior_values)
                    same = same and exact(pa.map_result.start_index, pb.map_result.start_index)
                    if not (same and views_equal(va, vb)):
                        ok = False
                        print(f"MISMATCH plan dof {dof} observation {i}")
            rows.append((f"plan, {dof}-DoF", times))

    print("\n| call | n | old median (ms) | new median (ms) | old - new (ms) | median per-call ratio old / new |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, t in rows:
        o, n = statistics.median(t["old"]) * 1e3, statistics.median(t["new"]) * 1e3
        ratio = statistics.median(a / b for a, b in zip(t["old"], t["new"]))
        print(f"| {label} | {len(t['old'])} | {o:.1f} | {n:.1f} | {o - n:.1f} | {ratio:.2f} |")
    print("\nidentical results (clouds, views, table estimates" + (", plans" if args.dofs else "") + "):",
          "yes" if ok else "NO")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
