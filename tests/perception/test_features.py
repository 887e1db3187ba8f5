"""Contracts of the point-wise and local grasp features (bayesgrasp.perception.features)."""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix, yaw_to_quat_xyzw
from bayesgrasp.perception.features import (
    box_offsets,
    crop_offsets,
    grasp_features,
    local_features_s1,
    local_features_s3,
    pointwise_features,
)
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork, FeaturePlanes

F64 = torch.float64
R = 40
CELL = 0.3 / R
CENTRES = (torch.arange(R, dtype=F64) + 0.5) * CELL  # workspace coordinate of each cell centre


def analytic_planes(fns: dict[str, callable], batch: int = 1) -> FeaturePlanes:
    """Planes whose cell (row, col) holds fn(col coordinate, row coordinate) per channel."""
    planes = {}
    rows, cols = torch.meshgrid(CENTRES, CENTRES, indexing="ij")
    for name in ("xy", "xz", "yz"):
        fn = fns.get(name)
        value = torch.zeros(2, R, R, dtype=F64) if fn is None else fn(cols, rows)
        planes[name] = value.unsqueeze(0).expand(batch, -1, -1, -1).contiguous()
    return FeaturePlanes(planes["xy"], planes["xz"], planes["yz"], torch.zeros(3, dtype=F64), torch.full((3,), 0.3, dtype=F64))


def linear(a: float, b: float, c: float):
    # Two channels, both affine in the plane coordinates: bilinear interpolation reproduces them exactly.
    return lambda u, v: torch.stack([a * u + b * v + c, -b * u + 2 * a * v])


def smooth(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.sin(20 * u) * torch.cos(14 * v), torch.cos(9 * u + 11 * v)])


def inside(n: int, seed: int, margin: float = 0.07) -> torch.Tensor:
    # Far enough from the border that crops and boxes stay in the cell-centre hull.
    g = torch.Generator().manual_seed(seed)
    return margin + (0.3 - 2 * margin) * torch.rand(n, 3, generator=g, dtype=F64)


def unit(n: int, d: int, seed: int) -> torch.Tensor:
    v = torch.randn(n, d, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return v / v.norm(dim=-1, keepdim=True)


LIN = {"xy": linear(1.0, 2.0, 0.5), "xz": linear(-0.5, 1.5, 0.0), "yz": linear(3.0, -1.0, 1.0)}


def lin_sum(p: torch.Tensor) -> torch.Tensor:
    x, y, z = p.unbind(-1)
    return (LIN["xy"](x, y) + LIN["xz"](x, z) + LIN["yz"](y, z)).movedim(0, -1)


def test_pointwise_features_sum_the_three_planes_exactly_for_affine_content() -> None:
    planes = analytic_planes(LIN)
    x = inside(200, 0, margin=CELL / 2)  # inside the hull of cell centres
    psi = pointwise_features(planes, x)
    assert psi.shape == (1, 200, 2)
    torch.testing.assert_close(psi[0], lin_sum(x))


def test_s1_crop_samples_the_rotated_square() -> None:
    planes = analytic_planes({"xy": linear(1.0, 2.0, 0.5)})
    x = inside(50, 1)
    yaw = unit(50, 2, 2)
    crops = local_features_s1(planes, x, yaw, size=0.08, k=6)
    assert crops.shape == (1, 50, 2, 6, 6)
    off = crop_offsets(0.08, 6, dtype=F64)  # (k, k, 2): [i, j] = (a_j, a_i)
    c, s = yaw[:, 0, None, None], yaw[:, 1, None, None]
    px = x[:, 0, None, None] + c * off[..., 0] - s * off[..., 1]
    py = x[:, 1, None, None] + s * off[..., 0] + c * off[..., 1]
    want = linear(1.0, 2.0, 0.5)(px, py).movedim(0, 1)  # (M, C, k, k)
    torch.testing.assert_close(crops[0], want)
    # The crop spans the gripper: outermost centres are size/2 - size/(2k) from x.
    torch.testing.assert_close(off[0, -1], torch.tensor([0.04 - 0.04 / 6, -0.04 + 0.04 / 6], dtype=F64))


def test_crop_at_yaw_plus_quarter_turn_is_the_crop_rotated_by_90_degrees() -> None:
    planes = analytic_planes({"xy": smooth})
    x = inside(40, 3)
    angle = torch.rand(40, generator=torch.Generator().manual_seed(4), dtype=F64) * 2 * math.pi
    s1 = torch.stack([angle.cos(), angle.sin()], -1)
    s1_turned = torch.stack([(angle + math.pi / 2).cos(), (angle + math.pi / 2).sin()], -1)
    crop = local_features_s1(planes, x, s1, k=8)
    turned = local_features_s1(planes, x, s1_turned, k=8)
    # Same sample points, permuted: exact up to rounding of the rotation.
    torch.testing.assert_close(turned, torch.rot90(crop, 1, dims=(-2, -1)), atol=1e-9, rtol=0)
    # Against the analytic content: bilinear interpolation error only (h^2/8 |f''|).
    off = crop_offsets(0.08, 8, dtype=F64)
    c, s = s1[:, 0, None, None], s1[:, 1, None, None]
    px = x[:, 0, None, None] + c * off[..., 0] - s * off[..., 1]
    py = x[:, 1, None, None] + s * off[..., 0] + c * off[..., 1]
    exact = smooth(px, py).movedim(0, 1)
    bound = CELL**2 / 8 * (20**2 + 14**2 + 2 * 20 * 14) * 1.01
    assert float((crop[0] - exact).abs().max()) < bound
    # and the test is not vacuous: a quarter turn changes the crop.
    assert float((turned - crop).abs().max()) > 0.1


def test_s3_grid_samples_the_rotated_box() -> None:
    planes = analytic_planes(LIN)
    x = inside(30, 5)
    q = unit(30, 4, 6)
    feats = local_features_s3(planes, x, q, size=(0.06, 0.08, 0.04), k=(3, 4, 2), centre=(0.0, 0.0, 0.02))
    assert feats.shape == (1, 30, 2, 3, 4, 2)
    off = box_offsets((0.06, 0.08, 0.04), (3, 4, 2), centre=(0.0, 0.0, 0.02), dtype=F64)
    pts = x[:, None, None, None, :] + torch.einsum("mij,abcj->mabci", quat_xyzw_to_matrix(q), off)
    torch.testing.assert_close(feats[0], lin_sum(pts).movedim(-1, 1))


def test_s3_with_a_yaw_quaternion_matches_the_s1_crop() -> None:
    # Only c_xy non-zero, one layer in z: the 3-D grid is the 2-D crop (axes x, y vs rows y, cols x).
    planes = analytic_planes({"xy": smooth})
    x = inside(20, 7)
    angle = torch.rand(20, generator=torch.Generator().manual_seed(8), dtype=F64) * 2 * math.pi
    s1 = torch.stack([angle.cos(), angle.sin()], -1)
    crop = local_features_s1(planes, x, s1, size=0.08, k=5)
    grid = local_features_s3(planes, x, yaw_to_quat_xyzw(angle), size=(0.08, 0.08, 0.01), k=(5, 5, 1))
    torch.testing.assert_close(grid[..., 0].transpose(-2, -1), crop)


def test_batched_equals_per_item_and_shared_grasps() -> None:
    net = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=16, n_blocks=2, unet_channels=(8, 16), init_seed=0).double()
    points = inside(3 * 64, 9).reshape(3, 64, 3)
    planes = net.encode(points)
    x = inside(3 * 10, 10).reshape(3, 10, 3)
    yaw = unit(30, 2, 11).reshape(3, 10, 2)
    q = unit(30, 4, 12).reshape(3, 10, 4)
    s1 = local_features_s1(planes, x, yaw)
    s3 = local_features_s3(planes, x, q)
    for i in range(3):
        single = planes.select(i)
        torch.testing.assert_close(local_features_s1(single, x[i], yaw[i]), s1[i : i + 1])
        torch.testing.assert_close(local_features_s3(single, x[i], q[i]), s3[i : i + 1])
    # (M, D) grasps are shared by every observation.
    shared = local_features_s1(planes, x[0], yaw[0])
    torch.testing.assert_close(shared, local_features_s1(planes, x[0].expand(3, -1, -1), yaw[0].expand(3, -1, -1)))
    h = torch.cat([x, yaw], -1)
    f = grasp_features(planes, h)
    assert f.shape == (3, 10, 8 + 8 * 64)
    torch.testing.assert_close(f[..., :8], pointwise_features(planes, x))
    torch.testing.assert_close(f[..., 8:], s1.flatten(2))
    f6 = grasp_features(planes, torch.cat([x, q], -1), k=3)
    assert f6.shape == (3, 10, 8 + 8 * 27)


def test_gradients_with_respect_to_position_yaw_and_quaternion() -> None:
    planes = analytic_planes({"xy": smooth, "xz": smooth, "yz": smooth})
    x = inside(4, 13).requires_grad_(True)
    yaw = unit(4, 2, 14).requires_grad_(True)
    q = unit(4, 4, 15).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: local_features_s1(planes, a, b, k=3), (x, yaw), eps=1e-7, atol=1e-5)
    # quat_xyzw_to_matrix normalises q, so off-sphere finite-difference steps are fine.
    assert torch.autograd.gradcheck(lambda a, b: local_features_s3(planes, a, b, k=2), (x, q), eps=1e-7, atol=1e-5)
    g = torch.autograd.grad(grasp_features(planes, torch.cat([x, q], -1)).square().sum(), (x, q))
    assert all(bool(torch.isfinite(t).all()) and float(t.abs().sum()) > 0 for t in g)


def test_local_features_translate_with_the_cloud() -> None:
    # Network planes (exact on the cell grid away from the borders, shifts by 4 cells).
    r = 96
    net = ConvOccupancyNetwork(resolution=r, init_seed=1).double()
    cell = 0.3 / r
    g = torch.Generator().manual_seed(16)
    points = ((torch.tensor([44, 46, 45], dtype=F64) + torch.randint(-4, 5, (300, 3), generator=g) + 0.1 + 0.8 * torch.rand(300, 3, generator=g, dtype=F64)) * cell).unsqueeze(0)
    t = torch.tensor([4, 4, 0], dtype=F64) * cell
    base, moved = net.encode(points), net.encode(points + t)
    x = (torch.tensor([46.0, 46.0, 45.0], dtype=F64) + torch.rand(50, 3, generator=g, dtype=F64)) * cell
    yaw = unit(50, 2, 17)
    # A 4 cm crop / box (half-diagonal <= 11 cells) around cell 46 stays inside
    # the cells that the zero padding cannot reach (receptive radius 26).
    assert net.encoder.unet.receptive_radius + 1 < 46 - 12 and 47 + 12 + 4 < r - net.encoder.unet.receptive_radius - 1
    torch.testing.assert_close(local_features_s1(moved, x + t, yaw, size=0.04), local_features_s1(base, x, yaw, size=0.04))
    q = unit(50, 4, 18)
    torch.testing.assert_close(local_features_s3(moved, x + t, q, size=0.04), local_features_s3(base, x, q, size=0.04))


def test_ten_thousand_grasps_in_one_call() -> None:
    net = ConvOccupancyNetwork(init_seed=2)
    with torch.no_grad():
        planes = net.encode(torch.rand(1, 2048, 3, generator=torch.Generator().manual_seed(0)) * 0.3)
        x = torch.rand(10_000, 3, generator=torch.Generator().manual_seed(1)) * 0.3
        yaw = unit(10_000, 2, 19).float()
        crops = local_features_s1(planes, x, yaw)
        parts = torch.cat([local_features_s1(planes, a, b) for a, b in zip(x.split(2500), yaw.split(2500))], dim=1)
    assert crops.shape == (1, 10_000, 32, 8, 8)
    assert bool(torch.isfinite(crops).all())
    torch.testing.assert_close(crops, parts)


def test_bad_input_is_refused_with_the_argument_name() -> None:
    planes = analytic_planes(LIN)
    x = inside(5, 20)
    with pytest.raises(ValueError, match="yaw_s1"):
        local_features_s1(planes, x, 2 * unit(5, 2, 0))
    with pytest.raises(ValueError, match="quat_xyzw"):
        local_features_s3(planes, x, 1.5 * unit(5, 4, 0))
    with pytest.raises(ValueError, match="same number"):
        local_features_s1(planes, x, unit(4, 2, 0))
    with pytest.raises(ValueError, match="yaw_s1"):
        local_features_s1(planes, x, unit(5, 3, 0))
    with pytest.raises(TypeError, match="yaw_s1"):
        local_features_s1(planes, x, unit(5, 2, 0).float())
    with pytest.raises(TypeError, match="planes"):
        local_features_s1(planes.xy, x, unit(5, 2, 0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="x"):
        pointwise_features(planes, torch.full((5, 3), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="size"):
        local_features_s1(planes, x, unit(5, 2, 0), size=0.0)
    with pytest.raises(ValueError, match="k"):
        local_features_s3(planes, x, unit(5, 4, 0), k=(2, 2))
    with pytest.raises(ValueError, match="h"):
        grasp_features(planes, torch.zeros(5, 6, dtype=F64))
