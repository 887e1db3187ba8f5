"""Proposals of the sequential rounds: the planner's prior and a trained model's posterior, for data generation.

Both are :class:`~bayesgrasp.data.proposals.Proposal` objects (the data layer's
protocol: ``sample(n, generator, context) -> GraspBatch`` with ``log_q``,
``log_prob(h, context)``), but they condition on a scene through networks, so
they live here, above the data layer, and wrap the one assembly of
encode -> prior -> ratio, :class:`~bayesgrasp.planning.posterior.GraspPosterior`:

- :class:`OccupancyPriorProposal`: p_0 = p(h | o = 1, P), the normalised
  occupancy grasp prior of the scene's observed cloud
  (:meth:`GraspPosterior.from_occupancy` + :meth:`~GraspPosterior.with_normalised_prior`);
- :class:`RatioPosteriorProposal`: a trained GraspModel's posterior
  q(h) = r(S = 1 | h, obs) p_0(h) / Z_r (:meth:`GraspPosterior.from_model`),
  drawn by sampling-importance-resampling (:meth:`GraspPosterior.sample_sir`).

Networks are injected: a loaded module, or a zero-argument loader called on
first use (so a proposal pickled to a worker process loads its network there);
a posterior's model may also be given as a checkpoint stem (loaded lazily,
checked against its sha256).  :func:`build_proposal` builds any generation
proposal spec, these two types included (:data:`PROPOSAL_BUILDERS`, which the
data layer's :func:`~bayesgrasp.data.proposals.build_proposal`,
:func:`~bayesgrasp.data.generation.load_config` and
:func:`~bayesgrasp.data.parallel.run_generation` take as ``builders``).

Proposal h forms: 6-DoF h (n, 7) = position + quat_xyzw is the prior's form;
4-DoF proposal h (n, 4) = position + angle, the prior's (n, 5) = position + (cos, sin).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from bayesgrasp.data.proposals import (
    GraspBatch,
    Proposal,
    ProposalBuilder,
    ProposalContext,
    check_count,
)
from bayesgrasp.data.proposals import build_proposal as build_data_proposal
from bayesgrasp.distributions.occupancy_prior import PANDA_FINGERTIP_OFFSET
from bayesgrasp.geometry.rotations import top_down_angle_to_quat_xyzw
from bayesgrasp.perception.pointcloud import CROP_HIGH, CROP_LOW
from bayesgrasp.planning.posterior import GraspModel, GraspPosterior
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["PROPOSAL_BUILDERS", "OccupancyPriorProposal", "RatioPosteriorProposal", "build_proposal"]

#: A network, or a zero-argument callable returning it (called once, on first use).
NetworkLike = nn.Module | Callable[[], nn.Module]


def _to_prior_form(h: torch.Tensor, dof: int) -> torch.Tensor:
    """Proposal h (n, 4) position + angle -> the priors' (n, 5) position + (cos, sin); 6-DoF (n, 7) unchanged."""
    if dof == 6:
        return h
    a = h[:, 3]
    return torch.cat([h[:, :3], torch.cos(a)[:, None], torch.sin(a)[:, None]], dim=-1)


def _batch_from_prior_form(hp: torch.Tensor, dof: int, log_prob: Callable[[torch.Tensor], torch.Tensor]) -> GraspBatch:
    """Draws in the priors' form (n, 5 | 7) -> a GraspBatch with ``log_q = log_prob(h)`` of the proposal's h."""
    if dof == 6:
        q = hp[:, 3:] / hp[:, 3:].norm(dim=-1, keepdim=True)
        h = torch.cat([hp[:, :3], q], dim=-1)
        return GraspBatch(h[:, :3].contiguous(), q.contiguous(), None, log_prob(h))
    angle = torch.atan2(hp[:, 4], hp[:, 3])
    h = torch.cat([hp[:, :3], angle[:, None]], dim=-1)
    return GraspBatch(h[:, :3].contiguous(), top_down_angle_to_quat_xyzw(angle), angle, log_prob(h))


def _observed_points(ctx: ProposalContext, name: str) -> np.ndarray:
    points = ctx.observation.get("points")
    if points is None:
        raise ValueError(f"the {name} proposal needs the observed point cloud (config point_cloud)")
    return np.asarray(points)


class OccupancyPriorProposal(Proposal):
    """The planner's own prior p(h | o = 1, P) as a proposal (the seed's p_0), normalised.

    The scene's observed point cloud (``context.observation["points"]`` (N, 3), the
    noisy cloud the planner conditions on) is encoded by the injected occupancy
    network, and grasps are drawn exactly (rejection) from the prior of
    :meth:`GraspPosterior.from_occupancy`.  ``log_q`` includes ``-log Z`` with Z
    estimated by Monte Carlo from ``n_normalizer`` uniform points (seeded by
    ``normalizer_seed``, so the recorded density is a deterministic function of the
    scene); its relative standard error is about ``sqrt((1 - Z) / (n Z))`` (~2 % for
    Z = 0.1 and n = 2^15).  Mix it with a heuristic to keep importance weights to the
    prior bounded (by ``1 / w_prior``).

    Args:
        dof: 4 (R^3 x S^1, h (n, 4) = position + angle) or 6 (h (n, 7)).
        network: the occupancy network (``encode``, ``log_occupancy``), or a
            zero-argument loader of it (e.g. :func:`bayesgrasp.models.load_default_occupancy`).
        low, high: the prior's box for the fingertip centre (m); None: the crop box.
        fingertip_offset: d of c(h) = x + d R e_z; None: the Panda's.
        n_normalizer: uniform points of the normaliser's estimate (>= 2).
        normalizer_seed: their seed.
        name: recorded in every row it proposes.
        prior_sampler: how prior draws are made: ``"rejection"`` (default, from the uniform box:
            what every dataset before issue 16 used, so their seeds reproduce them) or
            ``"envelope"`` (the same law from a grid envelope, several times fewer occupancy
            evaluations; docs/BENCHMARKS.md section 12).
    """

    needs_context = True

    def __init__(self, dof: int = 6, *, network: NetworkLike, low: Sequence[float] | None = None,
                 high: Sequence[float] | None = None, fingertip_offset: float | None = None,
                 n_normalizer: int = 32768, normalizer_seed: int = 0, name: str = "occupancy_prior",
                 prior_sampler: str = "rejection") -> None:
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        if isinstance(n_normalizer, bool) or not isinstance(n_normalizer, int) or n_normalizer < 2:
            raise ValueError(f"n_normalizer must be an int >= 2, got {n_normalizer!r}")
        if not (isinstance(network, nn.Module) or callable(network)):
            raise TypeError(f"network must be an occupancy network or a loader of one, got {type(network).__name__}")
        self.dof = dof
        self.low = tuple(float(v) for v in (CROP_LOW if low is None else low))
        self.high = tuple(float(v) for v in (CROP_HIGH if high is None else high))
        if len(self.low) != 3 or len(self.high) != 3 or not all(lo < hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"low and high must be 3 numbers each with low < high, got {self.low}, {self.high}")
        self.fingertip_offset = PANDA_FINGERTIP_OFFSET if fingertip_offset is None else float(fingertip_offset)
        self.n_normalizer, self.normalizer_seed = n_normalizer, int(normalizer_seed)
        self.prior_sampler = _check_prior_sampler(prior_sampler)
        self._network_arg = network
        self._network: nn.Module | None = network if isinstance(network, nn.Module) else None
        self.name = name
        self._cache: tuple[ProposalContext, GraspPosterior] | None = None

    @property
    def network(self) -> nn.Module:
        """The occupancy network (loaded on first use when a loader was injected)."""
        if self._network is None:
            net = self._network_arg()  # type: ignore[operator]
            if not isinstance(net, nn.Module):
                raise TypeError(f"the network loader returned {type(net).__name__}, not an nn.Module")
            self._network = net
        return self._network

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = None
        if not isinstance(self._network_arg, nn.Module):
            state["_network"] = None  # a worker loads it itself
        return state

    def posterior(self, context: ProposalContext | None) -> GraspPosterior:
        """The scene's prior-only :class:`GraspPosterior`, prior normalised (built once per context)."""
        ctx = self._context(context)
        # Keyed by the context object itself (held, so its id cannot be reused by a later
        # context: an id()-keyed cache handed one scene's prior to another scene's context).
        if self._cache is not None and self._cache[0] is ctx:
            return self._cache[1]
        post = GraspPosterior.from_occupancy(
            self.network, _observed_points(ctx, self.name), self.dof, rng=0, prior_low=self.low,
            prior_high=self.high, fingertip_offset=self.fingertip_offset, prior_sampler=self.prior_sampler,
        ).with_normalised_prior(self.n_normalizer, generator=self.normalizer_seed)
        self._cache = (ctx, post)
        return post

    def prior(self, context: ProposalContext | None) -> Any:
        """The normalised :class:`~bayesgrasp.distributions.occupancy_prior.OccupancyGraspPrior` of this context."""
        return self.posterior(context).prior

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        """``n`` exact prior draws with their ``log_q`` (n,); ``n = 0`` draws nothing."""
        n = check_count(n)
        g = torch_generator(generator)
        prior = self.prior(context)
        with torch.no_grad():
            hp = prior.sample((n,), generator=g).to(torch.float64)
        return _batch_from_prior_form(hp, self.dof, lambda h: self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        """log p_0(h): h (n, 7) [(n, 4) for dof 4] -> (n,) float64."""
        h = self._check_h(h)
        prior = self.prior(context)
        with torch.no_grad():
            return prior.log_prob(_to_prior_form(h, self.dof)).to(torch.float64)


class RatioPosteriorProposal(Proposal):
    """A trained model's posterior q(h) = r(S = 1 | h, obs) p_0(h | o = 1, P) / Z_r (the seed's SNRE rounds).

    Per scene, :meth:`GraspPosterior.from_model` encodes the observed cloud
    (``context.observation["points"]``) with the model's own occupancy network, its
    prior normalised as by :class:`OccupancyPriorProposal` (``n_normalizer`` points,
    ``normalizer_seed``), and

    - ``Z_r = E_p[r(S = 1 | h, obs)]`` is estimated once from ``n_candidates`` prior
      draws seeded by ``normalizer_seed`` (so ``log_prob`` is a deterministic
      function of the scene; Z_r = 1 for a calibrated ratio);
    - draws are sampling-importance-resampling (:meth:`GraspPosterior.sample_sir`):
      ``n_candidates`` fresh prior draws, resampled with replacement in proportion
      to r.  SIR's draws follow q exactly only as ``n_candidates`` grows (for finite
      pools they are slightly closer to the prior); the recorded ``log_q`` is q's
      density.  Mix this proposal with the prior (``occupancy_prior``) so the
      importance weights stay bounded (``w <= 1 / w_prior``) whatever the ratio does.

    Args:
        model: a :class:`~bayesgrasp.planning.posterior.GraspModel`, or the stem of its
            checkpoint (loaded on first use, in the process that uses it; checked
            against ``sha256`` when given).
        dof: 4 or 6 (needed for a stem; else checked against the model's).
        sha256: expected digest of ``STEM.pt``.
        n_candidates: SIR pool per draw and for Z_r (>= 2).
        normalizer_seed: seed of the prior normaliser and of Z_r's pool.
        n_normalizer: uniform points of the prior normaliser.
        name: recorded in every row it proposes.
        prior_sampler: the prior candidates' sampler, as in :class:`OccupancyPriorProposal`
            (default ``"rejection"``: the datasets made before issue 16).
    """

    needs_context = True

    def __init__(self, model: GraspModel | str | Path, *, dof: int | None = None, sha256: str | None = None,
                 n_candidates: int = 8192, normalizer_seed: int = 0, n_normalizer: int = 32768,
                 name: str = "posterior", prior_sampler: str = "rejection") -> None:
        if isinstance(n_candidates, bool) or not isinstance(n_candidates, int) or n_candidates < 2:
            raise ValueError(f"n_candidates must be an int >= 2, got {n_candidates!r}")
        if isinstance(n_normalizer, bool) or not isinstance(n_normalizer, int) or n_normalizer < 2:
            raise ValueError(f"n_normalizer must be an int >= 2, got {n_normalizer!r}")
        if isinstance(model, (str, bytes)) or hasattr(model, "__fspath__"):
            self._stem, self._model = str(Path(model)), None  # type: ignore[arg-type]
            if dof is None:
                raise ValueError("dof is needed when the model is given as a checkpoint path")
        else:
            if not isinstance(model, GraspModel):
                raise TypeError(f"model must be a GraspModel or a checkpoint stem, got {type(model).__name__}")
            self._stem, self._model = None, model
            if dof is not None and dof != model.dof:
                raise ValueError(f"dof {dof} differs from the model's {model.dof}")
            dof = model.dof
        if dof not in (4, 6):
            raise ValueError(f"dof must be 4 or 6, got {dof!r}")
        self.dof, self.sha256, self.n_candidates = dof, sha256, n_candidates
        self.normalizer_seed, self.n_normalizer, self.name = int(normalizer_seed), n_normalizer, name
        self.prior_sampler = _check_prior_sampler(prior_sampler)
        self._cache: tuple[ProposalContext, GraspPosterior, float] | None = None

    @property
    def model(self) -> GraspModel:
        """The GraspModel (loaded from the stem on first use)."""
        if self._model is None:
            from bayesgrasp.models import checkpoint

            if self.sha256 is not None:
                digest = hashlib.sha256(Path(self._stem + ".pt").read_bytes()).hexdigest()
                if digest != self.sha256:
                    raise ValueError(f"{self._stem}.pt has sha256 {digest}, the proposal expects {self.sha256}")
            model = checkpoint.load(self._stem).eval()
            if getattr(model, "dof", None) != self.dof:
                raise ValueError(f"{self._stem} is a {getattr(model, 'dof', '?')}-DoF model, the proposal is {self.dof}-DoF")
            if not isinstance(model, GraspModel):
                raise TypeError(f"{self._stem} holds a {type(model).__name__}, not a GraspModel")
            self._model = model
        return self._model

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = None
        if state["_stem"] is not None:
            state["_model"] = None  # workers load it themselves
        return state

    def posterior(self, context: ProposalContext | None) -> tuple[GraspPosterior, float]:
        """The scene's :class:`GraspPosterior` (prior normalised) and log Z_r (built once per context)."""
        ctx = self._context(context)
        # Keyed by the context object itself (held, so its id cannot be reused by a later
        # context: an id()-keyed cache handed one scene's prior to another scene's context).
        if self._cache is not None and self._cache[0] is ctx:
            return self._cache[1], self._cache[2]
        post = GraspPosterior.from_model(self.model, _observed_points(ctx, self.name), rng=0,
                                         prior_sampler=self.prior_sampler)
        post = post.with_normalised_prior(self.n_normalizer, generator=self.normalizer_seed)
        log_z = post.sample_sir(0, self.n_candidates, generator=self.normalizer_seed).log_evidence
        self._cache = (ctx, post, log_z)
        return post, log_z

    def sample(self, n: int, generator: SeedLike, context: ProposalContext | None = None) -> GraspBatch:
        """``n`` SIR draws (from ``n_candidates`` fresh prior draws) with their ``log_q`` (n,).

        The candidates are drawn even for ``n = 0``, so the generator advances the same way
        whatever share of a mixture's rows this component gets."""
        n = check_count(n)
        g = torch_generator(generator)
        post, _ = self.posterior(context)
        hp = post.sample_sir(n, self.n_candidates, generator=g).samples.to(torch.float64)
        return _batch_from_prior_form(hp, self.dof, lambda h: self.log_prob(h, context))

    def log_prob(self, h: torch.Tensor, context: ProposalContext | None = None) -> torch.Tensor:
        """log q(h) = log r(S = 1 | h) + log p_0(h) - log Z_r: h (n, 7) [(n, 4) for dof 4] -> (n,) float64."""
        h = self._check_h(h)
        post, log_z = self.posterior(context)
        with torch.no_grad():
            return post.log_prob(_to_prior_form(h, self.dof)).to(torch.float64) - log_z


def _check_prior_sampler(value: object) -> str:
    if value not in ("rejection", "envelope"):
        raise ValueError(f"prior_sampler must be 'rejection' or 'envelope', got {value!r}")
    return str(value)


def _occupancy_prior(spec: Mapping[str, Any]) -> Proposal:
    from bayesgrasp.models import load_default_occupancy

    return OccupancyPriorProposal(**spec, network=load_default_occupancy)


def _posterior(spec: Mapping[str, Any]) -> Proposal:
    spec = dict(spec)
    if "model" not in spec:
        raise ValueError("the posterior proposal spec needs model (a checkpoint stem)")
    return RatioPosteriorProposal(spec.pop("model"), **spec)


#: Builders of the proposal types above the data layer, for the data layer's ``builders``:
#: ``{"type": "occupancy_prior", "dof", "low", "high", "n_normalizer", "normalizer_seed", "prior_sampler"}``
#: (the shipped occupancy network) and
#: ``{"type": "posterior", "model": STEM, "dof", "sha256", "n_candidates", "n_normalizer", "normalizer_seed",
#: "prior_sampler"}``
#: (a trained GraspModel's posterior).
PROPOSAL_BUILDERS: dict[str, ProposalBuilder] = {"occupancy_prior": _occupancy_prior, "posterior": _posterior}


def build_proposal(spec: Mapping[str, Any]) -> Proposal:
    """Any generation proposal from its JSON description: the data layer's types and :data:`PROPOSAL_BUILDERS`'."""
    return build_data_proposal(spec, builders=PROPOSAL_BUILDERS)
