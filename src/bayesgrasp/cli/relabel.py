"""``bayesgrasp relabel``: a dataset's labels under the benchmark's execution (contact on the approach allowed).

Writes a new folder (the source is never changed): the source's scenes,
observations and grasps, with its ``contact_on_approach`` rows replayed with
the approach allowed to stop at a contact and close there, as the clutter
benchmark executes grasps (:mod:`bayesgrasp.data.relabel`).  Re-running the
same command resumes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "relabel",
        help="relabel a dataset for the benchmark's execution (a contact on the approach stops it there)",
        description="Replay the grasps a dataset labelled contact_on_approach with the approach allowed to "
        "stop at the contact (the clutter benchmark's execution) into a new folder. "
        "Example: bayesgrasp relabel data/g6_packed --out data/g6_packed_c",
    )
    p.add_argument("source", type=Path, help="a generated dataset folder (labelled with abort_on_contact=true)")
    p.add_argument("--out", type=Path, required=True, help="the relabelled folder (created; resumed if present)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes relabelling shards at once (default 1; the output is the same for any number)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from bayesgrasp.cli._common import output_dir
    from bayesgrasp.data.relabel import relabel_dataset

    output_dir(args.out)
    bar = tqdm(unit="shard", disable=args.no_progress, file=sys.stderr, desc=f"relabel {args.source.name}",
               dynamic_ncols=True)

    def progress(name: str, done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        s = relabel_dataset(args.source, args.out, workers=args.workers, progress=progress)
    finally:
        bar.close()
    print(f"dataset {s.folder}: {s.shards_total} shards ({s.shards_relabelled} relabelled by this run)")
    print(f"grasps {s.grasps}, positives {s.positives} ({100 * s.positive_rate:.2f} %); "
          f"{s.replayed} contact-on-approach grasps replayed, {s.flipped} of them succeed; "
          f"{s.wall_s:.1f} s")
    fails = {k: v for k, v in s.reasons.items() if k != "success" and v}
    if fails:
        print("failure reasons: " + ", ".join(f"{k} {v}" for k, v in sorted(fails.items(), key=lambda kv: -kv[1])))
    return 0
