"""The IMH proposal: a normalised density with positive mass everywhere, antipodal on S^3."""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.distributions.mode_mixture import ModeMixtureProposal
from bayesgrasp.distributions.uniform import UniformSphere
from bayesgrasp.geometry.manifolds import Euclidean, Product, Sphere

F64 = torch.float64


def _unit(v: list[float]) -> torch.Tensor:
    t = torch.tensor(v, dtype=F64)
    return t / t.norm()


def test_proposal_density_integrates_to_one_on_r1_s1() -> None:
    m = Product([Euclidean(1), Sphere(1)])
    modes = torch.tensor([[0.1, 1.0, 0.0], [-0.2, 0.0, -1.0]], dtype=F64)
    q = ModeMixtureProposal(m, modes, position_scale=0.05, rotation_concentration=8.0, broad_scale=0.3)
    x = torch.linspace(-3.0, 3.0, 1201, dtype=F64)
    a = torch.linspace(0.0, 2 * math.pi, 721, dtype=F64)[:-1]
    X, A = torch.meshgrid(x, a, indexing="ij")
    h = torch.stack([X, torch.cos(A), torch.sin(A)], dim=-1).reshape(-1, 3)
    dens = q.log_prob(h).exp().reshape(X.shape)
    total = float(dens.sum() * (x[1] - x[0]) * (a[1] - a[0]))
    assert total == pytest.approx(1.0, abs=2e-3)


def test_symmetric_proposal_on_s3_is_normalised_and_antipodal() -> None:
    m = Product([Euclidean(1), Sphere(3)])
    modes = torch.cat([torch.zeros(1, 1, dtype=F64), _unit([0.2, -0.3, 0.5, 0.7])[None]], dim=1)
    q = ModeMixtureProposal(m, modes, position_scale=0.2, rotation_concentration=10.0, broad_scale=0.3)
    g = torch.Generator().manual_seed(3)
    n = 400_000
    # E_{U([-1.5, 1.5] x S^3)}[q] * vol = 1
    x = 3.0 * torch.rand(n, 1, generator=g, dtype=F64) - 1.5
    u = UniformSphere(3, dtype=F64).sample((n,), generator=g)
    h = torch.cat([x, u], dim=1)
    w = q.log_prob(h).exp() * 3.0 * 2 * math.pi**2
    est, se = float(w.mean()), float(w.std() / math.sqrt(n))
    assert abs(est - 1.0) < 4 * se + 1e-3 and se < 0.02
    flipped = torch.cat([h[:, :1], -h[:, 1:]], dim=1)
    torch.testing.assert_close(q.log_prob(flipped[:1000]), q.log_prob(h[:1000]))
