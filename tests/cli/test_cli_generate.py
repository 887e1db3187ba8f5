"""``bayesgrasp generate``: SIGKILL mid-run, resume with the same command, byte-identical arrays."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bayesgrasp.cli import build_parser, main
from bayesgrasp.data.generation import load_config
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.data.storage import read_shard

N_SCENES, GRASPS = 8, 6


def _command(config: Path, out: Path, workers: int) -> list[str]:
    return [sys.executable, "-m", "bayesgrasp.cli", "generate", "--config", str(config), "--out", str(out),
            "--scenes", str(N_SCENES), "--grasps-per-scene", str(GRASPS), "--workers", str(workers),
            "--shard-size", "1", "--seed-offset", "100", "--no-progress"]


def _listed(out: Path) -> int:
    try:
        return len(json.loads((out / "manifest.json").read_text())["shards"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def test_generate_is_listed_in_help() -> None:
    assert "generate" in build_parser().format_help()


def test_bad_config_is_a_clear_error(tmp_path, capsys) -> None:
    code = main(["generate", "--config", "no_such_config", "--out", str(tmp_path), "--scenes", "1",
                 "--grasps-per-scene", "1"])
    assert code == 2
    assert "config must be one of" in capsys.readouterr().err


def _kill_resume_compare(tmp_path: Path, workers: int, tiny: dict) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny))
    ref = tmp_path / "ref"
    run_generation(load_config(config), ref, n_scenes=N_SCENES, grasps_per_scene=GRASPS, shard_size=1,
                   seed_offset=100)

    out = tmp_path / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_command(config, out, workers), env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        while _listed(out) < 1:
            assert proc.poll() is None, "generation ended before it could be killed"
            assert time.monotonic() < deadline, "no shard finished within 180 s"
            time.sleep(0.02)
    finally:
        # A real SIGKILL of the driver and its spawned workers (one process group).
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = _listed(out)
    assert 1 <= done < N_SCENES, f"kill came too late to test resumption ({done} shards done)"

    resumed = subprocess.run(_command(config, out, workers), env=env, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{done} already complete" in resumed.stdout or "already complete" in resumed.stdout
    assert "grasps/s" in resumed.stdout and "failure reasons" in resumed.stdout
    assert not list(out.glob("*.tmp"))

    m_ref = json.loads((ref / "manifest.json").read_text())
    m_out = json.loads((out / "manifest.json").read_text())
    assert sorted(m_ref["shards"]) == sorted(m_out["shards"]) and len(m_out["shards"]) == N_SCENES
    for name, rec in m_ref["shards"].items():
        assert m_out["shards"][name]["checksum"] == rec["checksum"], name
        a, b = read_shard(ref / name), read_shard(out / name)
        for k in a.arrays:
            x, y = np.ascontiguousarray(a.arrays[k]), np.ascontiguousarray(b.arrays[k])
            assert x.dtype == y.dtype and x.shape == y.shape, (name, k)
            if x.dtype.kind == "O":
                assert x.tolist() == y.tolist(), (name, k)
            else:
                assert x.tobytes() == y.tobytes(), (name, k)


def test_sigkill_mid_run_then_resume_equals_an_uninterrupted_run(tmp_path, tiny_generation_config) -> None:
    # One worker: the CLI process is the worker that dies.
    _kill_resume_compare(tmp_path, workers=1, tiny=tiny_generation_config)


@pytest.mark.slow
def test_sigkill_of_a_two_worker_pool_then_resume(tmp_path, tiny_generation_config) -> None:
    # The driver and both spawned workers die together (one process group).
    _kill_resume_compare(tmp_path, workers=2, tiny=tiny_generation_config)


def test_set_overrides_parse_nested_json_and_refuse_garbage() -> None:
    from bayesgrasp.cli.generate import parse_overrides

    assert parse_overrides(["lift.fast=true", "lift.finger_force=[15, 25]", "scene.n_objects=3"]) == {
        "lift": {"fast": True, "finger_force": [15, 25]}, "scene": {"n_objects": 3}}
    for bad in ("lift.fast", "=1", "lift..fast=1", "lift.fast=tru"):
        with pytest.raises(ValueError, match="--set"):
            parse_overrides([bad])


def test_set_and_posterior_of_reach_the_dataset_config(tmp_path, capsys) -> None:
    from bayesgrasp.cli.generate import posterior_config
    from importlib import resources

    from bayesgrasp.planning.proposals import PROPOSAL_BUILDERS

    cfg = load_config("grasp4_vgn_packed", {"lift": {"fast": True}}, builders=PROPOSAL_BUILDERS)
    out = posterior_config(cfg, "default", 0.3, 256, 512)
    comps = out["proposal"]["components"]
    assert out["proposal"]["weights"] == [0.3, 0.7] and comps[0]["type"] == "occupancy_prior"
    post = comps[1]
    assert post["type"] == "posterior" and post["n_candidates"] == 256 and post["n_normalizer"] == 512
    assert post["model"] == str((resources.files("bayesgrasp.models") / "grasp4_r9"))
    assert out["lift"]["fast"] is True
    code = main(["generate", "--config", "grasp4_vgn_packed", "--out", str(tmp_path / "d"), "--scenes", "1",
                 "--grasps-per-scene", "1", "--set", "lift.fst=true"])
    assert code == 2 and "lift has unknown keys" in capsys.readouterr().err


def test_prior_sampler_reaches_every_prior_drawing_component():
    from bayesgrasp.cli.generate import with_prior_sampler
    from bayesgrasp.planning.proposals import build_proposal

    spec = {"type": "mixture", "weights": [0.5, 0.5], "components": [
        {"type": "occupancy_prior", "dof": 6}, {"type": "uniform", "dof": 6}]}
    out = with_prior_sampler(spec, "envelope")
    assert out["components"][0]["prior_sampler"] == "envelope"
    assert "prior_sampler" not in out["components"][1]
    assert "prior_sampler" not in spec["components"][0]  # the input is left alone
    assert build_proposal(out["components"][0]).prior_sampler == "envelope"
    with pytest.raises(ValueError, match="prior_sampler"):
        build_proposal({"type": "occupancy_prior", "dof": 6, "prior_sampler": "hmc"})
