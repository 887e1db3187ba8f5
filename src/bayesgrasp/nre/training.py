"""Training loop for any loss module (e.g. ``NRELoss(estimator)``).

``fit`` runs mini-batch gradient descent on ``loss_module(*batch)``.  A step
whose loss or gradient is not finite is skipped (counted), so one bad batch
never corrupts the weights or the optimizer's moments.  With a validation
loader, the weights with the lowest validation loss are restored at the end;
``patience`` stops early after that many epochs without improvement.

Checkpointing (``checkpoint_path=stem``), written atomically after every epoch:

- ``<stem>.last.pt``: everything needed to resume (weights, optimizer and
  scheduler state, history, best weights, the loaders' generator states);
- ``<stem>.best.pt`` (+ ``<stem>.best.json`` when the estimator is a
  registered checkpointable, so :func:`bayesgrasp.models.checkpoint.load` can
  rebuild it): the estimator with the best monitored loss.

``fit(..., resume=True)`` continues from ``<stem>.last.pt``; with the same
seeds on CPU the result equals an uninterrupted run.  Give every DataLoader a
``generator`` (a torch DataLoader without one draws its shuffling and worker
seeds from torch's global RNG, which bayesgrasp never relies on).
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from bayesgrasp.models import checkpoint as _ckpt

ProgressFn = Callable[[int, float, float], None]
"""progress(epoch, train_loss, val_loss); val_loss is NaN without a val loader."""

OPTIMIZERS = ("adam", "adamw", "sgd")
SCHEDULERS = ("cosine", "plateau")


@dataclass
class TrainingHistory:
    """What happened during ``fit``.

    ``train_loss[e]`` is the mean finite step loss of epoch ``e``;
    ``val_loss[e]`` the mean validation loss (NaN without a val loader);
    ``best_epoch`` indexes the epoch whose weights were kept (by val loss, or
    train loss without a val loader); ``stop_reason`` is ``"epochs"``,
    ``"early_stopping"`` or ``"max_steps"``.
    """

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    lr: list[float] = field(default_factory=list)
    best_epoch: int | None = None
    best_loss: float = math.inf
    n_steps: int = 0
    n_skipped_nonfinite: int = 0
    time_s: float = 0.0
    stop_reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainingHistory:
        return cls(**{k: (list(v) if isinstance(v, list) else v) for k, v in d.items()})


def _call(loss_module: nn.Module, batch: Any) -> torch.Tensor:
    if isinstance(batch, Mapping):
        return loss_module(**batch)
    if isinstance(batch, (tuple, list)):
        return loss_module(*batch)
    return loss_module(batch)


def _batch_size(batch: Any) -> int:
    first = next(iter(batch.values())) if isinstance(batch, Mapping) else (
        batch[0] if isinstance(batch, (tuple, list)) else batch
    )
    return int(first.shape[0]) if isinstance(first, torch.Tensor) and first.dim() > 0 else 1


def _make_optimizer(name: str, params: list[nn.Parameter], lr: float, weight_decay: float) -> torch.optim.Optimizer:
    if name == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=weight_decay)
    raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {name!r}")


def _make_scheduler(name: str | None, opt: torch.optim.Optimizer, epochs: int) -> Any:
    if name is None:
        return None
    if name == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)
    if name == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=2)
    raise ValueError(f"scheduler must be None or one of {SCHEDULERS}, got {name!r}")


def _loader_generator(loader: Any) -> torch.Generator | None:
    g = getattr(loader, "generator", None)
    return g if isinstance(g, torch.Generator) else None


def _best_target(loss_module: nn.Module) -> nn.Module:
    est = getattr(loss_module, "estimator", None)
    return est if isinstance(est, nn.Module) else loss_module


def _save_best(target: nn.Module, stem: str) -> None:
    try:
        _ckpt.registered_name(target)
        registered = hasattr(target, "get_config")
    except TypeError:
        registered = False
    if registered:
        _ckpt.save(target, stem + ".best")
    else:
        state = {k: v.detach().cpu().clone() for k, v in target.state_dict().items()}
        _ckpt.atomic_write(stem + ".best.pt", lambda f: torch.save(state, f))


def evaluate(loss_module: nn.Module, loader: Iterable[Any]) -> float:
    """Mean loss over ``loader`` (weighted by batch size), without gradients."""
    was_training = loss_module.training
    loss_module.eval()
    total, count = 0.0, 0
    try:
        with torch.no_grad():
            for batch in loader:
                n = _batch_size(batch)
                total += float(_call(loss_module, batch)) * n
                count += n
    finally:
        loss_module.train(was_training)
    if count == 0:
        raise ValueError("the validation loader yielded no batches")
    return total / count


def fit(
    loss_module: nn.Module,
    train_loader: Iterable[Any],
    val_loader: Iterable[Any] | None = None,
    *,
    epochs: int,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    optimizer: str = "adam",
    scheduler: str | None = None,
    clip_norm: float | None = 1.0,
    patience: int | None = None,
    checkpoint_path: str | os.PathLike[str] | None = None,
    resume: bool = False,
    progress: ProgressFn | None = None,
    max_steps: int | None = None,
) -> TrainingHistory:
    """Train the parameters of ``loss_module`` (and so of its estimator).

    Args:
        loss_module: a module whose ``forward(*batch)`` returns a scalar loss;
            batches that are dicts are passed as keyword arguments.
        train_loader: iterable of batches, re-iterated every epoch.
        val_loader: optional iterable of batches for the validation loss.
        epochs: total number of epochs (including any already done, on resume).
        lr, weight_decay: optimizer settings.
        optimizer: ``"adam"``, ``"adamw"`` or ``"sgd"`` (momentum 0.9).
        scheduler: None, ``"cosine"`` (anneal to 0 over ``epochs``, stepped per
            epoch) or ``"plateau"`` (halve the lr after 3 epochs without
            improvement of the monitored loss).
        clip_norm: max global gradient norm (None: no clipping).
        patience: stop after this many epochs without a lower val loss
            (needs ``val_loader``).
        checkpoint_path: file stem for ``.last.pt`` / ``.best.pt`` (see module doc).
        resume: continue from ``<checkpoint_path>.last.pt`` if it exists.
        progress: called after each epoch as ``progress(epoch, train, val)``.
        max_steps: stop after this many batches in total.

    Returns:
        The :class:`TrainingHistory`; ``loss_module`` holds the best weights
        (by val loss) when a val loader is given, else the last ones.
    """
    if not isinstance(loss_module, nn.Module):
        raise TypeError(f"loss_module must be an nn.Module, got {type(loss_module).__name__}")
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise ValueError(f"epochs must be an int >= 1, got {epochs!r}")
    if not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"lr must be finite and > 0, got {lr!r}")
    if not (weight_decay >= 0 and math.isfinite(weight_decay)):
        raise ValueError(f"weight_decay must be finite and >= 0, got {weight_decay!r}")
    if clip_norm is not None and not (clip_norm > 0 and math.isfinite(clip_norm)):
        raise ValueError(f"clip_norm must be None or finite and > 0, got {clip_norm!r}")
    if patience is not None:
        if isinstance(patience, bool) or not isinstance(patience, int) or patience < 1:
            raise ValueError(f"patience must be None or an int >= 1, got {patience!r}")
        if val_loader is None:
            raise ValueError("patience (early stopping) needs a val_loader")
    if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be None or an int >= 1, got {max_steps!r}")
    if resume and checkpoint_path is None:
        raise ValueError("resume=True needs a checkpoint_path")
    params = [p for p in loss_module.parameters() if p.requires_grad]
    if not params:
        raise ValueError("loss_module has no trainable parameters")

    opt = _make_optimizer(optimizer, params, lr, weight_decay)
    sched = _make_scheduler(scheduler, opt, epochs)
    stem = None if checkpoint_path is None else str(checkpoint_path)
    gens = {"train": _loader_generator(train_loader), "val": _loader_generator(val_loader)}

    history = TrainingHistory()
    best_state: dict[str, torch.Tensor] | None = None
    bad_epochs = 0
    start_epoch = 0
    last_file = None if stem is None else Path(stem + ".last.pt")
    if resume and last_file is not None and last_file.exists():
        state = torch.load(last_file, map_location="cpu", weights_only=True)
        if state.get("optimizer_name") != optimizer or state.get("scheduler_name") != scheduler:
            raise ValueError(
                f"{last_file} was written with optimizer={state.get('optimizer_name')!r}, "
                f"scheduler={state.get('scheduler_name')!r}; resume with the same settings"
            )
        loss_module.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        if sched is not None:
            sched.load_state_dict(state["scheduler"])
        for key, g in gens.items():
            saved = state["generator_states"].get(key)
            if g is not None and saved is not None:
                g.set_state(saved)
        history = TrainingHistory.from_dict(state["history"])
        best_state = state["best_state"]
        bad_epochs = int(state["bad_epochs"])
        start_epoch = int(state["epoch"])

    was_training = loss_module.training
    t0 = time.perf_counter() - history.time_s
    stop_reason = "epochs"
    if history.stop_reason in ("early_stopping", "max_steps"):
        stop_reason = history.stop_reason  # a finished run resumes as finished
        start_epoch = epochs
    for epoch in range(start_epoch, epochs):
        loss_module.train()
        total, n_finite, hit_max = 0.0, 0, False
        for batch in train_loader:
            if max_steps is not None and history.n_steps >= max_steps:
                hit_max = True
                break
            history.n_steps += 1
            opt.zero_grad(set_to_none=True)
            loss = _call(loss_module, batch)
            if loss.dim() != 0:
                raise ValueError(f"loss_module must return a scalar, got shape {tuple(loss.shape)}")
            if not bool(torch.isfinite(loss)):
                history.n_skipped_nonfinite += 1
                continue
            loss.backward()
            norm = torch.nn.utils.clip_grad_norm_(params, clip_norm if clip_norm is not None else math.inf)
            if not bool(torch.isfinite(norm)):
                # clip_grad_norm_ may have scaled grads by NaN; they are dropped here.
                opt.zero_grad(set_to_none=True)
                history.n_skipped_nonfinite += 1
                continue
            opt.step()
            total += float(loss.detach())
            n_finite += 1
        if max_steps is not None and history.n_steps >= max_steps:
            hit_max = True
        train_loss = total / n_finite if n_finite else math.nan
        val_loss = evaluate(loss_module, val_loader) if val_loader is not None else math.nan
        monitored = val_loss if val_loader is not None else train_loss
        history.train_loss.append(train_loss)
        history.val_loss.append(val_loss)
        history.lr.append(float(opt.param_groups[0]["lr"]))
        if sched is not None:
            if scheduler == "plateau":
                sched.step(monitored if math.isfinite(monitored) else math.inf)
            else:
                sched.step()

        if math.isfinite(monitored) and monitored < history.best_loss:
            history.best_loss = monitored
            history.best_epoch = epoch
            best_state = copy.deepcopy(loss_module.state_dict())
            bad_epochs = 0
            if stem is not None:
                _save_best(_best_target(loss_module), stem)
        else:
            bad_epochs += 1
        if patience is not None and bad_epochs >= patience:
            stop_reason = "early_stopping"
        elif hit_max:
            stop_reason = "max_steps"
        history.time_s = time.perf_counter() - t0
        if stop_reason != "epochs":
            history.stop_reason = stop_reason

        if stem is not None:
            snapshot = {
                "epoch": epoch + 1,
                "optimizer_name": optimizer,
                "scheduler_name": scheduler,
                "model": loss_module.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": None if sched is None else sched.state_dict(),
                "generator_states": {k: (None if g is None else g.get_state()) for k, g in gens.items()},
                "history": history.to_dict(),
                "best_state": best_state,
                "bad_epochs": bad_epochs,
            }
            _ckpt.atomic_write(stem + ".last.pt", lambda f: torch.save(snapshot, f))
        if progress is not None:
            progress(epoch, train_loss, val_loss)
        if stop_reason != "epochs":
            break

    if val_loader is not None and best_state is not None:
        loss_module.load_state_dict(best_state)
    loss_module.train(was_training)
    history.stop_reason = stop_reason
    history.time_s = time.perf_counter() - t0
    return history
