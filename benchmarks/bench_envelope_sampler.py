"""The occupancy prior's envelope sampler against plain rejection on benchmark observations: not a test.

For held-out packed scenes i = 0..n-1 (the observations of ``bench_plan_speed.py``: scene seed
``scene_seed(900, i)``, one side view, dex noise) the shipped 6-DoF model's occupancy prior
(``GraspPosterior.from_model(model, obs, rng=i)``) is sampled ``--draws`` times by
``sample_rejection`` (generator i, and again with generator i + 200 for the noise level) and
by ``sample_envelope`` (generator i + 100) with each ``--grids`` setting.  Printed per scene:
wall time of each, the Z estimates, the envelope's proposals, grid evaluations and violations,
and the kernel MMD (``bayesgrasp.inference.diagnostics.mmd``) between the samplers' draws next
to that between the two rejection runs.

Usage:
    python benchmarks/bench_envelope_sampler.py [--scenes 6] [--draws 2000] [--grids 24:0.05,32:0.02]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--grids", default="24:0.05,32:0.02", help="grid:floor settings, comma-separated")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    from bench_plan_speed import make_observations

    from bayesgrasp.inference.diagnostics import mmd
    from bayesgrasp.models import load_default_grasp_model
    from bayesgrasp.planning.posterior import GraspPosterior

    model = load_default_grasp_model(6)
    settings = [(int(g), float(f)) for g, f in (s.split(":") for s in args.grids.split(","))]
    print("| scene | grid / floor | rejection (s) | envelope (s) | Z rejection | Z envelope | proposals | grid evaluations "
          "| violations | MMD(rejection, envelope) | MMD(rejection, rejection) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for i, obs in enumerate(make_observations(args.scenes, 900)):
        prior = GraspPosterior.from_model(model, obs, rng=i).prior.point_prior
        t = time.perf_counter()
        a = prior.sample_rejection(args.draws, generator=i)
        t_a = time.perf_counter() - t
        for grid, floor in settings:
            t = time.perf_counter()
            b = prior.sample_envelope(args.draws, generator=i + 100, grid=grid, floor=floor)
            t_b = time.perf_counter() - t
            a2 = prior.sample_rejection(args.draws, generator=i + 200)
            print(f"| {i} | {grid} / {floor} | {t_a:.2f} | {t_b:.2f} | {a.acceptance_rate:.4f} | {b.z_estimate:.4f} "
                  f"| {b.n_proposed} | {b.n_grid} | {b.n_violations} | {float(mmd(a.samples, b.samples)):.4f} "
                  f"| {float(mmd(a.samples, a2.samples)):.4f} |", flush=True)


if __name__ == "__main__":
    main()
