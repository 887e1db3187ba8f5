"""Batched kinematics: FK against a hand-written product, Jacobian against finite differences, IK against FK."""

import math

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.kinematics import Joint, KinematicChain, interpolate_joints, rotation_log, solve_ik


def _T(xyz=(0, 0, 0), R=None):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def ur5_dh_chain() -> KinematicChain:
    """The UR5's DH table as a chain (standard DH: Rz(q) Tz(d) Tx(a) Rx(alpha) per row)."""
    d = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823]
    a = [0, -0.425, -0.39225, 0, 0, 0]
    al = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]
    joints = []
    prev = np.eye(4)
    for i in range(6):
        joints.append(Joint(f"j{i}", "revolute", prev, (0, 0, 1), -2 * math.pi, 2 * math.pi))
        prev = _T((a[i], 0, d[i]), _rx(al[i]))
    return KinematicChain(tuple(joints), prev)


def dh_forward(q):
    d = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823]
    a = [0, -0.425, -0.39225, 0, 0, 0]
    al = [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]
    T = np.eye(4)
    for i in range(6):
        T = T @ _T((0, 0, 0), _rz(q[i])) @ _T((0, 0, d[i])) @ _T((a[i], 0, 0)) @ _T((0, 0, 0), _rx(al[i]))
    return T


def planar_chain(limit=math.pi) -> KinematicChain:
    return KinematicChain((
        Joint("a", "revolute", np.eye(4), (0, 0, 1), -limit, limit),
        Joint("b", "revolute", _T((0.3, 0, 0)), (0, 0, 1), -limit, limit),
        Joint("fixed", "fixed", _T((0.2, 0, 0))),
        Joint("c", "prismatic", np.eye(4), (0, 0, 1), -0.1, 0.1),
    ))


def test_forward_matches_the_dh_product():
    chain = ur5_dh_chain()
    rng = np.random.default_rng(0)
    q = rng.uniform(-3, 3, size=(5, 6))
    T = chain.forward(torch.tensor(q))
    for i in range(5):
        np.testing.assert_allclose(T[i].numpy(), dh_forward(q[i]), atol=1e-12)


def test_jacobian_matches_finite_differences():
    chain = ur5_dh_chain()
    q = torch.tensor([0.3, -1.0, 1.2, -0.4, 0.7, 0.2], dtype=torch.float64)
    T, J = chain.jacobian(q)
    eps = 1e-6
    for i in range(6):
        dq = torch.zeros(6, dtype=torch.float64)
        dq[i] = eps
        T2 = chain.forward(q + dq)
        lin = (T2[:3, 3] - T[:3, 3]) / eps
        ang = rotation_log(T2[:3, :3] @ T[:3, :3].T) / eps
        np.testing.assert_allclose(J[:3, i].numpy(), lin.numpy(), atol=1e-5)
        np.testing.assert_allclose(J[3:, i].numpy(), ang.numpy(), atol=1e-5)


def test_rotation_log_angles_up_to_pi():
    for angle in (0.0, 1e-8, 0.5, 2.0, math.pi - 1e-6, math.pi):
        axis = np.array([1.0, -2.0, 0.5])
        axis /= np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
        v = rotation_log(torch.tensor(R)).numpy()
        assert abs(np.linalg.norm(v) - angle) < 1e-6
        if 1e-6 < angle < math.pi - 1e-3:
            np.testing.assert_allclose(v / np.linalg.norm(v), axis, atol=1e-6)


def test_ik_reaches_fk_targets_within_limits():
    chain = ur5_dh_chain()
    gen = torch.Generator().manual_seed(1)
    lo, hi = chain.limits()
    q_true = lo + (hi - lo) * torch.rand(16, 6, generator=gen, dtype=torch.float64)
    target = chain.forward(q_true)
    res = solve_ik(chain, target, generator=3, n_restarts=8)
    assert res.success.float().mean() >= 0.9
    T = chain.forward(res.q)
    ok = res.success
    assert (T[ok, :3, 3] - target[ok, :3, 3]).norm(dim=-1).max() <= 1e-3
    assert ((res.q >= lo) & (res.q <= hi)).all()


def test_ik_respects_tight_joint_limits():
    chain = planar_chain(limit=0.5)
    # Reachable only with |joint| > 0.5: unreachable within the limits, and never returned outside them.
    target = chain.forward(torch.tensor([[1.2, -1.0, 0.0]], dtype=torch.float64))
    res = solve_ik(chain, target, generator=0, n_restarts=6)
    lo, hi = chain.limits()
    assert not bool(res.success[0])
    assert ((res.q >= lo) & (res.q <= hi)).all()


def test_batched_equals_per_item_and_is_seeded():
    chain = ur5_dh_chain()
    q_true = torch.tensor([[0.1, -1.2, 1.0, -0.5, 0.3, 0.0], [1.0, -0.5, -1.0, 0.5, -0.3, 1.0]],
                          dtype=torch.float64)
    target = chain.forward(q_true)
    init = torch.zeros(6, dtype=torch.float64)
    batch = solve_ik(chain, target, generator=7, q_init=init, n_restarts=1)
    for i in range(2):
        one = solve_ik(chain, target[i], generator=7, q_init=init, n_restarts=1)
        # One restart from q_init: no random draw decides the answer, so each item alone gives the same.
        np.testing.assert_allclose(one.q[0].numpy(), batch.q[i].numpy(), atol=1e-9)
    a = solve_ik(chain, target, generator=5, n_restarts=4)
    b = solve_ik(chain, target, generator=5, n_restarts=4)
    c = solve_ik(chain, target, generator=6, n_restarts=4)
    assert torch.equal(a.q, b.q)
    assert not torch.equal(a.q, c.q)


def test_prefers_the_solution_nearest_q_init():
    chain = planar_chain()
    q_elbow = torch.tensor([0.4, 0.8, 0.05], dtype=torch.float64)
    target = chain.forward(q_elbow)
    res = solve_ik(chain, target, generator=0, q_init=q_elbow + 0.05, n_restarts=8)
    assert bool(res.success[0])
    assert (res.q[0] - q_elbow).abs().max() < 0.02


def test_bad_inputs_are_named():
    chain = planar_chain()
    with pytest.raises(ValueError, match="T_base_target"):
        solve_ik(chain, torch.zeros(3, 3, dtype=torch.float64), generator=0)
    with pytest.raises(ValueError, match="n_restarts"):
        solve_ik(chain, torch.eye(4, dtype=torch.float64), generator=0, n_restarts=0)
    with pytest.raises(TypeError):
        solve_ik(chain, torch.eye(4, dtype=torch.float64), generator=None)
    with pytest.raises(ValueError, match="q must have shape"):
        chain.forward(torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="limits"):
        Joint("x", "revolute", np.eye(4), (0, 0, 1), 1.0, -1.0)
    with pytest.raises(ValueError, match="kind"):
        Joint("x", "ball", np.eye(4))


def test_interpolate_joints_caps_the_step():
    W = torch.tensor([[0.0, 0.0], [1.0, -0.5], [1.0, 0.5]], dtype=torch.float64)
    P = interpolate_joints(W, 0.1)
    assert torch.equal(P[0], W[0]) and torch.equal(P[-1], W[-1])
    assert (P[1:] - P[:-1]).abs().max() <= 0.1 + 1e-12
