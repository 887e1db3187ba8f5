"""Occupancy prior p(x | o=1, P): exact rejection sampling vs geodesic HMC (issue 6): not a test.

For analytic occupancies (smooth indicators of boxes: a connected L shape and
a packed scene of five disjoint boxes) measures, per sampler:
samples/s (wall clock, everything included: HMC's burn-in and its initial
rejection draws), rejection's acceptance rate (= Z), HMC's acceptance, and
agreement as the MMD (Gaussian kernel, bandwidth 2 cm, unbiased) between
the two sample sets and to a fine-grid reference (cell-centre grid of
96^3, resampled with probability proportional to the occupancy, jittered
uniformly inside the cell).  As a yardstick, MMD between two independent
reference sets and between the reference and uniform points are given.

Optionally (``--network-steps N``) the same for a convolutional occupancy
network trained for N steps on synthetic scenes (its reference is rejection
sampling itself, which is exact).

Usage:
    python benchmarks/bench_prior_sampling.py --out runs/bench_prior_sampling
    python benchmarks/bench_prior_sampling.py --n 4000 --chains 64 --network-steps 300
Prints a Markdown table; writes JSON under --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from bayesgrasp.distributions.occupancy_prior import OccupancyPointPrior, network_log_occupancy, smooth_box_log_occupancy
from bayesgrasp.inference.diagnostics import mmd

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

LOW = (0.02, 0.02, 0.055)
HIGH = (0.28, 0.28, 0.30)
SCENES = {
    "L-shape": [((0.12, 0.15, 0.08), (0.05, 0.015, 0.03)), ((0.155, 0.19, 0.08), (0.015, 0.04, 0.03))],
    "packed-5": [
        ((0.08, 0.08, 0.08), (0.02, 0.03, 0.03)),
        ((0.15, 0.09, 0.07), (0.025, 0.02, 0.02)),
        ((0.22, 0.10, 0.09), (0.02, 0.02, 0.04)),
        ((0.10, 0.20, 0.075), (0.03, 0.025, 0.025)),
        ((0.20, 0.21, 0.08), (0.025, 0.03, 0.03)),
    ],
}


def grid_reference(prior: OccupancyPointPrior, n: int, generator: torch.Generator, cells: int = 96) -> torch.Tensor:
    lo, hi = prior.low.double(), prior.high.double()
    edges = [torch.linspace(float(a), float(b), cells + 1, dtype=torch.float64) for a, b in zip(lo, hi)]
    centres = torch.stack(torch.meshgrid(*[0.5 * (e[1:] + e[:-1]) for e in edges], indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        w = torch.exp(prior.log_prob_unnormalized(centres))
    idx = torch.multinomial(w / w.sum(), n, replacement=True, generator=generator)
    cell = (hi - lo) / cells
    return centres[idx] + (torch.rand(n, 3, generator=generator, dtype=torch.float64) - 0.5) * cell


def run(prior: OccupancyPointPrior, name: str, args: argparse.Namespace, reference: torch.Tensor | None) -> dict:
    g = torch.Generator().manual_seed(args.seed)
    rej = prior.sample_rejection(args.n, generator=g)
    rej2 = prior.sample_rejection(args.n, generator=g)
    per_chain = max(1, args.n // args.chains)
    hmc = prior.sample_hmc(per_chain, generator=g, n_chains=args.chains, burn_in=args.burn_in,
                           step_size=args.step_size, n_leapfrog=args.leapfrog)
    x_hmc = hmc.samples.double()
    ref = reference if reference is not None else rej2.samples.double()
    uniform = prior.box.sample((args.n,), generator=g).double()
    bw = args.bandwidth

    def d(a: torch.Tensor, b: torch.Tensor) -> float:
        return float(mmd(a.double(), b.double(), bandwidth=bw))

    return {
        "scene": name,
        "rejection_samples_per_s": args.n / rej.time_s,
        "rejection_acceptance": rej.acceptance_rate,
        "hmc_samples_per_s": x_hmc.shape[0] / hmc.time_s,
        "hmc_acceptance": hmc.acceptance_rate,
        "hmc_divergent": hmc.n_divergent,
        "mmd_rejection_hmc": d(rej.samples, x_hmc),
        "mmd_rejection_ref": d(rej.samples, ref),
        "mmd_hmc_ref": d(x_hmc, ref),
        "mmd_two_rejection_sets": d(rej.samples, rej2.samples),
        "mmd_ref_uniform": d(ref, uniform),
        "n": args.n,
    }


def network_prior(steps: int, seed: int) -> OccupancyPointPrior:
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
    from bayesgrasp.perception.occupancy_fit import train_occupancy
    from bayesgrasp.perception.occupancy_synthetic import make_synthetic_occupancy_data

    data = make_synthetic_occupancy_data(64, rng=seed, n_points=1024, n_queries=1024)
    net = ConvOccupancyNetwork(init_seed=seed)
    train_occupancy(net, data, steps=steps, generator=seed)
    with torch.no_grad():
        planes = net.encode(data.points[:1])
    planes = planes.map(lambda p: p.detach())
    f = network_log_occupancy(net, planes)
    return OccupancyPointPrior(lambda x: f(x.float()).double(), LOW, HIGH)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--chains", type=int, default=40)
    ap.add_argument("--burn-in", type=int, default=100)
    ap.add_argument("--step-size", type=float, default=0.005)
    ap.add_argument("--leapfrog", type=int, default=8)
    ap.add_argument("--bandwidth", type=float, default=0.02)
    ap.add_argument("--network-steps", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for name, boxes in SCENES.items():
        prior = OccupancyPointPrior(smooth_box_log_occupancy(boxes), LOW, HIGH)
        ref = grid_reference(prior, args.n, torch.Generator().manual_seed(args.seed + 1))
        rows.append(run(prior, name, args, ref))
    if args.network_steps > 0:
        rows.append(run(network_prior(args.network_steps, args.seed), f"network({args.network_steps} steps)", args, None))
    print(f"CPU: {cpu_name()}, torch {torch.__version__}, 1 thread; n = {args.n}, HMC {args.chains} chains, "
          f"burn-in {args.burn_in}, eps {args.step_size}, L {args.leapfrog}; MMD bandwidth {args.bandwidth} m\n")
    print("| scene | rejection samples/s | acceptance (=Z) | HMC samples/s | HMC accept | MMD(rej, HMC) | MMD(rej, ref) | MMD(HMC, ref) | MMD(rej, rej') | MMD(ref, uniform) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['rejection_samples_per_s']:.0f} | {r['rejection_acceptance']:.4f} | "
              f"{r['hmc_samples_per_s']:.0f} | {r['hmc_acceptance']:.2f} | {r['mmd_rejection_hmc']:.4f} | "
              f"{r['mmd_rejection_ref']:.4f} | {r['mmd_hmc_ref']:.4f} | {r['mmd_two_rejection_sets']:.4f} | {r['mmd_ref_uniform']:.4f} |")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "prior_sampling.json").write_text(json.dumps({"cpu": cpu_name(), "args": vars(args) | {"out": str(args.out)}, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
