"""geometry.transforms: the one transform check, inverse, camera aim and quaternion conversions (NumPy, torch)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.geometry import rotations, transforms
from bayesgrasp.geometry.transforms import (
    TRANSFORM_ATOL,
    check_transform,
    invert_transform,
    look_at,
    matrix_to_quat_xyzw,
    matrix_to_quat_xyzw_np,
    quat_xyzw_to_matrix,
    quat_xyzw_to_matrix_np,
    translation,
)


def _random_rotations(n: int, seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return quat_xyzw_to_matrix_np(q)


def test_quaternions_round_trip_and_agree_with_the_torch_conversions():
    Rs = np.concatenate([_random_rotations(500, 0), np.stack([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                                                              np.diag([-1.0, -1.0, 1.0]), np.eye(3)])])
    for R in Rs:  # the 180-degree turns included: Shepperd's branch choice never divides by ~0
        q = matrix_to_quat_xyzw_np(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1.0) < 1e-12
        np.testing.assert_allclose(quat_xyzw_to_matrix_np(q), R, atol=1e-12)
        qt = matrix_to_quat_xyzw(torch.as_tensor(R)).numpy()
        assert abs(abs(float(q @ qt)) - 1.0) < 1e-12  # the same rotation as the torch conversion
    q = np.random.default_rng(1).normal(size=(7, 3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(quat_xyzw_to_matrix_np(q), quat_xyzw_to_matrix(torch.as_tensor(q)).numpy(), atol=1e-12)


def test_inverse_translation_and_look_at():
    T = np.eye(4)
    T[:3, :3] = _random_rotations(1, 2)[0]
    T[:3, 3] = [0.1, -0.2, 0.3]
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(translation((1, 2, 3))[:3, 3], [1, 2, 3])
    cam = look_at((0.4, 0.1, 0.5), (0.15, 0.15, 0.05))
    check_transform(cam)
    assert cam[2, 1] < 0  # image down is world down
    top = look_at((0.15, 0.15, 1.0), (0.15, 0.15, 0.0))  # parallel to up: world +y steers it
    np.testing.assert_allclose(top[:3, 2], [0, 0, -1])
    with pytest.raises(ValueError, match="coincide"):
        look_at((0, 0, 1), (0, 0, 1))


def test_check_transform_has_one_tolerance():
    T = np.eye(4)
    T[3, 0] = 0.5 * TRANSFORM_ATOL
    check_transform(T)
    T[3, 0] = 2 * TRANSFORM_ATOL
    with pytest.raises(ValueError, match="T.*last row"):
        check_transform(T)
    with pytest.raises(ValueError, match="rotation"):
        check_transform(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        check_transform(np.zeros((2, 4, 4)))
    assert check_transform(np.stack([np.eye(4)] * 2), batch=True).shape == (2, 4, 4)
    assert check_transform(torch.eye(4)).dtype == np.float64
    with pytest.raises(TypeError, match="T_x"):
        check_transform("eye", "T_x")


def _half_turns_and_near(eps: float = 1e-7) -> np.ndarray:
    """180-degree turns about many axes and rotations a hair short of them: where Shepperd's choice matters."""
    rng = np.random.default_rng(3)
    axes = np.concatenate([np.eye(3), rng.normal(size=(60, 3))])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    out = []
    for angle in (np.pi, np.pi - eps, np.pi - 1e-3, -np.pi + eps):
        q = np.concatenate([axes * np.sin(angle / 2), np.full((len(axes), 1), np.cos(angle / 2))], axis=1)
        out.append(quat_xyzw_to_matrix_np(q))
    return np.concatenate(out)


def test_numpy_round_trips_near_half_turns_and_the_simulator_form():
    for R in _half_turns_and_near():
        q = matrix_to_quat_xyzw_np(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1.0) < 1e-12
        np.testing.assert_allclose(quat_xyzw_to_matrix_np(q), R, atol=1e-12)
        q_sim = matrix_to_quat_xyzw_np(R, canonical=False)  # the simulator's branch rule and sign
        assert abs(abs(float(q @ q_sim)) - 1.0) < 1e-12
        np.testing.assert_allclose(quat_xyzw_to_matrix_np(q_sim), R, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_torch_batches_round_trip_near_half_turns(dtype):
    R = torch.as_tensor(_half_turns_and_near(), dtype=dtype).reshape(4, -1, 3, 3)  # (4, 63, 3, 3) batch
    q = matrix_to_quat_xyzw(R)
    assert q.shape == (4, 63, 4) and bool((q[..., 3] >= 0).all())
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(quat_xyzw_to_matrix(q), R, atol=tol, rtol=0)
    q_np = np.stack([matrix_to_quat_xyzw_np(r) for r in R.to(torch.float64).reshape(-1, 3, 3).numpy()])
    dots = np.abs(np.einsum("ij,ij->i", q_np, q.to(torch.float64).reshape(-1, 4).numpy()))
    np.testing.assert_allclose(dots, 1.0, atol=1e-12 if dtype == torch.float64 else 1e-5)  # NumPy and torch agree


def test_one_implementation_of_each_conversion():
    assert rotations.matrix_to_quat_xyzw is transforms.matrix_to_quat_xyzw
    assert rotations.quat_xyzw_to_matrix is transforms.quat_xyzw_to_matrix
    from bayesgrasp.sim import gripper

    T = translation((0.1, 0.2, 0.3))
    T[:3, :3] = _half_turns_and_near()[5]
    pos, q = gripper.matrix_to_pose(T)
    assert pos == [0.1, 0.2, 0.3] and q == matrix_to_quat_xyzw_np(T[:3, :3], canonical=False).tolist()


def test_check_transform_refuses_non_rigid_input_with_a_clear_error():
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    with pytest.raises(ValueError, match=r"T_world_grasp: the rotation block is not a rotation matrix"):
        check_transform(sheared, "T_world_grasp")
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="R\\^T R != I"):
        check_transform(scaled, "T_a_b")
    with pytest.raises(ValueError, match="non-finite"):
        check_transform(np.full((4, 4), np.nan), "T_a_b")
    with pytest.raises(ValueError, match=r"T_a_b: the last row"):
        check_transform(np.vstack([np.eye(4)[:3], [0.0, 0.0, 0.0, 2.0]]), "T_a_b")


def test_rigid_inverse_is_exact_on_both_sides_and_for_identity():
    rng = np.random.default_rng(5)
    for R in _half_turns_and_near()[::7]:
        T = translation(rng.uniform(-1, 1, 3))
        T[:3, :3] = R
        np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)
        np.testing.assert_allclose(T @ invert_transform(T), np.eye(4), atol=1e-12)
    assert np.array_equal(invert_transform(np.eye(4)), np.eye(4))


def test_look_at_degenerate_case_uses_world_y_and_never_fails():
    # View parallel to "up" (straight down): world +y replaces "up"; x = z cross (0, 1, 0).
    down = look_at((0.15, 0.15, 1.0), (0.15, 0.15, 0.0))
    check_transform(down)
    np.testing.assert_allclose(down[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(down[:3, 0], np.cross([0, 0, -1], [0, 1, 0]), atol=1e-12)  # world +x
    up = look_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))  # anti-parallel to "up" is degenerate too
    check_transform(up)
    np.testing.assert_allclose(up[:3, 0], np.cross([0, 0, 1], [0, 1, 0]), atol=1e-12)  # world -x
    # Away from the degenerate case "up" steers the image: image down (+y) has negative world z.
    side = look_at((0.5, 0.15, 0.5), (0.15, 0.15, 0.05))
    assert side[2, 1] < 0
    with pytest.raises(ValueError, match="3 finite"):
        look_at((0, 0, np.nan), (0, 0, 0))


def _matrix_entry_by_entry(quat_xyzw: torch.Tensor) -> torch.Tensor:
    q = quat_xyzw / torch.linalg.vector_norm(quat_xyzw, dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quat_to_matrix_is_bit_identical_to_the_entry_formula(dtype: torch.dtype) -> None:
    # The table product must reproduce the textbook entries exactly (training features and
    # data generation depend on these bits), for unit and unnormalised inputs, any batch shape.
    g = torch.Generator().manual_seed(3)
    for shape in ((20000, 4), (3, 5, 4), (4,), (0, 4)):
        q = 3.0 * torch.randn(*shape, dtype=dtype, generator=g) + 0.01
        out = quat_xyzw_to_matrix(q)
        assert out.shape == (*shape[:-1], 3, 3) and out.dtype == dtype
        assert torch.equal(out, _matrix_entry_by_entry(q))
    # Gradients agree with the entry formula's (to round-off).
    q = torch.randn(6, 4, dtype=torch.float64, generator=g, requires_grad=True)
    w = torch.randn(6, 3, 3, dtype=torch.float64, generator=g)
    (g1,) = torch.autograd.grad((quat_xyzw_to_matrix(q) * w).sum(), q)
    (g2,) = torch.autograd.grad((_matrix_entry_by_entry(q) * w).sum(), q)
    torch.testing.assert_close(g1, g2, rtol=1e-12, atol=1e-12)


def test_matrix_backward_equals_autograd_on_and_off_the_sphere() -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.randn(50, 4, generator=g, dtype=torch.float64) * 1.7  # not unit: the normalisation's part counts
    upstream = torch.randn(50, 3, 3, generator=g, dtype=torch.float64)
    leaf = q.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad((transforms.quat_xyzw_to_matrix(leaf) * upstream).sum(), leaf)
    got = transforms.quat_xyzw_to_matrix_backward(q, upstream)
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)
    assert (got * q).sum(-1).abs().max() < 1e-12  # no radial component: R(q) does not change with |q|
    assert (transforms.quat_xyzw_to_matrix_backward(q, upstream.transpose(-1, -2)) - ref).abs().max() > 1e-3
