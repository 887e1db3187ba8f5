"""Shared by the inference tests: a box x sphere prior on R^3 x S^3 with a known density and sampler."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.rng import torch_generator


class BoxSpherePrior:
    """Uniform on [-h, h]^3 x uniform on S^3 (log density -inf outside the box)."""

    def __init__(self, half: float = 0.3) -> None:
        self.half = half

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        inside = (theta[..., :3].abs() <= self.half).all(-1)
        c = -3 * math.log(2 * self.half) - math.log(2 * math.pi**2)
        return torch.where(inside, torch.full_like(theta[..., 0], c), torch.full_like(theta[..., 0], -math.inf))

    def sample(self, shape, generator):
        g = torch_generator(generator)
        n = int(np.prod(shape))
        p = (2 * torch.rand(n, 3, generator=g) - 1) * self.half
        q = torch.randn(n, 4, generator=g)
        q = q / q.norm(dim=-1, keepdim=True)
        return torch.cat([p, q], -1).reshape(*shape, 7)


@pytest.fixture(scope="session")
def box_sphere_prior() -> type[BoxSpherePrior]:
    """The class :class:`BoxSpherePrior` (call it with the half-width, default 0.3)."""
    return BoxSpherePrior
