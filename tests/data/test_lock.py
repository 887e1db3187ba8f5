"""One writer per dataset folder: the folder lock, stale locks, and real processes racing on one folder."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bayesgrasp.data.dataset import GraspDataset
from bayesgrasp.data.generation import load_config
from bayesgrasp.data.lock import LOCK_FILENAME, FolderLock, FolderLockedError, read_lock
from bayesgrasp.data.parallel import run_generation
from bayesgrasp.data.storage import read_shard

N_RACE = 4


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _write_lock(folder: Path, pid: int, host: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / LOCK_FILENAME).write_text(json.dumps(
        {"pid": pid, "host": host, "token": "old", "started": time.time() - 60, "command": "test"}))


def test_the_lock_names_its_holder_and_is_released(tmp_path) -> None:
    with FolderLock(tmp_path) as lock:
        holder = read_lock(tmp_path / LOCK_FILENAME)
        assert holder is not None and holder.pid == os.getpid() and holder.host == socket.gethostname()
        assert lock.took_over is None
    assert not (tmp_path / LOCK_FILENAME).exists()
    with pytest.raises(RuntimeError, match="boom"):
        with FolderLock(tmp_path):
            raise RuntimeError("boom")
    assert not (tmp_path / LOCK_FILENAME).exists()  # released on errors too
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_live_holder_is_refused_with_its_pid(tmp_path, tiny_generation_config) -> None:
    with FolderLock(tmp_path):
        with pytest.raises(FolderLockedError, match=rf"PID {os.getpid()} on host {socket.gethostname()}") as err:
            FolderLock(tmp_path).acquire()
        assert err.value.holder.pid == os.getpid()
        with pytest.raises(FolderLockedError, match=f"PID {os.getpid()}"):
            run_generation(load_config(tiny_generation_config), tmp_path, n_scenes=1, grasps_per_scene=1)
        assert not (tmp_path / "manifest.json").exists()  # refused before touching the folder


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path, tiny_generation_config) -> None:
    dead = _dead_pid()
    _write_lock(tmp_path, dead, socket.gethostname())
    with FolderLock(tmp_path) as lock:
        assert lock.took_over is not None and lock.took_over.pid == dead
        assert read_lock(tmp_path / LOCK_FILENAME).pid == os.getpid()
    assert not (tmp_path / LOCK_FILENAME).exists()
    _write_lock(tmp_path, dead, socket.gethostname())
    summary = run_generation(load_config(tiny_generation_config), tmp_path, n_scenes=1, grasps_per_scene=2)
    assert summary.scenes == 1 and summary.stale_lock is not None and summary.stale_lock["pid"] == dead
    assert not (tmp_path / LOCK_FILENAME).exists()


def test_a_lock_from_another_host_is_refused(tmp_path) -> None:
    # Whether a PID on another machine lives cannot be checked here: never taken over.
    _write_lock(tmp_path, _dead_pid(), "elsewhere.invalid")
    with pytest.raises(FolderLockedError, match=r"on host elsewhere\.invalid.*delete"):
        FolderLock(tmp_path).acquire()
    assert read_lock(tmp_path / LOCK_FILENAME).host == "elsewhere.invalid"


def test_an_unreadable_lock_file_is_refused_clearly(tmp_path) -> None:
    (tmp_path / LOCK_FILENAME).write_text("not json")
    with pytest.raises(FolderLockedError, match="unreadable lock file"):
        FolderLock(tmp_path, wait_unreadable_s=0.05).acquire()


RACER = r"""
# Imports once, then forks one real process per configuration (fast: no repeated torch import;
# nothing has touched PyBullet or torch threads yet).  Each child reports to its own result file.
import json, os, sys, time
from pathlib import Path
from bayesgrasp.data.generation import load_config
from bayesgrasp.data.parallel import run_generation

cfg_json, out, tmp, n_scenes = sys.argv[1:5]
grasps = [int(g) for g in sys.argv[5:]]
cfg = load_config(json.loads(cfg_json))
children = []
for i, g in enumerate(grasps):
    pid = os.fork()
    if pid:
        children.append(pid)
        continue
    code = 1
    try:
        Path(tmp, f"ready{i}").touch()
        while not Path(tmp, "go").exists():
            time.sleep(0.002)
        try:
            s = run_generation(cfg, out, n_scenes=int(n_scenes), grasps_per_scene=g, shard_size=1)
            res = {"ok": True, "generated": s.shards_generated, "scenes": s.scenes}
        except Exception as err:
            res = {"ok": False, "type": type(err).__name__, "msg": str(err)}
        res.update(pid=os.getpid(), grasps=g)
        Path(tmp, f"result{i}.json").write_text(json.dumps(res))
        code = 0
    finally:
        os._exit(code)
for pid in children:
    os.waitpid(pid, 0)
"""


def _race(tmp_path: Path, out: Path, grasps: tuple[int, ...], tiny: dict) -> list[tuple[int, dict]]:
    """Start one process per entry of ``grasps`` generating into ``out`` at the same instant;
    their PIDs and outcomes."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", RACER, json.dumps(tiny), str(out), str(tmp_path), str(N_RACE),
                             *map(str, grasps)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"ready{i}").exists() for i in range(len(grasps))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.005)
    (tmp_path / "go").touch()
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr[-2000:]
    results = []
    for i in range(len(grasps)):
        path = tmp_path / f"result{i}.json"
        assert path.exists(), f"racer {i} died: {stderr[-2000:]}"
        r = json.loads(path.read_text())
        results.append((r["pid"], r))
    return results


def test_processes_racing_on_one_folder_never_both_write_nor_mix_configurations(
        tmp_path, tiny_generation_config) -> None:
    """Three real processes start generating into one folder at the same instant: two with one
    configuration (3 grasps per scene), one with another (5).  Exactly one generates; each other
    one is refused while the winner holds the folder (naming its PID), or -- if it only got there
    after the winner finished -- finds the same dataset done, or is refused by the configuration
    check.  Never a crash, never two writers, never a folder of mixed configurations."""
    out = tmp_path / "race"
    results = _race(tmp_path, out, (3, 3, 5), tiny_generation_config)
    outcomes = [r for _, r in results]
    writers = [(pid, g) for (pid, r), g in zip(results, (3, 3, 5)) if r["ok"] and r["generated"]]
    assert len(writers) == 1, outcomes
    winner_pid, winner_grasps = writers[0]
    for (pid, r), g in zip(results, (3, 3, 5)):
        if pid == winner_pid:
            assert r["generated"] == N_RACE and r["scenes"] == N_RACE, outcomes
        elif r["ok"]:  # serialised after the winner: nothing left to do
            assert g == winner_grasps and r["generated"] == 0 and r["scenes"] == N_RACE, outcomes
        elif r["type"] == "FolderLockedError":
            assert f"PID {winner_pid} on host" in r["msg"], outcomes
        else:
            assert g != winner_grasps and r["type"] == "ValueError" and "another configuration" in r["msg"], outcomes
    m = json.loads((out / "manifest.json").read_text())
    assert m["config"]["grasps_per_scene"] == winner_grasps and len(m["shards"]) == N_RACE
    for name, rec in m["shards"].items():
        shard = read_shard(out / name)
        assert shard.checksum == rec["checksum"] and len(shard.arrays["label"]) == winner_grasps, name
    ds = GraspDataset(out)
    assert ds.scene_seeds.tolist() == list(range(N_RACE)) and ds.n_grasps == N_RACE * winner_grasps
    assert not list(out.glob("*.tmp")) and not (out / LOCK_FILENAME).exists()


STALE_RACER = r"""
# Per trial folder: four forked processes find its stale lock at the same instant; exit codes per trial.
import json, os, sys, time
from pathlib import Path
from bayesgrasp.data.lock import FolderLock, FolderLockedError

out = []
for folder in map(Path, sys.argv[1:]):
    go = time.time() + 0.1
    kids = []
    for i in range(4):
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                while time.time() < go:
                    pass
                try:
                    with FolderLock(folder) as lock:
                        (folder / f"held{i}").write_text(json.dumps(lock.took_over is not None))
                        time.sleep(0.2)
                    code = 0
                except FolderLockedError:
                    code = 3
            finally:
                os._exit(code)
        kids.append(pid)
    out.append([os.waitstatus_to_exitcode(os.waitpid(k, 0)[1]) for k in kids])
print(json.dumps(out))
"""


def test_processes_finding_one_stale_lock_take_it_over_once(tmp_path) -> None:
    dead = _dead_pid()
    folders = [tmp_path / f"t{trial}" for trial in range(5)]
    for folder in folders:
        _write_lock(folder, dead, socket.gethostname())
    done = subprocess.run([sys.executable, "-c", STALE_RACER, *map(str, folders)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    for folder, codes in zip(folders, json.loads(done.stdout), strict=True):
        assert sorted(codes) == [0, 3, 3, 3], codes  # one holder; the others refused while it held
        assert len(list(folder.glob("held*"))) == 1
        assert not (folder / LOCK_FILENAME).exists() and not list(folder.glob("*.tmp"))
