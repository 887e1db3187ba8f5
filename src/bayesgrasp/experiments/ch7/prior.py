"""The Ch. 7 prior p(h) = U_box(x) p(q) U(g) and its support (for the MLE rows).

p(q) is :func:`~bayesgrasp.distributions.seed_ch7_orientation_prior`: 4
antipodally symmetrised power-spherical modes, gripper pointing down, 90 deg
apart about z, kappa 30.  Grasp types are handled by enumeration (the seed
optimises per type and keeps the best), so the continuous prior here is on
(x, q) in R^3 x S^3, D = 7.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.distributions import Distribution

from bayesgrasp.distributions import ProductDistribution, UniformBox, seed_ch7_orientation_prior
from bayesgrasp.geometry.manifolds import R3S3, Product
from bayesgrasp.nre.multifinger import GRASP_TYPES
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["pose_prior", "PriorSupport", "sample_hands", "join_hand"]


def pose_prior(low: Sequence[float], high: Sequence[float], kappa: float = 30.0) -> ProductDistribution:
    """p(x, q): uniform box x 4-mode orientation prior, on R^3 x S^3 (samples (*, 7), float32)."""
    box = UniformBox(torch.tensor(list(low), dtype=torch.float32), torch.tensor(list(high), dtype=torch.float32))
    return ProductDistribution([box, seed_ch7_orientation_prior(kappa)], manifold=R3S3())


class PriorSupport:
    """The prior's support as a flat "prior": log_prob 0 inside the box, -inf outside.

    Maximising ``log r + PriorSupport.log_prob`` is the maximum-likelihood estimate over
    the prior's support; ``sample`` draws from ``prior`` (the starts).
    """

    def __init__(self, prior: ProductDistribution) -> None:
        self.prior = prior
        self.manifold: Product = R3S3()

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        """(*, 7) -> (*,): 0 where the prior is positive, -inf elsewhere."""
        lp = self.prior.log_prob(theta)
        return torch.where(torch.isfinite(lp), torch.zeros_like(lp), lp)

    def sample(self, sample_shape: Sequence[int] | torch.Size, generator: SeedLike) -> torch.Tensor:
        return self.prior.sample(sample_shape, generator=torch_generator(generator))


def join_hand(pose: torch.Tensor, grasp_type: int | torch.Tensor) -> torch.Tensor:
    """(*, 7) pose and a grasp-type index (int or (*,)) -> h (*, 8)."""
    g = torch.as_tensor(grasp_type, dtype=pose.dtype).expand(pose.shape[:-1])
    return torch.cat([pose, g.unsqueeze(-1)], dim=-1)


def sample_hands(prior: Distribution, n: int, generator: SeedLike) -> torch.Tensor:
    """``n`` hand configurations h ~ p(x, q) U(g): (n, 8) float32."""
    g = torch_generator(generator)
    pose = prior.sample((int(n),), generator=g)
    types = torch.randint(0, len(GRASP_TYPES), (int(n),), generator=g)
    return join_hand(pose, types.to(pose.dtype))
