"""``run_ch8``: the whole Ch. 8 study into one folder, stage by stage, resumable.

Stages and what each keeps in ``out`` (the layout of :mod:`bayesgrasp.experiments.ch7.pipeline`):

1. ``data``: ``data/shard_*.npz`` (:mod:`~bayesgrasp.experiments.ch8.data`); a shard that
   loads and holds its scenes is kept.
2. ``train``: ``models/ensemble`` (the :class:`~bayesgrasp.nre.ensembles.RatioEnsemble`
   checkpoint, sha256-verified on load) and ``models/training.json``; kept when both load.
3. ``eval``: ``eval/seen.jsonl``, ``eval/unseen.jsonl``, one line per attempt; a scene whose
   attempts are all there is kept.  ``eval/models.json`` ties them to the ensemble's checksum:
   after retraining, older attempts move to ``eval/stale-<n>/``.
4. ``report``: ``results.json`` (config, per-row summaries, the paired comparison, CPU seconds
   per stage) and ``table.md``, rewritten from the kept attempts.

``out/config.json`` records the settings; a folder made with other settings that
decide data, models or attempts is refused (only the evaluation scene counts may
grow).  Costs: each data shard records its CPU and wall seconds, each evaluated
scene its CPU seconds, and the train stage's CPU seconds are kept in
``out/timings.json``; ``results.json``'s ``cost`` sums them.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bayesgrasp.experiments.ch8.config import Ch8Config
from bayesgrasp.experiments.ch8.data import EVAL_OFFSETS, data_cost, generate_data, load_data, scene_seed
from bayesgrasp.experiments.ch8.evaluate import evaluate_set, read_attempts
from bayesgrasp.experiments.ch8.report import markdown_table, paired, summarise
from bayesgrasp.experiments.ch8.training import train_ensemble
from bayesgrasp.models import checkpoint
from bayesgrasp.nre.ensembles import RatioEnsemble

__all__ = ["STAGES", "run_ch8", "load_ensemble", "export_planner", "Progress"]

STAGES = ("data", "train", "eval", "report")
#: progress(stage, increment, total): called as work units of a stage finish (kept ones too).
Progress = Callable[[str, int, int], None]


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _check_folder(cfg: Ch8Config, out: Path) -> None:
    path = out / "config.json"
    if path.is_file():
        old = Ch8Config.from_dict(json.loads(path.read_text()))
        if old.fingerprint(*old.eval_fields) != cfg.fingerprint(*cfg.eval_fields):
            diff = sorted(k for k in cfg.eval_fields if old.to_dict()[k] != cfg.to_dict()[k])
            raise ValueError(f"--out {out} holds a study made with other settings ({', '.join(diff)} differ): "
                             f"give another folder or the same settings")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(path, cfg.to_dict())


def load_ensemble(folder: str | os.PathLike[str]) -> RatioEnsemble | None:
    """The trained ensemble in ``folder/models``, or None when it is missing or fails verification."""
    m = Path(folder) / "models"
    if not (m / "training.json").is_file():
        return None
    try:
        net = checkpoint.load(m / "ensemble")
    except (OSError, ValueError, KeyError):
        return None
    return net.eval() if isinstance(net, RatioEnsemble) else None


class _Timer:
    def __init__(self, out: Path) -> None:
        self.path = out / "timings.json"
        self.data: dict[str, float] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def add(self, stage: str, t0: float) -> None:
        self.data[stage] = round(self.data.get(stage, 0.0) + time.process_time() - t0, 1)
        _write_json(self.path, self.data)


def _bind_eval_to_model(out: Path) -> None:
    folder = out / "eval"
    folder.mkdir(parents=True, exist_ok=True)
    now = {"ensemble": checkpoint.read_metadata(out / "models" / "ensemble")["checksum"]}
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
        raise ValueError(f"{folder} holds attempts but no models.json: they cannot be tied to the ensemble in "
                         f"{out / 'models'}; move them away")
    _write_json(path, now)


def run_ch8(cfg: Ch8Config, out: str | os.PathLike[str], *, stages: tuple[str, ...] = STAGES,
            progress: Progress | None = None) -> dict[str, Any]:
    """Run (or resume) the study into ``out``; returns ``results.json``'s content (empty without ``report``).

    Raises:
        ValueError: ``out`` holds another study, the data hold no success, or a stage's input is missing.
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

    ensemble = load_ensemble(out)
    if "train" in stages and ensemble is None:
        t0 = time.process_time()
        data = load_data(cfg, out / "data")
        total = cfg.ensemble * -(-cfg.train_steps // 100)

        def member_progress(k: int, step: int) -> None:
            if progress is not None:
                progress("train", 1, total)

        ensemble, info = train_ensemble(data, n_members=cfg.ensemble, val_fraction=cfg.val_fraction,
                                        steps=cfg.train_steps, batch_scenes=cfg.batch_scenes,
                                        grasps_per_scene=cfg.grasps_per_batch_scene, seed=cfg.seed,
                                        progress=member_progress)
        (out / "models").mkdir(parents=True, exist_ok=True)
        checkpoint.save(ensemble, out / "models" / "ensemble")
        _write_json(out / "models" / "training.json", info)
        timer.add("train", t0)
    elif "train" in stages and progress is not None:
        progress("train", 1, 1)

    if "eval" in stages:
        if ensemble is None:
            raise ValueError(f"no trained ensemble in {out / 'models'}: run the train stage first")
        _bind_eval_to_model(out)
        t0 = time.process_time()
        for set_name, n in (("seen", cfg.eval_scenes_seen), ("unseen", cfg.eval_scenes_unseen)):
            evaluate_set(cfg, ensemble, set_name, n, out / "eval", progress=tick(f"eval {set_name}", n))
        timer.add("eval", t0)

    results: dict[str, Any] = {}
    if "report" in stages:
        attempts = []
        for set_name, n in (("seen", cfg.eval_scenes_seen), ("unseen", cfg.eval_scenes_unseen)):
            wanted = {scene_seed(cfg, EVAL_OFFSETS[set_name], i) for i in range(n)}
            attempts += [a for a in read_attempts(out / "eval" / f"{set_name}.jsonl") if a["scene_seed"] in wanted]
        summaries = summarise(attempts)
        by_scene = {(a["set"], a["scene_seed"]): a.get("scene_cpu_s", 0.0) for a in attempts}
        cost = {"data": data_cost(cfg, out / "data"), "train_cpu_s": timer.data.get("train"),
                "eval_cpu_s": round(sum(by_scene.values()), 1), "eval_scenes": len(by_scene)}
        tpath = out / "models" / "training.json"
        training = json.loads(tpath.read_text()) if tpath.is_file() else {}
        results = {"config": cfg.to_dict(), "rows": summaries, "paired_map_mle": paired(attempts),
                   "training": training, "cost": cost,
                   "skipped_scenes": [a["scene_seed"] for a in attempts if a.get("skipped")]}
        _write_json(out / "results.json", results)
        (out / "table.md").write_text(markdown_table(summaries))
        if progress is not None:
            progress("report", 1, 1)
    return results


def export_planner(cfg: Ch8Config, out: str | os.PathLike[str], stem: str | os.PathLike[str]) -> Path:
    """Write the study's planner (:class:`~bayesgrasp.planning.scene6.Scene6Model`: the trained ensemble
    with the study's planning settings) as one checkpoint ``stem`` (.pt/.json); returns the JSON's path.

    Raises:
        ValueError: ``out`` holds no trained ensemble.
    """
    from bayesgrasp.planning.scene6 import Scene6Model

    ensemble = load_ensemble(out)
    if ensemble is None:
        raise ValueError(f"no trained ensemble in {Path(out) / 'models'}: run the study's train stage first")
    planner = Scene6Model(ensemble, cfg.kappa, n_prior=cfg.n_prior, n_starts=cfg.max_replans + 1,
                          steps=cfg.map_steps, normalize=cfg.normalize).eval()
    checkpoint.save(planner, stem)
    return Path(str(stem) + ".json")
