"""Prior-sampling planners: the fingertip-centre convention, uniformity, the occupancy prior on a box, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats

from bayesgrasp.benchmark.planner import Observation, PlannerOutput
from bayesgrasp.benchmark.prior_planner import (
    OccupancyPriorPlanner,
    UniformPriorPlanner,
    grasps_from_h,
)
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW

OFFSET = 0.05  # Panda fingertip centre along the grasp frame's +z


def _fingertips(out: PlannerOutput) -> np.ndarray:
    return np.stack([g.position + OFFSET * g.approach for g in out.grasps])




@pytest.fixture(scope="module")
def network(occupancy_network):
    return occupancy_network


def test_uniform6_fingertip_centre_uniform_in_box_and_orientation_uniform(thin_box_observation):
    out = UniformPriorPlanner(0, dof=6, n_samples=4000)(thin_box_observation)
    assert len(out) == 4000 and out.planning_time_s >= 0
    assert np.allclose(out.scores, 1 / 4000) and all(g.width == pytest.approx(0.08) for g in out.grasps)
    c = _fingertips(out)
    lo, hi = np.asarray(CROP_LOW), np.asarray(CROP_HIGH)
    assert (c >= lo - 1e-9).all() and (c <= hi + 1e-9).all()
    for k in range(3):  # each coordinate of c is uniform on its side of the box
        assert stats.kstest((c[:, k] - lo[k]) / (hi[k] - lo[k]), "uniform").pvalue > 1e-3
    # Uniform on S^3 => the approach axis is uniform on S^2: each component uniform on [-1, 1] (Archimedes).
    z = np.stack([g.approach for g in out.grasps])
    for k in range(3):
        assert stats.kstest((z[:, k] + 1) / 2, "uniform").pvalue > 1e-3
    # ... and the grasp origin sits 5 cm behind the fingertips: not uniform in the crop box.
    x = np.stack([g.position for g in out.grasps])
    assert ((x < lo) | (x > hi)).any()


def test_uniform4_is_top_down_with_uniform_yaw(thin_box_observation):
    out = UniformPriorPlanner(1, dof=4, n_samples=2000)(thin_box_observation)
    approach = np.stack([g.approach for g in out.grasps])
    assert np.allclose(approach, [0, 0, -1], atol=1e-9)
    closing = np.stack([g.closing_axis for g in out.grasps])
    yaw = np.arctan2(closing[:, 1], closing[:, 0])
    assert stats.kstest((yaw + np.pi) / (2 * np.pi), "uniform").pvalue > 1e-3
    x = np.stack([g.position for g in out.grasps])
    assert np.allclose(x[:, 2] - OFFSET, _fingertips(out)[:, 2])  # fingertips 5 cm below the palm centre


def test_same_seed_same_grasps_and_reseed(thin_box_observation):
    a = UniformPriorPlanner(0, n_samples=5)
    first = [g.position for g in a(thin_box_observation).grasps]
    second = [g.position for g in a(thin_box_observation).grasps]
    assert not np.allclose(first, second)  # the generator advances between calls
    a.reseed(0)
    assert np.array_equal(first, [g.position for g in a(thin_box_observation).grasps])
    b = UniformPriorPlanner(0, n_samples=5)
    assert np.array_equal(first, [g.position for g in b(thin_box_observation).grasps])
    c = UniformPriorPlanner(1, n_samples=5)
    assert not np.allclose(first, [g.position for g in c(thin_box_observation).grasps])


def test_occupancy4_puts_the_fingertips_in_the_box(network, thin_box, thin_box_observation, box_distance):
    planner = OccupancyPriorPlanner(0, network=network, dof=4, n_samples=200)
    assert planner.name == "occupancy4"
    out = planner(thin_box_observation)
    assert len(out) == 200
    approach = np.stack([g.approach for g in out.grasps])
    assert np.allclose(approach, [0, 0, -1], atol=1e-9)
    near = box_distance(_fingertips(out), thin_box) < 0.01
    uniform = UniformPriorPlanner(0, dof=4, n_samples=200)(thin_box_observation)
    near_u = box_distance(_fingertips(uniform), thin_box) < 0.01
    assert near.mean() > 0.8 and near_u.mean() < 0.2
    # Same seed, same observation -> same draws (point-cloud resampling included).
    again = OccupancyPriorPlanner(0, network=network, dof=4, n_samples=200)(thin_box_observation)
    assert np.array_equal(_fingertips(out), _fingertips(again))


def test_occupancy6_scores_by_occupancy_sorted(network, thin_box, thin_box_observation, box_distance):
    out = OccupancyPriorPlanner(3, network=network, dof=6, n_samples=50, score="occupancy")(thin_box_observation)
    assert len(out) == 50 and np.all(np.diff(out.scores) <= 0)
    assert (out.scores >= 0).all() and (out.scores <= 1).all() and out.scores[0] > 0.5
    z = np.stack([g.approach for g in out.grasps])
    assert z[:, 2].max() > 0 and z[:, 2].min() < 0  # not top-down
    near = box_distance(_fingertips(out), thin_box) < 0.01
    assert near.mean() > 0.8


def test_occupancy_empty_observation_gives_no_grasp(network):
    obs = Observation(np.full((1, 48, 64), 0.5, np.float32), np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
                      np.eye(4)[None])  # nothing in the workspace
    out = OccupancyPriorPlanner(0, network=network)(obs)
    assert len(out) == 0 and out.best is None


def test_bad_arguments(thin_box_observation):
    with pytest.raises(TypeError, match="seed"):
        UniformPriorPlanner(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="dof"):
        UniformPriorPlanner(0, dof=5)
    with pytest.raises(ValueError, match="n_samples"):
        UniformPriorPlanner(0, n_samples=0)
    with pytest.raises(ValueError, match="score"):
        UniformPriorPlanner(0, score="best")
    with pytest.raises(ValueError, match="low and high"):
        UniformPriorPlanner(0, low=(0.0, 0.0), high=(1.0, 1.0))
    with pytest.raises(TypeError, match="observation"):
        UniformPriorPlanner(0)(np.zeros((4, 4)))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="network"):
        OccupancyPriorPlanner(0, network=object())
    with pytest.raises(ValueError, match="h must"):
        grasps_from_h(torch.zeros(3, 6), [0.5] * 3)
    with pytest.raises(ValueError, match="scores"):
        grasps_from_h(torch.tensor([[0.1, 0.1, 0.1, 1.0, 0.0]]), [0.5, 0.5])


@pytest.mark.slow
def test_occupancy4_clears_objects_in_simulated_rounds(network):
    """Physical outcome: the occupancy prior sample removes objects from packed scenes; the uniform one does not."""
    from bayesgrasp.benchmark.rounds import RoundConfig, run_round

    cfg = RoundConfig(object_set="random_urdfs_test", image_scale=0.5)
    occ = [run_round(OccupancyPriorPlanner(r, network=network), cfg, 0, r)[0] for r in range(4)]
    uni = [run_round(UniformPriorPlanner(r), cfg, 0, r)[0] for r in range(4)]
    assert sum(r.n_successes for r in occ) >= 2
    assert sum(r.n_successes for r in uni) <= sum(r.n_successes for r in occ)
