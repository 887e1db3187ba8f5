"""``bayesgrasp generate`` into an existing folder: growing, shrinking, and a folder another run holds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from bayesgrasp.cli import main
from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.data.generation import shard_name
from bayesgrasp.data.lock import FolderLock



def _args(config: Path, out: Path, scenes: int) -> list[str]:
    # Default --shard-size (16): the first run leaves one short shard, as in the reproduction.
    return ["generate", "--config", str(config), "--out", str(out), "--scenes", str(scenes),
            "--grasps-per-scene", "3", "--workers", "1", "--no-progress"]


def test_growing_then_shrinking_through_the_cli(tmp_path, capsys, tiny_generation_config) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_generation_config))
    out = tmp_path / "ov"
    assert main(_args(config, out, 4)) == 0
    capsys.readouterr()
    assert main(_args(config, out, 8)) == 0
    printed = capsys.readouterr().out
    assert "2 shards (1 generated, 1 already complete)" in printed
    assert "scenes 8, grasps 24" in printed and "this run: 12 grasps" in printed
    assert sorted(p.name for p in out.glob("*.h5")) == [shard_name(0, 4), shard_name(4, 8)]
    assert GraspDataset(out).scene_seeds.tolist() == list(range(8))
    # Shrinking is refused with the way out; nothing is deleted.
    assert main(_args(config, out, 2)) == 2
    err = capsys.readouterr().err
    assert "holds 8 scenes (seeds 0..7)" in err and "never shrunk" in err and "n_scenes >= 8" in err
    assert GraspDataset(out).scene_seeds.tolist() == list(range(8))


def test_a_folder_held_by_another_process_is_refused(tmp_path, tiny_generation_config) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_generation_config))
    out = tmp_path / "held"
    with FolderLock(out):  # this test process is the live holder
        done = subprocess.run([sys.executable, "-m", "bayesgrasp.cli", *_args(config, out, 1)],
                              capture_output=True, text=True, timeout=120,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 2, done.stderr[-2000:]
    assert f"being written by another run (PID {os.getpid()}" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (out / "manifest.json").exists()
