"""``run_ch7``: the whole Ch. 7 study into one folder, stage by stage, resumable.

Stages and what each keeps in ``out``:

1. ``data``: ``data/shard_*.npz`` (training scenes and lift-tested prior grasps,
   :mod:`~bayesgrasp.experiments.ch7.data`); a shard that loads and holds its
   scenes is kept.
2. ``train``: ``models/success``, ``models/image``, ``models/state`` (checkpoints,
   sha256-verified on load) and ``models/training.json``; kept when all load.
3. ``eval``: ``eval/seen.jsonl``, ``eval/unseen.jsonl``, one line per attempt; a
   scene whose attempts are all there is kept.  ``eval/models.json`` ties them to the
   models' checksums: after retraining, older attempts move to ``eval/stale-<n>/``.
4. ``report``: ``results.json`` (config, per-row summaries, CPU time per stage)
   and ``table.md``, rewritten from the kept attempts (cheap).

``out/config.json`` records the settings; a folder made with other settings
that decide data, models or attempts is refused (only the evaluation scene
counts may grow, so a run can be extended).  Costs: each data shard records
its CPU and wall seconds, each evaluated scene its CPU seconds, and the train
stage's CPU seconds are kept in ``out/timings.json``; ``results.json``'s
``cost`` sums them (kept work included, so a resumed run reports the whole study).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bayesgrasp.experiments.ch7.config import Ch7Config
from bayesgrasp.experiments.ch7.data import data_cost, generate_data, load_data
from bayesgrasp.experiments.ch7.evaluate import evaluate_set
from bayesgrasp.experiments.ch7.report import markdown_table, summarise
from bayesgrasp.experiments.ch7.strategies import Ch7Models
from bayesgrasp.experiments.ch7.training import split_scenes, train_factor, train_success
from bayesgrasp.models import checkpoint

__all__ = ["STAGES", "run_ch7", "load_models", "export_planner", "Progress"]

STAGES = ("data", "train", "eval", "report")
#: progress(stage, increment, total): called as work units of a stage finish (kept ones too).
Progress = Callable[[str, int, int], None]
_MODEL_NAMES = ("success", "image", "state")


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _check_folder(cfg: Ch7Config, out: Path) -> None:
    path = out / "config.json"
    if path.is_file():
        old = Ch7Config.from_dict(json.loads(path.read_text()))
        if old.fingerprint(*old.eval_fields) != cfg.fingerprint(*cfg.eval_fields):
            diff = sorted(k for k in cfg.eval_fields if old.to_dict()[k] != cfg.to_dict()[k])
            raise ValueError(f"--out {out} holds a study made with other settings ({', '.join(diff)} differ): "
                             f"give another folder or the same settings")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(path, cfg.to_dict())


def load_models(folder: str | os.PathLike[str]) -> Ch7Models | None:
    """The trained factors in ``folder/models``, or None when any is missing or fails verification."""
    m = Path(folder) / "models"
    if not (m / "training.json").is_file():
        return None
    try:
        loaded = {n: checkpoint.load(m / n) for n in _MODEL_NAMES}
    except (OSError, ValueError, KeyError):
        return None
    for net in loaded.values():
        net.eval()
    return Ch7Models(**loaded)


class _Timer:
    def __init__(self, out: Path) -> None:
        self.path = out / "timings.json"
        self.data: dict[str, float] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def add(self, stage: str, t0: float) -> None:
        self.data[stage] = round(self.data.get(stage, 0.0) + time.process_time() - t0, 1)
        _write_json(self.path, self.data)


def run_ch7(cfg: Ch7Config, out: str | os.PathLike[str], *, stages: tuple[str, ...] = STAGES,
            progress: Progress | None = None) -> dict[str, Any]:
    """Run (or resume) the study into ``out``; returns ``results.json``'s content.

    Args:
        cfg: the settings (:func:`~bayesgrasp.experiments.ch7.config.budget_config`).
        out: the study folder.
        stages: the stages to run, in order (a later stage needs the earlier ones' outputs).
        progress: see :data:`Progress`.

    Raises:
        ValueError: ``out`` holds another study, or the data hold too few successes to train.
    """
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown stages {unknown}; known: {STAGES}")
    out = Path(out)
    _check_folder(cfg, out)
    timer = _Timer(out)

    def tick(stage: str, total: int) -> Callable[[int], None]:
        return lambda n: progress(stage, n, total) if progress is not None else None

    if "data" in stages:
        t0 = time.process_time()
        generate_data(cfg, out / "data", tick("data", cfg.train_scenes))
        timer.add("data", t0)

    models = load_models(out)
    if "train" in stages and models is None:
        t0 = time.process_time()
        models = _train(cfg, out, progress)
        timer.add("train", t0)
    elif "train" in stages and progress is not None:
        progress("train", 3, 3)

    if "eval" in stages:
        if models is None:
            raise ValueError(f"no trained models in {out / 'models'}: run the train stage first")
        _bind_eval_to_models(out)
        t0 = time.process_time()
        for set_name, n in (("seen", cfg.eval_scenes_seen), ("unseen", cfg.eval_scenes_unseen)):
            evaluate_set(cfg, models, set_name, n, out / "eval", progress=tick(f"eval {set_name}", n))
        timer.add("eval", t0)

    results: dict[str, Any] = {}
    if "report" in stages:
        from bayesgrasp.experiments.ch7.evaluate import read_attempts
        from bayesgrasp.experiments.ch7.data import EVAL_OFFSETS, scene_seed

        attempts = []
        for set_name, n in (("seen", cfg.eval_scenes_seen), ("unseen", cfg.eval_scenes_unseen)):
            wanted = {scene_seed(cfg, EVAL_OFFSETS[set_name], i) for i in range(n)}
            attempts += [a for a in read_attempts(out / "eval" / f"{set_name}.jsonl") if a["scene_seed"] in wanted]
        summaries = summarise(attempts)
        by_scene = {(a["set"], a["scene_seed"]): a.get("scene_cpu_s", 0.0) for a in attempts}
        cost = {"data": data_cost(cfg, out / "data"), "train_cpu_s": timer.data.get("train"),
                "eval_cpu_s": round(sum(by_scene.values()), 1), "eval_scenes": len(by_scene)}
        training = json.loads((out / "models" / "training.json").read_text()) if (out / "models" / "training.json").is_file() else {}
        results = {"config": cfg.to_dict(), "rows": summaries, "training": training,
                   "cost": cost, "skipped_scenes": [a["scene_seed"] for a in attempts if a.get("skipped")]}
        _write_json(out / "results.json", results)
        (out / "table.md").write_text(markdown_table(summaries))
        if progress is not None:
            progress("report", 1, 1)
    return results


def _model_checksums(out: Path) -> dict[str, str]:
    return {n: checkpoint.read_metadata(out / "models" / n)["checksum"] for n in _MODEL_NAMES}


def _bind_eval_to_models(out: Path) -> None:
    """Keep evaluation attempts only for the models that made them: ``eval/models.json`` records the
    models' checksums; attempts made with other models are moved to ``eval/stale-<n>/`` (kept, unused)."""
    folder = out / "eval"
    folder.mkdir(parents=True, exist_ok=True)
    now = _model_checksums(out)
    path = folder / "models.json"
    if path.is_file() and json.loads(path.read_text()) != now:
        n = 0
        while (folder / f"stale-{n}").exists():
            n += 1
        stale = folder / f"stale-{n}"
        stale.mkdir()
        for f in folder.glob("*.jsonl"):
            os.replace(f, stale / f.name)
        os.replace(path, stale / "models.json")
    elif not path.is_file() and any(folder.glob("*.jsonl")):
        raise ValueError(f"{folder} holds attempts but no models.json: they cannot be tied to the models in "
                         f"{out / 'models'}; move them away")
    _write_json(path, now)


def _train(cfg: Ch7Config, out: Path, progress: Progress | None) -> Ch7Models:
    data = load_data(cfg, out / "data")
    n_scenes = len(data["scene_seed"])
    train, val = split_scenes(n_scenes, cfg.val_fraction, cfg.seed)
    (out / "models").mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] = {"n_scenes": int(n_scenes), "n_train_scenes": int(len(train)),
                            "n_val_scenes": int(len(val)), "n_grasps": int(len(data["label"])),
                            "n_successes": int(data["label"].sum())}

    def epochs(stage: str, total: int):
        return (lambda e, tr, va: progress(stage, 1, total)) if progress is not None else None

    low, high = list(cfg.box_low), list(cfg.box_high)
    success, hist = train_success(data, train, val, low=low, high=high, steps=cfg.success_steps,
                                  batch=cfg.success_batch, seed=cfg.seed * 1000 + 1,
                                  progress=epochs("train success", max(1, cfg.success_steps // 100)))
    info["success"] = {"history": hist.to_dict(), "base_rate": float(success.base_rate)}
    models = {"success": success}
    for k, kind in enumerate(("image", "state")):
        net, h, extra = train_factor(kind, data, train, val, low=low, high=high, epochs=cfg.factor_epochs,
                                     batch=cfg.factor_batch, seed=cfg.seed * 1000 + 2 + k,
                                     progress=epochs(f"train {kind}", cfg.factor_epochs))
        info[kind] = {"history": h.to_dict(), **extra}
        models[kind] = net
    for name, net in models.items():
        net.eval()
        checkpoint.save(net, out / "models" / name)
    _write_json(out / "models" / "training.json", info)
    return Ch7Models(**models)


def export_planner(cfg: Ch7Config, out: str | os.PathLike[str], stem: str | os.PathLike[str]) -> Path:
    """Write the three-finger planner of the study in ``out`` as one checkpoint ``stem`` (.pt/.json).

    The :class:`~bayesgrasp.planning.multifinger.MultiFingerModel` holds the trained success
    classifier and image factor, the prior (box, kappa) and the training camera (the benchmark
    camera scaled by ``cfg.camera_scale``, the side view), with the seed's planning defaults
    (1000 prior samples, 20 CG steps).

    Raises:
        ValueError: ``out`` holds no trained models.
    """
    from bayesgrasp.planning.multifinger import MultiFingerModel
    from bayesgrasp.sim.camera import CameraIntrinsics, side_view

    models = load_models(out)
    if models is None:
        raise ValueError(f"no trained models in {Path(out) / 'models'}: run the study's train stage first")
    K = CameraIntrinsics.benchmark().scaled(cfg.camera_scale)
    planner = MultiFingerModel(models.success, models.image, list(cfg.box_low), list(cfg.box_high), cfg.kappa,
                               K.K.tolist(), np.asarray(side_view()).tolist(), n_prior=cfg.n_prior,
                               cg_steps=cfg.cg_steps)
    planner.eval()
    checkpoint.save(planner, stem)
    return Path(str(stem) + ".json")
