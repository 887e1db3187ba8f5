"""Ensembles of ratio estimators, with the same API as one estimator.

Combination rules for K members with outputs ``l_k = log r_k``:

- ``"mean_ratio"``: ``log (1/K) sum_k r_k = logsumexp_k(l_k) - log K``.  This
  is the seed's Ch. 8 "log r = log mean exp(log r_k)" and its Ch. 10
  "r = mean r_k": the same quantity, computed in log space for stability.
- ``"mean_log"``: ``(1/K) sum_k l_k``, the log of the geometric mean of ratios.
- ``"mean_prob"``: average the classifier probabilities ``d_k = sigmoid(l_k)``,
  then return ``logit(mean_k d_k)``, computed as
  ``logsumexp_k log sigmoid(l_k) - logsumexp_k log sigmoid(-l_k)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp._checks import check_last_dim, check_tensor
from bayesgrasp.models.checkpoint import (
    module_from_config,
    module_to_config,
    register_checkpointable,
)

COMBINES = ("mean_ratio", "mean_log", "mean_prob")


def combine_log_ratios(log_r: torch.Tensor, combine: str) -> torch.Tensor:
    """Combine member outputs: log_r (K, *) -> (*,) by the rule ``combine``."""
    check_tensor(log_r, "log_r")
    if log_r.dim() < 1 or log_r.shape[0] < 1:
        raise ValueError(f"log_r must have shape (K, *) with K >= 1, got {tuple(log_r.shape)}")
    k = log_r.shape[0]
    if combine == "mean_ratio":
        return torch.logsumexp(log_r, dim=0) - math.log(k)
    if combine == "mean_log":
        return log_r.mean(dim=0)
    if combine == "mean_prob":
        return torch.logsumexp(F.logsigmoid(log_r), dim=0) - torch.logsumexp(F.logsigmoid(-log_r), dim=0)
    raise ValueError(f"combine must be one of {COMBINES}, got {combine!r}")


@register_checkpointable("RatioEnsemble")
class RatioEnsemble(nn.Module):
    """K ratio estimators combined into one ``log r``.

    Members need ``forward(theta, x)``; for ``embed_x`` / ``forward_embedded``
    they also need those methods and an int ``x_embedded_features``.  The
    ensemble's x embedding is the members' embeddings concatenated along the
    last axis, (*, sum_k E_k), so it broadcasts and indexes like one tensor.
    """

    def __init__(self, members: Sequence[nn.Module], combine: str = "mean_ratio") -> None:
        super().__init__()
        members = list(members)
        if not members:
            raise ValueError("members must hold at least one estimator")
        for k, m in enumerate(members):
            if not isinstance(m, nn.Module):
                raise TypeError(f"members[{k}] must be an nn.Module, got {type(m).__name__}")
        if combine not in COMBINES:
            raise ValueError(f"combine must be one of {COMBINES}, got {combine!r}")
        self.members = nn.ModuleList(members)
        self.combine = combine
        sizes = [getattr(m, "x_embedded_features", None) for m in members]
        self._embed_sizes: list[int] | None = sizes if all(isinstance(s, int) for s in sizes) else None  # type: ignore[assignment]
        self.x_embedded_features = sum(self._embed_sizes) if self._embed_sizes is not None else None

    def member_log_r(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Per-member log r: theta (*a, D), x (*b, X) -> (K, broadcast(*a, *b))."""
        return torch.stack([m(theta, x) for m in self.members])

    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """theta (*a, D), x (*b, X) -> combined log r (broadcast(*a, *b),)."""
        return combine_log_ratios(self.member_log_r(theta, x), self.combine)

    def _need_embedding_api(self) -> list[int]:
        if self._embed_sizes is None:
            raise TypeError("every member needs embed_x, forward_embedded and an int x_embedded_features")
        return self._embed_sizes

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """x (*, X) -> concatenated member embeddings (*, sum_k E_k)."""
        self._need_embedding_api()
        return torch.cat([m.embed_x(x) for m in self.members], dim=-1)

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """theta (*a, D), x_embedded (*b, sum_k E_k) -> (broadcast(*a, *b),)."""
        sizes = self._need_embedding_api()
        check_tensor(x_embedded, "x_embedded")
        check_last_dim(x_embedded, sum(sizes), "x_embedded")
        parts = x_embedded.split(sizes, dim=-1)
        log_r = torch.stack([m.forward_embedded(theta, e) for m, e in zip(self.members, parts)])
        return combine_log_ratios(log_r, self.combine)

    def get_config(self) -> dict[str, Any]:
        return {"members": [module_to_config(m) for m in self.members], "combine": self.combine}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RatioEnsemble:
        return cls([module_from_config(m) for m in config["members"]], config.get("combine", "mean_ratio"))
