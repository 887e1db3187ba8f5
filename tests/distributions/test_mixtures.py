"""AntipodalPowerSphericalMixture and the seed's orientation priors."""

import itertools
import math

import numpy as np
import pytest
import scipy.stats
import torch
from scipy.spatial.transform import Rotation

from bayesgrasp.distributions import (
    AntipodalPowerSphericalMixture,
    PowerSpherical,
    UniformSphere,
    log_sphere_area,
    seed_ch7_orientation_modes,
    seed_ch7_orientation_prior,
    seed_ch8_orientation_modes,
    seed_ch8_orientation_prior,
)

AREA_S3 = math.exp(log_sphere_area(3))


def _unit(shape, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(*shape, generator=g, dtype=dtype)
    return x / x.norm(dim=-1, keepdim=True)


def _rot_angle(q1, q2):
    """Rotation angle between quaternions (sign invariant), via the oracle scipy."""
    r = Rotation.from_quat(q1.numpy()).inv() * Rotation.from_quat(q2.numpy())
    return r.magnitude()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_antipodal_symmetry_is_exact(dtype):
    mix = AntipodalPowerSphericalMixture(
        _unit((5, 4), 0, dtype), torch.linspace(1, 30, 5, dtype=dtype),
        torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=dtype),
    )
    q = _unit((200, 4), 1, dtype)
    assert torch.equal(mix.log_prob(q), mix.log_prob(-q))
    assert mix.log_prob(q).dtype == dtype and mix.log_prob(q).shape == (200,)


def test_log_prob_equals_explicit_mixture_formula():
    locs, w = _unit((3, 4), 2), torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64)
    kappa = torch.tensor([2.0, 5.0, 9.0], dtype=torch.float64)
    mix = AntipodalPowerSphericalMixture(locs, kappa, w * 7)  # weights are normalised
    q = _unit((50, 4), 3)
    dens = sum(
        w[k] * 0.5 * (PowerSpherical(locs[k], kappa[k]).log_prob(q).exp()
                      + PowerSpherical(-locs[k], kappa[k]).log_prob(q).exp())
        for k in range(3)
    )
    torch.testing.assert_close(mix.log_prob(q), dens.log())


# Monte Carlo standard errors with 200k uniform points: 0.4 % (kappa 30) and 0.03 % (kappa 8).
@pytest.mark.parametrize(
    "prior, rel", [(seed_ch7_orientation_prior, 0.03), (seed_ch8_orientation_prior, 0.005)]
)
def test_seed_priors_integrate_to_one(prior, rel):
    mix = prior(dtype=torch.float64)
    u = UniformSphere(3, dtype=torch.float64).sample((200_000,), generator=0)
    est = float(mix.log_prob(u).exp().mean()) * AREA_S3
    assert est == pytest.approx(1.0, rel=rel)


def test_sampling_matches_log_prob_second_moments():
    # E_p[q q^T] from samples vs. the importance estimate E_uniform[q q^T p(q)] area(S^3)
    # that only uses log_prob: they agree only if the sampler draws from log_prob's density.
    mix = seed_ch8_orientation_prior(dtype=torch.float64)
    q = mix.sample((50_000,), generator=1)
    m_samples = (q.unsqueeze(-1) * q.unsqueeze(-2)).mean(0)
    u = UniformSphere(3, dtype=torch.float64).sample((200_000,), generator=2)
    wts = mix.log_prob(u).exp() * AREA_S3
    m_import = (wts[:, None, None] * u.unsqueeze(-1) * u.unsqueeze(-2)).mean(0)
    torch.testing.assert_close(m_samples, m_import, atol=0.01, rtol=0)


def test_component_frequencies_and_sign_flips():
    # orthogonal, concentrated modes so the nearest mode identifies the component
    locs = torch.eye(4, dtype=torch.float64)
    w = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    mix = AntipodalPowerSphericalMixture(locs, 200.0, w)
    q = mix.sample((8000,), generator=3)
    dots = q @ locs.T
    nearest = dots.abs().argmax(-1)
    counts = torch.bincount(nearest, minlength=4).numpy()
    assert scipy.stats.chisquare(counts, 8000 * w.numpy()).pvalue > 1e-3
    sign = dots.gather(-1, nearest[:, None]).squeeze(-1) > 0
    assert scipy.stats.binomtest(int(sign.sum()), 8000, 0.5).pvalue > 1e-3
    assert (q.norm(dim=-1) - 1).abs().max() < 1e-12


def test_ch7_modes_point_down_and_are_yawed_90_degrees():
    modes = seed_ch7_orientation_modes()
    mix = seed_ch7_orientation_prior()
    assert mix.n_components == 4 and torch.allclose(mix.scale, torch.tensor(30.0))
    r = Rotation.from_quat(modes.numpy())
    np.testing.assert_allclose(r.apply([0, 0, 1]), np.tile([0, 0, -1], (4, 1)), atol=1e-12)
    closing = r.apply([1, 0, 0])
    yaws = np.degrees(np.arctan2(closing[:, 1], closing[:, 0]))
    np.testing.assert_allclose(np.sort(np.mod(yaws, 360)), [0, 90, 180, 270], atol=1e-9)


def test_ch8_modes_layout():
    modes = seed_ch8_orientation_modes()
    mix = seed_ch8_orientation_prior()
    assert mix.n_components == 20 and torch.allclose(mix.scale, torch.tensor(8.0))
    r = Rotation.from_quat(modes.numpy())
    approach = r.apply([0, 0, 1])
    expected = [[0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]]
    for g, a in enumerate(expected):
        np.testing.assert_allclose(approach[4 * g: 4 * g + 4], np.tile(a, (4, 1)), atol=1e-12)
        # within a group the closing axes are turned by 90 degrees about the approach
        closing = r[4 * g: 4 * g + 4].apply([1, 0, 0])
        gram = closing @ closing.T
        np.testing.assert_allclose(np.abs(gram), np.abs(np.round(gram)), atol=1e-12)
        assert np.linalg.matrix_rank(closing, tol=1e-9) == 2
    # 20 distinct rotations, at least 90 degrees apart
    for i, j in itertools.combinations(range(20), 2):
        assert _rot_angle(modes[i], modes[j]) > math.pi / 2 - 1e-9
    # the top-down group is the Ch. 7 prior's set of rotations
    ch7 = seed_ch7_orientation_modes()
    match = (modes[:4] @ ch7.T).abs()
    assert torch.allclose(match.max(-1).values, torch.ones(4, dtype=torch.float64))


def test_log_prob_gradient_is_finite():
    q = _unit((30, 4), 4).requires_grad_(True)
    seed_ch8_orientation_prior(dtype=torch.float64).log_prob(q).sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_sample_shapes_and_reproducibility():
    mix = seed_ch7_orientation_prior()
    assert mix.batch_shape == () and mix.event_shape == (4,)
    x = mix.sample((3, 5), generator=0)
    assert x.shape == (3, 5, 4) and x.dtype == torch.float32
    assert torch.equal(x, mix.sample((3, 5), generator=0))
    assert mix.sample(generator=0).shape == (4,)
    assert mix.sample((0,), generator=0).shape == (0, 4)


def test_bad_input():
    locs = _unit((3, 4), 5)
    with pytest.raises(ValueError, match="locs"):
        AntipodalPowerSphericalMixture(locs[0], 1.0)
    with pytest.raises(ValueError, match="locs"):
        AntipodalPowerSphericalMixture(locs * 2, 1.0)
    with pytest.raises(ValueError, match="scale"):
        AntipodalPowerSphericalMixture(locs, 0.0)
    with pytest.raises(ValueError, match="scale"):
        AntipodalPowerSphericalMixture(locs, torch.ones(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        AntipodalPowerSphericalMixture(locs, 1.0, torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="weights"):
        AntipodalPowerSphericalMixture(locs, 1.0, torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64))
    mix = AntipodalPowerSphericalMixture(locs, 1.0)
    with pytest.raises(TypeError, match="generator"):
        mix.sample((2,))
    with pytest.raises(ValueError, match="unit sphere"):
        mix.log_prob(torch.ones(4, dtype=torch.float64))
