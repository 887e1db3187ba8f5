"""The benchmark observation under dex noise: the table from the observation, one emptiness decision."""

from __future__ import annotations

import numpy as np
import pytest

from bayesgrasp.benchmark.planner import Observation
from bayesgrasp.planning.observation import Observation as PlanningObservation
from bayesgrasp.sim.noise import dex

pytest.importorskip("pybullet")

SEEDS = range(20)


@pytest.fixture(scope="module")
def rendered():
    """Half-resolution side-view depth (sim) of the empty table and of a lone 5 x 3 x 2 cm box."""
    from bayesgrasp.sim import World
    from bayesgrasp.sim.camera import CameraIntrinsics, render, side_view

    intr, T = CameraIntrinsics.benchmark().scaled(0.5), side_view()
    with World() as world:
        empty = render(world, intr, T).depth
        world.add_box((0.025, 0.015, 0.01), (0.12, 0.17, 0.06))
        box = render(world, intr, T).depth
    return intr.K, T, empty, box


def test_noisy_empty_table_is_empty_and_a_low_box_is_not(rendered):
    K, T, empty, box = rendered
    for seed in SEEDS:
        e = Observation(dex(empty, seed)[None], K, T[None])
        assert e.is_empty(), e.detect_objects().describe()
        assert e.is_empty(10)  # RoundConfig.min_points
        b = Observation(dex(box, seed)[None], K, T[None])
        assert not b.is_empty(), b.detect_objects().describe()
        pts, nrm = b.points_with_normals()
        assert pts.shape == nrm.shape and pts.shape[0] > 0
        assert abs(np.median(pts[:, 2]) - 0.065) < 0.008  # the box's points, not the table's


def test_scale_factors_are_recorded_and_match_the_planning_decision(rendered):
    K, T, empty, box = rendered
    g = np.random.default_rng(7)
    k = float(g.gamma(1000.0, 0.001))
    noisy = dex(box * k, g, gamma_shape=1e12, gamma_scale=1e-12)
    obs = Observation(noisy[None], K, T[None])
    assert not obs.is_empty()
    assert abs(obs.metadata["table_scale"][0] / k - 1.0) < 0.005
    plan_obs = PlanningObservation(noisy[None], K, T[None])
    assert PlanningObservation is Observation  # one observation type
    assert plan_obs.detect_objects() == obs.detect_objects()


def test_known_table_mode_and_tsdf_stay_raw(rendered):
    K, T, empty, box = rendered
    obs = Observation((box * 0.96)[None], K, T[None], estimate_table=False)
    obs.points_with_normals()
    assert obs.metadata["table_scale"] == [1.0] and obs.metadata["table"][0]["reason"] == "disabled"
    fitted = Observation((box * 0.96)[None], K, T[None])
    # VGN's TSDF is fused from the raw depth either way.
    assert np.array_equal(fitted.tsdf().tsdf.numpy(), obs.tsdf().tsdf.numpy())


def test_map_planner_returns_no_grasp_on_a_noisy_empty_table(rendered):
    from bayesgrasp.benchmark.map_planner import MAPPlanner
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
    from bayesgrasp.planning.posterior import GraspModel

    K, T, empty, _ = rendered
    occ = ConvOccupancyNetwork(feature_dim=8, resolution=16, hidden=8, unet_channels=(8, 8), decoder_hidden=8, init_seed=0)
    model = GraspModel(occ, grasp_ratio_ensemble(4, 2, seed=0, feature_dim=8, resolution=16, reduced_dim=4, hidden=(16,)),
                       4, n_points=256)
    planner = MAPPlanner(model, seed=0, n_prior=50, k=2, steps=2, n_success_samples=50)
    for seed in (4, 5, 9):  # k < 1: the known-height pipeline kept ~30 000 table points here
        out = planner(Observation(dex(empty, seed)[None], K, T[None]))
        assert len(out) == 0 and planner.last_plan is None
