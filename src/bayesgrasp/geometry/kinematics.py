"""Serial-chain kinematics in pure torch: forward kinematics, Jacobians and batched damped-least-squares IK.

A :class:`KinematicChain` is a list of :class:`Joint` s from the arm's base frame to its tip
(the flange, or a tool frame fixed to it: :meth:`KinematicChain.with_tip`).  Each joint has a
fixed origin ``T_parent_joint`` (4, 4) in the previous joint's child frame (the URDF
``<origin>``), an axis (3,) in the joint frame, and limits.  Every function is batched over
any leading shape ``*`` and works in float32 or float64 (float64 is recommended for IK).

:func:`solve_ik` solves many targets at once: for B targets and R restarts it iterates damped
least squares on all B x R problems as one batch,
``dq = J^T (J J^T + lambda^2 I)^-1 e`` with ``e`` = (position error (m), rotation error as an
axis-angle vector (rad)) in the base frame, the step's norm capped and the joints clamped into
their limits after every step. Restart 0 starts from ``q_init`` (when given); the others from
configurations drawn uniformly within the limits with the caller's generator. Per target, the
converged restart nearest to ``q_init`` (else the one of smallest error) is returned.
Problems stop one by one (only active ones are computed): when converged, when their target
has a converged restart and 30 iterations have passed, or when their error has not fallen by
1 % for 20 iterations (stuck at a limit or in a local minimum).

Why our own solver rather than pytorch-kinematics or Pinocchio (measured with
``benchmarks/bench_ik.py``, docs/BENCHMARKS.md section 9): on the planner's batch sizes (1-240
grasp poses x 8 restarts, float64, one thread) this solver and pytorch-kinematics 0.10 (its
``PseudoInverseIK``, same restarts, tolerances and iteration cap) take about the same time
(within x1.5 either way; ours 3x faster on 240 UR5 targets) and solve the same share of
reachable targets (90-100 %), so speed does not decide. What does: pytorch-kinematics adds a
dependency tree (its own URDF parser, ``arm_pytorch_utilities``, ``pytorch_seed``, ``lxml``,
``absl-py``) and draws its restarts from torch's global RNG, which the house rules forbid; here
every restart comes from the caller's generator. Pinocchio (C++, one configuration per call
from Python, a large wheel, not batched in torch) was not measured.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from bayesgrasp._checks import check_finite, check_tensor
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["IKResult", "Joint", "KinematicChain", "interpolate_joints", "rotation_log", "solve_ik"]

#: Iterations every restart gets before a target's first solution ends the search.
_MIN_ITERATIONS = 30
#: A restart whose error has not fallen by 1 % in this many iterations stops (stuck at a limit
#: or in a local minimum).
_PATIENCE = 20

#: Joint kinds a :class:`Joint` may be.
JOINT_KINDS = ("revolute", "prismatic", "fixed")


@dataclass(frozen=True)
class Joint:
    """One joint of a serial chain.

    Attributes:
        name: the joint's name (the URDF's).
        kind: one of :data:`JOINT_KINDS`.
        T_parent_joint: (4, 4) joint frame in the parent link frame (the URDF ``<origin>``).
        axis: (3,) unit axis in the joint frame (ignored for ``"fixed"``).
        lower, upper: joint limits, rad or m (ignored for ``"fixed"``).
    """

    name: str
    kind: str
    T_parent_joint: np.ndarray
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = -math.pi
    upper: float = math.pi

    def __post_init__(self) -> None:
        if self.kind not in JOINT_KINDS:
            raise ValueError(f"joint {self.name!r}: kind must be one of {JOINT_KINDS}, got {self.kind!r}")
        T = np.asarray(self.T_parent_joint, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"joint {self.name!r}: T_parent_joint must be a finite (4, 4) array, got {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.abs(T[3] - (0, 0, 0, 1)).max() > 1e-9:
            raise ValueError(f"joint {self.name!r}: T_parent_joint is not a rigid transform")
        T = T.copy()
        T.setflags(write=False)
        object.__setattr__(self, "T_parent_joint", T)
        if self.kind != "fixed":
            a = np.asarray(self.axis, dtype=np.float64)
            n = float(np.linalg.norm(a)) if a.shape == (3,) else 0.0
            if a.shape != (3,) or not math.isfinite(n) or n < 1e-9:
                raise ValueError(f"joint {self.name!r}: axis must be a non-zero 3-vector, got {self.axis!r}")
            object.__setattr__(self, "axis", tuple((a / n).tolist()))
            if not (math.isfinite(self.lower) and math.isfinite(self.upper) and self.lower < self.upper):
                raise ValueError(f"joint {self.name!r}: limits must be finite with lower < upper, "
                                 f"got [{self.lower!r}, {self.upper!r}]")


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(*, 3) -> (*, 3, 3) cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack([
        torch.stack([z, -v[..., 2], v[..., 1]], -1),
        torch.stack([v[..., 2], z, -v[..., 0]], -1),
        torch.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def _mm(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """Matrix product (*, a, b) x (*, b, c) -> (*, a, c) by broadcast multiply-and-sum."""
    return (A[..., :, :, None] * B[..., None, :, :]).sum(-2)


def _mv(A: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(*, a, b) x (*, b) -> (*, a)."""
    return (A * v[..., None, :]).sum(-1)


def _spd_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve A x = b for symmetric positive-definite A (*, n, n), b (*, n), by Cholesky in plain tensor ops."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = A[..., i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = torch.sqrt(torch.clamp(s, min=1e-300)) if i == j else s / L[j][j]
    y = [None] * n
    for i in range(n):
        s = b[..., i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return torch.stack(x, -1)


def _axis_rotation(K: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: the skew matrix ``K`` (3, 3) of a unit axis, ``angle`` (*,) -> (*, 3, 3)."""
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=angle.dtype, device=angle.device)
    return eye + s * K + (1 - c) * _mm(K, K)


def rotation_log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (*, 3) (angle in [0, pi], rad) of rotation matrices ``R`` (*, 3, 3)."""
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    # Quaternion (Shepperd, all branches evaluated, the best one kept per item).
    w = 0.5 * torch.sqrt(torch.clamp(1 + tr, min=1e-12))
    v_w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    q_w = torch.cat([v_w / (4 * w[..., None]), w[..., None]], -1)
    quats = [q_w]
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        d = 0.5 * torch.sqrt(torch.clamp(1 + R[..., i, i] - R[..., j, j] - R[..., k, k], min=1e-12))
        comp = [None, None, None]
        comp[i] = d
        comp[j] = (R[..., j, i] + R[..., i, j]) / (4 * d)
        comp[k] = (R[..., k, i] + R[..., i, k]) / (4 * d)
        qw = (R[..., k, j] - R[..., j, k]) / (4 * d)
        quats.append(torch.stack([comp[0], comp[1], comp[2], qw], -1))
    diag = torch.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.stack(quats, -2).gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = torch.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    nv = torch.linalg.norm(v, dim=-1)
    angle = 2 * torch.atan2(nv, q[..., 3])
    scale = torch.where(nv > 1e-12, angle / torch.clamp(nv, min=1e-12), torch.full_like(nv, 2.0))
    return v * scale[..., None]


@dataclass(frozen=True, eq=False)
class KinematicChain:
    """A serial chain from the base frame to the tip.

    Attributes:
        joints: the joints in order, root first (fixed joints allowed anywhere).
        T_last_tip: (4, 4) tip frame in the last joint's child frame (identity: the last link).
    """

    joints: tuple[Joint, ...]
    T_last_tip: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints or not all(isinstance(j, Joint) for j in self.joints):
            raise ValueError("joints must be a non-empty sequence of Joint")
        if not any(j.kind != "fixed" for j in self.joints):
            raise ValueError("the chain has no movable joint")
        T = np.asarray(self.T_last_tip, dtype=np.float64)
        Joint("T_last_tip", "fixed", T)  # the same rigid-transform check
        T = T.copy()
        T.setflags(write=False)
        object.__setattr__(self, "T_last_tip", T)
        object.__setattr__(self, "_cache", {})

    @property
    def movable(self) -> tuple[Joint, ...]:
        """The non-fixed joints, in order (their values make ``q``)."""
        return tuple(j for j in self.joints if j.kind != "fixed")

    @property
    def n_dof(self) -> int:
        """Number of movable joints (length of ``q``)."""
        return len(self.movable)

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the movable joints, in ``q`` order."""
        return tuple(j.name for j in self.movable)

    def limits(self, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
        """``(lower, upper)``, each (n_dof,)."""
        lo = torch.tensor([j.lower for j in self.movable], dtype=dtype)
        hi = torch.tensor([j.upper for j in self.movable], dtype=dtype)
        return lo, hi

    def with_tip(self, T_last_tip: np.ndarray) -> KinematicChain:
        """The same joints with another tip frame ``T_last_tip`` (4, 4) (e.g. flange @ T_flange_tcp)."""
        return KinematicChain(self.joints, T_last_tip)

    def _check_q(self, q: torch.Tensor) -> torch.Tensor:
        check_tensor(q, "q")
        if q.dim() == 0 or q.shape[-1] != self.n_dof:
            raise ValueError(f"q must have shape (..., {self.n_dof}), got {tuple(q.shape)}")
        return check_finite(q, "q")

    def _constants(self, dtype: torch.dtype, device: torch.device) -> list[tuple]:
        key = (dtype, str(device))
        if key not in self._cache:
            out = []
            for j in self.joints:
                T = torch.tensor(np.array(j.T_parent_joint), dtype=dtype, device=device)
                if j.kind == "fixed":
                    out.append((j.kind, T, None, None))
                else:
                    axis = torch.tensor(j.axis, dtype=dtype, device=device)
                    out.append((j.kind, T, axis, _skew(axis)))
            tip = torch.tensor(np.array(self.T_last_tip), dtype=dtype, device=device)
            self._cache[key] = (out, tip)
        return self._cache[key]

    def _walk(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tip pose (*, 4, 4), each movable joint's origin (*, n, 3) and world axis (*, n, 3).

        Products are written as broadcast multiply-and-sum (no BLAS call): for 4 x 4 matrices
        that is faster than batched matmul and never waits on a thread pool.
        """
        joints, tip = self._constants(q.dtype, q.device)
        batch = q.shape[:-1]
        R = torch.eye(3, dtype=q.dtype, device=q.device).expand(*batch, 3, 3)
        p = torch.zeros(*batch, 3, dtype=q.dtype, device=q.device)
        origins, axes = [], []
        i = 0
        for kind, T, axis, K in joints:
            p = p + _mv(R, T[:3, 3])
            R = _mm(R, T[:3, :3])
            if kind == "fixed":
                continue
            origins.append(p)
            axes.append(_mv(R, axis))
            if kind == "revolute":
                R = _mm(R, _axis_rotation(K, q[..., i]))
            else:
                p = p + _mv(R, axis) * q[..., i, None]
            i += 1
        p = p + _mv(R, tip[:3, 3])
        R = _mm(R, tip[:3, :3])
        T = torch.cat([torch.cat([R, p[..., None]], -1),
                       tip[3:].expand(*batch, 1, 4)], -2)
        return T, torch.stack(origins, -2), torch.stack(axes, -2)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """Tip poses ``T_base_tip`` (*, 4, 4) at joint values ``q`` (*, n_dof)."""
        return self._walk(self._check_q(q))[0]

    def jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(T_base_tip (*, 4, 4), J (*, 6, n_dof))``: the geometric Jacobian in the base frame.

        Rows 0-2: tip linear velocity (m/s per joint unit); rows 3-5: angular velocity (rad/s).
        """
        T, p, z = self._walk(self._check_q(q))
        tip = T[..., None, :3, 3]
        kinds = torch.tensor([j.kind == "revolute" for j in self.movable], device=q.device)
        lin = torch.where(kinds[:, None], torch.linalg.cross(z, tip - p), z)
        ang = torch.where(kinds[:, None], z, torch.zeros_like(z))
        return T, torch.cat([lin, ang], -1).transpose(-1, -2)


@dataclass(frozen=True)
class IKResult:
    """Solutions of :func:`solve_ik` for B targets.

    Attributes:
        q: (B, n_dof) joint values (within the limits); meaningful where ``success``.
        success: (B,) bool, both errors within tolerance.
        position_error: (B,) metres.
        rotation_error: (B,) radians.
    """

    q: torch.Tensor
    success: torch.Tensor
    position_error: torch.Tensor
    rotation_error: torch.Tensor


def _pose_error(T: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(*, 6): target minus current position, then rotation log(R_target R^T) (base frame)."""
    dp = target[..., :3, 3] - T[..., :3, 3]
    dr = rotation_log(_mm(target[..., :3, :3], T[..., :3, :3].transpose(-1, -2)))
    return torch.cat([dp, dr], -1)


def solve_ik(
    chain: KinematicChain,
    T_base_target: torch.Tensor,
    *,
    generator: SeedLike,
    q_init: torch.Tensor | None = None,
    n_restarts: int = 8,
    max_iterations: int = 150,
    damping: float = 0.05,
    max_step: float = 0.3,
    position_tolerance: float = 1e-3,
    rotation_tolerance: float = 1e-2,
) -> IKResult:
    """Joint values reaching ``T_base_target`` (B, 4, 4) or (4, 4), all targets solved as one batch.

    Args:
        chain: the arm (its tip is the frame to place).
        T_base_target: (B, 4, 4) or (4, 4) target tip poses in the base frame (float64 recommended).
        generator: torch generator or int seed for the random restarts.
        q_init: (n_dof,) or (B, n_dof) start of restart 0 and the configuration solutions are
            chosen near (None: every restart is random).
        n_restarts: restarts per target (>= 1), run in parallel.
        max_iterations: damped-least-squares iterations.
        damping: lambda (m or rad): larger is slower but steadier near singularities.
        max_step: cap on a step's joint-space norm, rad.
        position_tolerance, rotation_tolerance: success thresholds, m and rad.

    Returns:
        :class:`IKResult` with tensors of ``T_base_target``'s dtype (B = 1 for a single pose).
    """
    check_tensor(T_base_target, "T_base_target")
    target = T_base_target[None] if T_base_target.dim() == 2 else T_base_target
    if target.dim() != 3 or target.shape[-2:] != (4, 4):
        raise ValueError(f"T_base_target must have shape (B, 4, 4) or (4, 4), got {tuple(T_base_target.shape)}")
    check_finite(target, "T_base_target")
    for name, v in (("n_restarts", n_restarts), ("max_iterations", max_iterations)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    for name, v in (("damping", damping), ("max_step", max_step), ("position_tolerance", position_tolerance),
                    ("rotation_tolerance", rotation_tolerance)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    gen = torch_generator(generator)
    dtype, B, n = target.dtype, target.shape[0], chain.n_dof
    lo, hi = chain.limits(dtype)
    R = n_restarts
    q = lo + (hi - lo) * torch.rand(B, R, n, generator=gen, dtype=dtype)
    if q_init is not None:
        check_tensor(q_init, "q_init")
        q0 = q_init.to(dtype).expand(B, n) if q_init.dim() == 1 else q_init.to(dtype)
        if q0.shape != (B, n):
            raise ValueError(f"q_init must have shape ({n},) or ({B}, {n}), got {tuple(q_init.shape)}")
        check_finite(q0, "q_init")
        q[:, 0] = torch.clamp(q0, lo, hi)
    tgt = target[:, None].expand(B, R, 4, 4)
    eye6 = torch.eye(6, dtype=dtype)
    lam2 = damping ** 2
    # Active set over the B * R problems: only those still iterating are computed. A problem
    # stops when it converges, when its target has a converged restart and every restart had
    # _MIN_ITERATIONS (to offer nearer ones), or when its error stalls for _PATIENCE iterations.
    qf, tf = q.reshape(B * R, n).clone(), tgt.reshape(B * R, 4, 4)
    owner = torch.arange(B).repeat_interleave(R)
    active = torch.ones(B * R, dtype=torch.bool)
    converged = torch.zeros(B * R, dtype=torch.bool)
    best = torch.full((B * R,), math.inf, dtype=dtype)
    stall = torch.zeros(B * R, dtype=torch.long)
    for it in range(max_iterations):
        idx = active.nonzero().squeeze(1)
        if idx.numel() == 0:
            break
        T, J = chain.jacobian(qf[idx])
        e = _pose_error(T, tf[idx])
        pe_a, re_a = e[:, :3].norm(dim=-1), e[:, 3:].norm(dim=-1)
        conv = (pe_a <= position_tolerance) & (re_a <= rotation_tolerance)
        converged[idx] = conv
        err = pe_a + 0.1 * re_a
        improved = err < 0.99 * best[idx]
        best[idx] = torch.where(improved, err, best[idx])
        stall[idx] = torch.where(improved, torch.zeros_like(stall[idx]), stall[idx] + 1)
        stop = conv | (stall[idx] >= _PATIENCE)
        if it >= _MIN_ITERATIONS:
            solved = torch.zeros(B, dtype=torch.bool).index_fill_(0, owner[converged], True)
            stop = stop | solved[owner[idx]]
        active[idx[stop]] = False
        go = ~stop
        if not bool(go.any()):
            continue
        Jg, eg = J[go], e[go]
        A = _mm(Jg, Jg.transpose(-1, -2)) + lam2 * eye6
        dq = _mv(Jg.transpose(-1, -2), _spd_solve(A, eg))
        norm = dq.norm(dim=-1, keepdim=True)
        dq = dq * torch.clamp(max_step / torch.clamp(norm, min=1e-12), max=1.0)
        qf[idx[go]] = torch.clamp(qf[idx[go]] + dq, lo, hi)
    q = qf.reshape(B, R, n)
    T = chain.forward(q)
    e = _pose_error(T, tgt)
    pe, re = e[..., :3].norm(dim=-1), e[..., 3:].norm(dim=-1)
    ok = (pe <= position_tolerance) & (re <= rotation_tolerance)
    if q_init is not None:
        cost = (q - q0[:, None]).norm(dim=-1)
    else:
        cost = pe + 0.1 * re
    cost = torch.where(ok, cost, cost + 1e6 * (1 + pe + re))
    best = cost.argmin(-1)
    idx = torch.arange(B)
    return IKResult(q[idx, best], ok[idx, best], pe[idx, best], re[idx, best])


def interpolate_joints(waypoints: Sequence[torch.Tensor] | torch.Tensor, max_step: float) -> torch.Tensor:
    """Straight joint-space segments between ``waypoints`` (N, n) resampled so no step exceeds ``max_step`` (rad).

    Returns (M, n) with the first and last waypoints kept exactly.
    """
    W = torch.stack(list(waypoints)) if not isinstance(waypoints, torch.Tensor) else waypoints
    if W.dim() != 2 or W.shape[0] < 1:
        raise ValueError(f"waypoints must have shape (N, n) with N >= 1, got {tuple(W.shape)}")
    if not (math.isfinite(max_step) and max_step > 0):
        raise ValueError(f"max_step must be finite and > 0, got {max_step!r}")
    out = [W[:1]]
    for a, b in zip(W[:-1], W[1:]):
        k = max(1, int(math.ceil(float((b - a).abs().max()) / max_step)))
        t = torch.arange(1, k + 1, dtype=W.dtype)[:, None] / k
        out.append(a + t * (b - a))
    return torch.cat(out)
