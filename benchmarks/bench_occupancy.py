"""Benchmark of the convolutional occupancy network and local grasp features: not a test.

Measures, with the default network (C = 32, R = 40, U-Net (32, 64, 64)) on CPU:
  1. encoder time per observation (2048 points);
  2. occupancy query throughput (points/s) for 10^4 and 10^5 points, without
     gradients and with the gradient in x (as MAP / HMC need it);
  3. local-feature throughput (grasps/s) for 10^3 and 10^4 grasps: 4-DoF
     crops of c_xy (8 x 8) and 6-DoF 4 x 4 x 4 psi grids;
for torch.set_num_threads(1) and (2).  Prints a Markdown table; --json writes
the numbers.  Timings are medians of --repeats runs after one warm-up.

Usage:
    python benchmarks/bench_occupancy.py [--threads 1,2] [--repeats 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from bayesgrasp.perception.features import local_features_s1, local_features_s3
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)


def median_time(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (allocator, oneDNN kernel selection)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def unit(n: int, d: int, gen: torch.Generator) -> torch.Tensor:
    v = torch.randn(n, d, generator=gen)
    return v / v.norm(dim=-1, keepdim=True)


def run(threads: int, repeats: int) -> list[dict]:
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(0)
    net = ConvOccupancyNetwork(init_seed=0).eval()
    points = torch.rand(1, 2048, 3, generator=gen) * 0.3
    rows = []
    with torch.no_grad():
        t = median_time(lambda: net.encode(points), repeats)
        rows.append({"what": "encode 2048 points", "n": 1, "seconds": t, "rate": 1 / t, "unit": "obs/s"})
        planes = net.encode(points)
        for n in (10_000, 100_000):
            x = torch.rand(n, 3, generator=gen) * 0.3
            t = median_time(lambda: net.occupancy(planes, x), repeats)
            rows.append({"what": "occupancy query", "n": n, "seconds": t, "rate": n / t, "unit": "points/s"})
        for n in (1_000, 10_000):
            x = torch.rand(n, 3, generator=gen) * 0.3
            yaw = unit(n, 2, gen)
            q = unit(n, 4, gen)
            t = median_time(lambda: local_features_s1(planes, x, yaw), repeats)
            rows.append({"what": "4-DoF crop 8x8", "n": n, "seconds": t, "rate": n / t, "unit": "grasps/s"})
            t = median_time(lambda: local_features_s3(planes, x, q), repeats)
            rows.append({"what": "6-DoF grid 4x4x4", "n": n, "seconds": t, "rate": n / t, "unit": "grasps/s"})
    for n in (10_000, 100_000):
        x = (torch.rand(n, 3, generator=gen) * 0.3).requires_grad_(True)

        def with_grad() -> None:
            torch.autograd.grad(net.log_occupancy(planes, x).sum(), x)

        t = median_time(with_grad, repeats)
        rows.append({"what": "log_occupancy + grad x", "n": n, "seconds": t, "rate": n / t, "unit": "points/s"})
    for row in rows:
        row["threads"] = threads
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    rows = []
    for threads in (int(v) for v in args.threads.split(",")):
        rows.extend(run(threads, args.repeats))
    n_params = sum(p.numel() for p in ConvOccupancyNetwork().parameters())
    print(f"CPU: {cpu_name()}; torch {torch.__version__}; default network, {n_params} parameters")
    print("command: python benchmarks/bench_occupancy.py " + " ".join(f"--{k} {v}" for k, v in (("threads", args.threads), ("repeats", args.repeats))))
    print()
    print("| what | n | threads | median time (ms) | throughput |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['what']} | {r['n']} | {r['threads']} | {1e3 * r['seconds']:.1f} | {r['rate']:.3g} {r['unit']} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cpu": cpu_name(), "torch": torch.__version__, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
