"""The shipped grasp models: checksums, and physical outcomes of their plans (issue 6's acceptance tests)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from bayesgrasp import models
from bayesgrasp.models.checkpoint import CheckpointError
from bayesgrasp.planning import Observation, plan

pytest.importorskip("pybullet")

BOX_CENTRE, BOX_HALF = (0.15, 0.15, 0.075), (0.02, 0.03, 0.025)  # 4 x 6 x 5 cm on the table (z = 0.05)


@pytest.fixture(scope="module", params=[4, 6])
def model(request):
    return models.load_default_grasp_model(request.param)


def test_shipped_models_match_their_pinned_checksums(tmp_path, monkeypatch):
    for dof in (4, 6):
        m = models.load_default_grasp_model(dof)
        assert m.dof == dof and not m.training
        # the 6-DoF default is the product of two five-member models (docs/BENCHMARKS.md 11.20)
        assert len(m.ratio.members) == {4: 5, 6: 10}[dof]
    # A replaced file is caught, whatever its JSON says.
    stem = tmp_path / "grasp4_default"
    for ext in (".pt", ".json"):
        shutil.copy(models.default_grasp_stem(4).with_suffix(ext), stem.with_suffix(ext))
    monkeypatch.setattr(models, "MODELS_DIR", tmp_path)
    monkeypatch.setattr(models, "default_grasp_stem", lambda dof: tmp_path / f"grasp{dof}_default")
    data = bytearray(stem.with_suffix(".pt").read_bytes())
    data[-10] ^= 0xFF
    stem.with_suffix(".pt").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="sha256"):
        models.load_default_grasp_model(4)


def _box_world():
    from bayesgrasp.sim.world import World

    world = World()
    world.add_box(BOX_HALF, BOX_CENTRE, mass=0.1, role="object")
    world.settle()
    return world


def test_plan_on_a_single_box_straddles_it_and_lifts_it(model):
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test

    with _box_world() as world:
        obs = Observation.from_world(world)
        result = plan(obs, model, generator=0)
        best = result.best
        assert best.log_posterior >= float(result.prior_values.max()) - 1e-5  # MAP >= every initial sample
        T = best.T_world_grasp
        # The box centre in the grasp frame: between the fingers (|y| < half the 8 cm opening),
        # within the finger depth along the approach and across the pads' width.
        c = np.linalg.inv(T) @ np.array([*BOX_CENTRE, 1.0])
        assert abs(c[1]) < 0.04 and 0.0 < c[2] < 0.09 and abs(c[0]) < 0.03, c
        outcome = lift_test(world, Gripper(world, PandaHand()), T)
    assert outcome.label == 1, outcome.reason


def test_posterior_samples_concentrate_on_the_objects(model):
    from bayesgrasp.benchmark.rounds import RoundConfig, observe
    from bayesgrasp.distributions.occupancy_prior import grasp_point
    from bayesgrasp.sim import World, generate_scene, get_object_set

    with World() as world:
        generate_scene("packed", 5_100_000, get_object_set("random_urdfs_test"), mode="eval", world=world)
        import pybullet as pb

        boxes = [pb.getAABB(b, physicsClientId=world.client) for b in world.bodies]
        bench_obs = observe(world, RoundConfig(noise="dex"), 0)
    obs = bench_obs  # the benchmark renders the one Observation type
    result = plan(obs, model, generator=1, n_posterior_samples=200, hmc_burn_in=50)
    c = grasp_point(result.samples.to(torch.float64), model.fingertip_offset).numpy()
    inside = np.zeros(len(c), bool)
    for lo, hi in boxes:
        inside |= np.all((c >= np.asarray(lo) - 0.01) & (c <= np.asarray(hi) + 0.01), axis=1)
    assert inside.mean() > 0.5, inside.mean()
