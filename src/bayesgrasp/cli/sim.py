"""``bayesgrasp sim``: build a seeded scene and look at it.

Builds a single-object, packed or pile scene from a seed, prints a summary,
optionally writes the scene record (JSON) and a PNG of the side view's RGB
and depth images, or opens the PyBullet GUI.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="build a seeded clutter scene; save a picture or open the PyBullet GUI",
        description="Generate a seeded scene (single object, packed or pile) in PyBullet. "
        "Example: bayesgrasp sim --scene packed --seed 0 --save scene.png",
    )
    p.add_argument("--scene", choices=("single", "packed", "pile"), default="packed",
                   help="scene kind (default packed)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--objects", default="random_urdfs_test",
                   help="random_urdfs_test (default), random_urdfs_train, blocks, or a folder of "
                   "URDF / OBJ / STL files")
    p.add_argument("--mode", choices=("train", "eval"), default="eval",
                   help="object-count law: eval = 5 objects (default), train = Poisson(4) + 1")
    p.add_argument("--n-objects", type=int, default=None, help="fixed object count (overrides --mode)")
    p.add_argument("--gui", action="store_true", help="open the PyBullet GUI on the scene")
    p.add_argument("--save", type=Path, default=None,
                   help="write a PNG with the RGB and depth images of GIGA's side view")
    p.add_argument("--renderer", choices=("auto", "egl", "tiny"), default="auto",
                   help="renderer for --save: EGL when it loads (auto, default), or TinyRenderer")
    p.add_argument("--record", type=Path, default=None, help="write the scene record (JSON) here")
    p.set_defaults(func=run)


def _save_png(path: Path, rgb, depth, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].imshow(rgb)
    axes[0].set_title("RGB")
    shown = np.where(depth > 0, depth, np.nan)
    # The far table dominates the range; stretch the colours over the near part.
    lo, hi = (np.nanpercentile(shown, [1, 60]) if np.isfinite(shown).any() else (0.0, 1.0))
    im = axes[1].imshow(shown, cmap="viridis", vmin=lo, vmax=hi)
    axes[1].set_title("depth (m)")
    fig.colorbar(im, ax=axes[1], fraction=0.046)
    for a in axes:
        a.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    import time

    from bayesgrasp.sim.camera import CameraIntrinsics, render, side_view
    from bayesgrasp.sim.objects import get_object_set
    from bayesgrasp.sim.scenes import generate_scene
    from bayesgrasp.sim.world import World

    if args.save is not None and args.save.suffix.lower() != ".png":
        raise ValueError(f"--save must name a .png file, got {args.save}")
    if args.save is not None:
        from bayesgrasp.cli._common import output_file

        output_file(args.save, "--save")
    objects = get_object_set(args.objects)
    t0 = time.perf_counter()
    record = generate_scene(args.scene, args.seed, objects, mode=args.mode, n_objects=args.n_objects)
    print(
        f"{args.scene} scene, seed {args.seed}, {objects.name}: "
        f"{len(record.objects)} of {record.n_requested} objects placed "
        f"({'settled' if record.settled else 'still moving at the time-out'}) "
        f"in {time.perf_counter() - t0:.2f} s"
    )
    for o in record.objects:
        x, y, z = o.pos
        print(f"  {o.name:>24s}  scale {o.scale:.3f}  at ({x:.3f}, {y:.3f}, {z:.3f})")
    if args.record is not None:
        record.save(args.record)
        print(f"wrote {args.record}")
    if args.save is not None:
        with World(renderer=args.renderer) as world:
            record.build(world)
            frame = render(world, CameraIntrinsics.benchmark(), side_view())
        _save_png(args.save, frame.rgb, frame.depth,
                  f"{args.scene} seed {args.seed} ({frame.renderer} renderer)")
        print(f"wrote {args.save} ({frame.renderer} renderer)")
    if args.gui:
        with World(gui=True) as world:
            record.build(world)
            print("PyBullet GUI open; close its window or press Ctrl-C to quit")
            try:
                import pybullet

                while pybullet.isConnected(physicsClientId=world.client):
                    time.sleep(0.05)
            except KeyboardInterrupt:
                pass
    return 0
