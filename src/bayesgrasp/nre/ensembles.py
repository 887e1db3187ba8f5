"""Ensembles of ratio estimators, with the same API as one estimator.

Combination rules for K members with outputs ``l_k = log r_k``:

- ``"mean_ratio"``: ``log (1/K) sum_k r_k = logsumexp_k(l_k) - log K``.  This
  is the seed's Ch. 8 "log r = log mean exp(log r_k)" and its Ch. 10
  "r = mean r_k": the same quantity, computed in log space for stability.
- ``"mean_log"``: ``(1/K) sum_k l_k``, the log of the geometric mean of ratios.
- ``"mean_prob"``: average the classifier probabilities ``d_k = sigmoid(l_k)``,
  then return ``logit(mean_k d_k)``, computed as
  ``logsumexp_k log sigmoid(l_k) - logsumexp_k log sigmoid(-l_k)``.
- ``"min"``: ``min_k l_k``, the most pessimistic member: an optimiser of the
  combined ratio can only climb where every member agrees, so it cannot ride one
  member's error (the optimiser's curse; docs/BENCHMARKS.md 11.15).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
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

COMBINES = ("mean_ratio", "mean_log", "mean_prob", "min")
MEMBER_OUTPUTS = ("log_ratio", "logit")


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
    if combine == "min":
        return log_r.amin(dim=0)
    raise ValueError(f"combine must be one of {COMBINES}, got {combine!r}")


@register_checkpointable("RatioEnsemble")
class RatioEnsemble(nn.Module):
    """K ratio estimators combined into one ``log r``.

    Members need ``forward(theta, x)``; for ``embed_x`` / ``forward_embedded``
    they also need those methods and an int ``x_embedded_features``.  The
    ensemble's x embedding is the members' embeddings concatenated along the
    last axis, (*, sum_k E_k), so it broadcasts and indexes like one tensor.

    Batched evaluation: when the members' class has a classmethod
    ``stack(members, *, detach) -> batched form or None`` (e.g.
    :meth:`~bayesgrasp.nre.grasp_estimators.GraspRatioEstimator.stack`),
    ``forward_embedded`` evaluates all members in one batched pass instead of
    member by member (equal up to float round-off).  The batched form is built
    from the members on first use and rebuilt whenever a parameter changes
    (new storage or an in-place update; after replacing a layer inside a
    member, call :meth:`clear_stacked`); when gradients to the parameters may
    be needed (grad mode on and a parameter requires grad) it is built afresh
    from differentiable views, so training through the ensemble is unchanged.
    ``member_log_r_embedded(..., batched=False)`` is the member-by-member form.

    Member outputs.  With ``member_output="log_ratio"`` (default) a member's output is its
    log r.  With ``"logit"`` the members are success classifiers, their output the logit of
    p(S = 1 | theta, x), and their log ratio is ``log sigmoid(logit) - log_base_rate``
    (r = p(S = 1 | h, obs) / p(S = 1 | obs) with ``log_base_rate`` = log p(S = 1 | obs), e.g. the
    training scenes' rate under the prior): every ``member_log_r*`` method returns that log
    ratio, so planners and the combine rules see a ratio either way.
    """

    def __init__(self, members: Sequence[nn.Module], combine: str = "mean_ratio", *,
                 member_output: str = "log_ratio", log_base_rate: float = 0.0) -> None:
        super().__init__()
        members = list(members)
        if not members:
            raise ValueError("members must hold at least one estimator")
        for k, m in enumerate(members):
            if not isinstance(m, nn.Module):
                raise TypeError(f"members[{k}] must be an nn.Module, got {type(m).__name__}")
        if combine not in COMBINES:
            raise ValueError(f"combine must be one of {COMBINES}, got {combine!r}")
        if member_output not in MEMBER_OUTPUTS:
            raise ValueError(f"member_output must be one of {MEMBER_OUTPUTS}, got {member_output!r}")
        if isinstance(log_base_rate, bool) or not isinstance(log_base_rate, (int, float)) \
                or not math.isfinite(log_base_rate) or log_base_rate > 0:
            raise ValueError(f"log_base_rate must be a finite number <= 0 (a log probability), got {log_base_rate!r}")
        if member_output == "log_ratio" and log_base_rate != 0.0:
            raise ValueError("log_base_rate applies to member_output='logit' only")
        self.members = nn.ModuleList(members)
        self.combine = combine
        self.member_output = member_output
        self.log_base_rate = float(log_base_rate)
        sizes = [getattr(m, "x_embedded_features", None) for m in members]
        self._embed_sizes: list[int] | None = sizes if all(isinstance(s, int) for s in sizes) else None  # type: ignore[assignment]
        self.x_embedded_features = sum(self._embed_sizes) if self._embed_sizes is not None else None
        self._stacked_cache: tuple[tuple[Any, ...], Any] | None = None
        self._param_list: tuple[tuple[int, ...], list[nn.Parameter]] | None = None

    def _as_log_ratio(self, out: torch.Tensor) -> torch.Tensor:
        """Members' outputs (K, *) -> their log ratios (K, *) (see the class docstring)."""
        if self.member_output == "log_ratio":
            return out
        return F.logsigmoid(out) - self.log_base_rate

    def member_log_r(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Per-member log r: theta (*a, D), x (*b, X) -> (K, broadcast(*a, *b))."""
        return self._as_log_ratio(torch.stack([m(theta, x) for m in self.members]))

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

    def _parameters_cached(self) -> list[nn.Parameter]:
        # Walking the module tree costs ~0.5 ms per call: list the parameters once per set of members.
        ids = tuple(id(m) for m in self.members)
        if self._param_list is None or self._param_list[0] != ids:
            self._param_list = (ids, list(self.parameters()))
        return self._param_list[1]

    def _parameter_key(self) -> tuple[Any, ...]:
        return tuple((id(p), p.data_ptr(), p._version, p.dtype, p.device) for p in self._parameters_cached())

    def clear_stacked(self) -> None:
        """Forget the batched form and the parameter list (after replacing a layer inside a member)."""
        self._stacked_cache = None
        self._param_list = None

    def stacked(self, *, detach: bool = True) -> Any | None:
        """The members' batched form (see the class docstring), or None when they cannot be stacked.

        With ``detach=True`` (inference) it is cached and rebuilt only when a
        parameter changed; ``detach=False`` builds differentiable views afresh.
        """
        first = self.members[0]
        stack = getattr(type(first), "stack", None)
        if not callable(stack) or any(type(m) is not type(first) for m in self.members):
            return None
        if not detach:
            return stack(list(self.members), detach=False)
        key = self._parameter_key()
        if self._stacked_cache is None or self._stacked_cache[0] != key:
            self._stacked_cache = (key, stack(list(self.members), detach=True))
        return self._stacked_cache[1]

    def _needs_parameter_grad(self) -> bool:
        return torch.is_grad_enabled() and any(p.requires_grad for p in self._parameters_cached())

    def member_log_r_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor, *, batched: bool = True) -> torch.Tensor:
        """Per-member log r: theta (*a, D), x_embedded (*b, sum_k E_k) -> (K, broadcast(*a, *b)).

        ``batched=True`` evaluates the members in one pass where they can be
        stacked; ``batched=False`` calls them one by one.
        """
        sizes = self._need_embedding_api()
        check_tensor(x_embedded, "x_embedded")
        check_last_dim(x_embedded, sum(sizes), "x_embedded")
        if batched:
            stacked = self.stacked(detach=not self._needs_parameter_grad())
            if stacked is not None:
                return self._as_log_ratio(stacked.member_log_r_embedded(theta, x_embedded))
        parts = x_embedded.split(sizes, dim=-1)
        return self._as_log_ratio(torch.stack([m.forward_embedded(theta, e) for m, e in zip(self.members, parts)]))

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """theta (*a, D), x_embedded (*b, sum_k E_k) -> (broadcast(*a, *b),)."""
        return combine_log_ratios(self.member_log_r_embedded(theta, x_embedded), self.combine)

    def embedded_evaluator(self, x_embedded: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        """log r against one fixed embedded observation, for inference: theta (*, D) -> (*,).

        x_embedded: (sum_k E_k,) or (1, sum_k E_k).  The parameters are read
        detached (no gradient reaches them; gradients with respect to theta
        flow), the observation's stacked planes are prepared once, and the
        batched form follows parameter changes.  A batched form with
        ``member_log_r_inference`` (6-DoF grasp members: the same values, a
        hand-written gradient in theta) is called through it.  Members that cannot be
        stacked are evaluated by :meth:`forward_embedded`.
        """
        sizes = self._need_embedding_api()
        check_tensor(x_embedded, "x_embedded")
        check_last_dim(x_embedded, sum(sizes), "x_embedded")
        if x_embedded.numel() != sum(sizes):
            raise ValueError(f"x_embedded must hold one observation, got shape {tuple(x_embedded.shape)}")
        x_one = x_embedded.detach().reshape(1, -1)
        if self.stacked(detach=True) is None:
            return lambda theta: self.forward_embedded(theta, x_one[0])
        prepared: dict[str, Any] = {}

        def log_r(theta: torch.Tensor) -> torch.Tensor:
            stacked = self.stacked(detach=True)
            if prepared.get("stacked") is not stacked:  # first call, or the parameters changed
                prepared["stacked"] = stacked
                prepared["planes"] = stacked.stacked_planes(x_one).map(lambda p: p.contiguous())
                fast = callable(getattr(stacked, "member_log_r_inference", None))
                prepared["stack"] = prepared["planes"].stack() if fast else None
            theta = stacked.check_theta(theta)
            shape = theta.shape[:-1]
            if theta.numel() == 0:  # no grasps: nothing to crop (the box reshape needs >= 1 row)
                return combine_log_ratios(theta.new_zeros(stacked.k, *shape).to(stacked.dtype), self.combine)
            flat = theta.reshape(1, -1, theta.shape[-1])
            if prepared["stack"] is not None:  # e.g. a hand-written gradient in theta
                out = stacked.member_log_r_inference(flat, prepared["planes"], prepared["stack"])  # (K, 1, M)
            else:
                out = stacked.member_log_r_planes(flat, prepared["planes"])
            return combine_log_ratios(self._as_log_ratio(out.reshape(out.shape[0], *shape)), self.combine)

        return log_r

    def get_config(self) -> dict[str, Any]:
        config: dict[str, Any] = {"members": [module_to_config(m) for m in self.members], "combine": self.combine}
        if self.member_output != "log_ratio":  # the default stays out: older checkpoints' configs are unchanged
            config["member_output"] = self.member_output
            config["log_base_rate"] = self.log_base_rate
        return config

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RatioEnsemble:
        return cls([module_from_config(m) for m in config["members"]], config.get("combine", "mean_ratio"),
                   member_output=config.get("member_output", "log_ratio"),
                   log_base_rate=float(config.get("log_base_rate", 0.0)))
