"""The three-finger planner through ``plan()``: the Observation API, the training camera, CG per type."""

import math

import numpy as np
import pytest
import torch

from bayesgrasp.models import checkpoint
from bayesgrasp.models.registry import CHECKPOINTABLE
from bayesgrasp.nre.multifinger import ImageRatio, SuccessRatio
from bayesgrasp.planning import Observation, plan
from bayesgrasp.planning.multifinger import (
    HandObjective,
    HandPlan,
    MultiFingerModel,
    optimise_hands,
    plan_multifinger,
    pose_prior,
)
from bayesgrasp.sim.camera import CameraIntrinsics, side_view

LOW, HIGH = [0.10, 0.10, 0.10], [0.20, 0.20, 0.22]
K80 = CameraIntrinsics.benchmark().scaled(0.125)


def _model():
    return MultiFingerModel(SuccessRatio(LOW, HIGH, base_rate=0.04, seed=0), ImageRatio(LOW, HIGH, seed=1), LOW,
                            HIGH, 30.0, K80.K, side_view(), n_prior=100, cg_steps=5)


def _observation(scale=0.125, T=None):
    K = CameraIntrinsics.benchmark().scaled(scale)
    h, w = K.shape
    depth = np.full((h, w), 0.6, np.float32)
    depth[: h // 3] = 0.0  # missing pixels
    return Observation(depth, K.K, side_view() if T is None else T)


def test_plan_dispatches_to_the_three_finger_planner_and_round_trips_the_checkpoint(tmp_path):
    model = _model()
    out = plan(_observation(), model, generator=0)
    assert isinstance(out, HandPlan) and len(out.grasps) == 1
    g = out.grasps[0]
    assert g.grasp_type in ("basic", "wide", "pinch") and out.type_values[g.grasp_type] == max(out.type_values.values())
    assert g.log_posterior == pytest.approx(max(out.type_values.values()), abs=1e-4)
    assert np.all(g.position >= np.array(LOW)) and np.all(g.position <= np.array(HIGH))
    R = g.T_world_grasp[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.allclose(g.T_world_grasp[:3, 3], g.position)
    assert 0.0 < g.success_probability < 1.0
    # Same seed, same plan; the checkpoint rebuilds the same planner.
    again = plan_multifinger(_observation(), model, generator=0)
    assert torch.equal(again.grasps[0].h, g.h)
    checkpoint.save(model, tmp_path / "tf")
    back = checkpoint.load(tmp_path / "tf")
    assert torch.equal(plan(_observation(), back, generator=0).grasps[0].h, g.h)
    assert CHECKPOINTABLE["MultiFingerModel"] == "bayesgrasp.planning.multifinger:MultiFingerModel"
    # A full-resolution image of the same camera is subsampled to the model's pixels.
    full = plan(_observation(scale=1.0), model, generator=0)
    assert torch.equal(full.grasps[0].h, g.h)


def test_other_cameras_are_refused_with_the_view_named():
    model = _model()
    T = side_view().copy()
    T[0, 3] += 0.05
    with pytest.raises(ValueError, match="0.050 m .* trained with"):
        plan(_observation(T=T), model, generator=0)
    two = Observation(np.full((2, 60, 80), 0.6, np.float32), K80.K, np.stack([side_view()] * 2))
    with pytest.raises(ValueError, match="one depth view"):
        plan(two, model, generator=0)
    odd = Observation(np.full((50, 80), 0.6, np.float32), K80.K, side_view())
    with pytest.raises(ValueError, match="integer multiple"):
        plan(odd, model, generator=0)
    with pytest.raises(TypeError, match="MultiFingerModel"):
        plan_multifinger(_observation(), SuccessRatio(LOW, HIGH), generator=0)


def test_cg_per_type_never_loses_and_finds_a_known_optimum():
    prior = pose_prior(LOW, HIGH, 30.0)
    target = torch.tensor([0.13, 0.17, 0.15])

    def bowl(h):  # maximal at x = target for type "wide" (1), lower for the others
        return -200.0 * ((h[..., :3] - target) ** 2).sum(-1) - 0.5 * (h[..., 7] - 1.0).abs()

    objs = [HandObjective(bowl, use_prior=False), HandObjective(bowl, use_prior=True)]
    start = optimise_hands(objs, prior, n_prior=50, cg_steps=0, generators=[3, 4])
    end = optimise_hands(objs, prior, n_prior=50, cg_steps=30, generators=[3, 4])
    for a, b in zip(start, end):
        assert all(y >= x - 1e-6 for x, y in zip(a.type_values, b.type_values))
        assert int(b.h[7]) == 1
    mle = end[0]
    assert float((mle.h[:3] - target).norm()) < 2e-3  # the MLE finds the bowl's bottom
    assert mle.value > start[0].value + 1e-3
    assert math.isclose(float(mle.h[3:7].norm()), 1.0, abs_tol=1e-5)
    with pytest.raises(ValueError, match="one generator per objective"):
        optimise_hands(objs, prior, generators=[0])
