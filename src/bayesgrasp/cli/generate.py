"""``bayesgrasp generate``: seeded, sharded, resumable grasp datasets.

Re-running the same command resumes: finished shards are verified and
skipped, missing or damaged ones regenerated, with the same bytes an
uninterrupted run would have written.  Re-running with more ``--scenes``
grows the dataset (only the missing seeds are generated); fewer is refused
(a dataset is never shrunk).  One run per ``--out`` folder at a time: a
second is refused, naming the PID of the run holding the folder.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "generate",
        help="generate a grasp dataset (scenes, observations, labelled grasps) in resumable shards",
        description="Generate scenes, render observations and label grasps with the lift test. "
        "Example: bayesgrasp generate --config packed_depth --out data/packed --scenes 1000 "
        "--grasps-per-scene 200 --workers 2",
    )
    p.add_argument("--config", required=True,
                   help="shipped configuration (single_depth, single_tsdf, packed_depth, occupancy) "
                   "or a JSON file")
    p.add_argument("--out", type=Path, required=True,
                   help="dataset folder (created; resumed or grown if present; one run at a time)")
    p.add_argument("--scenes", type=int, required=True,
                   help="number of scenes N (more than the folder holds grows it; fewer is refused)")
    p.add_argument("--grasps-per-scene", type=int, required=True, help="grasps labelled per scene M")
    p.add_argument("--workers", type=int, default=1, help="local worker processes K (default 1)")
    p.add_argument("--seed-offset", type=int, default=0, help="first scene seed S (default 0)")
    p.add_argument("--shard-size", type=int, default=16, help="scenes per shard (default 16)")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="local processes or Ray tasks")
    p.add_argument("--address", default=None, help="Ray cluster address (--backend ray; default: local Ray)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=JSON",
                   help="override one configuration entry, e.g. --set lift.fast=true "
                   "--set 'lift.finger_force=[15, 25]' (repeatable; the value is JSON)")
    p.add_argument("--posterior-of", default=None, metavar="STEM",
                   help="propose grasps from this GraspModel's posterior mixed with the occupancy prior "
                   "(a sequential round): a checkpoint stem, or 'default' for the shipped model of the "
                   "config's DoF")
    p.add_argument("--prior-weight", type=float, default=0.5,
                   help="weight of the occupancy prior in the --posterior-of mixture (default 0.5)")
    p.add_argument("--n-candidates", type=int, default=4096,
                   help="SIR pool of the --posterior-of proposal (default 4096)")
    p.add_argument("--n-normalizer", type=int, default=8192,
                   help="prior draws estimating the --posterior-of proposal's normaliser (default 8192)")
    p.add_argument("--prior-sampler", choices=("rejection", "envelope"), default=None,
                   help="sampler of the occupancy prior's draws in the proposal (its occupancy_prior and "
                   "posterior components): rejection from the uniform box (the configs' default, what "
                   "earlier datasets used) or the same law from a grid envelope, several times faster")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def with_prior_sampler(spec: dict, sampler: str) -> dict:
    """A copy of the proposal ``spec`` whose occupancy_prior / posterior parts use ``sampler``."""
    spec = dict(spec)
    if spec.get("type") in ("occupancy_prior", "posterior"):
        spec["prior_sampler"] = sampler
    if isinstance(spec.get("components"), list):
        spec["components"] = [with_prior_sampler(c, sampler) for c in spec["components"]]
    return spec


def parse_overrides(items: list[str]) -> dict:
    """``["lift.fast=true", ...]`` -> nested ``{"lift": {"fast": True}}`` (values are JSON)."""
    out: dict = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key or any(not k for k in key.split(".")):
            raise ValueError(f"--set needs KEY=JSON (e.g. lift.fast=true), got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError as err:
            raise ValueError(f"--set {key}: the value must be JSON (strings in double quotes), got {raw!r}: {err.msg}") from None
        node = out
        parts = key.split(".")
        for k in parts[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {key}: {k} was already set to a value")
        node[parts[-1]] = value
    return out


def posterior_config(cfg: dict, stem: str, prior_weight: float, n_candidates: int, n_normalizer: int) -> dict:
    """``cfg`` with the proposal of a sequential round from model ``stem`` (``default`` = the shipped
    default of the config's DoF; a shipped model's name such as ``grasp6_r0``; or a checkpoint stem)."""
    from bayesgrasp.planning.sequential import round_config

    from pathlib import Path

    from bayesgrasp.models import MODELS_DIR, SHIPPED_CHECKSUMS, default_grasp_stem

    if stem == "default":
        stem = str(default_grasp_stem(int(cfg["dof"])))
    elif stem in SHIPPED_CHECKSUMS and not Path(stem + ".json").exists():
        stem = str(MODELS_DIR / stem)  # a shipped model by name, e.g. grasp6_r0
    return round_config(cfg, stem, int(cfg["dof"]), prior_weight=prior_weight, n_candidates=n_candidates,
                        n_normalizer=n_normalizer)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from bayesgrasp.cli._common import output_dir
    from bayesgrasp.data.generation import load_config, validate_config
    from bayesgrasp.data.parallel import run_generation
    from bayesgrasp.planning.proposals import PROPOSAL_BUILDERS, build_proposal

    output_dir(args.out)
    cfg = load_config(args.config, parse_overrides(args.overrides) or None, builders=PROPOSAL_BUILDERS)
    if args.posterior_of is not None:
        cfg = posterior_config(cfg, args.posterior_of, args.prior_weight, args.n_candidates, args.n_normalizer)
    if args.prior_sampler is not None:
        cfg = {**cfg, "proposal": with_prior_sampler(cfg["proposal"], args.prior_sampler)}
    if args.posterior_of is not None or args.prior_sampler is not None:
        validate_config(cfg, builders=PROPOSAL_BUILDERS)
    # The top layer builds the proposal (networks load on first use, in the workers) and injects it.
    proposal = build_proposal(cfg["proposal"])
    # The bar counts scenes generated by this run (a resumed run finishes early).
    bar = tqdm(total=args.scenes, unit="scene", disable=args.no_progress, file=sys.stderr,
               desc=f"generate {cfg['name']}", dynamic_ncols=True)
    seen = {"grasps": 0, "positives": 0}

    def progress(result) -> None:
        seen["grasps"] += result.counts["grasps"]
        seen["positives"] += result.counts["positives"]
        rate = seen["grasps"] / max(bar.format_dict["elapsed"], 1e-9)
        bar.set_postfix(grasps=seen["grasps"], pos=seen["positives"], grasps_s=f"{rate:.1f}")
        bar.update(result.counts["scenes"])

    try:
        summary = run_generation(
            cfg, args.out, n_scenes=args.scenes, grasps_per_scene=args.grasps_per_scene, workers=args.workers,
            seed_offset=args.seed_offset, shard_size=args.shard_size, backend=args.backend, address=args.address,
            progress=progress, proposal=proposal,
        )
    finally:
        bar.close()
    if summary.stale_lock is not None:
        print(f"took over the stale lock of PID {summary.stale_lock['pid']} on {summary.stale_lock['host']} "
              "(that run is gone)")
    if summary.removed:
        print(f"removed {len(summary.removed)} unlisted shard file(s) left by an interrupted run: "
              + ", ".join(summary.removed))
    rate = summary.positive_rate
    print(f"dataset {summary.folder}: {summary.shards_total} shards "
          f"({summary.shards_generated} generated, {summary.shards_skipped} already complete"
          + (f", {len(summary.regenerated)} regenerated after damage" if summary.regenerated else "") + ")")
    print(f"scenes {summary.scenes}, grasps {summary.grasps}, positives {summary.positives} "
          f"({100 * rate:.2f} %)" if summary.grasps else f"scenes {summary.scenes}, no grasps")
    print(f"this run: {summary.generated_grasps} grasps in {summary.wall_s:.1f} s = "
          f"{summary.grasps_per_s:.1f} grasps/s ({args.workers} worker(s), backend {args.backend})")
    fails = {k: v for k, v in summary.reasons.items() if k != "success" and v}
    if fails:
        print("failure reasons: " + ", ".join(f"{k} {v}" for k, v in sorted(fails.items(), key=lambda kv: -kv[1])))
    if summary.timings:
        print("time by stage (s, summed over workers): "
              + json.dumps({k: round(v, 2) for k, v in summary.timings.items()}))
    return 0
