"""Depth images per second per PyBullet renderer, for a 5-object packed scene.

Usage:  OMP_NUM_THREADS=1 python benchmarks/bench_render.py [--repeats 30] [--seed 0]

Renders GIGA's side view of one packed scene (5 random_urdfs test objects) at
640x480 and 320x240 with TinyRenderer and (where it loads) the EGL plugin, and
prints a Markdown table of medians over the repeats after one warm-up frame.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    from bayesgrasp.sim.camera import CameraIntrinsics, render, side_view
    from bayesgrasp.sim.objects import random_urdfs_test
    from bayesgrasp.sim.scenes import generate_scene
    from bayesgrasp.sim.world import World

    record = generate_scene("packed", args.seed, random_urdfs_test(), mode="eval")
    cams = {"640x480": CameraIntrinsics.benchmark(), "320x240": CameraIntrinsics.benchmark().scaled(0.5)}
    rows = []
    for renderer in ("tiny", "egl"):
        try:
            world = World(renderer=renderer)
        except ValueError:
            rows.append((renderer, "not available", "", ""))
            continue
        with world:
            record.build(world)
            for size, K in cams.items():
                render(world, K, side_view())  # warm-up (first frame builds GL buffers)
                times = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    frame = render(world, K, side_view())
                    times.append(time.perf_counter() - t0)
                assert (frame.depth > 0).mean() > 0.5
                med = statistics.median(times)
                rows.append((renderer, size, f"{1000 * med:.1f}", f"{1 / med:.1f}"))
    print(f"packed scene seed {args.seed}, {len(record.objects)} objects, GIGA side view, "
          f"median of {args.repeats} renders (depth + RGB + segmentation)")
    print(f"machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}")
    print()
    print("| renderer | resolution | ms / image | images / s |")
    print("|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print()
    print("command: OMP_NUM_THREADS=1 python benchmarks/bench_render.py " + " ".join(sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
