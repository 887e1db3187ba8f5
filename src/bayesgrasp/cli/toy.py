"""``bayesgrasp toy``: the toy problems with closed-form posteriors.

Trains the ratio, samples the learned posterior with geodesic HMC, prints the
MMD to the exact posterior and the expected-coverage curve.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "toy",
        help="toy problems on S^1, S^3 and R^3 x S^3 with known posteriors",
        description="Train an NRE ratio on a toy problem with a closed-form posterior, sample it "
        "with geodesic HMC, and report MMD to the true posterior and expected coverage.",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sphere", type=int, choices=(1, 3), default=None,
                   help="the seed's Ch. 9 App. B problem on S^1 or S^3 (default: 3)")
    g.add_argument("--product", action="store_true", help="the R^3 x S^3 problem instead")
    p.add_argument("--budget", choices=("reduced", "seed", "tiny"), default="reduced",
                   help="reduced (default, minutes on 2 CPU cores), the seed's full budget, or tiny "
                   "(seconds; a smoke test whose numbers mean nothing)")
    p.add_argument("--epochs", type=int, default=None, help="override the number of epochs")
    p.add_argument("--n-train", type=int, default=None, help="override the number of training pairs")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: on 2 shared cores, more threads were up to 7x "
                   "slower for these small networks)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for result.json and coverage.png (default: nothing saved)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import torch
    from tqdm import tqdm

    from bayesgrasp.cli._common import output_dir
    from bayesgrasp.experiments.toy import ToyConfig, run_toy

    if args.out is not None:
        output_dir(args.out)
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    problem = "r3s3" if args.product else f"s{args.sphere or 3}"
    config = {"seed": ToyConfig.seed_budget, "tiny": ToyConfig.tiny_budget}.get(
        args.budget, lambda pr: ToyConfig(problem=pr))(problem)
    overrides = {"seed": args.seed}
    if args.epochs is not None:
        overrides["epochs"] = args.epochs
    if args.n_train is not None:
        overrides["n_train"] = args.n_train
    config = dataclasses.replace(config, **overrides)
    print(f"toy problem {problem}: {config.n_train} training pairs, batch {config.batch_size}, "
          f"{config.epochs} epochs; HMC {config.n_chains} chains x {config.n_samples} samples "
          f"(burn-in {config.burn_in}, eps {config.step_size}, L {config.n_leapfrog}); seed {config.seed}")

    bars: dict[str, tqdm] = {}

    def progress(stage: str, info: dict) -> None:
        if stage not in bars:
            total = info["epochs"] if stage == "train" else info["steps"]
            bars[stage] = tqdm(total=total, desc=stage, unit="epoch" if stage == "train" else "step")
        bar = bars[stage]
        if stage == "train":
            bar.update(1)
            bar.set_postfix(train=f"{info['train_loss']:.4f}",
                            val=f"{info['val_loss']:.4f}" if info["val_loss"] is not None else "-")
        else:
            bar.n = info["step"]
            bar.refresh()

    result = run_toy(config, progress=progress)
    for bar in bars.values():
        bar.close()

    s = result.summary()
    ref = {"s1": 0.0028, "s3": 0.01}.get(problem)
    print(f"\nMMD (seed's statistic: squared distance of sample means), {config.n_observations} observations:")
    print(f"  median {s['mmd_linear_median']:.5f}  mean {s['mmd_linear_mean']:.5f}"
          + (f"  (seed reports {ref})" if ref is not None else ""))
    print(f"  exact-vs-exact floor {s['mmd_linear_exact_floor']:.5f}")
    print(f"MMD^2, Gaussian kernel (median bandwidth): median {s['mmd_gaussian_median']:.5f}")
    print(f"HMC acceptance {s['acceptance']:.3f}; train {result.train_time_s:.1f} s, "
          f"HMC {result.hmc_time_s:.1f} s, coverage {result.coverage_time_s:.1f} s")
    print("\nExpected coverage (credibility level -> empirical coverage):")
    for lv, c in zip(result.coverage_levels, result.coverage):
        bar = "#" * int(round(40 * c))
        print(f"  {lv:4.2f} -> {c:5.3f} {bar}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "result.json").write_text(json.dumps(result.to_dict(), indent=2))
        from bayesgrasp.viz.coverage import plot_coverage

        plot_coverage(result.coverage_levels, result.coverage, args.out / "coverage.png",
                      title=f"Expected coverage, toy {problem}")
        print(f"\nwrote {args.out / 'result.json'} and {args.out / 'coverage.png'}")
    return 0
