"""VGN re-implementation: architecture facts, weight loading, post-processing, a grasp on a box."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from bayesgrasp.benchmark.vgn import (
    VGN_SHA256,
    VGN_VOXEL_SIZE,
    VGNNet,
    VGNPlanner,
    default_weights_path,
    load_vgn_weights,
    vgn_postprocess,
)
from bayesgrasp.perception.depth import Box

WEIGHTS = default_weights_path()
needs_weights = pytest.mark.skipif(not WEIGHTS.is_file(), reason=f"VGN weights absent at {WEIGHTS}")

#: Layer shapes from shared/baselines/README.md (the architecture facts).
EXPECTED_SHAPES = {
    "encoder.conv1.weight": (16, 1, 5, 5, 5),
    "encoder.conv2.weight": (32, 16, 3, 3, 3),
    "encoder.conv3.weight": (64, 32, 3, 3, 3),
    "decoder.conv1.weight": (64, 64, 3, 3, 3),
    "decoder.conv2.weight": (32, 64, 3, 3, 3),
    "decoder.conv3.weight": (16, 32, 5, 5, 5),
    "conv_qual.weight": (1, 16, 5, 5, 5),
    "conv_rot.weight": (4, 16, 5, 5, 5),
    "conv_width.weight": (1, 16, 5, 5, 5),
}


def test_parameter_count_and_layer_shapes() -> None:
    net = VGNNet()
    assert sum(p.numel() for p in net.parameters()) == 313_238
    sd = net.state_dict()
    assert len(sd) == 18
    for key, shape in EXPECTED_SHAPES.items():
        assert tuple(sd[key].shape) == shape
        assert tuple(sd[key.replace("weight", "bias")].shape) == (shape[0],)


def test_forward_shapes_ranges_and_seeded_init() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 1, 40, 40, 40, generator=g)
    net = VGNNet(seed=0).eval()
    with torch.no_grad():
        quality, quat, width = net(x)
        q0, _, _ = net(x[:1])
    assert quality.shape == (2, 1, 40, 40, 40) and quat.shape == (2, 4, 40, 40, 40) and width.shape == (2, 1, 40, 40, 40)
    assert float(quality.detach().min()) > 0 and float(quality.detach().max()) < 1
    torch.testing.assert_close(quat.norm(dim=1), torch.ones(2, 40, 40, 40))
    # Batched == one by one (no cross-talk between grids).
    torch.testing.assert_close(q0, quality[:1])
    same = VGNNet(seed=0).state_dict()
    other = VGNNet(seed=1).state_dict()
    assert all(torch.equal(same[k], v) for k, v in net.state_dict().items())
    assert not torch.equal(other["conv_qual.weight"], same["conv_qual.weight"])
    with pytest.raises(ValueError, match="grid"):
        net(torch.zeros(1, 40, 40, 40))
    with pytest.raises(TypeError, match="grid"):
        net(torch.zeros(1, 1, 40, 40, 40, dtype=torch.int64))


@needs_weights
def test_weights_load_with_every_key_and_shape_matched() -> None:
    state = torch.load(WEIGHTS, map_location="cpu", weights_only=True)
    net = load_vgn_weights()  # verifies the sha256 of the shared file
    mine = net.state_dict()
    assert set(state) == set(mine)
    for k, v in state.items():
        assert mine[k].shape == v.shape
        assert torch.equal(mine[k], v)
    assert not net.training
    assert hashlib.sha256(WEIGHTS.read_bytes()).hexdigest() == VGN_SHA256


@needs_weights
def test_mismatched_weights_are_refused_naming_the_key(tmp_path) -> None:
    state = torch.load(WEIGHTS, map_location="cpu", weights_only=True)
    bad = dict(state)
    bad["conv_rot.weight"] = torch.zeros(3, 16, 5, 5, 5)
    del bad["decoder.conv2.bias"]
    bad["head.extra"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save(bad, path)
    with pytest.raises(ValueError) as err:
        load_vgn_weights(path=path)
    msg = str(err.value)
    assert "conv_rot.weight" in msg and "(3, 16, 5, 5, 5)" in msg
    assert "decoder.conv2.bias" in msg and "head.extra" in msg
    with pytest.raises(ValueError, match="sha256"):
        load_vgn_weights(path=path, verify_sha256=True)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth"):
        load_vgn_weights(path=junk)


def test_missing_weights_file_is_a_clear_error(tmp_path, monkeypatch) -> None:
    with pytest.raises(FileNotFoundError, match="BAYESGRASP_VGN_WEIGHTS"):
        load_vgn_weights(path=tmp_path / "nope.pth")
    monkeypatch.setenv("BAYESGRASP_VGN_WEIGHTS", str(tmp_path / "env.pth"))
    assert default_weights_path() == tmp_path / "env.pth"
    with pytest.raises(FileNotFoundError, match="env.pth"):
        VGNPlanner()
    # A state dict saved from the re-implementation itself round-trips through the env path.
    net = VGNNet(seed=3)
    torch.save(net.state_dict(), tmp_path / "env.pth")
    loaded = load_vgn_weights()
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in net.state_dict().items())


def _slab_grid() -> np.ndarray:
    """A flat surface at k = 10: occupied band below (encoded < 0.5), free band above (> 0.5)."""
    grid = np.zeros((40, 40, 40), dtype=np.float32)
    for k in range(6, 14):
        tsdf = (k - 10 + 0.5) / 4.0  # the surface between voxels 9 and 10
        grid[:, :, k] = 0.5 * (np.clip(tsdf, -1, 1) + 1.0)
    return grid


def test_postprocess_known_answer() -> None:
    grid = _slab_grid()
    quality = np.zeros((40, 40, 40))
    quat = np.zeros((4, 40, 40, 40))
    quat[3] = 1.0
    width = np.full((40, 40, 40), 0.04 / VGN_VOXEL_SIZE)
    # Peaks (each a 5^3 block so the sigma-1 smoothing keeps its centre above 0.9):
    blocks = {
        (10, 10, 12): 1.0,  # free space next to the surface: kept
        (30, 30, 12): 1.0,  # kept, but its width is rejected below
        (20, 20, 5): 1.0,  # inside the object (below the surface): rejected
        (10, 30, 30): 1.0,  # far free space, not next to a surface: rejected
    }
    for (i, j, k), v in blocks.items():
        quality[i - 2 : i + 3, j - 2 : j + 3, k - 2 : k + 3] = v
    width[26:35, 26:35, 8:17] = 0.09 / VGN_VOXEL_SIZE
    pos, quats, widths, scores = vgn_postprocess(grid, quality, quat, width)
    assert pos.shape == (1, 3)
    np.testing.assert_allclose(pos[0], np.array([10, 10, 12]) * VGN_VOXEL_SIZE)
    np.testing.assert_allclose(quats[0], [0, 0, 0, 1])
    np.testing.assert_allclose(widths[0], 0.04)
    assert 0.9 <= scores[0] <= 1.0
    # A lower threshold does not bring back voxels that fail the surface rule.
    pos_low, *_ = vgn_postprocess(grid, quality, quat, width, threshold=0.5)
    assert {tuple(np.round(p / VGN_VOXEL_SIZE).astype(int)) for p in pos_low} == {(10, 10, 12)}


def test_postprocess_non_maximum_suppression_and_ranking() -> None:
    grid = _slab_grid()
    quality = np.zeros((40, 40, 40))
    quat = np.zeros((4, 40, 40, 40))
    quat[3] = 1.0
    width = np.full((40, 40, 40), 5.0)
    quality[8:13, 8:13, 10:15] = 0.97  # a plateau with one slightly higher voxel
    quality[10, 10, 12] = 1.0
    quality[26:31, 10:15, 10:15] = 0.99  # a second, separate peak region
    quality[28, 12, 12] = 1.0
    pos, _, _, scores = vgn_postprocess(grid, quality, quat, width)
    idx = {tuple(np.round(p / VGN_VOXEL_SIZE).astype(int)) for p in pos}
    assert idx == {(10, 10, 12), (28, 12, 12)}
    assert np.all(np.diff(scores) <= 0)
    pos1, *_ = vgn_postprocess(grid, quality, quat, width, max_grasps=1)
    assert len(pos1) == 1
    centred, *_ = vgn_postprocess(grid, quality, quat, width, voxel_offset=0.5, max_grasps=1)
    np.testing.assert_allclose(centred[0] - pos1[0], 0.5 * VGN_VOXEL_SIZE)


def test_planner_rejects_bad_grids() -> None:
    planner = VGNPlanner(VGNNet(seed=0))
    with pytest.raises(ValueError, match="encoding"):
        planner(np.full((1, 40, 40, 40), -0.5, dtype=np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        planner(np.full((1, 40, 40, 40), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        planner(np.zeros((1, 32, 32, 32), dtype=np.float32))


@needs_weights
def test_vgn_plans_a_grasp_on_a_single_box(thin_box_observation, thin_box: Box) -> None:
    """Six analytic views of a 3 x 10 x 6 cm box fused into the 40^3 TSDF: the best grasp is on the box."""
    planner = VGNPlanner()
    out = planner(thin_box_observation)
    assert len(out) >= 1 and out.scores[0] >= 0.9
    g = out.best
    R = thin_box.rotation()
    half = 0.5 * np.asarray(thin_box.extent)
    local = R.T @ (g.position - np.asarray(thin_box.center))
    # Over the box footprint (one voxel of slack: VGN's positions are on the voxel grid).
    assert np.all(np.abs(local[:2]) <= half[:2] + VGN_VOXEL_SIZE), local
    # The fingertips (5 cm along the approach) reach between the table and the box top.
    tips = g.position + 0.05 * g.approach
    assert 0.05 < tips[2] < 0.05 + thin_box.extent[2]
    # It closes across the 3 cm side (within 37 deg: the trained net's rotations are coarse off the
    # grid axes, ~25 deg here; reading the quaternion as w, x, y, z instead gives ~70 deg).
    assert abs(float(R[:, 0] @ g.closing_axis)) > 0.8
    assert thin_box.extent[0] <= g.width <= 0.07
    # The same TSDF through the grid entry point gives the same plan.
    again = planner(thin_box_observation.tsdf().vgn_grid())
    np.testing.assert_allclose(again.best.position, g.position)


@needs_weights
def test_random_selection_draws_one_peak_uniformly_and_is_seeded(thin_box_observation) -> None:
    """VGN's own rule: a uniformly random peak above the threshold, returned alone; seeded."""
    grid = thin_box_observation.tsdf().vgn_grid()
    ranked = VGNPlanner(threshold=0.5)(grid)
    assert len(ranked) >= 2  # a low threshold leaves several peaks to choose from
    net = VGNPlanner().net
    picks = [VGNPlanner(net, threshold=0.5, selection="random", seed=s)(grid) for s in range(40)]
    assert all(len(p) == 1 and p.best.planner == "vgn-random" for p in picks)
    chosen = {tuple(np.round(p.best.position, 6)) for p in picks}
    peaks = {tuple(np.round(g.position, 6)) for g in ranked.grasps}
    assert chosen <= peaks and len(chosen) >= 2  # not always the best one
    again = VGNPlanner(net, threshold=0.5, selection="random", seed=7)(grid)
    np.testing.assert_array_equal(again.best.position, picks[7].best.position)
    with pytest.raises(ValueError, match="needs a seed"):
        VGNPlanner(net, selection="random")
    with pytest.raises(ValueError, match="selection"):
        VGNPlanner(net, selection="first")


@needs_weights
def test_vgn_best_grasp_lifts_a_simulated_block(sim_single_block) -> None:
    """Physical check of the frames: VGN's top grasp, executed by the lift test, lifts the block
    (seed 2: a 2.5 x 10 x 4 cm box, which cannot be lifted across its 10 cm side)."""
    from bayesgrasp.sim.lift import lift_test

    world, gripper, obs = sim_single_block(2)
    try:
        out = VGNPlanner()(obs)
        assert len(out) >= 1
        result = lift_test(world, gripper, out.best.T_world_grasp, abort_on_contact=False)
        assert result.label, result.reason
        # The same grasp rotated by pi about its approach axis is the same parallel-jaw grasp.
        T = out.best.T_world_grasp @ np.diag([-1.0, -1.0, 1.0, 1.0])
        assert lift_test(world, gripper, T, abort_on_contact=False).label
        # Control: a quarter turn about the approach closes along the box's long side and fails.
        Rz = np.eye(4)
        Rz[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
        assert not lift_test(world, gripper, out.best.T_world_grasp @ Rz, abort_on_contact=False).label
    finally:
        world.close()
