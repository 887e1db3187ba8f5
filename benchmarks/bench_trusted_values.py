"""The planner's value checks, on and off, in one process: not a test.

``plan()`` skips the value checks of the points it makes itself (``bayesgrasp._checks.trusted_values``
around its prior draws and optimiser). This script times ``plan`` with that block and with it replaced
by a null context (every posterior evaluation checks its input, as before), alternating per
observation and swapping the order, on fresh observations of the 8 held-out scenes
``scene_seed(900, i)`` (``bench_plan_speed.make_observations``), 4 repeats, shipped models, one
thread; it prints the thread-CPU medians and their ratio per DoF.

Usage:
    OMP_NUM_THREADS=1 python benchmarks/bench_trusted_values.py [--obs obs.pkl]
"""
from __future__ import annotations

import argparse
import contextlib
import pickle
import statistics
import sys
import time
from pathlib import Path

import torch

import bench_plan_speed as b  # benchmarks/ is on sys.path when run as a script
import bayesgrasp.planning.planner as P
from bayesgrasp.models import load_default_grasp_model
from bayesgrasp.planning import plan

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--obs", type=Path, default=None, help="pickled observation arrays (default: render the 8 scenes)")
args = ap.parse_args()
torch.set_num_threads(1)
arrs = pickle.loads(args.obs.read_bytes()) if args.obs else [b.observation_arrays(o) for o in b.make_observations(8, 900)]
real = P.trusted_values
for dof in (4, 6):
    m = load_default_grasp_model(dof)
    plan(b.planning_observation_from(arrs[0]), m, generator=0)
    t_on, t_off = [], []
    for rep in range(4):
        for i in range(1, 8):
            for arm in ((True, False) if (rep + i) % 2 else (False, True)):
                P.trusted_values = real if arm else contextlib.nullcontext
                o = b.planning_observation_from(arrs[i])
                c = time.thread_time(); r = plan(o, m, generator=i); c = time.thread_time() - c
                (t_on if arm else t_off).append(c)
    P.trusted_values = real
    print(dof, f"checks every call {statistics.median(t_off):.3f} s, trusted block {statistics.median(t_on):.3f} s, ratio {statistics.median(t_off)/statistics.median(t_on):.3f}, n={len(t_on)}")
