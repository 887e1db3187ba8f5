"""Rotation conversions against scipy.spatial.transform.Rotation and known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.manifolds import Sphere
from bayesgrasp.geometry.rotations import (
    angle_to_s1,
    matrix_to_quat_xyzw,
    quat_xyzw_angle,
    quat_xyzw_conjugate,
    quat_xyzw_multiply,
    quat_xyzw_normalize,
    quat_xyzw_rotate,
    quat_xyzw_to_matrix,
    quat_xyzw_to_top_down_angle,
    quat_xyzw_to_top_down_s1,
    s1_to_angle,
    s1_to_top_down_quat_xyzw,
    top_down_angle_to_quat_xyzw,
    yaw_to_quat_xyzw,
)

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation


def _quats(n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    return Sphere(3).random(n, generator=seed, dtype=dtype)


def test_to_matrix_matches_scipy():
    q = _quats(100, 0)
    R = quat_xyzw_to_matrix(q)
    ref = Rotation.from_quat(q.numpy()).as_matrix()
    np.testing.assert_allclose(R.numpy(), ref, atol=1e-12)
    assert R.shape == (100, 3, 3)


def test_matrix_roundtrip_and_sign_convention():
    q = _quats(200, 1)
    q2 = matrix_to_quat_xyzw(quat_xyzw_to_matrix(q))
    assert (q2[..., 3] >= 0).all()
    torch.testing.assert_close(q2, torch.where(q[..., 3:] < 0, -q, q))
    ref = Rotation.from_matrix(quat_xyzw_to_matrix(q).numpy()).as_quat()
    ref = ref * np.sign(ref[:, 3:])
    np.testing.assert_allclose(q2.numpy(), ref, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matrix_to_quat_robust_at_half_turns(dtype):
    # 180-degree rotations (trace = -1) and the identity are where naive formulas divide by 0
    axes = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 1, 1e-7]], dtype=dtype)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    q = torch.cat([axes, torch.zeros(5, 1, dtype=dtype)], -1)
    q = torch.cat([q, torch.tensor([[0, 0, 0, 1.0]], dtype=dtype)])
    R = quat_xyzw_to_matrix(q).requires_grad_(True)
    q2 = matrix_to_quat_xyzw(R)
    assert quat_xyzw_angle(q, q2.detach()).max() < (1e-3 if dtype == torch.float32 else 1e-7)
    q2.sum().backward()
    assert torch.isfinite(R.grad).all()


def test_matrix_to_quat_rejects_non_rotations():
    with pytest.raises(ValueError, match="rotation"):
        matrix_to_quat_xyzw(torch.diag(torch.tensor([1.0, 1.0, -1.0])))  # reflection
    with pytest.raises(ValueError, match="rotation"):
        matrix_to_quat_xyzw(2 * torch.eye(3))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3, 3\)"):
        matrix_to_quat_xyzw(torch.eye(4))
    with pytest.raises(ValueError, match="non-finite"):
        matrix_to_quat_xyzw(torch.full((3, 3), float("nan")))


def test_multiply_and_conjugate_match_scipy():
    a, b = _quats(50, 2), _quats(50, 3)
    ab = quat_xyzw_multiply(a, b)
    ref = (Rotation.from_quat(a.numpy()) * Rotation.from_quat(b.numpy())).as_quat()
    assert quat_xyzw_angle(ab, torch.from_numpy(ref)).max() < 1e-7
    ident = quat_xyzw_multiply(a, quat_xyzw_conjugate(a))
    assert quat_xyzw_angle(ident, torch.tensor([0, 0, 0, 1.0], dtype=torch.float64)).max() < 1e-7
    # the matrix of a product is the product of matrices
    torch.testing.assert_close(quat_xyzw_to_matrix(ab), quat_xyzw_to_matrix(a) @ quat_xyzw_to_matrix(b))


def test_rotate_matches_matrix_and_scipy():
    q = _quats(50, 4)
    v = torch.randn(50, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    r = quat_xyzw_rotate(q, v)
    torch.testing.assert_close(r, (quat_xyzw_to_matrix(q) @ v[..., None])[..., 0])
    np.testing.assert_allclose(r.numpy(), Rotation.from_quat(q.numpy()).apply(v.numpy()), atol=1e-12)
    # one rotation, many vectors
    assert quat_xyzw_rotate(q[0], v).shape == (50, 3)


def test_angle_sign_invariant_and_matches_scipy():
    a, b = _quats(100, 6), _quats(100, 7)
    ang = quat_xyzw_angle(a, b)
    ref = (Rotation.from_quat(a.numpy()).inv() * Rotation.from_quat(b.numpy())).magnitude()
    np.testing.assert_allclose(ang.numpy(), ref, atol=1e-10)
    torch.testing.assert_close(quat_xyzw_angle(a, -b), ang)
    assert (ang >= 0).all() and (ang <= math.pi + 1e-12).all()
    torch.testing.assert_close(ang, 2 * Sphere(3, antipodal=True).dist(a, b))
    # accurate for tiny angles where arccos(|dot|) loses all precision
    eps = 1e-9
    small = quat_xyzw_angle(yaw_to_quat_xyzw(torch.tensor(0.0, dtype=torch.float64)),
                            yaw_to_quat_xyzw(torch.tensor(eps, dtype=torch.float64)))
    assert abs(float(small) - eps) < 1e-15


def test_yaw_and_s1():
    yaw = torch.tensor([0.0, 0.7, -2.0, math.pi], dtype=torch.float64)
    q = yaw_to_quat_xyzw(yaw)
    ref = Rotation.from_euler("z", yaw.numpy()[:, None]).as_quat()
    assert quat_xyzw_angle(q, torch.from_numpy(ref)).max() < 1e-12
    z = angle_to_s1(yaw)
    Sphere(1).check_point(z)
    torch.testing.assert_close(s1_to_angle(z)[:3], yaw[:3])
    assert abs(abs(float(s1_to_angle(z)[3])) - math.pi) < 1e-12
    with pytest.raises(ValueError, match=r"z must have shape \(\.\.\., 2\)"):
        s1_to_angle(torch.zeros(3))


def test_top_down_convention():
    a = torch.tensor([0.0, 0.4, -1.3, 2.9], dtype=torch.float64)
    q = top_down_angle_to_quat_xyzw(a)
    R = quat_xyzw_to_matrix(q)
    down = torch.tensor([0, 0, -1.0], dtype=torch.float64)
    # approach (+z of the grasp frame) points along world -z
    torch.testing.assert_close(R[..., :, 2], down.expand(4, 3))
    # grasp x axis at angle a in the world xy plane; closing axis y = (sin a, -cos a, 0)
    torch.testing.assert_close(R[..., :, 0], torch.stack([a.cos(), a.sin(), 0 * a], -1))
    torch.testing.assert_close(R[..., :, 1], torch.stack([a.sin(), -a.cos(), 0 * a], -1))
    torch.testing.assert_close(quat_xyzw_to_top_down_angle(q), a)
    torch.testing.assert_close(quat_xyzw_to_top_down_angle(-q), a)
    torch.testing.assert_close(s1_to_top_down_quat_xyzw(angle_to_s1(a)), q)
    torch.testing.assert_close(quat_xyzw_to_top_down_s1(q), angle_to_s1(a))
    # a grasp tilted by 0.1 rad is refused; the tolerance is adjustable
    tilted = quat_xyzw_multiply(q, torch.tensor([math.sin(0.05), 0, 0, math.cos(0.05)], dtype=torch.float64))
    with pytest.raises(ValueError, match="top-down"):
        quat_xyzw_to_top_down_angle(tilted)
    torch.testing.assert_close(quat_xyzw_to_top_down_angle(tilted, max_tilt=0.11), a, atol=0.11, rtol=0)
    with pytest.raises(ValueError, match="top-down"):
        quat_xyzw_to_top_down_angle(torch.tensor([0, 0, 0, 1.0]))


def test_bad_quaternions():
    with pytest.raises(ValueError, match="zero quaternion"):
        quat_xyzw_to_matrix(torch.zeros(4))
    with pytest.raises(ValueError, match=r"quat_xyzw must have shape \(\.\.\., 4\)"):
        quat_xyzw_to_matrix(torch.zeros(3))
    with pytest.raises(TypeError, match="torch.Tensor"):
        quat_xyzw_to_matrix([0, 0, 0, 1])
    with pytest.raises(ValueError, match="q2 must have shape"):
        quat_xyzw_multiply(torch.zeros(4), torch.zeros(5))
    torch.testing.assert_close(quat_xyzw_normalize(torch.tensor([0, 0, 0, 2.0])), torch.tensor([0, 0, 0, 1.0]))


def test_axis_angle_matches_scipy_and_rejects_zero_axis():
    import pytest
    from scipy.spatial.transform import Rotation

    from bayesgrasp.geometry.rotations import axis_angle_to_quat_xyzw

    axis = torch.tensor([[0.3, -1.2, 0.5], [0.0, 0.0, 2.0]], dtype=torch.float64)
    angle = torch.tensor([0.7, -2.5], dtype=torch.float64)
    q = axis_angle_to_quat_xyzw(axis, angle)
    rotvec = (axis / axis.norm(dim=-1, keepdim=True) * angle[:, None]).numpy()
    ref = torch.from_numpy(Rotation.from_rotvec(rotvec).as_quat())
    assert torch.allclose(q, ref, atol=1e-12) or torch.allclose(q, -ref, atol=1e-12)
    with pytest.raises(ValueError, match="non-zero"):
        axis_angle_to_quat_xyzw(torch.zeros(3, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
