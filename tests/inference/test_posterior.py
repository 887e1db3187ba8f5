"""Posterior: values, gradients (autograd vs analytic, Taylor slope), support edges, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesgrasp.geometry.manifolds import R3S1, R3S3, Euclidean
from bayesgrasp.inference.posterior import Posterior

MU_X = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64)
MU_Q = torch.tensor([0.2, -0.4, 0.1, 0.8], dtype=torch.float64)
MU_Q = MU_Q / MU_Q.norm()
SIGMA, KAPPA = 0.1, 20.0


def gauss_vmf(theta: torch.Tensor) -> torch.Tensor:
    """Analytic log ratio: Gaussian in position, vMF-like in the quaternion; (*, 7) -> (*,)."""
    mx, mq = MU_X.to(theta.dtype), MU_Q.to(theta.dtype)
    return -((theta[..., :3] - mx) ** 2).sum(-1) / (2 * SIGMA**2) + KAPPA * (theta[..., 3:] @ mq)


def gauss_vmf_egrad(theta: torch.Tensor) -> torch.Tensor:
    mx, mq = MU_X.to(theta.dtype), MU_Q.to(theta.dtype)
    return torch.cat([-(theta[..., :3] - mx) / SIGMA**2, KAPPA * mq.expand(*theta.shape[:-1], 4)], -1)


def make_posterior(prior_cls, **kw) -> Posterior:
    return Posterior(prior_cls(), gauss_vmf, R3S3(), **kw)


def _inside(prior_cls, n: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    # re-project after the cast so float64 points are unit to float64 precision
    return R3S3().projx(prior_cls(0.29).sample((n,), seed).to(dtype))


def test_log_prob_is_prior_plus_ratio_with_batch_shapes(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    theta = _inside(box_sphere_prior, 10, 0).reshape(2, 5, 7)
    lp = post.log_prob(theta)
    assert lp.shape == (2, 5)
    torch.testing.assert_close(lp, box_sphere_prior().log_prob(theta) + gauss_vmf(theta))
    assert post.log_prob(theta[0, 0]).shape == ()


def test_chunked_equals_unchunked(box_sphere_prior):
    theta = _inside(box_sphere_prior, 53, 1)
    full = make_posterior(box_sphere_prior).log_prob_and_rgrad(theta)
    for chunked in (make_posterior(box_sphere_prior, chunk_size=7).log_prob_and_rgrad(theta),
                    make_posterior(box_sphere_prior).log_prob_and_rgrad(theta, chunk_size=10)):
        torch.testing.assert_close(chunked[0], full[0])
        torch.testing.assert_close(chunked[1], full[1])
    torch.testing.assert_close(make_posterior(box_sphere_prior, chunk_size=4).log_prob(theta), full[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_grad_matches_analytic_and_rgrad_is_tangent(dtype, box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    theta = _inside(box_sphere_prior, 20, 2, dtype)
    g = post.grad(theta)
    assert g.dtype == dtype and not g.requires_grad
    torch.testing.assert_close(g, gauss_vmf_egrad(theta))
    rg = post.rgrad(theta)
    R3S3().check_vector(theta, rg)
    torch.testing.assert_close(rg, R3S3().proju(theta, gauss_vmf_egrad(theta)))
    v, rg2 = post.log_prob_and_rgrad(theta)
    torch.testing.assert_close(rg2, rg)
    torch.testing.assert_close(v, post.log_prob(theta))


def test_grad_under_no_grad_and_without_touching_parameters(box_sphere_prior):
    net = torch.nn.Sequential(torch.nn.Linear(7, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1)).double()
    post = Posterior(box_sphere_prior(), lambda t: net(t).squeeze(-1), R3S3())
    theta = _inside(box_sphere_prior, 8, 3)
    with torch.no_grad():
        v, g = post.log_prob_and_rgrad(theta)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    assert all(p.grad is None for p in net.parameters())  # no parameter gradients accumulated
    assert not v.requires_grad and not g.requires_grad
    # the autograd result equals a finite difference along a tangent direction
    u = R3S3().randn_tangent(theta, generator=4)
    h = 1e-6
    fd = (post.log_prob(R3S3().expmap(theta, h * u)) - post.log_prob(R3S3().expmap(theta, -h * u))) / (2 * h)
    torch.testing.assert_close(fd.detach(), R3S3().inner(theta, g, u), atol=1e-6, rtol=1e-6)


def test_log_prob_stays_differentiable_for_callers(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    theta = _inside(box_sphere_prior, 4, 5).requires_grad_(True)
    post.log_prob(theta).sum().backward()
    torch.testing.assert_close(theta.grad, gauss_vmf_egrad(theta.detach()))


def test_taylor_error_slope_is_two(box_sphere_prior):
    """|f(exp_x(t u)) - f(x) - t <rgrad, u>| = O(t^2): slope about 2 in log-log."""
    post = make_posterior(box_sphere_prior)
    M = R3S3()
    x = _inside(box_sphere_prior, 6, 6)
    u = M.randn_tangent(x, generator=7)
    u = u / M.norm(x, u)[:, None]
    f0, rg = post.log_prob_and_rgrad(x)
    ts = np.logspace(-5, -2, 8)
    errs = []
    for t in ts:
        ft = post.log_prob(M.expmap(x, t * u))
        errs.append((ft - f0 - t * M.inner(x, rg, u)).abs().numpy())
    errs = np.array(errs)  # (len(ts), 6)
    for j in range(x.shape[0]):
        slope = np.polyfit(np.log(ts), np.log(errs[:, j]), 1)[0]
        assert 1.8 <= slope <= 2.2, slope
    # the check has teeth: a gradient 10 % off gives slope ~1
    bad = [float((post.log_prob(M.expmap(x, t * u)) - f0 - 1.1 * t * M.inner(x, rg, u)).abs()[0]) for t in ts]
    assert np.polyfit(np.log(ts), np.log(bad), 1)[0] < 1.2


def test_minus_inf_prior_gives_zero_not_nan_gradient(box_sphere_prior):
    class BallPrior:  # log(1 - |p|^2)_+: its autograd gradient is NaN outside the ball
        def log_prob(self, t):
            return torch.log(torch.relu(1 - (t[..., :3] ** 2).sum(-1)))

    post = Posterior(BallPrior(), gauss_vmf, R3S3())
    theta = _inside(box_sphere_prior, 4, 8)
    theta[:2, :3] = 2.0  # outside the support
    v, g = post.log_prob_and_rgrad(theta)
    assert torch.isneginf(v[:2]).all() and torch.isfinite(v[2:]).all()
    assert torch.isfinite(g).all()
    assert (g[:2] == 0).all() and (g[2:] != 0).any()
    # box prior: -inf outside, gradient of the ratio inside
    v2, g2 = make_posterior(box_sphere_prior).log_prob_and_rgrad(theta)
    assert torch.isneginf(v2[:2]).all() and (g2[:2] == 0).all()


def test_constant_density_has_zero_gradient(box_sphere_prior):
    post = Posterior(box_sphere_prior(), lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype), R3S3())
    theta = _inside(box_sphere_prior, 3, 9)
    assert (post.grad(theta) == 0).all()


def test_sample_prior(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    s = post.sample_prior(11, generator=0)
    assert s.shape == (11, 7)
    torch.testing.assert_close(s, post.sample_prior(11, generator=0))
    with pytest.raises(TypeError, match="seed"):
        post.sample_prior(3, generator=None)
    with pytest.raises(ValueError, match="n must be a positive int"):
        post.sample_prior(0, generator=0)

    class NoSample:
        def log_prob(self, t):
            return t[..., 0]

    with pytest.raises(TypeError, match="no sample"):
        Posterior(NoSample(), gauss_vmf, R3S3()).sample_prior(3, generator=0)


def test_bad_input(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    with pytest.raises(ValueError, match=r"theta must have shape \(\.\.\., 7\)"):
        post.log_prob(torch.zeros(3, 5, dtype=torch.float64))
    off = _inside(box_sphere_prior, 3, 10)
    off[:, 3:] *= 2
    with pytest.raises(ValueError, match="unit sphere"):
        post.grad(off)
    nan = _inside(box_sphere_prior, 3, 11)
    nan[0, 0] = math.nan
    with pytest.raises(ValueError, match="non-finite"):
        post.log_prob(nan)
    with pytest.raises(TypeError, match="theta must be a torch.Tensor"):
        post.log_prob([0.0] * 7)
    with pytest.raises(ValueError, match=r"log_ratio\(theta\) must return shape \(3,\)"):
        Posterior(box_sphere_prior(), lambda t: t[..., :1], R3S3()).log_prob(_inside(box_sphere_prior, 3, 12))
    with pytest.raises(TypeError, match="log_ratio must be callable"):
        Posterior(box_sphere_prior(), 3.0, R3S3())
    with pytest.raises(TypeError, match="log_prob"):
        Posterior(object(), gauss_vmf, R3S3())
    with pytest.raises(TypeError, match="manifold"):
        Posterior(box_sphere_prior(), gauss_vmf, "R3S3")
    with pytest.raises(ValueError, match="chunk_size"):
        Posterior(box_sphere_prior(), gauss_vmf, R3S3(), chunk_size=0)
    # validate=False skips the manifold check but still checks the shape
    loose = Posterior(box_sphere_prior(), gauss_vmf, R3S3(), validate=False)
    assert torch.isfinite(loose.log_prob(off)).all()
    with pytest.raises(ValueError, match="theta must have shape"):
        loose.log_prob(torch.zeros(2, 3, dtype=torch.float64))


def test_other_manifolds(box_sphere_prior):
    post = Posterior(
        type("P", (), {"log_prob": staticmethod(lambda t: -(t**2).sum(-1))})(),
        lambda t: t[..., 0],
        Euclidean(2),
    )
    torch.testing.assert_close(post.grad(torch.zeros(2)), torch.tensor([1.0, 0.0]))
    post1 = Posterior(box_sphere_prior(), lambda t: 3 * t[..., 3], R3S1())
    th = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0])
    # on S^1 at angle pi/2 the gradient of 3 cos(a) is -3 along d/da = (-1, 0)
    torch.testing.assert_close(post1.rgrad(th), torch.tensor([0.0, 0.0, 0.0, 3.0, 0.0]))
