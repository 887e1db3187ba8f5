"""The shipped three-finger planner: pinned, and it plans from a depth image through ``plan()``."""

import json
import shutil

import numpy as np
import pytest
import torch

from bayesgrasp import models
from bayesgrasp.models import checkpoint
from bayesgrasp.models.checkpoint import CheckpointError
from bayesgrasp.planning import Observation, plan
from bayesgrasp.planning.multifinger import MultiFingerModel


def test_shipped_three_finger_model_is_pinned_and_an_edited_copy_is_refused(tmp_path):
    model = models.load_default_three_finger_model()
    assert isinstance(model, MultiFingerModel) and not model.training
    assert (model.kappa, model.n_prior, model.cg_steps) == (30.0, 1000, 20)
    meta = checkpoint.read_metadata(models.DEFAULT_THREE_FINGER_STEM)
    assert meta["checksum"] == models.SHIPPED_CHECKSUMS["three_finger_default"]
    for ext in (".pt", ".json"):
        shutil.copy(models.MODELS_DIR / f"three_finger_default{ext}", tmp_path / f"tf{ext}")
    js = tmp_path / "tf.json"
    meta = json.loads(js.read_text())
    meta["config"]["kappa"] = 5.0
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="config.kappa"):
        checkpoint.load(tmp_path / "tf")


def test_shipped_planner_grasps_unseen_objects_from_one_depth_image():
    from bayesgrasp.experiments.ch7.scene import lift_hand, open_scene
    from bayesgrasp.sim import get_object_set

    model = models.load_default_three_finger_model()
    objects = get_object_set("vgn_packed_test")
    labels = []
    for i in (1, 2, 3, 4):  # unseen objects, scene seeds outside the training range (evaluation scenes)
        with open_scene(2_000_000 + i, objects, 0.125) as scene:
            obs = Observation(scene.depth, scene.K, scene.T_world_camera)
            out = plan(obs, model, generator=i, n_prior=300, cg_steps=20)
            g = out.grasps[0]
            lo, hi = scene.world.get_aabb(scene.world.bodies[0])
            # The image factor puts the hand over the object it sees (the prior's box is 10 x 10 cm).
            assert np.all(g.position[:2] > lo[:2] - 0.02) and np.all(g.position[:2] < hi[:2] + 0.02), i
            labels.append(lift_hand(scene, g.h.numpy())[0])
            # A MAP: no prior sample of this observation scores higher.
            prior = model.prior()
            xq = prior.sample((300,), generator=torch.Generator().manual_seed(99))
            f = model.log_ratio_fn(model.image_from(obs))
            with torch.no_grad():
                best = max(float((f(torch.cat([xq, torch.full((300, 1), float(t))], -1)) + prior.log_prob(xq)).max())
                           for t in range(3))
            assert g.log_posterior >= best - 1e-4
    assert sum(labels) >= 3, labels  # measured: 4 of 4 with the shipped weights
