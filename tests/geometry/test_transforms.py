"""geometry.transforms: the one NumPy rigid-transform check, inverse, camera aim and quaternion conversions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.rotations import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from bayesgrasp.geometry.transforms import (
    TRANSFORM_ATOL,
    check_transform,
    invert_transform,
    look_at,
    matrix_to_quat_xyzw_np,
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
