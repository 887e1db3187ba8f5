"""Convex decomposition for generated meshes (issue 19): PyBullet's VHACD against CoACD.  Not a test.

For each object, both decompositions are made by :func:`bayesgrasp.sim.objects.mesh_to_urdf`
(fresh cache), and measured for:

- time: seconds of the decomposition alone (``MeshInfo.decomposition_seconds``), one core;
- parts: convex parts in the collision file;
- volume ratio: summed volume of the convex parts / mesh volume (watertight meshes; overlapping
  parts count twice, so > 1 can mean overlap as well as bloat);
- Hausdorff distance (mm) between the mesh surface and the parts' surfaces, from
  ``--points`` seeded surface samples each way (a KD-tree on the samples: an estimate within
  the sample spacing; the parts' inner faces count, so it is an upper bound), and the mean
  mesh-to-parts distance;
- lift-test labels: the object alone on the table (same placement), ``--grasps`` seeded
  top-down Panda grasps around its bounding-box centre (offsets up to 8 mm, tilt up to 15 deg,
  random yaw), each run on both decompositions: the fraction of equal labels and each success rate.

Objects: the six primitives of ``own_objects_sets.py`` (one non-convex ring) and six non-convex
meshes of the VGN pile test set (``--vgn``, from the shared folder, when present).

Run:  python benchmarks/bench_decomposition.py --grasps 24 --points 20000
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from bayesgrasp.rng import numpy_rng
from bayesgrasp.sim import objects as obj
from bayesgrasp.sim.gripper import Gripper, PandaHand
from bayesgrasp.sim.lift import lift_test
from bayesgrasp.sim.world import TABLE_HEIGHT, WORKSPACE_SIZE, World

sys.path.insert(0, str(Path(__file__).parent))
from _common import cpu_name  # noqa: E402
from own_objects_sets import make_sets  # noqa: E402

VGN_PILE = ("bowl", "donut_poisson_000", "hammer_poisson_008", "mushroom_poisson_005", "pliers_poisson_014",
            "bottle_new_poisson_000")
#: Grasp-frame z of the Panda's closed fingertip pads (as in bench_lift.py).
PAD_Z = 0.04


def _hausdorff(mesh: trimesh.Trimesh, parts: list, n: int, seed: int) -> tuple[float, float]:
    a = trimesh.sample.sample_surface(mesh, n, seed=seed)[0]
    hull = trimesh.util.concatenate([p.convex_hull for p in parts])
    b = trimesh.sample.sample_surface(hull, n, seed=seed + 1)[0]
    d_ab = cKDTree(b).query(a)[0]
    d_ba = cKDTree(a).query(b)[0]
    return float(max(d_ab.max(), d_ba.max())), float(d_ab.mean())


def _grasps(mesh: trimesh.Trimesh, pos: np.ndarray, n: int, seed: int) -> list[np.ndarray]:
    g = numpy_rng(seed)
    lo, hi = mesh.bounds + pos
    centre = 0.5 * (lo + hi)
    out = []
    for _ in range(n):
        yaw = g.uniform(0, 2 * math.pi)
        tilt, tilt_dir = g.uniform(0, math.radians(15)), g.uniform(0, 2 * math.pi)
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
        axis = np.array([math.cos(tilt_dir), math.sin(tilt_dir), 0.0])
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = (np.eye(3) + math.sin(tilt) * K + (1 - math.cos(tilt)) * K @ K) @ R
        T = np.eye(4)
        T[:3, :3] = R
        top = min(hi[2], centre[2] + 0.02)
        T[:3, 3] = (centre[0] + g.uniform(-0.008, 0.008), centre[1] + g.uniform(-0.008, 0.008),
                    top - g.uniform(0.0, 0.03)) - R[:, 2] * PAD_Z
        out.append(T)
    return out


def _labels(urdf: Path, pos: np.ndarray, grasps: list[np.ndarray]) -> list[bool]:
    with World() as w:
        w.load_urdf(urdf, pos)
        w.settle()
        hand = Gripper(w, PandaHand())
        return [bool(lift_test(w, hand, T).label) for T in grasps]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grasps", type=int, default=24, help="lift tests per object per decomposition")
    ap.add_argument("--points", type=int, default=20000, help="surface samples per side for Hausdorff")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-vgn", action="store_true", help="only the six primitives")
    args = ap.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="bench_decomposition_"))
    try:
        _, folder = make_sets(work / "sets")
        meshes = sorted(p for p in folder.iterdir() if p.suffix in obj.MESH_SUFFIXES)
        if not args.no_vgn:
            from bayesgrasp._shared import shared_path

            pile = shared_path("objects", "vgn", "pile", "test")
            meshes += [pile / f"{n}_visual.obj" for n in VGN_PILE if (pile / f"{n}_visual.obj").is_file()]
        rows, totals = [], {"vhacd": [], "coacd": []}
        agree_all = []
        for i, m in enumerate(meshes):
            mesh = trimesh.load(str(m), force="mesh")
            pos = np.array([WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, TABLE_HEIGHT + 0.002 - mesh.bounds[0][2]])
            grasps = _grasps(mesh, pos, args.grasps, args.seed + i)
            res = {}
            for method in ("vhacd", "coacd"):
                urdf = obj.mesh_to_urdf(m, work / f"cache_{method}", decomposition=method)
                info = obj.mesh_info(urdf)
                parts = obj._obj_parts(urdf.parent / f"{urdf.stem}_{method}.obj")
                vol = sum(p.convex_hull.volume for p in parts)
                ratio = vol / mesh.volume if mesh.is_watertight and mesh.volume > 0 else float("nan")
                h, mean = _hausdorff(mesh, parts, args.points, args.seed)
                t0 = time.perf_counter()
                labels = _labels(urdf, pos, grasps)
                res[method] = dict(t=info.decomposition_seconds, parts=info.convex_parts, ratio=ratio,
                                   h=h * 1000, mean=mean * 1000, labels=labels, lift_s=time.perf_counter() - t0)
                totals[method].append(res[method])
            agree = np.mean([a == b for a, b in zip(res["vhacd"]["labels"], res["coacd"]["labels"])])
            agree_all += [a == b for a, b in zip(res["vhacd"]["labels"], res["coacd"]["labels"])]
            name = m.stem.replace("_visual", "")
            rows.append(f"| {name} | " + " | ".join(
                f"{res[k]['t']:.1f} / {res[k]['parts']} / {res[k]['ratio']:.3f} / {res[k]['h']:.1f} / "
                f"{res[k]['mean']:.2f} / {np.mean(res[k]['labels']):.2f}" for k in ("vhacd", "coacd"))
                + f" | {agree:.2f} |")
            print(f"done {name}", file=sys.stderr, flush=True)
        print(f"Machine: {cpu_name()}; {args.grasps} grasps an object, {args.points} surface samples a side, "
              f"seed {args.seed}.\n")
        print("Per decomposition: time (s) / parts / volume ratio / Hausdorff (mm) / mean mesh-to-parts (mm) / "
              "lift success rate.\n")
        print("| object | VHACD | CoACD | label agreement |")
        print("|---|---|---|---|")
        print("\n".join(rows))

        def summary(k: str) -> str:
            r = totals[k]
            ratios = [x["ratio"] for x in r if not math.isnan(x["ratio"])]
            return (f"{np.median([x['t'] for x in r]):.1f} / {np.median([x['parts'] for x in r]):.0f} / "
                    f"{np.median(ratios):.3f} / {np.median([x['h'] for x in r]):.1f} / "
                    f"{np.median([x['mean'] for x in r]):.2f} / "
                    f"{np.mean([np.mean(x['labels']) for x in r]):.2f}")

        print(f"| **median** (success: mean) | {summary('vhacd')} | {summary('coacd')} | "
              f"{np.mean(agree_all):.2f} ({sum(agree_all)}/{len(agree_all)}) |")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
