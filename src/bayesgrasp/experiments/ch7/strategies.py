"""The rows of the seed's Ch. 7 Table 1: how each strategy picks one hand configuration.

Each strategy maximises an objective over h = (x, q, g): per grasp type g, the
best of ``n_prior`` prior samples starts ``cg_steps`` Riemannian conjugate-gradient
steps on R^3 x S^3 (:func:`~bayesgrasp.inference.map.find_map`, ``method="cg"``),
and the type with the highest objective wins (the seed's Algorithm 2).  Objectives
(log r from the trained factors; MLE rows use the prior's *support*, MAP rows the prior):

============== ==================================== ==============================
key            objective                            seed's Table 1 (seen / unseen)
============== ==================================== ==============================
prior_sample   h ~ p(h) (no optimisation)           0.8
prior_map      log p(h)                             0.6
mle_grasp      log r(S=1 | h)                       43
map_grasp      log r(S=1 | h) + log p(h)            44
mle_image      ... + log r(i | S=1, h)              64 / 71
map_image      ... + log r(i | S=1, h) + log p(h)   71 / 75
mle_state      log r(S=1 | h) + log r(z | S=1, h)   80
map_state      ... + log p(h)                       85
============== ==================================== ==============================
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from bayesgrasp.distributions import ProductDistribution
from bayesgrasp.nre.multifinger import GRASP_TYPES, ImageRatio, StateRatio, SuccessRatio
from bayesgrasp.planning.multifinger import HandObjective, optimise_hands, sample_hands
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["Strategy", "STRATEGIES", "STRATEGY_KEYS", "Ch7Models", "plan_hand", "plan_hands", "Plan"]


@dataclass(frozen=True)
class Strategy:
    """One row: ``key``, the Table-1 expression ``label``, its factors and the seed's numbers."""

    key: str
    label: str
    group: str
    factors: tuple[str, ...]  # subset of ("success", "image", "state")
    use_prior: bool
    optimise: bool
    thesis_seen: float | None
    thesis_unseen: float | None


STRATEGIES: tuple[Strategy, ...] = (
    Strategy("prior_sample", "h ~ p(h)", "prior", (), True, False, 0.8, None),
    Strategy("prior_map", "argmax p(h)", "prior", (), True, True, 0.6, None),
    Strategy("mle_grasp", "argmax r(S=1 | h)", "metric", ("success",), False, True, 43.0, None),
    Strategy("map_grasp", "argmax p(h | S=1)", "metric", ("success",), True, True, 44.0, None),
    Strategy("mle_image", "argmax r(S=1, i | h)", "partial observation", ("success", "image"), False, True,
             64.0, 71.0),
    Strategy("map_image", "argmax p(h | S=1, i)", "partial observation", ("success", "image"), True, True,
             71.0, 75.0),
    Strategy("mle_state", "argmax r(S=1, z | h)", "full observation", ("success", "state"), False, True,
             80.0, None),
    Strategy("map_state", "argmax p(h | S=1, z)", "full observation", ("success", "state"), True, True,
             85.0, None),
)
STRATEGY_KEYS = tuple(s.key for s in STRATEGIES)


@dataclass
class Ch7Models:
    """The trained factors (any may be None when a strategy needing it is not run)."""

    success: SuccessRatio | None = None
    image: ImageRatio | None = None
    state: StateRatio | None = None


@dataclass
class Plan:
    """A chosen hand configuration: ``h`` (8,), its objective ``value`` and per-type values (3,)."""

    h: torch.Tensor
    value: float
    type_values: list[float]


def _log_ratio(strategy: Strategy, models: Ch7Models, image: torch.Tensor | None,
               state: torch.Tensor | None) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """log r(... | h) as a function of h (*, 8) -> (*,), with each observation embedded once."""
    parts: list[Callable[[torch.Tensor], torch.Tensor]] = []
    for f in strategy.factors:
        if f == "success":
            if models.success is None:
                raise ValueError(f"strategy {strategy.key} needs the success classifier")
            parts.append(models.success)
        elif f == "image":
            if models.image is None or image is None:
                raise ValueError(f"strategy {strategy.key} needs the image factor and an image")
            emb = models.image.embed_x(image)
            parts.append(lambda h, e=emb: models.image.forward_embedded(h, e))
        elif f == "state":
            if models.state is None or state is None:
                raise ValueError(f"strategy {strategy.key} needs the state factor and a state")
            emb = models.state.embed_x(state)
            parts.append(lambda h, e=emb: models.state.forward_embedded(h, e))
    if not parts:
        return None
    return lambda h: sum(p(h) for p in parts)


def plan_hands(strategies: Sequence[Strategy], prior: ProductDistribution, models: Ch7Models, *,
               image: torch.Tensor | None = None, state: torch.Tensor | None = None,
               n_prior: int = 1000, cg_steps: int = 20, generators: Sequence[SeedLike]) -> list[Plan]:
    """Each strategy's hand configuration for one observation, all optimised in one batch.

    Per strategy s (its own generator ``generators[s]``) and grasp type g: ``n_prior`` prior
    samples of (x, q), the best under s's objective with type g starts ``cg_steps`` steps of
    Riemannian CG (:func:`~bayesgrasp.planning.multifinger.optimise_hands`: every start is
    independent, so batching changes nothing); the type with the highest final objective wins.

    Args:
        strategies: rows of :data:`STRATEGIES`.
        prior: p(x, q) (:func:`~bayesgrasp.planning.multifinger.pose_prior`).
        models: the trained factors the strategies name.
        image: the preprocessed depth image (H, W) (image rows).
        state: the true state z (17,) (state rows).
        n_prior, cg_steps: starts drawn per strategy and CG steps.
        generators: one seed or generator per strategy.

    Returns:
        One :class:`Plan` per strategy, in order.
    """
    if len(generators) != len(strategies):
        raise ValueError(f"need one generator per strategy: {len(strategies)} strategies, {len(generators)} generators")
    plans: dict[int, Plan] = {}
    opt, objectives, gens = [], [], []
    for i, s in enumerate(strategies):
        if not s.optimise:
            h = sample_hands(prior, 1, torch_generator(generators[i]))[0]
            plans[i] = Plan(h, float(prior.log_prob(h[:7])), [float("nan")] * len(GRASP_TYPES))
            continue
        opt.append(i)
        objectives.append(HandObjective(_log_ratio(s, models, image, state), s.use_prior))
        gens.append(generators[i])
    for i, o in zip(opt, optimise_hands(objectives, prior, n_prior=n_prior, cg_steps=cg_steps, generators=gens)):
        plans[i] = Plan(o.h, o.value, o.type_values)
    return [plans[i] for i in range(len(strategies))]


def plan_hand(strategy: Strategy, prior: ProductDistribution, models: Ch7Models, *,
              image: torch.Tensor | None = None, state: torch.Tensor | None = None,
              n_prior: int = 1000, cg_steps: int = 20, generator: SeedLike) -> Plan:
    """One strategy's hand configuration (:func:`plan_hands` with one strategy)."""
    return plan_hands([strategy], prior, models, image=image, state=state, n_prior=n_prior, cg_steps=cg_steps,
                      generators=[generator])[0]
