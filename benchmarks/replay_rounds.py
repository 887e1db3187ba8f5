"""Replay single benchmark rounds with this tree's code and say how each ends: not a test.

A round of ``bayesgrasp benchmark`` is a pure function of (seed, round id, planner, settings), so
it can be played again alone, e.g. the rounds a run logged as ``empty_observation`` after a change
to the object detector. Every view the planner judges empty is reported with the detector's reason
and the heights of the objects' tops above the table, so a round that still ends empty with an
object on the table shows which object it was.

Usage:
    python benchmarks/replay_rounds.py --scene pile map6:2:54 map4:4:16 [--views side] [--noise dex]
"""

from __future__ import annotations

import argparse
import sys

from bayesgrasp.benchmark.rounds import RoundConfig, _derive, run_round, scene_seed
import bayesgrasp.benchmark.rounds as rounds_module
from bayesgrasp.cli.benchmark import make_planner_factory
from bayesgrasp.planning.observation import Observation
from bayesgrasp.sim.world import TABLE_HEIGHT


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("rounds", nargs="+", metavar="PLANNER:SEED:ROUND")
    ap.add_argument("--scene", default="packed", choices=("packed", "pile"))
    ap.add_argument("--views", default="side", choices=("side", "six"))
    ap.add_argument("--noise", default="dex", choices=("none", "dex"))
    ap.add_argument("--objects", default=None, help="object set (default: the benchmark's for the scene kind)")
    args = ap.parse_args(argv)
    config = RoundConfig(scene=args.scene, n_objects=5, views=args.views, noise=args.noise, object_set=args.objects)
    world_of: dict[str, object] = {}
    observe = rounds_module.observe

    def observing(world, cfg, seed):  # keep the world of the observation being judged
        world_of["world"] = world
        return observe(world, cfg, seed)

    is_empty = Observation.is_empty

    def reporting(self, min_points=None):
        empty = is_empty(self, min_points)
        if empty:
            world = world_of["world"]
            tops = [round(float(world.get_aabb(b)[1][2]) - TABLE_HEIGHT, 4) for b in world.bodies]
            print(f"  a view judged empty: {self.detect_objects().describe()}; object tops above the table (m): {tops}")
        return empty

    rounds_module.observe, Observation.is_empty = observing, reporting  # this script's process only
    for item in args.rounds:
        try:
            planner, seed, rid = item.split(":")
            seed, rid = int(seed), int(rid)
        except ValueError:
            ap.error(f"{item!r} is not PLANNER:SEED:ROUND")
        factory = make_planner_factory(planner)
        rnd, _ = run_round(factory(_derive(scene_seed(seed, rid), 2)), config, seed, rid, name=planner)
        print(f"{planner} seed {seed} round {rid}: {rnd.end_reason}, {rnd.n_successes} of {rnd.n_objects} objects "
              f"removed in {rnd.n_attempts} attempts", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
