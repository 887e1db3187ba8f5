"""MAP optimisers: known modes, monotone best values, start independence, errors, seeds."""

from __future__ import annotations

import math

import pytest
import torch

from bayesgrasp.geometry.manifolds import R3S3, Euclidean, Sphere
from bayesgrasp.geometry.rotations import quat_xyzw_angle
from bayesgrasp.inference.map import MAPResult, best_of_prior, default_step_sizes, find_map
from bayesgrasp.inference.posterior import Posterior

MU_X = torch.tensor([0.1, -0.05, 0.2], dtype=torch.float64)
MU_Q = torch.tensor([0.2, -0.4, 0.1, 0.8], dtype=torch.float64)
MU_Q = MU_Q / MU_Q.norm()
SIGMA, KAPPA = 0.1, 50.0


def gauss_power_spherical(theta: torch.Tensor) -> torch.Tensor:
    """Gaussian in position x power-spherical (1 + mu^T q)^kappa; (*, 7) -> (*,); mode (MU_X, MU_Q)."""
    mx, mq = MU_X.to(theta.dtype), MU_Q.to(theta.dtype)
    lin = -((theta[..., :3] - mx) ** 2).sum(-1) / (2 * SIGMA**2)
    return lin + KAPPA * torch.log1p(theta[..., 3:] @ mq)


def make_posterior(prior_cls) -> Posterior:
    return Posterior(prior_cls(), gauss_power_spherical, R3S3())


def f64_init(post: Posterior, k: int = 8, seed: int = 0) -> torch.Tensor:
    return R3S3().projx(best_of_prior(post, 400, k, generator=seed).double())


def errors(point: torch.Tensor) -> tuple[float, float]:
    pos = float((point[:3].double() - MU_X).norm())
    ang = float(quat_xyzw_angle(point[3:].double(), MU_Q))
    return pos, ang


@pytest.mark.parametrize(
    "method,kw,steps,tol_pos,tol_ang",
    [
        ("gd", {}, 150, 1e-6, 1e-4),  # the seed's steps 0.008 / 0.005, raw gradient
        ("gd", {"normalize": True}, 150, 5e-3, 5e-3),  # unit steps: within a step of the mode
        ("adam", {"step_sizes": 0.02}, 150, 2e-3, 2e-3),
        ("cg", {}, 60, 1e-7, 1e-6),
    ],
)
def test_recovers_known_mode(method, kw, steps, tol_pos, tol_ang, box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    res = find_map(post, f64_init(post), method=method, steps=steps, **kw)
    pos, ang = errors(res.point)
    assert pos < tol_pos and ang < tol_ang, (pos, ang)
    assert res.method == method
    # the starts all go to the one mode; the ranking is by value
    assert (res.values[:-1] >= res.values[1:]).all()
    assert res.value == float(res.values[0]) == pytest.approx(float(post.log_prob(res.point)))


def test_cg_converges_to_grad_tol(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    res = find_map(post, f64_init(post), method="cg", steps=200, tol=1e-5)
    assert res.stop_reason == "grad_tol" and res.iterations < 200
    assert (res.grad_norm < 1e-5).all()


def test_float32_with_prior_initialisation(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    res = find_map(post, method="gd", steps=100, n_prior=1800, k=20, generator=0)
    assert res.points.shape == (20, 7) and res.values.shape == (20,)
    assert res.point.dtype == torch.float32 and res.iterations == 100 and res.stop_reason == "max_steps"
    pos, ang = errors(res.point)
    assert pos < 1e-4 and ang < 3e-3  # float32 limits the angle through 1 - cos
    assert res.history.shape == (101, 20) and res.time_s > 0


@pytest.mark.parametrize("method", ["gd", "adam", "cg"])
def test_best_value_monotone_and_never_below_init(method, box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    init = f64_init(post, k=6, seed=1)
    # deliberately too large steps for gd / adam so raw iterates get worse
    kw = {"step_sizes": [0.5, 1.0]} if method != "cg" else {}
    res = find_map(post, init, method=method, steps=30, **kw)
    assert (res.history[1:] >= res.history[:-1]).all()
    assert (res.values >= res.init_values).all()
    torch.testing.assert_close(res.history[0], res.init_values)
    torch.testing.assert_close(res.history[-1], res.values)
    torch.testing.assert_close(res.init_values, post.log_prob(init)[res.start_index])
    torch.testing.assert_close(post.log_prob(res.points), res.values)


@pytest.mark.parametrize("method", ["gd", "adam", "cg"])
def test_starts_are_independent(method, box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    init = f64_init(post, k=10, seed=2)
    few = find_map(post, init[:3], method=method, steps=25)
    many = find_map(post, init, method=method, steps=25)

    def by_start(res: MAPResult, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        inv = torch.argsort(res.start_index)  # back to the initial order
        return res.points[inv][:n], res.history[:, inv][:, :n]

    p_few, h_few = by_start(few, 3)
    p_many, h_many = by_start(many, 3)
    torch.testing.assert_close(p_few, p_many, atol=0, rtol=0)
    torch.testing.assert_close(h_few, h_many, atol=0, rtol=0)


@pytest.mark.parametrize("method", ["gd", "adam", "cg"])
def test_deterministic_under_seed(method, box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    a = find_map(post, method=method, steps=10, n_prior=200, k=4, generator=3)
    b = find_map(post, method=method, steps=10, n_prior=200, k=4, generator=3)
    c = find_map(post, method=method, steps=10, n_prior=200, k=4, generator=4)
    assert torch.equal(a.points, b.points) and torch.equal(a.values, b.values)
    assert not torch.equal(a.points, c.points)


def test_best_of_prior_is_top_k_of_prior_samples(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    top = best_of_prior(post, n=300, k=5, generator=7)
    samples = post.sample_prior(300, generator=7)
    vals = post.log_prob(samples)
    torch.testing.assert_close(post.log_prob(top), torch.sort(vals, descending=True).values[:5])
    assert top.shape == (5, 7)


def test_stop_reasons(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    mode = torch.cat([MU_X, MU_Q])[None].repeat(2, 1)
    at_mode = find_map(post, mode, method="gd", steps=50)
    assert at_mode.stop_reason == "grad_tol" and at_mode.iterations == 0
    torch.testing.assert_close(at_mode.point, mode[0])
    zero = find_map(post, f64_init(post, 3), method="adam", steps=0)
    assert zero.iterations == 0 and zero.stop_reason == "max_steps"
    # diverging raw steps never improve: patience stops every start
    stuck = find_map(post, f64_init(post, 3), method="gd", steps=50, step_sizes=[5.0, 3.0], patience=3)
    assert stuck.stop_reason == "no_progress" and stuck.iterations < 50
    # a start whose whole neighbourhood is worse (outside the support) stalls the line search
    outside = f64_init(post, 1).clone()
    outside[:, :3] = 1.0
    cg = find_map(post, outside, method="cg", steps=5)
    assert cg.stop_reason == "no_progress" and math.isinf(cg.value)


def test_euclidean_and_sphere_only_manifolds():
    A = torch.tensor([[3.0, 1.0], [1.0, 2.0]], dtype=torch.float64)
    b = torch.tensor([1.0, -1.0], dtype=torch.float64)
    prior = type("Flat", (), {"log_prob": staticmethod(lambda t: torch.zeros(t.shape[:-1], dtype=t.dtype))})()
    quad = Posterior(prior, lambda t: -0.5 * ((t @ A) * t).sum(-1) + t @ b, Euclidean(2))
    res = find_map(quad, torch.zeros(3, 2, dtype=torch.float64), method="cg", steps=50, tol=1e-10)
    torch.testing.assert_close(res.point, torch.linalg.solve(A, b))
    mu = torch.tensor([0.0, 0.6, 0.8], dtype=torch.float64)
    sph = Posterior(prior, lambda t: 5.0 * (t @ mu), Sphere(2))
    init = Sphere(2).random(4, generator=8, dtype=torch.float64)
    for method in ("gd", "adam", "cg"):
        r = find_map(sph, init, method=method, steps=400, step_sizes=None if method == "cg" else 0.05)
        assert float(Sphere(2).dist(r.point, mu)) < 5e-3, method
    assert default_step_sizes(R3S3()) == [0.008, 0.005]


def test_bad_input(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    init = f64_init(post, 2)
    with pytest.raises(ValueError, match="method must be one of"):
        find_map(post, init, method="sgd")
    with pytest.raises(ValueError, match="steps must be an int"):
        find_map(post, init, steps=-1)
    with pytest.raises(ValueError, match=r"init must have shape \(\.\.\., 7\)"):
        find_map(post, init[:, :5])
    with pytest.raises(ValueError, match=r"init must have shape \(k, D\)"):
        find_map(post, init[None])
    with pytest.raises(ValueError, match="unit sphere"):
        find_map(post, init * 2)
    with pytest.raises(TypeError, match="generator"):
        find_map(post)
    with pytest.raises(ValueError, match="one value per factor"):
        find_map(post, init, step_sizes=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="step_sizes must be finite and > 0"):
        find_map(post, init, step_sizes=[0.1, -1.0])
    with pytest.raises(ValueError, match="'cg' uses a line search"):
        find_map(post, init, method="cg", step_sizes=0.1)
    with pytest.raises(ValueError, match="must not exceed"):
        find_map(post, n_prior=10, k=20, generator=0)
    with pytest.raises(ValueError, match="tol"):
        find_map(post, init, tol=-1.0)
    with pytest.raises(TypeError, match="posterior must be a Posterior"):
        find_map(gauss_power_spherical, init)
    # the single-start shape (D,) is accepted
    assert find_map(post, init[0], steps=2).points.shape == (1, 7)


def test_progress_callback(box_sphere_prior):
    post = make_posterior(box_sphere_prior)
    seen: list[tuple[int, int]] = []
    find_map(post, f64_init(post, 2), steps=4, progress=lambda i, n: seen.append((i, n)))
    assert seen == [(1, 4), (2, 4), (3, 4), (4, 4)]
