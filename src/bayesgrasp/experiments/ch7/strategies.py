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
from bayesgrasp.experiments.ch7.prior import PriorSupport, join_hand, sample_hands
from bayesgrasp.geometry.manifolds import Euclidean, Product, Sphere
from bayesgrasp.inference.map import find_map
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.nre.multifinger import GRASP_TYPES, ImageRatio, StateRatio, SuccessRatio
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


class _BatchedObjective:
    """All strategies' objectives on one batch: theta (N, 9) = (x, q, type, strategy row) -> (N,).

    The last two coordinates select the grasp type and the strategy of each row; they
    enter through ``detach`` and ``round``, so their gradient is 0 and an optimiser on
    R^3 x S^3 x R x R never moves them: every start keeps its type and strategy.
    """

    def __init__(self, strategies: Sequence[Strategy], prior: ProductDistribution, models: Ch7Models,
                 image: torch.Tensor | None, state: torch.Tensor | None) -> None:
        self.prior = prior
        self.support = PriorSupport(prior)
        use = {f for s in strategies for f in s.factors}
        self.fns = {}
        for f in use:
            one = Strategy(f, f, "", (f,), False, True, None, None)
            self.fns[f] = _log_ratio(one, models, image, state)
        self.mask = torch.tensor([[float(f in s.factors) for f in sorted(use)] for s in strategies]).reshape(
            len(strategies), len(use))
        self.names = sorted(use)
        self.use_prior = torch.tensor([s.use_prior for s in strategies])

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        """The "prior" part: log p(x, q) (MAP rows) or the support's 0 / -inf (MLE rows)."""
        xq, row = theta[..., :7], theta[..., 8].detach().round().long()
        lp = self.prior.log_prob(xq)
        sup = torch.where(torch.isfinite(lp), torch.zeros_like(lp), lp)
        return torch.where(self.use_prior[row], lp, sup)

    def sample(self, sample_shape, generator):  # pragma: no cover - starts are passed explicitly
        raise TypeError("pass the starts to find_map explicitly")

    def log_ratio(self, theta: torch.Tensor) -> torch.Tensor:
        h = torch.cat([theta[..., :7], theta[..., 7:8].detach().round()], dim=-1)
        row = theta[..., 8].detach().round().long()
        total = torch.zeros(theta.shape[:-1], dtype=theta.dtype)
        for j, f in enumerate(self.names):
            m = self.mask[row, j].to(theta.dtype)
            if bool((m > 0).any()):
                total = total + m * self.fns[f](h).to(theta.dtype)
        return total


def plan_hands(strategies: Sequence[Strategy], prior: ProductDistribution, models: Ch7Models, *,
               image: torch.Tensor | None = None, state: torch.Tensor | None = None,
               n_prior: int = 1000, cg_steps: int = 20, generators: Sequence[SeedLike]) -> list[Plan]:
    """Each strategy's hand configuration for one observation, all optimised in one batch.

    Per strategy s (its own generator ``generators[s]``) and grasp type g: ``n_prior`` prior
    samples of (x, q), the best under s's objective with type g starts ``cg_steps`` steps of
    Riemannian CG (:func:`~bayesgrasp.inference.map.find_map`, every start independent, so
    batching changes nothing); the type with the highest final objective wins.

    Args:
        strategies: rows of :data:`STRATEGIES`.
        prior: p(x, q) (:func:`~bayesgrasp.experiments.ch7.prior.pose_prior`).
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
    n_types = len(GRASP_TYPES)
    opt = [i for i, s in enumerate(strategies) if s.optimise]
    plans: dict[int, Plan] = {}
    starts = []
    for i, s in enumerate(strategies):
        g = torch_generator(generators[i])
        if not s.optimise:
            h = sample_hands(prior, 1, g)[0]
            plans[i] = Plan(h, float(prior.log_prob(h[:7])), [float("nan")] * n_types)
            continue
        starts.append(prior.sample((int(n_prior),), generator=g))
    if opt:
        objective = _BatchedObjective([strategies[i] for i in opt], prior, models, image, state)
        manifold = Product([Euclidean(3), Sphere(3), Euclidean(2)])
        post = Posterior(objective, objective.log_ratio, manifold, validate=False)
        init = []
        with torch.no_grad():
            for j, xq in enumerate(starts):
                for t in range(n_types):
                    tag = torch.tensor([float(t), float(j)]).expand(len(xq), 2)
                    cand = torch.cat([xq, tag], dim=-1)
                    init.append(cand[torch.argmax(post.log_prob(cand))])
        res = find_map(post, torch.stack(init), method="cg", steps=cg_steps)
        # res.points are sorted by value; start_index gives each one's start row.
        final = torch.empty_like(res.points)
        values = torch.empty_like(res.values)
        final[res.start_index] = res.points
        values[res.start_index] = res.values
        for j, i in enumerate(opt):
            v = values[j * n_types:(j + 1) * n_types]
            t = int(torch.argmax(v))
            point = final[j * n_types + t]
            plans[i] = Plan(join_hand(point[:7].detach(), t), float(v[t]), [float(a) for a in v])
    return [plans[i] for i in range(len(strategies))]


def plan_hand(strategy: Strategy, prior: ProductDistribution, models: Ch7Models, *,
              image: torch.Tensor | None = None, state: torch.Tensor | None = None,
              n_prior: int = 1000, cg_steps: int = 20, generator: SeedLike) -> Plan:
    """One strategy's hand configuration (:func:`plan_hands` with one strategy)."""
    return plan_hands([strategy], prior, models, image=image, state=state, n_prior=n_prior, cg_steps=cg_steps,
                      generators=[generator])[0]
