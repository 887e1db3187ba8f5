"""Training of the Ch. 7 networks on the study's data.

- :func:`train_success`: the grasp-only classifier of S given h on *all* lift tests,
  balanced (half successes, half failures per batch), then its base rate p(S=1)
  set so it returns log r(S=1 | h) (:class:`~bayesgrasp.nre.multifinger.SuccessRatio`).
- :func:`train_factor`: an observation factor r(obs | S=1, h) (the image's or the
  state's) by :class:`~bayesgrasp.nre.losses.NRELoss` on *successful* tuples only
  (:func:`successes`): joint (h, obs) pairs against pairs with h shuffled in the batch.

Scenes are split into train and validation by scene (:func:`split_scenes`); every
run of :func:`~bayesgrasp.nre.training.fit` keeps the weights with the lowest
validation loss.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp.nre.losses import NRELoss
from bayesgrasp.nre.multifinger import ImageRatio, StateRatio, SuccessRatio, preprocess_depth
from bayesgrasp.nre.training import TrainingHistory, fit
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["BalancedBCELoss", "split_scenes", "successes", "train_success", "train_factor", "factor_inputs"]

_STEPS_PER_EPOCH = 100


class BalancedBCELoss(nn.Module):
    """Class-balanced BCE of a :class:`SuccessRatio`'s logit: (mean over S=1 + mean over S=0) / 2.

    ``forward(theta (B, 8), label (B,))`` -> scalar; a batch needs both classes.
    """

    def __init__(self, model: SuccessRatio) -> None:
        super().__init__()
        self.model = model

    def forward(self, theta: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        y = label.to(torch.float32)
        if not (bool((y > 0.5).any()) and bool((y < 0.5).any())):
            raise ValueError("a balanced batch needs both successes and failures")
        bce = F.binary_cross_entropy_with_logits(self.model.logit(theta), y, reduction="none")
        pos = y > 0.5
        return 0.5 * (bce[pos].mean() + bce[~pos].mean())


class _BalancedBatches:
    """An epoch of ``steps`` batches, half successes and half failures, drawn with replacement."""

    def __init__(self, h: torch.Tensor, label: torch.Tensor, batch: int, steps: int, generator: torch.Generator):
        self.h, self.label = h, label
        self.pos = torch.nonzero(label).squeeze(-1)
        self.neg = torch.nonzero(~label).squeeze(-1)
        self.batch, self.steps, self.g = batch, steps, generator

    def __iter__(self) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        half = max(1, self.batch // 2)
        for _ in range(self.steps):
            i = self.pos[torch.randint(len(self.pos), (half,), generator=self.g)]
            j = self.neg[torch.randint(len(self.neg), (half,), generator=self.g)]
            idx = torch.cat([i, j])
            yield self.h[idx], self.label[idx]


class _Shuffled:
    """Epochs of shuffled mini-batches of aligned tensors (the last short batch dropped if < 2)."""

    def __init__(self, tensors: tuple[torch.Tensor, ...], batch: int, generator: torch.Generator | None):
        self.tensors, self.batch, self.g = tensors, batch, generator

    def __iter__(self) -> Iterator[tuple[torch.Tensor, ...]]:
        n = len(self.tensors[0])
        order = torch.randperm(n, generator=self.g) if self.g is not None else torch.arange(n)
        for a in range(0, n, self.batch):
            idx = order[a:a + self.batch]
            if len(idx) >= 2:
                yield tuple(t[idx] for t in self.tensors)


def split_scenes(n_scenes: int, val_fraction: float, seed: SeedLike) -> tuple[np.ndarray, np.ndarray]:
    """Scene rows for training and validation: ``(train (n - v,), val (v,))``, v >= 1."""
    if n_scenes < 2:
        raise ValueError(f"need >= 2 scenes to hold one out, got {n_scenes}")
    perm = torch.randperm(n_scenes, generator=torch_generator(seed)).numpy()
    v = min(n_scenes - 1, max(1, round(val_fraction * n_scenes)))
    return np.sort(perm[v:]), np.sort(perm[:v])


def successes(data: dict[str, np.ndarray], scenes: np.ndarray) -> np.ndarray:
    """Indices of the successful grasps of scene rows ``scenes``: (k,) int64."""
    in_set = np.isin(data["grasp_scene"], scenes)
    return np.nonzero(in_set & data["label"])[0]


def train_success(data: dict[str, np.ndarray], train: np.ndarray, val: np.ndarray, *, low: Sequence[float],
                  high: Sequence[float],
                  steps: int, batch: int, seed: SeedLike,
                  progress: Callable[[int, float, float], None] | None = None) -> tuple[SuccessRatio, TrainingHistory]:
    """The grasp-only success classifier on every grasp of the ``train`` scenes.

    Raises:
        ValueError: the training scenes hold no success or no failure.
    """
    g = torch_generator(seed)
    model = SuccessRatio(low, high, seed=int(torch.randint(0, 2**31, (1,), generator=g)))
    rows = np.isin(data["grasp_scene"], train)
    h = torch.as_tensor(data["h"][rows])
    y = torch.as_tensor(data["label"][rows])
    n_pos = int(y.sum())
    if n_pos == 0 or n_pos == len(y):
        raise ValueError(f"the training scenes hold {n_pos} successes of {len(y)} grasps: the success "
                         f"classifier needs both (raise train_scenes or grasps_per_scene)")
    vrows = np.isin(data["grasp_scene"], val)
    vy = torch.as_tensor(data["label"][vrows])
    val_loader = None
    if bool(vy.any()) and not bool(vy.all()):
        val_loader = [(torch.as_tensor(data["h"][vrows]), vy)]
    epochs = max(1, steps // _STEPS_PER_EPOCH)
    loader = _BalancedBatches(h, y, batch, min(steps, _STEPS_PER_EPOCH), g)
    hist = fit(BalancedBCELoss(model), loader, val_loader, epochs=epochs, lr=1e-3, weight_decay=1e-5,
               progress=progress)
    model.set_base_rate(n_pos / len(y))
    return model, hist


def factor_inputs(kind: str, data: dict[str, np.ndarray], scene_rows: np.ndarray) -> torch.Tensor:
    """Observations of scene rows ``scene_rows`` for factor ``kind`` ("image": preprocessed (k, H, W),
    "state": (k, 17))."""
    if kind == "image":
        return preprocess_depth(torch.as_tensor(data["depth"][scene_rows]))
    if kind == "state":
        return torch.as_tensor(data["state"][scene_rows])
    raise ValueError(f"kind must be 'image' or 'state', got {kind!r}")


def train_factor(kind: str, data: dict[str, np.ndarray], train: np.ndarray, val: np.ndarray, *,
                 low: Sequence[float], high: Sequence[float],
                 epochs: int, batch: int, seed: SeedLike,
                 progress: Callable[[int, float, float], None] | None = None,
                 ) -> tuple[ImageRatio | StateRatio, TrainingHistory, dict[str, Any]]:
    """r(obs | S=1, h) for ``kind`` "image" or "state", trained on the successful tuples only.

    Returns:
        (model, history, info) with info = {"n_train": successes used, "n_val": ...}.

    Raises:
        ValueError: fewer than 2 successes in the training scenes.
    """
    g = torch_generator(seed)
    tr, va = successes(data, train), successes(data, val)
    if len(tr) < 2:
        raise ValueError(f"the training scenes hold {len(tr)} successes; the {kind} factor needs >= 2 "
                         f"(raise train_scenes or grasps_per_scene)")
    init_seed = int(torch.randint(0, 2**31, (1,), generator=g))
    if kind == "image":
        shape = tuple(data["depth"].shape[1:])
        model: ImageRatio | StateRatio = ImageRatio(low, high, image_shape=shape, seed=init_seed)
    else:
        model = StateRatio(low, high, state_dim=int(data["state"].shape[1]), seed=init_seed)
        model.set_standardisation(torch.as_tensor(data["state"][np.unique(data["grasp_scene"][tr])]))
    x_tr = factor_inputs(kind, data, data["grasp_scene"][tr])
    loader = _Shuffled((torch.as_tensor(data["h"][tr]), x_tr), batch, g)
    val_loader = None
    if len(va) >= 2:
        val_loader = list(_Shuffled((torch.as_tensor(data["h"][va]),
                                     factor_inputs(kind, data, data["grasp_scene"][va])), 4 * batch,
                                    torch_generator(0)))
    # No weight decay: with Adam, an L2 term on a plateau (log r ~ 0 while the CNN finds the object)
    # becomes unit-size steps towards 0 that erase the weights before the signal arrives.
    hist = fit(NRELoss(model), loader, val_loader, epochs=epochs, lr=1e-3, weight_decay=0.0,
               progress=progress)
    return model, hist, {"n_train": int(len(tr)), "n_val": int(len(va))}
