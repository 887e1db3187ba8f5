"""Lift-test fidelity: label agreement with the reference simulator (VGN's executor) per closing mode.

Replays the 222 grasps of ``shared/baselines/vgn_executor_reference.json`` (37 packed scenes of the
standard test objects; 96 grasps VGN itself ranks top, 126 perturbed copies) with our lift test,
as the benchmark runs it (contact on the approach allowed), once per closing mode of the Panda
hand, and prints the agreement table of ``docs/BENCHMARKS.md`` (lift-test fidelity).

Run:  python benchmarks/bench_lift_fidelity.py            (about 1 minute per closing on one core)
"""

from __future__ import annotations

import argparse
import time

from bayesgrasp._shared import shared_path
from bayesgrasp.benchmark.fidelity import agreement, default_reference_path, replay_reference
from bayesgrasp.sim.gripper import CLOSINGS, PandaHand

from _common import cpu_name  # benchmarks/ is on sys.path when run as a script


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--reference", default=str(default_reference_path()), help="reference JSON")
    p.add_argument("--objects", default=str(shared_path("objects", "vgn")), help="standard object sets' folder")
    args = p.parse_args()
    import pybullet

    print(f"CPU: {cpu_name()}; pybullet {pybullet.getAPIVersion()}; one process")
    print("| closing | all | VGN top | perturbed | ref. success, ours fail | ref. fail, ours success | "
          "our successes / ref. | time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for closing in CLOSINGS:
        t = time.perf_counter()
        rows = replay_reference(args.reference, args.objects, make_spec=lambda c=closing: PandaHand(closing=c))
        dt = time.perf_counter() - t
        a, top = agreement(rows), agreement(rows, "vgn_top")
        pert = agreement([r for r in rows if r.source != "vgn_top"])
        print(f"| {closing} | {100 * a['rate']:.1f} % ({a['agree']}/{a['n']}) | {100 * top['rate']:.1f} % | "
              f"{100 * pert['rate']:.1f} % | {a['ref_success_ours_fail']} | {a['ref_fail_ours_success']} | "
              f"{a['ours_successes']} / {a['ref_successes']} | {dt:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
