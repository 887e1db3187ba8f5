"""Embeddings: known answers, symmetries, gradients, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.nre.embeddings import (
    AngleS1,
    BoxScale,
    IdentityEmbedding,
    ProductEmbedding,
    QuaternionToMatrix,
    quat_xyzw_to_matrix_flat,
    r3s1_embedding,
    r3s3_embedding,
)


def _unit_quats(n: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=dtype)
    return q / q.norm(dim=-1, keepdim=True)


def test_quaternion_to_matrix_matches_scipy_and_is_a_rotation() -> None:
    from scipy.spatial.transform import Rotation

    q = _unit_quats(64, seed=0)
    out = QuaternionToMatrix()(q)
    assert out.shape == (64, 9)
    R = out.reshape(64, 3, 3)
    expected = Rotation.from_quat(q.numpy()).as_matrix()  # scipy is scalar-last (x, y, z, w)
    np.testing.assert_allclose(R.numpy(), expected, atol=1e-12)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=torch.float64))


def test_quaternion_known_answer_quarter_turn_about_z() -> None:
    half = math.pi / 4
    q = torch.tensor([0.0, 0.0, math.sin(half), math.cos(half)], dtype=torch.float64)
    R = QuaternionToMatrix()(q).reshape(3, 3)
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(R, expected, atol=1e-12, rtol=0)


def test_quaternion_embedding_is_antipodal_and_scale_invariant() -> None:
    q = _unit_quats(32, seed=1)
    emb = QuaternionToMatrix()
    torch.testing.assert_close(emb(q), emb(-q), atol=1e-12, rtol=0)
    torch.testing.assert_close(emb(q), emb(3.0 * q), atol=1e-12, rtol=0)
    # Distinct rotations do give distinct features (the map is not trivially constant).
    assert (emb(q[:1]) - emb(q[1:2])).abs().max() > 1e-3


def test_quaternion_embedding_gradcheck_and_batch_shapes() -> None:
    q = _unit_quats(3, seed=2).requires_grad_(True)
    assert torch.autograd.gradcheck(quat_xyzw_to_matrix_flat, (q,))
    emb = QuaternionToMatrix()
    assert emb(_unit_quats(6, seed=3).reshape(2, 3, 4)).shape == (2, 3, 9)
    assert emb(_unit_quats(1, seed=3).float()).dtype == torch.float32


def test_quaternion_embedding_rejects_bad_input() -> None:
    emb = QuaternionToMatrix()
    with pytest.raises(ValueError, match="quat_xyzw"):
        emb(torch.zeros(2, 4))
    with pytest.raises(ValueError, match="quat_xyzw"):
        emb(torch.ones(2, 3))
    with pytest.raises(ValueError, match="quat_xyzw"):
        emb(torch.tensor([[float("nan"), 0.0, 0.0, 1.0]]))
    with pytest.raises(TypeError, match="quat_xyzw"):
        emb(torch.ones(2, 4, dtype=torch.int64))


def _angles_to_s1(a: torch.Tensor) -> torch.Tensor:
    return torch.stack((torch.cos(a), torch.sin(a)), dim=-1)


def test_angle_s1_passes_unit_complex_through() -> None:
    z = _angles_to_s1(torch.linspace(-3.0, 3.0, 7, dtype=torch.float64))
    emb = AngleS1()
    assert emb.out_features == 2
    assert torch.equal(emb(z), z)


@pytest.mark.parametrize("pi_symmetric", [False, True])
def test_angle_s1_harmonics_match_trigonometry(pi_symmetric: bool) -> None:
    a = torch.linspace(-math.pi, math.pi, 25, dtype=torch.float64)
    emb = AngleS1(harmonics=4, pi_symmetric=pi_symmetric)
    out = emb(_angles_to_s1(a))
    assert out.shape == (25, 8) and emb.out_features == 8
    ks = [2 * k for k in range(1, 5)] if pi_symmetric else list(range(1, 5))
    expected = torch.stack([f(k * a) for k in ks for f in (torch.cos, torch.sin)], dim=-1)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


def test_angle_s1_pi_symmetry() -> None:
    a = torch.linspace(0.0, 2 * math.pi, 17, dtype=torch.float64)
    z, z_flip = _angles_to_s1(a), _angles_to_s1(a + math.pi)
    sym = AngleS1(harmonics=3, pi_symmetric=True)
    torch.testing.assert_close(sym(z), sym(z_flip), atol=1e-12, rtol=0)
    plain = AngleS1(harmonics=3)
    assert (plain(z) - plain(z_flip)).abs().max() > 1.0


def test_angle_s1_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="harmonics"):
        AngleS1(harmonics=0)
    with pytest.raises(ValueError, match="z"):
        AngleS1()(torch.ones(3, 3))


def test_box_scale_maps_box_onto_unit_cube() -> None:
    low, high = [-0.2, 0.0, 0.5], [0.2, 0.4, 1.5]
    emb = BoxScale(low, high)
    pts = torch.tensor([low, high, [0.0, 0.2, 1.0], [0.1, 0.3, 1.25]], dtype=torch.float64)
    expected = torch.tensor([[-1.0] * 3, [1.0] * 3, [0.0] * 3, [0.5] * 3], dtype=torch.float64)
    out = emb(pts)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)
    assert emb(pts.float()).dtype == torch.float32


def test_box_scale_rejects_bad_boxes() -> None:
    with pytest.raises(ValueError, match="high must exceed low"):
        BoxScale([0.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="low and high"):
        BoxScale([0.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="low"):
        BoxScale([float("nan")], [1.0])
    with pytest.raises(ValueError, match="x"):
        BoxScale([0.0], [1.0])(torch.ones(4, 2))


def test_product_embedding_concatenates_factors() -> None:
    g = torch.Generator().manual_seed(4)
    pos = torch.rand(5, 3, generator=g, dtype=torch.float64)
    q = _unit_quats(5, seed=5)
    emb = r3s3_embedding([0.0] * 3, [1.0] * 3)
    assert (emb.in_features, emb.out_features) == (7, 12)
    out = emb(torch.cat((pos, q), dim=-1))
    torch.testing.assert_close(out[:, :3], 2 * pos - 1)
    torch.testing.assert_close(out[:, 3:], QuaternionToMatrix()(q))
    # antipodal invariance survives the product
    torch.testing.assert_close(out, emb(torch.cat((pos, -q), dim=-1)))

    emb4 = r3s1_embedding([0.0] * 3, [1.0] * 3, harmonics=2, pi_symmetric=True)
    assert (emb4.in_features, emb4.out_features) == (5, 7)
    z = _angles_to_s1(torch.tensor([0.3, 1.2], dtype=torch.float64))
    h = torch.cat((pos[:2], z), dim=-1)
    h_flip = torch.cat((pos[:2], -z), dim=-1)
    torch.testing.assert_close(emb4(h), emb4(h_flip))


def test_product_embedding_validates_parts() -> None:
    with pytest.raises(ValueError, match="sizes"):
        ProductEmbedding([IdentityEmbedding(3), QuaternionToMatrix()], [3, 3])
    with pytest.raises(ValueError, match="equal length"):
        ProductEmbedding([IdentityEmbedding(3)], [3, 4])
    with pytest.raises(TypeError, match="out_features"):
        ProductEmbedding([torch.nn.Tanh()], [3])
    with pytest.raises(ValueError, match="x"):
        ProductEmbedding([IdentityEmbedding(3)], [3])(torch.ones(2, 4))


def test_identity_embedding() -> None:
    x = torch.randn(4, 3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(IdentityEmbedding(3)(x), x)
    with pytest.raises(ValueError, match="features"):
        IdentityEmbedding(0)
