"""Training objectives for ratio estimators; each wraps any estimator.

An estimator is any module ``estimator(theta (*, D), x (*, X)) -> log_r (*,)``.
If it also has ``embed_x`` / ``forward_embedded`` (as
:class:`~bayesgrasp.nre.estimators.RatioEstimator` and
:class:`~bayesgrasp.nre.ensembles.RatioEnsemble` do), each batch of x is
encoded once for the joint and the marginal pairs.

The classifier ``d = sigmoid(log_r)`` separates joint pairs (label 1) from
pairs drawn from the product of marginals (label 0); at the optimum
``log_r = log p(theta, x) / (p(theta) p(x))``.

Importance weights (``weight``, shape (B,), non-negative) correct for data
simulated from a proposal p~(theta) instead of the prior p(theta):
``w_i = p(theta_i) / p~(theta_i)`` up to a constant.  A joint pair i gets
weight ``w_i``; a marginal pair (theta_j, x_i) gets ``w_i * w_j`` (x_i came
from the weighted joint, theta_j from the weighted marginal).  Each
expectation is self-normalised, ``E[f] ~ sum_i w_i f_i / sum_i w_i``, so weights
need no normalising and all-ones weights equal the unweighted loss.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp._checks import check_finite, check_shape, check_tensor

LOG2 = math.log(2.0)


def _log_r_pairs(estimator: nn.Module, theta: torch.Tensor, theta_neg: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """log r of (theta_i, x_i) and (theta_neg_i, x_i): -> (2, B)."""
    both = torch.stack((theta, theta_neg))  # (2, B, D)
    # An ensemble of plain members has the methods but x_embedded_features None.
    if (
        hasattr(estimator, "embed_x")
        and hasattr(estimator, "forward_embedded")
        and getattr(estimator, "x_embedded_features", 0) is not None
    ):
        return estimator.forward_embedded(both, estimator.embed_x(x))
    return estimator(both, x.unsqueeze(0).expand(2, *x.shape))


def _check_batch(theta: torch.Tensor, x: torch.Tensor) -> int:
    check_tensor(theta, "theta")
    check_tensor(x, "x")
    if theta.dim() != 2:
        raise ValueError(f"theta must have shape (B, D), got {tuple(theta.shape)}")
    if x.dim() < 1 or x.shape[0] != theta.shape[0]:
        raise ValueError(f"x must have shape (B, ...) with B = {theta.shape[0]} (theta's), got {tuple(x.shape)}")
    if theta.shape[0] < 2:
        raise ValueError(f"a batch needs >= 2 pairs to form negatives, got B = {theta.shape[0]}")
    return theta.shape[0]


def _check_weight(weight: torch.Tensor | None, batch: int, like: torch.Tensor) -> torch.Tensor | None:
    if weight is None:
        return None
    check_tensor(weight, "weight")
    check_shape(weight, (batch,), "weight")
    check_finite(weight, "weight")
    if bool((weight < 0).any()) or not bool(weight.sum() > 0):
        raise ValueError("weight must be non-negative with a positive sum")
    return weight.to(like.dtype)


def _wmean(values: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    if weight is None:
        return values.mean()
    return (weight * values).sum() / weight.sum()


def _nre_terms(
    log_r: torch.Tensor, w_joint: torch.Tensor | None, w_marg: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    # -log sigmoid(l) = softplus(-l) and -log(1 - sigmoid(l)) = softplus(l), both stable.
    bce = _wmean(F.softplus(-log_r[0]), w_joint) + _wmean(F.softplus(log_r[1]), w_marg)
    balance = _wmean(torch.sigmoid(log_r[0]), w_joint) + _wmean(torch.sigmoid(log_r[1]), w_marg) - 1.0
    return bce, balance


class NRELoss(nn.Module):
    """Binary cross-entropy of joint vs marginal pairs (Hermans et al. 2020).

    ``loss = -E_i[log sigmoid(log r(theta_i, x_i))]
    - E_i[log(1 - sigmoid(log r(theta_{i+1 mod B}, x_i)))]``:
    negatives pair each x_i with the next theta in the batch (theta rolled by
    one), so the batch must be shuffled.  A constant ``log r = 0`` scores
    ``2 log 2``.
    """

    def __init__(self, estimator: nn.Module) -> None:
        super().__init__()
        if not isinstance(estimator, nn.Module):
            raise TypeError(f"estimator must be an nn.Module, got {type(estimator).__name__}")
        self.estimator = estimator

    def pair_log_r(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log r of joint and rolled pairs: theta (B, D), x (B, X) -> (2, B)."""
        _check_batch(theta, x)
        return _log_r_pairs(self.estimator, theta, torch.roll(theta, -1, dims=0), x)

    def _weights(self, weight: torch.Tensor | None, theta: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        w = _check_weight(weight, theta.shape[0], theta)
        return (None, None) if w is None else (w, w * torch.roll(w, -1, dims=0))

    def forward(self, theta: torch.Tensor, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """theta (B, D), x (B, X), weight (B,) or None -> scalar loss."""
        log_r = self.pair_log_r(theta, x)
        bce, _ = _nre_terms(log_r, *self._weights(weight, theta))
        return bce


class BNRELoss(NRELoss):
    """Balanced NRE (Delaunoy et al. 2022): NRE loss + ``lmbda * balance^2``.

    ``balance = E_joint[sigmoid(log r)] + E_marg[sigmoid(log r)] - 1``; the
    Bayes-optimal classifier has ``balance = 0``, and penalising it pushes the
    estimator toward conservative (not overconfident) posteriors.
    """

    def __init__(self, estimator: nn.Module, lmbda: float = 100.0) -> None:
        super().__init__(estimator)
        if not (isinstance(lmbda, (int, float)) and math.isfinite(lmbda) and lmbda >= 0):
            raise ValueError(f"lmbda must be a finite number >= 0, got {lmbda!r}")
        self.lmbda = float(lmbda)

    def balance(self, theta: torch.Tensor, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """The balance term (not squared): theta (B, D), x (B, X) -> scalar."""
        _, bal = _nre_terms(self.pair_log_r(theta, x), *self._weights(weight, theta))
        return bal

    def forward(self, theta: torch.Tensor, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """theta (B, D), x (B, X), weight (B,) or None -> scalar loss."""
        bce, bal = _nre_terms(self.pair_log_r(theta, x), *self._weights(weight, theta))
        return bce + self.lmbda * bal.square()


def within_group_successor(groups: torch.Tensor) -> torch.Tensor:
    """For each i, the index of the next element of i's group (cyclically).

    groups (B,) integer ids -> perm (B,) long, ``groups[perm] == groups``;
    elements keep their batch order inside a group, and a group of one maps
    to itself.
    """
    if not isinstance(groups, torch.Tensor) or groups.dim() != 1 or groups.is_floating_point():
        raise ValueError(f"groups must be a 1-D integer tensor, got {groups!r}")
    order = torch.sort(groups, stable=True).indices
    _, counts = torch.unique_consecutive(groups[order], return_counts=True)
    starts = torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    lengths = torch.repeat_interleave(counts, counts)
    pos = torch.arange(groups.numel(), device=groups.device)
    nxt = starts + (pos - starts + 1) % lengths
    perm = torch.empty_like(order)
    perm[order] = order[nxt]
    return perm


class LabelledNRELoss(nn.Module):
    """NRE on labelled grasp data: learns ``log r(S | h, obs)``.

    Data are tuples ``(h_i, S_i, obs_i)``: a grasp h drawn from a proposal
    p~(h | obs) that does not look at the outcome, its simulated success
    ``S_i in {0, 1}`` and the observation of the scene.  The estimator sees
    ``theta = [h, S]`` (size D + 1, S as a float 0/1 in the last entry; see
    :meth:`join`) and ``x = obs``, so one observation is embedded once for
    all grasp queries.

    Formulation.  Joint tuples ``(h_i, S_i, obs_i)`` (label 1) against tuples
    ``(h_{pi(i)}, S_i, obs_i)`` (label 0), where ``pi`` moves h to another
    tuple of the same scene (``groups``: scene ids; without them, the whole
    batch is one scene-independent pool and ``pi(i) = i + 1 mod B``).  The
    negatives are distributed as ``p~(h | obs) p(S, obs)``, the joint as
    ``p~(h | obs) p(S | h, obs) p(obs)``, so the Bayes-optimal logit is

        log r(S | h, obs) = log p(S | h, obs) - log p(S | obs),

    and ``p(h | S, obs) = r(S | h, obs) p~(h | obs)``.  Without ``groups`` this
    holds when h is drawn independently of obs (e.g. a fixed workspace prior);
    with a scene-dependent proposal, pass ``groups`` so h is only shuffled
    within its scene.  Pairs whose group has a single element have no
    negative and are left out.  Loss: the :class:`NRELoss` cross-entropy
    (plus ``lmbda * balance^2`` if ``lmbda > 0``, as in :class:`BNRELoss`),
    with the same importance-weight rule.

    For inference, ``log r(S=1 | h, obs) = estimator(join(h, ones), obs)``.
    """

    def __init__(self, estimator: nn.Module, lmbda: float = 0.0) -> None:
        super().__init__()
        if not isinstance(estimator, nn.Module):
            raise TypeError(f"estimator must be an nn.Module, got {type(estimator).__name__}")
        if not (isinstance(lmbda, (int, float)) and math.isfinite(lmbda) and lmbda >= 0):
            raise ValueError(f"lmbda must be a finite number >= 0, got {lmbda!r}")
        self.estimator = estimator
        self.lmbda = float(lmbda)

    @staticmethod
    def join(h: torch.Tensor, success: torch.Tensor | float) -> torch.Tensor:
        """theta = [h, S]: h (*, D), success (*,) or a scalar -> (*, D + 1)."""
        check_tensor(h, "h")
        s = torch.as_tensor(success, dtype=h.dtype, device=h.device)
        s = s.expand(h.shape[:-1]) if s.dim() == 0 else s
        if s.shape != h.shape[:-1]:
            raise ValueError(f"success must have shape {tuple(h.shape[:-1])}, got {tuple(s.shape)}")
        return torch.cat((h, s.unsqueeze(-1)), dim=-1)

    def pair_log_r(
        self, h: torch.Tensor, success: torch.Tensor, obs: torch.Tensor, groups: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Joint and negative log r.

        Returns:
            log_r (2, B') for the B' kept tuples, keep (B',) their indices,
            perm (B,) the index whose h each tuple's negative borrows.
        """
        batch = _check_batch(h, obs)
        if not isinstance(success, torch.Tensor) or success.shape != (batch,):
            raise ValueError(f"success must be a tensor of shape ({batch},), got {success!r}")
        s = success.to(h.dtype)
        if not bool(((s == 0) | (s == 1)).all()):
            raise ValueError("success must hold only 0 and 1")
        if groups is None:
            perm = torch.roll(torch.arange(batch, device=h.device), -1)
        else:
            if groups.shape != (batch,):
                raise ValueError(f"groups must have shape ({batch},), got {tuple(groups.shape)}")
            perm = within_group_successor(groups)
        keep = torch.nonzero(perm != torch.arange(batch, device=h.device)).squeeze(-1)
        if keep.numel() == 0:
            raise ValueError("no group has two or more tuples: no negatives can be formed")
        theta = self.join(h, s)
        theta_neg = self.join(h[perm], s)
        log_r = _log_r_pairs(self.estimator, theta[keep], theta_neg[keep], obs[keep])
        return log_r, keep, perm

    def forward(
        self,
        h: torch.Tensor,
        success: torch.Tensor,
        obs: torch.Tensor,
        weight: torch.Tensor | None = None,
        groups: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """h (B, D), success (B,), obs (B, X), weight (B,), groups (B,) -> scalar loss."""
        w = _check_weight(weight, h.shape[0], h) if h.dim() == 2 else None
        log_r, keep, perm = self.pair_log_r(h, success, obs, groups)
        w_joint = w_marg = None
        if w is not None:
            w_joint = w[keep]
            w_marg = (w * w[perm])[keep]
        bce, bal = _nre_terms(log_r, w_joint, w_marg)
        return bce + self.lmbda * bal.square() if self.lmbda > 0 else bce
