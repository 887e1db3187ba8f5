"""Figure: one scene of the antipodal data round, what the proposal saw against what the model is shown.

Left, the stored observation (the noisy side view's cloud, top-down): all the classifier is trained on. Right, the
proposal's noise-free six-view cloud with the scene's labelled grasps drawn on it, green where the lift test held
and red where it did not (docs/BENCHMARKS.md 11.15).

    python benchmarks/fig_antipodal_round.py --data data/g6_packed_r5 --scene 2 --out docs/img/antipodal_round5.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.geometry.transforms import quat_xyzw_to_matrix_np
from bayesgrasp.viz.frames import gripper_segments
from bayesgrasp.viz.scene import draw_grasps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a dataset folder generated with proposal_views")
    ap.add_argument("--scene", type=int, default=0, help="scene index in seed order")
    ap.add_argument("--grasps", type=int, default=40, help="grasps drawn (the scene's first ones)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    ds = GraspDataset(args.data)
    item = ds[args.scene]
    obs = {k: np.asarray(v) for k, v in item.items() if k in ("points", "proposal_points")}
    g = {k: np.asarray(v) for k, v in item["grasps"].items()}
    n = min(args.grasps, len(g["label"]))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = np.stack([quat_xyzw_to_matrix_np(q) for q in g["quat_xyzw"][:n]])
    T[:, :3, 3] = g["position"][:n]
    seg = gripper_segments(T)[..., :2]
    label = g["label"][:n].astype(float)
    fig = Figure(figsize=(11.0, 5.0), layout="constrained")
    for k, (key, title) in enumerate((("points", "what the model is shown: the noisy side view"),
                                      ("proposal_points", "what the proposal saw: six noise-free views"))):
        ax = fig.add_subplot(1, 2, k + 1)
        ax.add_patch(Rectangle((0, 0), 0.3, 0.3, fill=False, ec="k", ls="--", lw=1.0))
        p = obs[key]
        p = p[np.linalg.norm(p, axis=1) > 0]
        p = p[np.argsort(p[:, 2])]
        ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=3, cmap="viridis", edgecolors="none", rasterized=True)
        if k == 1:
            draw_grasps(ax, seg, label, cmap="RdYlGn", label_top=0, linewidth=1.0)
            ax.set_title(f"{title}\n{n} of its grasps: green held ({int(label.sum())}), red did not", fontsize=9)
        else:
            ax.set_title(f"{title} ({len(p)} points)", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(0.0, 0.3)
        ax.set_ylim(0.05, 0.3)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.suptitle(f"{args.data.name}, scene seed {item['scene_seed']}, top-down", fontsize=10)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
