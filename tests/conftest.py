"""Shared test configuration.

Tests run single-threaded per process (the CI machine has 2 cores); each test
builds its own generators from explicit seeds.
"""

import math as _math
import os

import pytest
import torch

import bayesgrasp.distributions as _dist

os.environ.setdefault("MPLBACKEND", "Agg")
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_generation_config() -> dict:
    """The smallest dataset-engine configuration (two blocks, a 64 x 48 camera, 64 points); read-only."""
    return {
        "name": "tiny",
        "scene": {"kind": "packed", "objects": "blocks", "n_objects": 2},
        "camera": {"preset": "benchmark", "scale": 0.1},
        "point_cloud": {"n_points": 64},
        "proposal": {"type": "mixture", "components": [{"type": "uniform"}, {"type": "surface"}]},
    }


def _mass_in_box(prop, ctx, lo, hi, dof: int, n: int = 20000, seed: int = 11):
    """(P_q(box) from q's samples, E_u[q / u 1_box] from q's density, combined standard error)."""
    s = prop.sample(n, seed, ctx)
    inside = ((s.position >= lo) & (s.position <= hi)).all(-1).double()
    box = _dist.UniformBox(lo, hi)
    g = torch.Generator().manual_seed(seed + 1)
    x = box.sample((n,), generator=g).to(torch.float64)
    if dof == 4:
        other = ((torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1) * _math.pi)[:, None]
        log_u = box.log_prob(x) - _math.log(2 * _math.pi)
    else:
        other = _dist.UniformSphere(3, dtype=torch.float64).sample((n,), generator=g)
        log_u = box.log_prob(x) - _dist.UniformSphere(3, dtype=torch.float64).log_area
    ratio = torch.exp(prop.log_prob(torch.cat([x, other], -1), ctx) - log_u)
    se = _math.sqrt(float(inside.var()) / n + float(ratio.var()) / n)
    return float(inside.mean()), float(ratio.mean()), se


@pytest.fixture(scope="session")
def mass_in_box():
    """A generation proposal's mass in a box two ways, for checking that its sampler and density agree:
    ``mass_in_box(prop, ctx, lo, hi, dof, n=, seed=) -> (P_q(box) from samples, E_u[q / u 1_box]
    from the density, their combined standard error)``."""
    return _mass_in_box
