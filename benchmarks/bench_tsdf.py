"""Time TSDF integration (per 640x480 view, 40^3 and 120^3) and back-projection.

Scene: the clutter benchmark's camera (640 x 480, f = 540) on VGN's six views,
looking at a table, a box and a sphere rendered exactly by ray casting.
Prints a Markdown table of medians and the command that produced it.

    OMP_NUM_THREADS=1 python benchmarks/bench_tsdf.py --repeats 5
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from bayesgrasp.perception import Box, Plane, Sphere, TSDFVolume, depth_to_points, look_at, raycast_depth

K = np.array([[540.0, 0.0, 320.0], [0.0, 540.0, 240.0], [0.0, 0.0, 1.0]])


def vgn_views(n: int = 6) -> np.ndarray:
    target = np.array([0.15, 0.15, 0.0])
    polar = np.deg2rad(30.0)
    eyes = [
        target + 0.6 * np.array([np.sin(polar) * np.cos(a), np.sin(polar) * np.sin(a), np.cos(polar)])
        for a in 2 * np.pi * np.arange(n) / n
    ]
    return np.stack([look_at(e, target) for e in eyes])


def median_time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall time and median process CPU time (s); CPU time is steadier on a shared machine."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    views = vgn_views()
    shapes = [Plane((0, 0, 1), 0.05), Box((0.12, 0.15, 0.08), (0.05, 0.04, 0.06), 0.3), Sphere((0.19, 0.16, 0.09), 0.04)]
    depths = np.stack([raycast_depth(shapes, K, T, 640, 480)[0] for T in views])

    rows = []
    for res in (40, 120):
        vol = TSDFVolume(resolution=res)
        one = median_time(lambda: vol.integrate(depths[0], K, views[0]), args.repeats)
        six = median_time(lambda: vol.integrate(depths, K, views), args.repeats)
        surf = median_time(lambda: vol.surface_points(), args.repeats)
        rows.append((f"TSDF integrate, {res}^3, 1 view", one))
        rows.append((f"TSDF integrate, {res}^3, 6 views batched (per view)", (six[0] / 6, six[1] / 6)))
        rows.append((f"TSDF surface points, {res}^3", surf))
    one = median_time(lambda: depth_to_points(depths[0], K, views[0]), args.repeats)
    six = median_time(lambda: depth_to_points(depths, K, views), args.repeats)
    rows.append(("back-projection, 1 view (N, 3), world frame", one))
    rows.append(("back-projection, 6 views batched (per view)", (six[0] / 6, six[1] / 6)))

    print(f"Command: {' '.join(['python', *sys.argv])}  (torch threads = {args.threads})")
    print(f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"median of {args.repeats} after one warm-up; 640 x 480 depth")
    print()
    print("| operation | wall median (ms) | CPU median (ms) |")
    print("|---|---|---|")
    for name, (wall, cpu) in rows:
        print(f"| {name} | {wall * 1e3:.1f} | {cpu * 1e3:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
