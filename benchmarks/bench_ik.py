"""Batched IK: bayesgrasp.geometry.kinematics against pytorch-kinematics (if importable), same targets.

Targets: B grasp-frame poses reachable by construction (FK of configurations drawn uniformly
within the limits, seeded), for the Panda (arm + Panda hand TCP) and the UR5 (DH). Each solver
gets R random restarts per target, tolerances 1 mm / 0.01 rad, float64, one thread. Reported:
wall time per call (median of 3), success rate, and for ours the FK/Jacobian time.

pytorch-kinematics is not a dependency: install it beside (``pip install --target DIR
--no-deps pytorch-kinematics absl-py lxml pytorch_seed arm_pytorch_utilities`` and
``PYTHONPATH=DIR``) to fill its column; its restarts draw from torch's global RNG, which this
script seeds (``torch.manual_seed``) only for that column.

Run:  python benchmarks/bench_ik.py --batch 1 10 60 240 --restarts 8
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from bayesgrasp.geometry.kinematics import solve_ik
from bayesgrasp.sim.arm import PandaArm, UR5Arm
from bayesgrasp.sim.gripper import PandaHand

try:
    from _common import cpu_name
except ImportError:  # run from elsewhere
    def cpu_name() -> str:
        return "unknown CPU"


def _targets(chain, B: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = chain.limits()
    q = lo + (hi - lo) * torch.rand(B, chain.n_dof, generator=g, dtype=torch.float64)
    return chain.forward(q)


def _time(fn, repeats: int = 3) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def _pk_solver(spec, hand, R: int):
    try:
        import pytorch_kinematics as pk
    except ImportError:
        return None
    tip = spec.T_flange_mount @ hand.T_flange_tcp
    chain = pk.build_serial_chain_from_urdf(open(spec.resolved_urdf(), "rb").read(), spec.flange_link)
    chain = chain.to(dtype=torch.float64)
    lim = torch.tensor(chain.get_joint_limits(), dtype=torch.float64).T
    ik = pk.PseudoInverseIK(chain, max_iterations=150, num_retries=R, joint_limits=lim, pos_tolerance=1e-3,
                            rot_tolerance=1e-2, early_stopping_any_converged=True, lr=0.2)
    tip_t = torch.tensor(np.linalg.inv(tip), dtype=torch.float64)

    def solve(T: torch.Tensor):
        torch.manual_seed(0)
        sol = ik.solve(pk.Transform3d(matrix=T @ tip_t, dtype=torch.float64))
        return float(sol.converged.any(dim=1).double().mean())

    return solve


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 10, 60, 240])
    ap.add_argument("--restarts", type=int, default=8)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"machine: {cpu_name()}, torch {torch.__version__}, 1 thread")
    print("| arm | targets B | restarts | ours: time (s) | ours: solved | pytorch-kinematics: time (s) | pk: solved |")
    print("|---|---|---|---|---|---|---|")
    hand = PandaHand()
    for spec in (PandaArm(), UR5Arm()):
        chain = spec.tcp_chain(hand)
        pk_solve = _pk_solver(spec, hand, args.restarts)
        for B in args.batch:
            T = _targets(chain, B, seed=B)
            t_ours, res = _time(lambda: solve_ik(chain, T, generator=0, n_restarts=args.restarts))
            ok = float(res.success.double().mean())
            if pk_solve is not None:
                t_pk, ok_pk = _time(lambda: pk_solve(T))
                pk_cols = f"{t_pk:.3f} | {100 * ok_pk:.0f} %"
            else:
                pk_cols = "- | -"
            print(f"| {spec.name} | {B} | {args.restarts} | {t_ours:.3f} | {100 * ok:.0f} % | {pk_cols} |")
    q = torch.zeros(240 * args.restarts, 7, dtype=torch.float64)
    t_jac, _ = _time(lambda: PandaArm().tcp_chain(hand).jacobian(q))
    print(f"\nPanda FK + Jacobian of {q.shape[0]} configurations: {1000 * t_jac:.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
