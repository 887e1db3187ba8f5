"""``bayesgrasp demo``: scene -> view -> plan -> lift test -> figures, with an untrained GraspModel.

The shipped trained model does not exist in every build, so these tests save a
small untrained model; the pipeline is the real one (simulator, renderer,
occupancy network, planner, HMC, lift test, matplotlib), only with small
planner settings.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from bayesgrasp.cli import main
from bayesgrasp.cli.demo import load_model, run_demo

#: Small planner settings: the demo's pipeline, a fraction of the default work.
FAST = {"n_prior": 200, "k": 4, "steps": 10, "n_success_samples": 200, "hmc_burn_in": 5, "hmc_leapfrog": 5}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _save_model(path, dof):
    from bayesgrasp.models import load_default_occupancy
    from bayesgrasp.models import checkpoint
    from bayesgrasp.nre.grasp_estimators import grasp_ratio_ensemble
    from bayesgrasp.planning.posterior import GraspModel

    model = GraspModel(load_default_occupancy(), grasp_ratio_ensemble(dof, 2, hidden=(32,)), dof)
    checkpoint.save(model, path)
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    return {dof: _save_model(root / f"grasp{dof}", dof) for dof in (4, 6)}


@pytest.fixture(scope="module")
def demo4(models, tmp_path_factory):
    out = tmp_path_factory.mktemp("demo4")
    torch.set_num_threads(1)
    return run_demo(scene="packed", seed=0, dof=4, model=models[4], out=out, n_samples=20,
                    noise="dex", plan_seed=0, plan_options=FAST), out


def _check_png(path):
    import matplotlib.image

    assert path.is_file() and path.read_bytes()[:8] == PNG_MAGIC
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
    assert np.ptp(img[..., :3]) > 0.3  # a picture, not a blank canvas


def test_run_demo_writes_result_and_figures(demo4, models):
    result, out = demo4
    on_disk = json.loads((out / "result.json").read_text())
    assert on_disk == result
    for key in ("seed", "dof", "outcome", "reason", "timing", "p_success", "pose", "model", "scene_seed"):
        assert key in result
    assert result["seed"] == 0 and result["dof"] == 4 and result["scene"] == "packed"
    assert result["outcome"] == ("success" if result["success"] else "failure")
    from bayesgrasp.sim.lift import REASONS

    assert result["reason"] in REASONS + ("object_not_held",)
    assert (result["reason"] == "success") == result["success"]
    assert 1 <= result["n_objects"] <= 5 and result["n_posterior_samples"] == 20
    # Planning time: every stage is timed and the stages add up to at most the total.
    timing = result["timing"]
    assert {"posterior", "success_rate", "init", "optimise", "imh", "total"} <= set(timing)
    assert result["posterior_sampler"] == "imh" and 0 <= result["sampler_acceptance"] <= 1
    assert result["effective_sample_size"] is None or result["effective_sample_size"] > 0
    assert all(v >= 0 for v in timing.values())
    assert sum(v for k, v in timing.items() if k != "total") <= timing["total"] + 1e-6
    assert result["p_success"] is None or 0.0 <= result["p_success"] <= 1.0
    # The pose: a rigid transform whose quaternion is the recorded one; 4-DoF grasps approach top-down.
    from bayesgrasp.geometry.rotations import (
        quat_xyzw_to_matrix,
        s1_to_top_down_quat_xyzw,
    )

    T = np.array(result["pose"]["T_world_grasp"])
    q = np.array(result["pose"]["quat_xyzw"])
    assert np.allclose(T[:3, 3], result["pose"]["position"]) and abs(np.linalg.norm(q) - 1) < 1e-9
    assert np.allclose(quat_xyzw_to_matrix(torch.as_tensor(q)).numpy(), T[:3, :3], atol=1e-9)
    assert np.allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-9)
    h = np.array(result["h"])
    q_h = s1_to_top_down_quat_xyzw(torch.as_tensor(h[3:5])).numpy()
    assert min(np.abs(q_h - q).max(), np.abs(q_h + q).max()) < 1e-9
    assert 0.0 <= T[0, 3] <= 0.3 and 0.0 <= T[1, 3] <= 0.3
    # Provenance: the sha256 of the weights that were loaded.
    pt = models[4].with_name(models[4].name + ".pt")
    assert result["model"]["sha256"] == hashlib.sha256(pt.read_bytes()).hexdigest()
    for name in ("scene", "posterior"):
        _check_png(out / f"{name}.png")
    assert json.loads((out / "scene.json").read_text())["seed"] == result["scene_seed"]


def test_outcome_agrees_with_an_independent_lift_test_and_reruns_are_identical(demo4, models, tmp_path):
    from bayesgrasp.sim import World, generate_scene, get_object_set
    from bayesgrasp.sim.gripper import Gripper, PandaHand
    from bayesgrasp.sim.lift import lift_test

    result, _ = demo4
    T = np.array(result["pose"]["T_world_grasp"])
    with World() as world:
        record = generate_scene("packed", result["scene_seed"], get_object_set(result["objects"]), mode="eval",
                                world=world)
        gripper = Gripper(world, PandaHand())
        lift = lift_test(world, gripper, T, finger_force=record.finger_torque, abort_on_contact=False,
                         restore=False)
        held = bool(lift.label) and lift.object_id in world.bodies
    assert held == result["success"]
    assert lift.reason == result["reason"] or (result["reason"] == "object_not_held" and lift.reason == "success")

    again = run_demo(scene="packed", seed=0, dof=4, model=models[4], out=tmp_path, n_samples=20, noise="dex",
                     plan_seed=0, plan_options=FAST)
    assert again["pose"] == result["pose"] and again["h"] == result["h"]
    assert (again["success"], again["reason"]) == (result["success"], result["reason"])
    assert again["p_success"] == result["p_success"]


def test_cli_demo_6dof_prints_summary_and_writes_files(models, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["demo", "--scene", "single", "--seed", "1", "--dof", "6", "--model", str(models[6]),
               "--samples", "8", "--noise", "none", "--out", str(out), "--plan-options", json.dumps(FAST)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "outcome:" in text and "planning time:" in text and "p(S=1 | h, obs)" in text
    for name in ("scene.png", "posterior.png", "result.json"):
        assert str(out / name) in text
    result = json.loads((out / "result.json").read_text())
    assert result["dof"] == 6 and result["n_objects"] == 1 and result["noise_seed"] is None
    assert len(result["h"]) == 7 and result["n_posterior_samples"] == 8
    _check_png(out / "posterior.png")


def test_cli_demo_without_samples_skips_the_posterior_figure(models, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["demo", "--scene", "single", "--dof", "4", "--model", str(models[4]), "--samples", "0", "--noise", "none",
               "--out", str(out), "--plan-options", json.dumps(FAST)])
    assert rc == 0
    assert "no posterior.png" in capsys.readouterr().out
    assert (out / "scene.png").is_file() and not (out / "posterior.png").exists()
    timing = json.loads((out / "result.json").read_text())["timing"]
    assert "hmc" not in timing and "imh" not in timing


def test_cli_demo_rejects_bad_input(models, tmp_path, capsys):
    missing = tmp_path / "nowhere" / "model"
    assert main(["demo", "--model", str(missing), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and str(missing) in err
    assert not (tmp_path / "o").exists()  # nothing is written before the model loads
    assert main(["demo", "--model", str(models[4]), "--dof", "6", "--out", str(tmp_path / "o")]) == 2
    assert "--dof 4" in capsys.readouterr().err
    assert main(["demo", "--model", str(models[4]), "--out", str(tmp_path / "o")]) == 2  # the default --dof is 6
    assert "--dof 4" in capsys.readouterr().err
    assert main(["demo", "--dof", "4", "--model", str(models[4]), "--plan-options", "{bad", "--out", str(tmp_path / "o")]) == 2
    assert "--plan-options" in capsys.readouterr().err
    assert main(["demo", "--dof", "4", "--model", str(models[4]), "--threads", "0"]) == 2
    for bad in (["--dof", "5"], ["--scene", "heap"], ["--noise", "kinect"]):
        with pytest.raises(SystemExit):
            main(["demo", *bad])
    with pytest.raises(ValueError, match="n_posterior_samples"):
        run_demo(dof=4, model=models[4], out=tmp_path / "o", plan_options={"n_posterior_samples": 3})


def test_the_readme_demo_runs_on_the_shipped_model(tmp_path, capsys):
    """``bayesgrasp demo`` as the README's first command runs it (default model and plan settings)."""
    from bayesgrasp.models import DEFAULT_GRASP_SHA256

    if 6 not in DEFAULT_GRASP_SHA256:
        pytest.skip("this build ships no trained 6-DoF grasp model")
    assert main(["demo", "--out", str(tmp_path / "o"), "--samples", "40"]) == 0
    result = json.loads((tmp_path / "o" / "result.json").read_text())
    assert result["model"]["sha256"] == DEFAULT_GRASP_SHA256[6] and result["dof"] == 6
    assert result["outcome"] in ("success", "failure") and 0.0 <= result["p_success"] <= 1.0
    for name in ("scene", "posterior"):
        _check_png(tmp_path / "o" / f"{name}.png")
    assert "outcome:" in capsys.readouterr().out


def test_missing_default_model_is_a_clear_error(tmp_path, capsys):
    from bayesgrasp.models import DEFAULT_GRASP_SHA256, default_grasp_stem

    stem = default_grasp_stem(6)
    if stem.with_name(stem.name + ".pt").is_file() and 6 in DEFAULT_GRASP_SHA256:
        pytest.skip("this build ships the trained 6-DoF grasp model")
    with pytest.raises(FileNotFoundError, match="--model"):
        load_model(None, 6)
    assert main(["demo", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "no shipped 6-DoF grasp model" in err and "--model STEM" in err


def test_demo_is_listed_in_help(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "demo" in capsys.readouterr().out
