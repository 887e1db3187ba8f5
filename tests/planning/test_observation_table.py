"""Planning on noisy simulated tables: the table from the observation, nothing to grasp, checked clouds."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
from bayesgrasp.planning import EmptyObservationError, GraspModel, Observation, plan
from bayesgrasp.sim.noise import dex

pytest.importorskip("pybullet")

SEEDS = range(20)


@pytest.fixture(scope="module")
def rendered():
    """Half-resolution GIGA side-view depth of the empty table and of a lone 4 x 4 x 2 cm box (sim)."""
    from bayesgrasp.sim import World
    from bayesgrasp.sim.camera import CameraIntrinsics, render, side_view

    intr, T = CameraIntrinsics.benchmark().scaled(0.5), side_view()
    with World() as world:
        empty = render(world, intr, T).depth
        world.add_box((0.02, 0.02, 0.01), (0.15, 0.15, 0.06), (0.0, 0.0, float(np.sin(0.2)), float(np.cos(0.2))))
        box = render(world, intr, T).depth
    return intr.K, T, empty, box


@pytest.fixture(scope="module")
def model():
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    return GraspModel(occ, grasp_ratio_ensemble(4, 2, seed=0, feature_dim=8, resolution=16, reduced_dim=4, hidden=(16,)),
                      4, n_points=256)


TINY = {"n_prior": 50, "k": 2, "steps": 2, "n_success_samples": 50}


def test_noisy_empty_tables_are_nothing_to_grasp(rendered, model):
    K, T, empty, _ = rendered
    for seed in SEEDS:
        obs = Observation.from_depth(dex(empty, seed), K, T)
        with pytest.raises(EmptyObservationError, match="nothing to grasp") as info:
            obs.point_cloud(256, rng=0)
        assert info.value.reason in ("nothing_to_grasp", "no_points")
        assert len(obs.metadata["table_scale"]) == 1
    # plan() reports it explicitly, the same typed error.
    with pytest.raises(EmptyObservationError, match="nothing to grasp"):
        plan(Observation.from_depth(dex(empty, 4), K, T), model, generator=0, **TINY)


def test_empty_table_with_one_stray_pixel_is_nothing_to_grasp(rendered, model):
    K, T, empty, _ = rendered
    depth = empty.copy()
    v, u = depth.shape[0] // 2, depth.shape[1] // 2  # the view's centre looks at the workspace centre
    depth[v, u] *= 0.85
    obs = Observation.from_depth(depth, K, T)
    with pytest.raises(EmptyObservationError, match="nothing to grasp") as info:
        plan(obs, model, generator=0, **TINY)
    assert info.value.detection is not None and info.value.detection.n_points >= 1


def test_a_lone_low_box_is_always_seen_and_k_is_recovered(rendered):
    K, T, _, box = rendered
    for seed in SEEDS:
        g = np.random.default_rng(seed)
        k = float(g.gamma(1000.0, 0.001))
        # dex with a factor we know: the image times k, then dex's smooth additive part.
        noisy = dex(box * k, g, gamma_shape=1e12, gamma_scale=1e-12)
        obs = Observation.from_depth(noisy, K, T)
        P = obs.point_cloud(256, rng=0)
        assert P.shape == (256, 3)
        assert abs(obs.metadata["table_scale"][0] / k - 1.0) < 0.005
        assert not obs.metadata["table"][0]["fallback"]
        # The box is where it is: its top at 2 cm above the table.
        assert abs(np.quantile(P[:, 2], 0.95) - 0.07) < 0.006


def test_a_lone_low_box_survives_plain_dex_noise(rendered):
    K, T, _, box = rendered
    for seed in SEEDS:
        P = Observation.from_depth(dex(box, seed), K, T).point_cloud(256, rng=0)
        assert np.abs(np.median(P[:, :2], axis=0) - 0.15).max() < 0.03


def test_table_estimation_can_be_turned_off(rendered):
    K, T, _, box = rendered
    obs = Observation.from_depth(box * 0.97, K, T, )
    on = obs.point_cloud(256, rng=0)
    off = Observation.from_depth(box * 0.97, K, T).point_cloud(256, rng=0, estimate_table=False)
    assert abs(np.median(on[:, 2]) - np.median(off[:, 2])) > 0.003  # the known-height cloud sits ~1 cm high
    assert Observation(box[None] * 0.97, K, T, estimate_table=False).point_cloud(256, rng=0).shape == (256, 3)


def test_point_clouds_given_to_plan_are_checked(rendered, model):
    K, T, _, box = rendered
    P = Observation.from_depth(box, K, T).point_cloud(256, rng=0)
    with pytest.raises(ValueError, match="millimetres"):
        plan(P * 1000.0, model, generator=0, **TINY)
    with pytest.raises(ValueError, match=r"outside the workspace.*low=\(-0.1, -0.1, -0.1\)"):
        plan(P + np.array([5.0, 0.0, 0.0], dtype=P.dtype), model, generator=0, **TINY)
    with pytest.raises(TypeError, match="floating"):
        plan(P.astype(np.int32), model, generator=0, **TINY)
    with pytest.raises(ValueError, match="non-finite"):
        plan(np.r_[P, [[np.nan, 0.1, 0.1]]], model, generator=0, **TINY)
    flat = P.copy()
    flat[:, 2] = 0.052  # a table-height cloud: nothing stands on the table
    with pytest.raises(EmptyObservationError, match="nothing to grasp"):
        plan(flat, model, generator=0, **TINY)
    assert len(plan(P, model, generator=0, **TINY).grasps) >= 1
