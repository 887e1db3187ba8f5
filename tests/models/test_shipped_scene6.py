"""The shipped Ch. 8 planner: pinned, small, and it plans from depth views through ``plan()``."""

import json
import shutil

import numpy as np
import pytest
import torch

from bayesgrasp import models
from bayesgrasp.models import checkpoint
from bayesgrasp.models.checkpoint import CheckpointError
from bayesgrasp.planning import Observation, plan
from bayesgrasp.planning.scene6 import Scene6Model, Scene6Plan, grasp_frame


def test_shipped_scene6_model_is_pinned_small_and_an_edited_copy_is_refused(tmp_path):
    model = models.load_default_scene6_model()
    assert isinstance(model, Scene6Model) and not model.training
    assert (model.kappa, model.n_prior, model.steps, model.n_starts) == (8.0, 1000, 300, 4)
    assert len(model.ensemble.members) == 4 and model.ensemble.combine == "mean_ratio"
    assert (models.MODELS_DIR / "scene6_default.pt").stat().st_size < 2_000_000
    meta = checkpoint.read_metadata(models.DEFAULT_SCENE6_STEM)
    assert meta["checksum"] == models.SHIPPED_CHECKSUMS["scene6_default"]
    for ext in (".pt", ".json"):
        shutil.copy(models.MODELS_DIR / f"scene6_default{ext}", tmp_path / f"s6{ext}")
    js = tmp_path / "s6.json"
    meta = json.loads(js.read_text())
    meta["config"]["kappa"] = 30.0
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="config.kappa"):
        checkpoint.load(tmp_path / "s6")


def test_shipped_planner_plans_inside_the_object_box_in_the_world_frame():
    from bayesgrasp.experiments.ch8.scene import open_scene
    from bayesgrasp.sim import get_object_set

    model = models.load_default_scene6_model()
    objects = get_object_set("vgn_packed_test")
    from bayesgrasp.planning.scene6 import observe_tsdf

    with open_scene(2_000_003, objects, 4, 0.25) as scene:  # an unseen object, an evaluation seed
        obs = Observation(scene.observation.depth, scene.observation.K, scene.observation.T_world_camera)
        out = plan(obs, model, generator=0, n_prior=300, steps=30)
        assert isinstance(out, Scene6Plan) and len(out.grasps) == 4  # the plan and its 3 replans
        g = out.grasps[0]
        assert np.all(g.position >= out.box_low - 1e-6) and np.all(g.position <= out.box_high + 1e-6)
        assert np.allclose(out.box_low, scene.box_low) and np.allclose(out.box_high, scene.box_high)
        assert np.allclose(g.T_world_grasp, grasp_frame(g.h)) and np.isclose(np.linalg.det(g.T_world_grasp[:3, :3]), 1.0)
        # Every grasp reports the calibrated p(S=1 | h, V) of the members' mean, and the members' spread.
        with torch.no_grad():
            sp = model.success_probability(torch.stack([x.h for x in out.grasps]),
                                           model.ensemble.embed_x(observe_tsdf(obs)[2]))
        for i, x in enumerate(out.grasps):
            assert 0.0 <= x.success_probability <= 1.0 and x.success_probability_spread >= 0.0
            assert np.isclose(x.success_probability, model.calibrator(x.success_probability_raw), atol=1e-6)
            assert np.isclose(x.success_probability, float(sp.calibrated[i]), atol=1e-5)
            assert np.isclose(x.success_probability_spread, float(sp.spread[i]), atol=1e-5)
        values = [x.log_posterior for x in out.grasps]
        assert values == sorted(values, reverse=True)
        # A MAP: no prior sample scores higher (the prior is the one the plan reports).
        from bayesgrasp.planning.scene6 import observe_tsdf, scene_prior

        prior = scene_prior(out.box_low, out.box_high, model.kappa)
        f = model.log_ratio_fn(observe_tsdf(obs)[2])
        xq = prior.sample((300,), generator=torch.Generator().manual_seed(99))
        with torch.no_grad():
            assert g.log_posterior >= float((f(xq) + prior.log_prob(xq)).max()) - 1e-4
    # A workspace frame moved in the world moves the grasp with it.
    T_ww = np.eye(4)
    T_ww[:3, 3] = [1.0, -2.0, 0.5]
    moved = Observation(obs.depth, obs.K, np.einsum("ij,vjk->vik", T_ww, obs.T_world_camera), T_world_workspace=T_ww)
    g2 = plan(moved, model, generator=0, n_prior=300, steps=30).grasps[0]
    assert np.allclose(g2.T_world_grasp, T_ww @ g.T_world_grasp, atol=1e-4)


def test_shipped_scene6_model_carries_an_isotonic_calibrator_and_nothing_else_changed():
    from bayesgrasp.inference.calibration import IsotonicCalibrator

    model = models.load_default_scene6_model()
    assert isinstance(model.calibrator, IsotonicCalibrator) and model.calibrator.n_fit > 1000
    p = np.linspace(0.0, 1.0, 101)
    q = model.calibrator(p)
    assert np.all((q >= 0) & (q <= 1)) and np.all(np.diff(q) >= -1e-12)
    # Without its calibrator the JSON is the uncalibrated model's (issue 15 added that field only).
    meta = checkpoint.read_metadata(models.DEFAULT_SCENE6_STEM)
    del meta["config"]["calibrator"]
    assert checkpoint.content_checksum(meta) == "09e1b94edc350dddb4177a42168b3303eaefb90f499183b01f16074c613fb9da"
    # Without a calibrator the model reports the raw number.
    model.calibrator = None
    h = torch.tensor([[0.15, 0.15, 0.06, 1.0, 0.0, 0.0, 0.0]])
    x = torch.cat([torch.zeros(40 ** 3), torch.tensor([0.15, 0.15, 0.05, 0.0])])
    with torch.no_grad():
        sp = model.success_probability(h, model.ensemble.embed_x(x))
    assert torch.equal(sp.calibrated, sp.raw) and 0.0 <= float(sp.raw) <= 1.0
