"""Dataset-generation throughput and the positive rate of each proposal (issue 4): not a test.

Records, for docs/BENCHMARKS.md (section 3):
  1. grasps/s (and positives/s) of ``run_generation`` with 1 and 2 local
     workers, on packed scenes with the shipped ``packed_depth`` configuration
     (one side view, dex noise, point cloud + normals, mixture proposal), and
     the time of each stage summed over workers: scene generation (physics
     settling), rendering, perception (points, normals), proposal sampling
     and densities, lift tests (physics steps), storage (HDF5 write);
  2. the positive rate of each proposal (uniform prior, surface heuristic,
     their 50/50 mixture) on the same packed scenes, with a Wilson 95 %
     interval, ms per lift test and physics steps per grasp.

Usage:
    python benchmarks/bench_generate.py --scenes 4 --grasps-per-scene 100 --out runs/bench_generate
Prints Markdown; writes JSON under --out.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from bayesgrasp.data.generation import generate_shard, load_config
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.planning.proposals import PROPOSAL_BUILDERS, build_proposal

from _common import cpu_name  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

PROPOSALS = {
    "uniform prior": {"type": "uniform"},
    "surface heuristic": {"type": "surface"},
    "mixture 50/50": {"type": "mixture", "weights": [0.5, 0.5],
                      "components": [{"type": "uniform"}, {"type": "surface"}]},
}


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def throughput(cfg: dict, scenes: int, grasps: int, workers: int, shard_size: int, seed_offset: int) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="bench_generate_"))
    try:
        t = time.perf_counter()
        s = run_generation(cfg, tmp, n_scenes=scenes, grasps_per_scene=grasps, workers=workers,
                           shard_size=shard_size, seed_offset=seed_offset, proposal=build_proposal(cfg["proposal"]))
        wall = time.perf_counter() - t
        size = sum(p.stat().st_size for p in tmp.glob("*.h5"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"workers": workers, "scenes": s.scenes, "grasps": s.grasps, "positives": s.positives,
            "wall_s": wall, "grasps_per_s": s.grasps / wall, "positives_per_s": s.positives / wall,
            "timings": s.timings, "bytes": size}


def proposal_rates(cfg: dict, scenes: int, grasps: int, seed_offset: int) -> list[dict]:
    rows = []
    for label, spec in PROPOSALS.items():
        c = load_config({**cfg, "proposal": spec})
        t = time.perf_counter()
        r = generate_shard(c, (seed_offset, seed_offset + scenes), grasps)
        wall = time.perf_counter() - t
        n, k = r.counts["grasps"], r.counts["positives"]
        lo, hi = wilson(k, n)
        reasons = {key[len("reason_"):]: v for key, v in r.counts.items() if key.startswith("reason_") and v}
        rows.append({"proposal": label, "grasps": n, "positives": k, "rate": k / n if n else float("nan"),
                     "ci": [lo, hi], "lift_ms": 1000 * r.timings["lift"] / max(n, 1),
                     "steps_per_grasp": r.counts["physics_steps"] / max(n, 1),
                     "proposal_ms": 1000 * r.timings["proposal"] / max(n, 1), "wall_s": wall,
                     "reasons": reasons})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="packed_depth")
    ap.add_argument("--scenes", type=int, default=4, help="scenes per measurement")
    ap.add_argument("--grasps-per-scene", type=int, default=100)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--seed-offset", type=int, default=1000, help="first scene seed (scenes differ from tests')")
    ap.add_argument("--out", type=Path, default=None, help="write results.json here")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cfg = load_config(args.config, builders=PROPOSAL_BUILDERS)
    t0 = time.perf_counter()
    thr = [throughput(cfg, args.scenes, args.grasps_per_scene, int(w), 1, args.seed_offset)
           for w in args.workers.split(",")]
    rates = proposal_rates(cfg, args.scenes, args.grasps_per_scene, args.seed_offset)
    total = time.perf_counter() - t0

    cmd = "python benchmarks/bench_generate.py " + " ".join(sys.argv[1:] if argv is None else argv)
    print(f"## Dataset generation (`{args.config}`)\n")
    print(f"Command: `{cmd.strip()}`  ")
    print(f"Budget: {args.scenes} packed scenes x {args.grasps_per_scene} grasps per measurement, "
          f"{total:.0f} s in all; {cpu_name()}, {os.cpu_count()} logical CPUs, load average at the end "
          f"{os.getloadavg()[0]:.1f} (machine shared with other engineers).\n")
    print("| workers | scenes | grasps | positives | wall s | grasps/s | positives/s |")
    print("|---|---|---|---|---|---|---|")
    for r in thr:
        print(f"| {r['workers']} | {r['scenes']} | {r['grasps']} | {r['positives']} | {r['wall_s']:.1f} | "
              f"{r['grasps_per_s']:.1f} | {r['positives_per_s']:.2f} |")
    print("\nTime by stage, seconds summed over workers (what bounds the rate):\n")
    stages = ["scene", "render", "perception", "proposal", "lift", "storage"]
    print("| workers | " + " | ".join(stages) + " | worker start-up + other |")
    print("|---" * (len(stages) + 2) + "|")
    for r in thr:
        busy = sum(r["timings"].get(s, 0.0) for s in stages)
        other = r["wall_s"] * r["workers"] - busy
        print(f"| {r['workers']} | " + " | ".join(f"{r['timings'].get(s, 0.0):.2f}" for s in stages)
              + f" | {other:.2f} |")
    print("\nPositive rate per proposal (same scenes, in-process; early exits on):\n")
    print("| proposal | grasps | positives | rate | 95 % CI (Wilson) | lift ms/grasp | steps/grasp "
          "| proposal ms/grasp | main failure reasons |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rates:
        top = ", ".join(f"{k} {v}" for k, v in sorted(r["reasons"].items(), key=lambda kv: -kv[1])[:3])
        print(f"| {r['proposal']} | {r['grasps']} | {r['positives']} | {100 * r['rate']:.2f} % | "
              f"[{100 * r['ci'][0]:.2f}, {100 * r['ci'][1]:.2f}] % | {r['lift_ms']:.2f} | "
              f"{r['steps_per_grasp']:.0f} | {r['proposal_ms']:.3f} | {top} |")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps({"throughput": thr, "proposals": rates,
                                                           "command": cmd, "total_s": total}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
