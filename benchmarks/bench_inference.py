"""Benchmarks of the inference core (issue 2): not a test.

Records, for docs/BENCHMARKS.md:
  1. MMD to the exact posterior on the seed's toy problems S^1 and S^3 (and R^3 x S^3),
     next to the seed's 0.0028 and 0.01, with the expected-coverage curve;
  2. geodesic HMC effective samples per second on R^3 x S^3;
  3. MAP time for 1000 starts (each optimiser) on R^3 x S^3.

Usage:
    python benchmarks/bench_inference.py --out runs/bench_inference            # everything
    python benchmarks/bench_inference.py --only hmc,map                         # a part
Prints Markdown tables; writes JSON (and coverage PNGs) under --out.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import torch

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def analytic_posterior(dtype: torch.dtype = torch.float32):
    """A posterior on R^3 x S^3 with a known answer: N(mu, 0.05^2 I) x exp(kappa (m.q)^2)."""
    from bayesgrasp.geometry.manifolds import R3S3
    from bayesgrasp.inference.posterior import Posterior

    manifold = R3S3()
    mu = torch.tensor([0.15, 0.15, 0.10], dtype=dtype)
    m = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype)
    kappa = 10.0

    class Prior:
        def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
            return torch.zeros(theta.shape[:-1], dtype=theta.dtype)

        def sample(self, shape, generator):
            x = 0.3 * torch.rand((*shape, 3), generator=generator, dtype=dtype)
            q = torch.randn((*shape, 4), generator=generator, dtype=dtype)
            return torch.cat([x, q / q.norm(dim=-1, keepdim=True)], -1)

    def log_ratio(theta: torch.Tensor) -> torch.Tensor:
        x, q = theta[..., :3], theta[..., 3:]
        return -0.5 * ((x - mu) ** 2).sum(-1) / 0.05**2 + kappa * (q @ m) ** 2

    return Posterior(Prior(), log_ratio, manifold), manifold, mu, m, kappa


def exact_mq2(kappa: float) -> float:
    """E[(m.q)^2] under exp(kappa (m.q)^2) on S^3: t = m.q has density ~ sqrt(1 - t^2) exp(kappa t^2)."""
    from scipy.integrate import quad

    w = lambda t: math.sqrt(1 - t * t) * math.exp(kappa * t * t)  # noqa: E731
    return quad(lambda t: t * t * w(t), -1, 1)[0] / quad(w, -1, 1)[0]


def bench_toy(out: Path, problems: list[str], budget: str, repeats: int) -> list[dict]:
    import dataclasses

    from bayesgrasp.experiments.toy import ToyConfig, run_toy
    from bayesgrasp.viz.coverage import plot_coverage

    rows = []
    for problem in problems:
        for seed in range(repeats):
            cfg = ToyConfig.seed_budget(problem) if budget == "seed" else ToyConfig(problem=problem)
            cfg = dataclasses.replace(cfg, seed=seed)
            t0 = time.perf_counter()
            res = run_toy(cfg)
            wall = time.perf_counter() - t0
            s = res.summary()
            s.update(seed=seed, wall_s=wall, n_train=cfg.n_train, epochs=cfg.epochs,
                     coverage=res.coverage, levels=res.coverage_levels)
            rows.append(s)
            (out / f"toy_{problem}_seed{seed}.json").write_text(json.dumps(res.to_dict(), indent=2))
            plot_coverage(res.coverage_levels, res.coverage, out / f"coverage_{problem}_seed{seed}.png",
                          title=f"Expected coverage, toy {problem} (seed {seed})")
    return rows


def bench_hmc(n_chains: int = 512, n_samples: int = 600, burn_in: int = 200) -> dict:
    from bayesgrasp.inference.diagnostics import effective_sample_size
    from bayesgrasp.inference.hmc import GeodesicHMC

    post, manifold, mu, m, kappa = analytic_posterior()
    g = torch.Generator().manual_seed(0)
    init = post.prior.sample((n_chains,), g)
    hmc = GeodesicHMC(post, step_size=0.01, n_leapfrog=10)
    t0 = time.perf_counter()
    res = hmc.sample(init, n_samples, burn_in=burn_in, generator=g)
    dt = time.perf_counter() - t0
    # ESS of the statistics we care about: the position and (m.q)^2 (sign-invariant).
    s = res.samples
    stats = torch.cat([s[..., :3], ((s[..., 3:] @ m) ** 2).unsqueeze(-1)], -1)
    ess = effective_sample_size(stats)
    return {
        "chains": n_chains, "samples": n_samples, "burn_in": burn_in, "leapfrog": 10, "time_s": dt,
        "acceptance": float(res.acceptance_rate.mean()),
        "ess_min": float(ess.min()), "ess_per_s_min": float(ess.min()) / dt,
        "E_mq2": float(stats[..., 3].mean()), "E_mq2_exact": exact_mq2(kappa),
    }


def bench_map(n_starts: int = 1000, steps: int = 100, repeats: int = 3) -> list[dict]:
    from bayesgrasp.inference.map import find_map

    post, manifold, mu, m, kappa = analytic_posterior()
    rows = []
    variants = (("gd (raw gradient, the seed's)", "gd", {}), ("gd (unit gradient)", "gd", {"normalize": True}),
                ("adam", "adam", {}), ("cg", "cg", {}))
    for label, method, kw in variants:
        times, errs, reasons = [], [], []
        for r in range(repeats):
            g = torch.Generator().manual_seed(r)
            init = post.prior.sample((n_starts,), g)
            t0 = time.perf_counter()
            res = find_map(post, init=init, method=method, steps=steps, generator=g, **kw)
            times.append(time.perf_counter() - t0)
            errs.append(float((res.point[:3] - mu).norm()))
            reasons.append(res.stop_reason)
        rows.append({"method": label, "starts": n_starts, "steps": steps, "stop_reason": reasons[0],
                     "median_s": statistics.median(times), "position_error_m": statistics.median(errs)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_inference"))
    ap.add_argument("--only", default="toy,hmc,map")
    ap.add_argument("--problems", default="s1,s3,r3s3")
    ap.add_argument("--budget", choices=("reduced", "seed"), default="reduced")
    ap.add_argument("--repeats", type=int, default=1, help="toy repeats (seeds 0..R-1)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    parts = set(args.only.split(","))
    report: dict = {"cpu": cpu_name(), "threads": args.threads, "torch": torch.__version__}
    print(f"CPU: {report['cpu']}, torch {torch.__version__}, {args.threads} threads\n")

    if "toy" in parts:
        rows = bench_toy(args.out, args.problems.split(","), args.budget, args.repeats)
        report["toy"] = rows
        ref = {"s1": "0.0028", "s3": "0.01", "r3s3": "-"}
        print("| problem | seed | budget (pairs x epochs) | MMD (seed's linear) | exact floor | MMD^2 Gaussian | "
              "seed reports | HMC acc. | wall s |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['problem']} | {r['seed']} | {r['n_train']} x {r['epochs']} | {r['mmd_linear_median']:.5f} | "
                  f"{r['mmd_linear_exact_floor']:.5f} | {r['mmd_gaussian_median']:.5f} | {ref[r['problem']]} | "
                  f"{r['acceptance']:.3f} | {r['wall_s']:.0f} |")
        print()
        print("Expected coverage (level: coverage):")
        for r in rows:
            pts = ", ".join(f"{lv:.2f}: {c:.2f}" for lv, c in zip(r["levels"], r["coverage"]) if
                            round(lv * 100) % 10 == 5 or abs(lv - 0.95) < 1e-6)
            print(f"- {r['problem']} seed {r['seed']}: {pts}")
        print()
    if "hmc" in parts:
        h = bench_hmc()
        report["hmc"] = h
        print("| chains x samples (burn-in) | L | time s | acceptance | min ESS | min ESS/s | E[(m.q)^2] (exact) |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {h['chains']} x {h['samples']} ({h['burn_in']}) | {h['leapfrog']} | {h['time_s']:.1f} | "
              f"{h['acceptance']:.3f} | {h['ess_min']:.0f} | {h['ess_per_s_min']:.0f} | {h['E_mq2']:.4f} ({h['E_mq2_exact']:.4f}) |\n")
    if "map" in parts:
        rows = bench_map()
        report["map"] = rows
        print("| MAP method | starts | steps | median time s | position error m | stop reason |")
        print("|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['method']} | {r['starts']} | {r['steps']} | {r['median_s']:.3f} | "
                  f"{r['position_error_m']:.2e} | {r['stop_reason']} |")
        print()
    (args.out / "report.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
