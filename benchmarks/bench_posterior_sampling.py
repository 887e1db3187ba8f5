"""Posterior samples of a grasp plan: independence Metropolis-Hastings against geodesic HMC. Not a test.

On ``--scenes`` held-out packed scenes (the observations of ``bench_plan_speed.py``: 5 objects of
``random_urdfs_test``, one side view, dex noise, scene i seeded ``scene_seed(900, i)``), one torch
thread, the shipped model of each DoF: plan once (MAP, default settings), then draw
``--samples`` posterior samples from the same :class:`~bayesgrasp.planning.posterior.GraspPosterior`
with

- ``hmc``: :class:`~bayesgrasp.inference.hmc.GeodesicHMC` as ``plan(..., posterior_sampler="hmc")``
  runs it (chains at the k = 10 optimised points, step sizes 0.004 m / 0.01 rad, 20 leapfrog
  steps), with ``--hmc-burn-in`` transitions first (100: plan's default; the demo used 10);
- ``imh``: :func:`~bayesgrasp.inference.imh.independence_mh` with plan's defaults.

The two run alternately per scene (order swapped every scene).  Per sampler it prints the median
wall time, acceptance, the smallest per-coordinate effective sample size (multi-chain ESS of the
kept states) and effective samples per second, and per scene the kernel MMD between the two
sample sets (an independent IMH run of another seed gives the MMD level of two draws of one law).

Usage:
    python benchmarks/bench_posterior_sampling.py [--scenes 10] [--samples 200] [--dofs 4,6] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--dofs", default="4,6")
    ap.add_argument("--hmc-burn-in", type=int, default=100)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sys.path.insert(0, str(HERE))
    from _common import cpu_name
    from bench_plan_speed import make_observations

    from bayesgrasp.benchmark.map_planner import planning_observation
    from bayesgrasp.inference.diagnostics import effective_sample_size, mmd
    from bayesgrasp.inference.hmc import GeodesicHMC
    from bayesgrasp.inference.imh import independence_mh
    from bayesgrasp.models import load_default_grasp_model
    from bayesgrasp.planning import plan

    observations = make_observations(args.scenes, 900)
    print(f"# {cpu_name()}; one torch thread; {args.scenes} scenes; {args.samples} samples; "
          f"HMC burn-in {args.hmc_burn_in}")
    summary: dict[str, Any] = {"cpu": cpu_name(), "scenes": args.scenes, "samples": args.samples, "dofs": {}}
    print("\n| DoF | sampler | median time (s) | median acceptance | median min ESS | median ESS / s "
          "| median MMD to the other sampler | median MMD IMH vs IMH (other seed) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for dof in (int(d) for d in args.dofs.split(",")):
        model = load_default_grasp_model(dof)
        rows: dict[str, list[dict[str, float]]] = {"hmc": [], "imh": []}
        mmds, mmd_same = [], []
        for i, obs in enumerate(observations):
            res = plan(planning_observation(obs), model, generator=i)
            post = res.posterior.posterior
            starts = res.map_result.points[torch.isfinite(res.map_result.values)]
            out: dict[str, torch.Tensor] = {}
            for name in (("hmc", "imh") if i % 2 == 0 else ("imh", "hmc")):
                t = time.perf_counter()
                if name == "hmc":
                    per_chain = math.ceil(args.samples / starts.shape[0])
                    h = GeodesicHMC(post, (0.004, 0.01), 20).sample(starts, per_chain, burn_in=args.hmc_burn_in,
                                                                    generator=1000 + i)
                    wall = time.perf_counter() - t
                    chains, acc = h.samples, h.overall_acceptance
                else:
                    m = independence_mh(post, starts, math.ceil(args.samples / 8), generator=1000 + i, n_chains=8,
                                        thin=4, burn_in=10, n_pilot=512, n_adapt=2)
                    wall = time.perf_counter() - t
                    chains, acc = m.samples, m.overall_acceptance
                ess = effective_sample_size(chains)
                ess = ess[torch.isfinite(ess)]
                min_ess = float(ess.min()) if ess.numel() else float("nan")
                rows[name].append({"time": wall, "acc": acc, "ess": min_ess, "ess_per_s": min_ess / wall})
                out[name] = chains.reshape(-1, chains.shape[-1])[: args.samples]
            other = independence_mh(post, starts, math.ceil(args.samples / 8), generator=5000 + i, n_chains=8,
                                    thin=4, burn_in=10, n_pilot=512, n_adapt=2).samples
            mmds.append(float(mmd(out["hmc"], out["imh"])))
            mmd_same.append(float(mmd(out["imh"], other.reshape(-1, other.shape[-1])[: args.samples])))
        summary["dofs"][dof] = {"rows": rows, "mmd": mmds, "mmd_imh_imh": mmd_same}
        for name, r in rows.items():
            med = {k: statistics.median(x[k] for x in r) for k in ("time", "acc", "ess", "ess_per_s")}
            print(f"| {dof} | {name} | {med['time']:.3f} | {med['acc']:.2f} | {med['ess']:.1f} | {med['ess_per_s']:.1f} "
                  f"| {statistics.median(mmds):.4f} | {statistics.median(mmd_same):.4f} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
