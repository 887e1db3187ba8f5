"""``bayesgrasp train-amortised``: teacher files per scene (resumable), a head that loads and knows its teacher."""

from __future__ import annotations

import json

import numpy as np

from bayesgrasp.cli import main
from bayesgrasp.data.storage import write_shard


def _box_cloud(rng: np.random.Generator, n: int = 512) -> np.ndarray:
    lo = np.array([0.12, 0.12, 0.05]) + rng.uniform(-0.02, 0.02, 3) * [1, 1, 0]
    hi = lo + np.array([0.04, 0.06, 0.05])
    pts = rng.uniform(lo, hi, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    pts[np.arange(n), axis] = np.where(rng.integers(0, 2, size=n) == 1, hi[axis], lo[axis])
    return pts.astype(np.float32)


def _folder(path, seeds):
    path.mkdir()
    rng = np.random.default_rng(seeds[0])
    write_shard(path / f"shard-{seeds[0]:010d}-{seeds[-1] + 1:010d}.h5",
                {"points": np.stack([_box_cloud(rng) for _ in seeds]), "scene_seed": np.array(seeds, dtype=np.int64)})
    return path


def test_train_amortised_writes_a_head_of_its_teacher_and_resumes(tmp_path, capsys):
    from bayesgrasp import models

    data, val = _folder(tmp_path / "train", [10, 11]), _folder(tmp_path / "val", [20])
    teacher, out = tmp_path / "teacher", tmp_path / "head4"
    args = ["train-amortised", "--dof", "4", "--data", str(data), "--val", str(val), "--teacher", str(teacher),
            "--n-prior", "64", "--grid", "4", "4", "3", "--hidden", "8", "--seed", "1", "--no-progress"]
    assert main(args + ["--teacher-only"]) == 0
    files = sorted(teacher.glob("scene_*.pt"))
    assert [f.name for f in files] == ["scene_0000000010.pt", "scene_0000000011.pt", "scene_0000000020.pt"]
    stamps = [f.stat().st_mtime_ns for f in files]
    assert main(args + ["--out", str(out), "--steps", "3", "--batch-size", "2"]) == 0
    assert [f.stat().st_mtime_ns for f in files] == stamps  # the teacher stage resumed: nothing recomputed
    head = models.load_amortised_head(out)
    assert head.dof == 4 and head.grid == (4, 4, 3) and head.teacher_name == "grasp4_r9"
    head.check_model(models.load_default_grasp_model(4))
    report = json.loads((tmp_path / "head4.train.json").read_text())
    assert report["train_scenes"] == 2 and report["val"]["n"] == 1
    capsys.readouterr()
    assert main(["train-amortised", "--dof", "4", "--data", str(data), "--teacher", str(teacher)]) == 2
    assert "--out is required" in capsys.readouterr().err


def test_a_teacher_folder_of_another_model_is_refused(tmp_path, capsys):
    import torch

    from bayesgrasp import models
    from bayesgrasp.models import checkpoint

    data = _folder(tmp_path / "train", [10])
    teacher = tmp_path / "teacher"
    args = ["train-amortised", "--dof", "4", "--data", str(data), "--teacher", str(teacher), "--n-prior", "64",
            "--teacher-only", "--no-progress"]
    assert main(args) == 0
    other = models.load_default_grasp_model(4)
    with torch.no_grad():
        next(other.ratio.parameters()).add_(0.01)  # another model: one weight moved
    checkpoint.save(other, tmp_path / "other4")
    capsys.readouterr()
    assert main(args + ["--model", str(tmp_path / "other4")]) == 2
    assert "planned by another grasp model" in capsys.readouterr().err
    assert main(args) == 0  # its own model still resumes from it
