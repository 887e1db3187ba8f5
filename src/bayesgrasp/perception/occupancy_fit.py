"""Fitting the convolutional occupancy network: its loss, its IoU and the one training loop.

:func:`train_occupancy` is the only occupancy training loop of bayesgrasp (Adam on the BCE of
:func:`occupancy_loss` over any dataset of ``(points, queries, labels)`` items); the engine-data
trainer :func:`bayesgrasp.planning.occupancy_training.train_occupancy_on_engine` and the
benchmarks call it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from bayesgrasp._checks import check_positive, check_shape, check_tensor
from bayesgrasp.rng import SeedLike, torch_generator

if TYPE_CHECKING:  # for the annotations only: no run-time import of the network's module
    from bayesgrasp.perception.occupancy import ConvOccupancyNetwork

__all__ = ["occupancy_iou", "occupancy_loss", "train_occupancy"]


def occupancy_loss(
    net: ConvOccupancyNetwork,
    points: torch.Tensor,
    queries: torch.Tensor,
    labels: torch.Tensor,
    tsdf: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean binary cross-entropy of the occupancy logits.

    Args:
        points: (B, N, 3) point clouds.
        queries: (B, M, 3) query points.
        labels: (B, M) occupancy in {0, 1} (float).
        tsdf: optional (B, 1, T, T, T).

    Returns:
        Scalar loss.
    """
    labels = check_tensor(labels, "labels")
    queries = check_tensor(queries, "queries")
    check_shape(queries, (points.shape[0], None, 3), "queries")
    check_shape(labels, tuple(queries.shape[:2]), "labels")
    if not bool(((labels == 0) | (labels == 1)).all()):
        raise ValueError("labels must be 0 or 1")
    logits = net(points, queries, tsdf)
    return F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype))


def occupancy_iou(prob: torch.Tensor, labels: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Intersection over union of {prob > threshold} and {labels == 1}, per item.

    Args:
        prob: (B, M) occupancy probabilities.
        labels: (B, M) in {0, 1}.

    Returns:
        (B,) IoU; an item with empty union scores 1.
    """
    check_shape(check_tensor(prob, "prob"), (None, None), "prob")
    check_shape(check_tensor(labels, "labels"), tuple(prob.shape), "labels")
    pred = prob > threshold
    true = labels > 0.5
    inter = (pred & true).sum(-1).to(prob.dtype)
    union = (pred | true).sum(-1).to(prob.dtype)
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))


def train_occupancy(
    net: ConvOccupancyNetwork,
    data: torch.utils.data.Dataset,
    *,
    steps: int,
    generator: SeedLike,
    batch_size: int = 8,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    progress: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Fit ``net`` by Adam on the BCE of :func:`occupancy_loss`.

    Args:
        data: a dataset whose items are ``(points (N, 3), queries (M, 3),
            labels (M,))``, or with a fourth entry ``tsdf (1, T, T, T)`` for
            a TSDF-conditioned network, with the same N and M for every item
            (e.g. :class:`SyntheticOccupancyData`).
        steps: optimiser steps; each draws ``batch_size`` items uniformly with
            replacement using ``generator``.
        generator: torch.Generator or int seed (the only randomness).
        progress: called as ``progress(step, loss)`` after every step.

    Returns:
        The training loss of every step.  ``net`` is left in eval mode.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    check_positive(lr, "lr")
    n = len(data)  # type: ignore[arg-type]
    if n == 0:
        raise ValueError("data must hold at least one item")
    gen = torch_generator(generator)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    dtype = next(net.parameters()).dtype
    history: list[float] = []
    net.train()
    for step in range(steps):
        idx = torch.randint(0, n, (batch_size,), generator=gen).tolist()
        items = [data[i] for i in idx]
        stacked = [torch.stack([it[k] for it in items]).to(dtype) for k in range(len(items[0]))]
        loss = occupancy_loss(net, *stacked)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        if progress is not None:
            progress(step, history[-1])
    net.eval()
    return history
