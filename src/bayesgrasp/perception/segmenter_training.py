"""Training the U-Net segmenter: the seeded loop and the shipped checkpoint's recipe.

:func:`train_segmenter` fits a :class:`~bayesgrasp.perception.unet_segmenter.UNetSegmenter` on
:class:`~bayesgrasp.perception.segmenter_data.SegmentationData` (Adam with cosine decay, BCE +
soft Dice, random flips and crops); :func:`reproduce_default_checkpoint` renders, trains and
saves the shipped one by :data:`DEFAULT_RECIPE`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from bayesgrasp.models.checkpoint import read_metadata, save
from bayesgrasp.perception.segmenter_data import SegmentationData, render_segmentation_data
from bayesgrasp.perception.unet_segmenter import UNetSegmenter, _check_int, _encode
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["DEFAULT_RECIPE", "POS_WEIGHT", "TrainingLog", "reproduce_default_checkpoint", "train_segmenter"]

#: Default BCE weight of object pixels in :func:`train_segmenter`.
POS_WEIGHT = 5.0


@dataclass(frozen=True)
class TrainingLog:
    """Per-step loss, final wall time (s) and the number of steps."""

    loss: list[float]
    seconds: float
    steps: int


def _loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, pos_weight: float) -> torch.Tensor:
    # Plain BCE under-segments: objects are ~1-5 % of the pixels.  Up-weighting
    # them and adding soft Dice (overlap, blind to the imbalance) fixes that.
    # pos_weight 1 takes the unweighted kernel: bitwise what the shipped recipe used.
    pw = None if pos_weight == 1.0 else logits.new_tensor(pos_weight)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none", pos_weight=pw)
    bce = (bce * valid).sum() / valid.sum().clamp_min(1.0)
    p = torch.sigmoid(logits) * valid
    inter = (p * target).sum(dim=(1, 2))
    dice = 1.0 - (2 * inter + 1.0) / (p.sum(dim=(1, 2)) + target.sum(dim=(1, 2)) + 1.0)
    return bce + dice.mean()


def train_segmenter(
    data: SegmentationData,
    *,
    steps: int = 2000,
    batch_size: int = 8,
    lr: float = 2e-3,
    seed: SeedLike = 0,
    model: UNetSegmenter | None = None,
    crop: Sequence[int] | None = (64, 96),
    pos_weight: float = POS_WEIGHT,
    time_limit_s: float | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[UNetSegmenter, TrainingLog]:
    """Train a :class:`UNetSegmenter` on ``data`` (Adam, cosine learning-rate decay).

    Batches are drawn with replacement from ``data`` by ``seed``'s generator,
    flipped left-right / up-down at random (a mirrored depth image is the
    image of a mirrored scene), and cropped to ``crop`` ``(h, w)`` (divisible
    by ``2**levels``; None trains on whole images) after encoding, so the
    relief channel still refers to the whole image's median.  ``model`` defaults to ``UNetSegmenter(seed=0)``.
    ``time_limit_s`` stops early (making the result machine-dependent; None
    for reproducible checkpoints).  ``pos_weight`` up-weights object pixels
    (~1-5 % of all) in the BCE term; 1 leaves BCE unweighted, as the shipped
    recipe does.  ``progress(step, loss)`` is called per step.

    Returns:
        ``(model, TrainingLog)``; the model is left in eval mode.
    """
    if not isinstance(data, SegmentationData) or len(data) == 0:
        raise TypeError("data must be a non-empty SegmentationData")
    steps = _check_int(steps, "steps", 1)
    batch_size = _check_int(batch_size, "batch_size", 1)
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr!r}")
    if not (isinstance(pos_weight, (int, float)) and math.isfinite(pos_weight) and pos_weight > 0):
        raise ValueError(f"pos_weight must be finite and > 0, got {pos_weight!r}")
    pw = float(pos_weight)
    g = torch_generator(seed)
    net = model if model is not None else UNetSegmenter(seed=0)
    dtype = net.head.weight.dtype
    x_all = _encode(torch.from_numpy(np.ascontiguousarray(data.depth)).to(dtype), net.input_size,
                    net.depth_range)
    y_all = torch.from_numpy(np.ascontiguousarray(data.mask)).to(dtype)
    if tuple(y_all.shape[-2:]) != net.input_size:
        y_all = (F.interpolate(y_all[:, None], size=net.input_size, mode="area")[:, 0] > 0.5).float()
    H, W = net.input_size
    crop_hw = None
    if crop is not None:
        crop_hw = tuple(_check_int(v, "crop", 1) for v in crop)
        if len(crop_hw) != 2 or crop_hw[0] > H or crop_hw[1] > W or any(v % 2**net.levels for v in crop_hw):
            raise ValueError(f"crop must be (h, w) <= {net.input_size}, divisible by {2**net.levels}; got {crop!r}")
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=lr * 0.02)
    net.train()
    losses: list[float] = []
    t0 = time.perf_counter()
    step = 0
    for step in range(1, steps + 1):
        idx = torch.randint(len(data), (batch_size,), generator=g)
        x, y = x_all[idx], y_all[idx]
        if crop_hw is not None:
            r0 = int(torch.randint(H - crop_hw[0] + 1, (1,), generator=g))
            c0 = int(torch.randint(W - crop_hw[1] + 1, (1,), generator=g))
            x = x[..., r0:r0 + crop_hw[0], c0:c0 + crop_hw[1]]
            y = y[..., r0:r0 + crop_hw[0], c0:c0 + crop_hw[1]]
        flips = torch.rand(2, generator=g)
        if flips[0] < 0.5:
            x, y = x.flip(-1), y.flip(-1)
        if flips[1] < 0.5:
            x, y = x.flip(-2), y.flip(-2)
        loss = _loss(net(x), y, x[:, 2], pw)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(step, losses[-1])
        if time_limit_s is not None and time.perf_counter() - t0 > time_limit_s:
            break
    net.eval()
    return net, TrainingLog(losses, time.perf_counter() - t0, step)


#: The shipped checkpoint's recipe (see docs/BENCHMARKS.md (section 4)).
DEFAULT_RECIPE: dict[str, Any] = {
    "data_seed": 0,
    "n_scenes": 300,
    "views_per_scene": 4,
    "object_set": "random_urdfs_train",
    "model_seed": 0,
    "train_seed": 0,
    "steps": 3000,
    "batch_size": 8,
    "lr": 2e-3,
    "crop": [64, 96],
    "pos_weight": 1.0,
}


def reproduce_default_checkpoint(
    out_stem: str | Path,
    *,
    cache: str | Path | None = None,
    recipe: dict[str, Any] | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """Render the training set, train and save the default segmenter.

    ``cache`` (an ``.npz`` path) stores the rendered images and is reused when
    it exists.  For bitwise-identical weights run single-threaded
    (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``) on the same CPU
    and torch build.  Returns a summary with the checkpoint's sha256, the
    number of images and the render / train wall times (s).
    """
    r = dict(DEFAULT_RECIPE if recipe is None else recipe)
    t0 = time.perf_counter()
    if cache is not None and Path(cache).exists():
        data = SegmentationData.load(cache)
    else:
        data = render_segmentation_data(r["n_scenes"], r["data_seed"], views_per_scene=r["views_per_scene"],
                                        object_set=r["object_set"])
        if cache is not None:
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            data.save(cache)
    render_s = time.perf_counter() - t0
    model = UNetSegmenter(seed=r["model_seed"])
    model, log = train_segmenter(data, steps=r["steps"], batch_size=r["batch_size"], lr=r["lr"],
                                 seed=r["train_seed"], model=model, crop=r["crop"],
                                 pos_weight=r["pos_weight"], progress=progress)
    save(model, out_stem)
    return {"sha256": read_metadata(out_stem)["sha256"], "images": len(data), "render_s": render_s,
            "train_s": log.seconds, "final_loss": float(np.mean(log.loss[-100:]))}
