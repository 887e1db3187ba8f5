"""Train and evaluate the convolutional occupancy network on dataset-engine shards.

The dataset engine (``bayesgrasp generate --config occupancy``) stores, per
scene, the observed point cloud ``points (P, 3)`` (from the noisy depth) and
ground-truth occupancy samples ``occ_points (Q, 3)`` / ``occ_labels (Q,)``
(half near the observed surfaces, half uniform in the workspace; labels from
the simulator's inside tests).  This module turns such folders into
``(points, queries, labels)`` items for :func:`~bayesgrasp.perception.occupancy_fit.train_occupancy`,
trains with a held-out validation set, checkpoints through
:func:`bayesgrasp.models.checkpoint.save`, and scores IoU at threshold 0.5 next
to the trivial all-occupied and all-free predictions.

Reproducibility: the data are a pure function of the generation seeds, the
initial weights of ``init_seed`` and the minibatch order of ``seed``; with
``torch.set_num_threads(1)`` on one CPU the trained weights are bitwise
repeatable (checked by the tests on a short run).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bayesgrasp._checks import check_finite, check_positive
from bayesgrasp.perception.occupancy import ConvOccupancyNetwork
from bayesgrasp.perception.occupancy_fit import occupancy_iou, train_occupancy
from bayesgrasp.rng import torch_generator

__all__ = [
    "EngineOccupancyData",
    "OccupancyEvaluation",
    "TrainingResult",
    "evaluate_occupancy",
    "train_occupancy_on_engine",
]


class EngineOccupancyData(torch.utils.data.Dataset):
    """Occupancy items from one or more dataset-engine folders, held in memory.

    Item ``i`` is ``(points (N, 3), queries (M, 3), labels (M,))``, float32,
    labels in {0, 1}: scene i's observed point cloud and its ground-truth
    occupancy samples.  Scenes are in folder order, then seed order.

    Args:
        folders: one folder or a sequence of folders written by
            ``bayesgrasp generate`` with a configuration that stores
            ``points`` and ``occ_points``/``occ_labels`` (e.g. ``occupancy``).
        verify: check every shard's checksum on open (default True).

    Attributes:
        points: (S, N, 3) float32.
        queries: (S, M, 3) float32.
        labels: (S, M) float32 in {0, 1}.
        scene_seeds: (S,) int64 generation seeds (to prove splits disjoint).

    Raises:
        FileNotFoundError: a folder has no manifest.
        ValueError: a folder lacks the needed arrays, the sizes differ between
            folders, or an array holds non-finite values.
    """

    def __init__(self, folders: str | Path | Sequence[str | Path], *, verify: bool = True) -> None:
        from bayesgrasp.data.dataset import GraspDataset

        if isinstance(folders, (str, Path)):
            folders = [folders]
        folders = [Path(f) for f in folders]
        if not folders:
            raise ValueError("folders must name at least one dataset folder")
        points, queries, labels, seeds = [], [], [], []
        for folder in folders:
            ds = GraspDataset(folder, verify=verify)
            missing = [k for k in ("points", "occ_points", "occ_labels") if k not in ds.observation_keys]
            if missing:
                raise ValueError(
                    f"dataset {folder} lacks {missing}; generate it with a configuration that has "
                    "point_cloud and occupancy set (e.g. --config occupancy)"
                )
            for i in range(len(ds)):
                obs = ds.observation(i)
                points.append(obs["points"].to(torch.float32))
                queries.append(obs["occ_points"].to(torch.float32))
                labels.append(obs["occ_labels"].to(torch.float32))
            seeds.append(ds.scene_seeds)
        shapes = {(tuple(p.shape), tuple(q.shape)) for p, q in zip(points, queries)}
        if len(shapes) != 1:
            raise ValueError(f"every scene needs the same point and query counts, got shapes {sorted(shapes)}")
        self.points = check_finite(torch.stack(points), "points")
        self.queries = check_finite(torch.stack(queries), "occ_points")
        self.labels = torch.stack(labels)
        self.scene_seeds = np.concatenate(seeds).astype(np.int64)
        if len(np.unique(self.scene_seeds)) != len(self.scene_seeds):
            raise ValueError("the folders share scene seeds: a scene would be counted twice")
        self.folders = tuple(str(f) for f in folders)

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.points[i], self.queries[i], self.labels[i]

    @property
    def occupied_fraction(self) -> float:
        """Share of occupied query samples over all scenes."""
        return float(self.labels.mean())


@dataclass
class OccupancyEvaluation:
    """IoU and accuracy at a threshold on a set of scenes, with trivial baselines.

    ``iou`` is the mean over scenes of the per-scene IoU of {p > threshold}
    and {label = 1} over that scene's query samples (scenes with an empty
    union score 1, as in :func:`~bayesgrasp.perception.occupancy_fit.occupancy_iou`).
    The all-occupied prediction has IoU = occupied fraction; the all-free
    prediction has IoU 0 (on any scene with an occupied sample) but accuracy
    1 - occupied fraction.
    """

    n_scenes: int
    n_queries: int
    threshold: float
    iou: float
    accuracy: float
    bce: float
    occupied_fraction: float
    iou_all_occupied: float
    accuracy_all_occupied: float
    iou_all_free: float
    accuracy_all_free: float
    per_scene_iou: list[float] = field(repr=False)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _iter_batches(data: torch.utils.data.Dataset, batch_size: int) -> Iterator[list[torch.Tensor]]:
    n = len(data)  # type: ignore[arg-type]
    for start in range(0, n, batch_size):
        items = [data[i] for i in range(start, min(n, start + batch_size))]
        yield [torch.stack([it[k] for it in items]) for k in range(3)]


@torch.no_grad()
def evaluate_occupancy(
    net: ConvOccupancyNetwork,
    data: torch.utils.data.Dataset,
    *,
    threshold: float = 0.5,
    batch_size: int = 8,
) -> OccupancyEvaluation:
    """Score ``net`` on every scene of ``data`` (items ``(points, queries, labels)``).

    Args:
        net: the network (put in eval mode; it has no train-only layers).
        data: e.g. :class:`EngineOccupancyData` of held-out scenes.
        threshold: probability above which a query counts as occupied.
        batch_size: scenes per forward pass (memory only; the result does not
            depend on it).

    Returns:
        OccupancyEvaluation.
    """
    if not isinstance(net, ConvOccupancyNetwork):
        raise TypeError(f"net must be a ConvOccupancyNetwork, got {type(net).__name__}")
    if not (isinstance(threshold, (int, float)) and 0.0 < float(threshold) < 1.0):
        raise ValueError(f"threshold must be in (0, 1), got {threshold!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if len(data) == 0:  # type: ignore[arg-type]
        raise ValueError("data must hold at least one scene")
    net.eval()
    dtype = next(net.parameters()).dtype
    ious, correct, bce_sum, count, occupied = [], 0.0, 0.0, 0, 0.0
    iou_full, acc_full = [], []
    for points, queries, labels in _iter_batches(data, batch_size):
        points, queries, labels = points.to(dtype), queries.to(dtype), labels.to(dtype)
        logits = net(points, queries)
        prob = torch.sigmoid(logits)
        ious.append(occupancy_iou(prob, labels, threshold))
        iou_full.append(occupancy_iou(torch.ones_like(prob), labels, threshold))
        pred = prob > threshold
        correct += float((pred == (labels > 0.5)).sum())
        bce_sum += float(torch.nn.functional.binary_cross_entropy_with_logits(logits, labels, reduction="sum"))
        count += labels.numel()
        occupied += float(labels.sum())
        acc_full.append(labels.mean(-1))
    per_scene = torch.cat(ious)
    frac = occupied / count
    # All-free: IoU is 1 only on a scene without any occupied sample.
    iou_free = float(torch.cat([(a == 0).to(dtype) for a in acc_full]).mean())
    return OccupancyEvaluation(
        n_scenes=int(per_scene.numel()),
        n_queries=int(count),
        threshold=float(threshold),
        iou=float(per_scene.mean()),
        accuracy=correct / count,
        bce=bce_sum / count,
        occupied_fraction=frac,
        iou_all_occupied=float(torch.cat(iou_full).mean()),
        accuracy_all_occupied=frac,
        iou_all_free=iou_free,
        accuracy_all_free=1.0 - frac,
        per_scene_iou=[float(v) for v in per_scene],
    )


@dataclass
class TrainingResult:
    """What :func:`train_occupancy_on_engine` did.

    Attributes:
        net: the trained network (eval mode), weights of the last step.
        losses: training BCE of every step.
        validation: ``(step, OccupancyEvaluation)`` every ``eval_every`` steps
            and after the last (monitoring only: the weights are not selected
            on it, so the held-out scores stay unbiased).
        checkpoint: (pt, json) paths written, or None.
        seconds: wall time of the optimisation (without data loading).
        cpu_seconds: process CPU time of the optimisation.
        report: the JSON-serialisable summary written to ``<out>.train.json``.
    """

    net: ConvOccupancyNetwork
    losses: list[float]
    validation: list[tuple[int, OccupancyEvaluation]]
    checkpoint: tuple[Path, Path] | None
    seconds: float
    cpu_seconds: float
    report: dict[str, Any]


def train_occupancy_on_engine(
    train: EngineOccupancyData,
    *,
    steps: int,
    seed: int,
    validation: EngineOccupancyData | None = None,
    out: str | Path | None = None,
    net_config: dict[str, Any] | None = None,
    batch_size: int = 8,
    lr: float = 1e-3,
    eval_every: int = 100,
    progress: Callable[[int, float], None] | None = None,
) -> TrainingResult:
    """Train a :class:`ConvOccupancyNetwork` on engine scenes; validate; checkpoint.

    Args:
        train: training scenes.
        steps: Adam steps of ``batch_size`` scenes each (all of a scene's
            query samples are used).
        seed: the initial weights (``init_seed``) and the minibatch stream.
        validation: held-out scenes, whose seeds must be disjoint from the
            training seeds (ValueError otherwise).
        out: checkpoint stem: writes ``<out>.pt``/``<out>.json`` with
            :func:`bayesgrasp.models.checkpoint.save`, and ``<out>.train.json``
            with the training budget, data seeds and scores.
        net_config: keyword arguments of :class:`ConvOccupancyNetwork`
            (``init_seed`` defaults to ``seed``).
        eval_every: validate every this many steps (and after the last).
        progress: called as ``progress(step, loss)`` after every step.

    Returns:
        TrainingResult.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if not isinstance(eval_every, int) or eval_every < 1:
        raise ValueError(f"eval_every must be a positive int, got {eval_every!r}")
    check_positive(lr, "lr")
    if validation is not None:
        shared = np.intersect1d(train.scene_seeds, validation.scene_seeds)
        if len(shared):
            raise ValueError(
                f"validation shares {len(shared)} scene seed(s) with train (e.g. {shared[:5].tolist()}): "
                "held-out scenes must come from seeds never used for training"
            )
    config = {"init_seed": seed, **(net_config or {})}
    net = ConvOccupancyNetwork(**config)
    history: list[tuple[int, OccupancyEvaluation]] = []

    def on_step(step: int, loss: float) -> None:
        done = step + 1
        if validation is not None and (done % eval_every == 0 or done == steps):
            history.append((done, evaluate_occupancy(net, validation)))
            net.train()
        if progress is not None:
            progress(step, loss)

    wall, cpu = time.perf_counter(), time.process_time()
    losses = train_occupancy(net, train, steps=steps, generator=torch_generator(seed),
                             batch_size=batch_size, lr=lr, progress=on_step)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    report = {
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "seed": seed,
        "net_config": net.get_config(),
        "n_parameters": sum(p.numel() for p in net.parameters()),
        "train_folders": list(train.folders),
        "train_scenes": len(train),
        "train_seed_range": [int(train.scene_seeds.min()), int(train.scene_seeds.max())],
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "final_train_loss_mean_last_50": float(np.mean(losses[-50:])),
    }
    if validation is not None:
        report["validation_folders"] = list(validation.folders)
        report["validation_seed_range"] = [int(validation.scene_seeds.min()), int(validation.scene_seeds.max())]
        report["validation"] = [{"step": s, **{k: v for k, v in e.as_dict().items() if k != "per_scene_iou"}}
                                for s, e in history]
    written = None
    if out is not None:
        from bayesgrasp.models.checkpoint import atomic_write, save

        written = save(net, out)
        report["sha256"] = json.loads(written[1].read_text())["sha256"]
        stem = written[0].with_suffix("")
        text = json.dumps(report, indent=2, sort_keys=True, default=_json_default)
        atomic_write(stem.with_name(stem.name + ".train.json"), lambda f: f.write(text), binary=False)
    return TrainingResult(net, losses, history, written, wall, cpu, report)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        f = float(value)
        return f if math.isfinite(f) else None
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")
