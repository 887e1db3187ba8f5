"""Contract tests run over every manifold and both float dtypes."""

from __future__ import annotations

import math
import warnings

import pytest
import torch

from bayesgrasp.geometry.manifolds import (
    Euclidean,
    Manifold,
    Product,
    R3S1,
    R3S3,
    Sphere,
)

MANIFOLDS = {
    "R3": lambda: Euclidean(3),
    "S1": lambda: Sphere(1),
    "S2": lambda: Sphere(2),
    "S3": lambda: Sphere(3),
    "RP3": lambda: Sphere(3, antipodal=True),
    "R3S3": lambda: R3S3(),
    "R3S1": lambda: R3S1(),
}
DTYPES = [torch.float32, torch.float64]


def tol(dtype: torch.dtype) -> float:
    return 1e-5 if dtype == torch.float32 else 1e-11


@pytest.fixture(params=list(MANIFOLDS), ids=list(MANIFOLDS))
def M(request) -> Manifold:
    return MANIFOLDS[request.param]()


@pytest.fixture(params=DTYPES, ids=["f32", "f64"])
def dtype(request) -> torch.dtype:
    return request.param


def _tangent(M: Manifold, x: torch.Tensor, seed: int, max_norm: float) -> torch.Tensor:
    """Tangent vectors at x with per-factor norm below max_norm (away from cut loci)."""
    g = torch.Generator().manual_seed(seed)
    u = M.randn_tangent(x, generator=g)
    if isinstance(M, Product):
        parts = []
        for f, p in zip(M.factors, M.split(u)):
            n = torch.linalg.vector_norm(p, dim=-1, keepdim=True).clamp_min(1e-12)
            r = torch.rand(p.shape[:-1] + (1,), generator=g, dtype=p.dtype)
            parts.append(p / n * r * max_norm)
        return M.proju(x, M.join(parts))
    n = torch.linalg.vector_norm(u, dim=-1, keepdim=True).clamp_min(1e-12)
    r = torch.rand(u.shape[:-1] + (1,), generator=g, dtype=u.dtype)
    return M.proju(x, u / n * r * max_norm)


def _max_norm(M: Manifold) -> float:
    # Antipodal spheres are injective only for |u| < pi/2.
    antip = isinstance(M, Sphere) and M.antipodal
    return 1.4 if antip else 2.8


def test_random_on_manifold_and_shapes(M, dtype):
    x = M.random(5, 3, generator=0, dtype=dtype)
    assert x.shape == (5, 3, M.ambient_dim) and x.dtype == dtype
    M.check_point(x)
    assert torch.equal(x, M.random(5, 3, generator=0, dtype=dtype))
    assert not torch.equal(x, M.random(5, 3, generator=1, dtype=dtype))


def test_random_refuses_none_seed(M):
    with pytest.raises(TypeError, match="seed"):
        M.random(3, generator=None)


def test_projx_idempotent(M, dtype):
    g = torch.Generator().manual_seed(1)
    z = 3.0 * torch.randn(64, M.ambient_dim, generator=g, dtype=dtype)
    p = M.projx(z)
    M.check_point(p)
    torch.testing.assert_close(M.projx(p), p, atol=tol(dtype), rtol=0)


def test_proju_tangent_and_idempotent(M, dtype):
    x = M.random(64, generator=2, dtype=dtype)
    g = torch.Generator().manual_seed(3)
    z = torch.randn(64, M.ambient_dim, generator=g, dtype=dtype)
    u = M.proju(x, z)
    M.check_vector(x, u)
    torch.testing.assert_close(M.proju(x, u), u, atol=tol(dtype), rtol=0)
    torch.testing.assert_close(M.egrad2rgrad(x, z), u)
    # the residual z - u is orthogonal to every tangent vector
    w = M.randn_tangent(x, generator=4)
    assert M.inner(x, z - u, w).abs().max() < 10 * tol(dtype)


def test_batched_equals_per_element(M, dtype):
    x = M.random(2, 3, generator=5, dtype=dtype)
    u = _tangent(M, x, 6, _max_norm(M))
    y = M.random(2, 3, generator=7, dtype=dtype)
    v = M.randn_tangent(x, generator=8)
    batched = {
        "expmap": M.expmap(x, u),
        "retr": M.retr(x, u),
        "logmap": M.logmap(x, y),
        "dist": M.dist(x, y),
        "inner": M.inner(x, u, v),
        "norm": M.norm(x, u),
        "transp": M.transp(x, y, v),
        "proju": M.proju(x, v),
    }
    for i in range(2):
        for j in range(3):
            xi, ui, yi, vi = x[i, j], u[i, j], y[i, j], v[i, j]
            single = {
                "expmap": M.expmap(xi, ui),
                "retr": M.retr(xi, ui),
                "logmap": M.logmap(xi, yi),
                "dist": M.dist(xi, yi),
                "inner": M.inner(xi, ui, vi),
                "norm": M.norm(xi, ui),
                "transp": M.transp(xi, yi, vi),
                "proju": M.proju(xi, vi),
            }
            for k, val in single.items():
                torch.testing.assert_close(batched[k][i, j], val, msg=k)


def test_broadcasting_one_point_many_vectors(M, dtype):
    x = M.random(generator=9, dtype=dtype)
    u = _tangent(M, x.expand(10, -1), 10, 0.5)
    assert M.expmap(x, u).shape == (10, M.ambient_dim)
    assert M.dist(x, M.expmap(x, u)).shape == (10,)


def test_exp_log_roundtrip(M, dtype):
    x = M.random(200, generator=11, dtype=dtype)
    u = _tangent(M, x, 12, _max_norm(M))
    y = M.expmap(x, u)
    M.check_point(y)
    atol = 1e-4 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(M.logmap(x, y), u, atol=atol, rtol=0)
    torch.testing.assert_close(M.expmap(x, M.logmap(x, y)), y, atol=atol, rtol=0)


def test_log_exp_roundtrip_random_pairs(M, dtype):
    x = M.random(200, generator=13, dtype=dtype)
    y = M.random(200, generator=14, dtype=dtype)
    u = M.logmap(x, y)
    M.check_vector(x, u)
    y2 = M.expmap(x, u)
    # equality as points of the manifold (dist accounts for antipodal identification)
    assert M.dist(y, y2).max() < (3e-3 if dtype == torch.float32 else 1e-7)
    torch.testing.assert_close(M.norm(x, u), M.dist(x, y), atol=1e-4 if dtype == torch.float32 else 1e-9, rtol=0)


def test_dist_of_expmap_is_norm(M, dtype):
    x = M.random(200, generator=15, dtype=dtype)
    u = _tangent(M, x, 16, _max_norm(M))
    d = M.dist(x, M.expmap(x, u))
    torch.testing.assert_close(d, M.norm(x, u), atol=1e-5 if dtype == torch.float32 else 1e-10, rtol=0)


def test_dist_symmetric_nonnegative_zero_on_diagonal(M, dtype):
    x = M.random(50, generator=17, dtype=dtype)
    y = M.random(50, generator=18, dtype=dtype)
    torch.testing.assert_close(M.dist(x, y), M.dist(y, x))
    assert (M.dist(x, y) >= 0).all()
    assert M.dist(x, x).abs().max() < (1e-3 if dtype == torch.float32 else 1e-7)


def test_transport_keeps_norm_and_inner_and_lands_tangent(M, dtype):
    x = M.random(100, generator=19, dtype=dtype)
    u = _tangent(M, x, 20, _max_norm(M))
    y = M.expmap(x, u)
    v = M.randn_tangent(x, generator=21)
    w = M.randn_tangent(x, generator=22)
    tv, tw = M.transp(x, y, v), M.transp(x, y, w)
    M.check_vector(y, tv)
    a = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(M.norm(y, tv), M.norm(x, v), atol=a, rtol=a)
    torch.testing.assert_close(M.inner(y, tv, tw), M.inner(x, v, w), atol=a, rtol=a)
    # transport along the geodesic carries its velocity: T(u) = -log_y(x)
    torch.testing.assert_close(M.transp(x, y, u), -M.logmap(y, x), atol=10 * a, rtol=0)
    # back and forth is the identity
    torch.testing.assert_close(M.transp(y, x, tv), v, atol=10 * a, rtol=0)


def test_retr_agrees_with_expmap_to_second_order(M):
    dtype = torch.float64
    x = M.random(20, generator=23, dtype=dtype)
    u = M.randn_tangent(x, generator=24)
    errs = []
    ts = [1e-1, 5e-2, 2.5e-2, 1.25e-2]
    for t in ts:
        errs.append(float(torch.linalg.vector_norm(M.retr(x, t * u) - M.expmap(x, t * u), dim=-1).max()))
    if isinstance(M, Euclidean):
        assert max(errs) < 1e-12
        return
    slope = (math.log(errs[0]) - math.log(errs[-1])) / (math.log(ts[0]) - math.log(ts[-1]))
    assert slope > 2.7  # error O(t^3): agreement to second order


def test_expmap_gradient_finite_at_zero(M, dtype):
    x = M.random(4, generator=25, dtype=dtype)
    u = torch.zeros_like(x, requires_grad=True)
    y = M.expmap(x, u)
    (y * torch.arange(M.ambient_dim, dtype=dtype)).sum().backward()
    assert torch.isfinite(u.grad).all()
    # d/du exp_x(u) at 0 is the identity on T_x: grad = proju(x, c) for the weights c
    c = torch.arange(M.ambient_dim, dtype=dtype).expand_as(x)
    torch.testing.assert_close(M.proju(x, u.grad), M.proju(x, c), atol=1e-4, rtol=1e-4)


def test_gradients_finite_at_degenerate_points(M, dtype):
    x = M.random(4, generator=26, dtype=dtype).requires_grad_(True)
    y = x.detach().clone().requires_grad_(True)
    for fn in (lambda: M.dist(x, y).sum(), lambda: M.logmap(x, y).sum(), lambda: M.norm(x, 0 * y).sum()):
        x.grad = y.grad = None
        fn().backward()
        for t in (x, y):
            assert t.grad is None or torch.isfinite(t.grad).all()


def test_bad_input_errors(M):
    x = M.random(3, generator=27, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., "):
        M.check_point(torch.zeros(3, M.ambient_dim + 1, dtype=torch.float64))
    bad = x.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        M.check_point(bad)
    with pytest.raises(TypeError, match="floating-point"):
        M.check_point(torch.zeros(3, M.ambient_dim, dtype=torch.int64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        M.check_point([0.0] * M.ambient_dim)
    with pytest.raises(ValueError, match="u must have shape"):
        M.check_vector(x, torch.zeros(3, M.ambient_dim - 1, dtype=torch.float64))
    if not isinstance(M, Euclidean):
        with pytest.raises(ValueError, match="sphere"):
            M.check_point(2.0 * x)
        with pytest.raises(ValueError, match="tangent"):
            M.check_vector(x, x)


def test_check_point_tolerance_per_dtype():
    S = Sphere(3)
    q = torch.tensor([0.0, 0.0, 0.0, 1.0 + 5e-5])
    S.check_point(q)  # float32 allows for rounding
    with pytest.raises(ValueError, match="unit sphere"):
        S.check_point(q.double())


def test_antipodal_identification():
    S, P = Sphere(3), Sphere(3, antipodal=True)
    q = S.random(100, generator=28, dtype=torch.float64)
    torch.testing.assert_close(P.dist(q, -q), torch.zeros(100, dtype=torch.float64), atol=1e-7, rtol=0)
    torch.testing.assert_close(S.dist(q, -q), torch.full((100,), math.pi, dtype=torch.float64))
    r = S.random(100, generator=29, dtype=torch.float64)
    torch.testing.assert_close(P.dist(q, r), torch.minimum(S.dist(q, r), S.dist(q, -r)))
    assert P.dist(q, r).max() <= math.pi / 2 + 1e-12
    torch.testing.assert_close(P.logmap(q, r), P.logmap(q, -r))
    # transport to either representative describes the same tangent vector of RP^3
    v = P.randn_tangent(q, generator=30)
    torch.testing.assert_close(P.transp(q, -r, v), -P.transp(q, r, v))


def test_sphere1_is_planar_angle():
    S = Sphere(1)
    a = torch.tensor([0.3, -2.0, 1.0], dtype=torch.float64)
    z = torch.stack([torch.cos(a), torch.sin(a)], -1)
    t = torch.tensor([0.5, 1.0, -2.5], dtype=torch.float64)
    u = t[:, None] * torch.stack([-torch.sin(a), torch.cos(a)], -1)  # d/da (cos, sin)
    y = S.expmap(z, u)
    torch.testing.assert_close(y, torch.stack([torch.cos(a + t), torch.sin(a + t)], -1))


def test_random_sphere_is_uniform():
    x = Sphere(2).random(20000, generator=31, dtype=torch.float64)
    # uniform on S^2: mean 0, second moment I/3
    assert x.mean(0).abs().max() < 0.02
    torch.testing.assert_close(x.T @ x / len(x), torch.eye(3, dtype=torch.float64) / 3, atol=0.01, rtol=0)


def test_product_split_join_and_combination():
    M = R3S3()
    assert M.ambient_dim == 7 and M.dim == 6 and M.slices == [slice(0, 3), slice(3, 7)]
    x = M.random(8, generator=32, dtype=torch.float64)
    y = M.random(8, generator=33, dtype=torch.float64)
    p, q = M.split(x)
    assert p.shape == (8, 3) and q.shape == (8, 4)
    torch.testing.assert_close(M.join([p, q]), x)
    d = M.dist(x, y)
    dp, dq = Euclidean(3).dist(p, M.split(y)[0]), Sphere(3).dist(q, M.split(y)[1])
    torch.testing.assert_close(d, torch.sqrt(dp**2 + dq**2))
    with pytest.raises(ValueError, match="parts must hold 2"):
        M.join([p])
    with pytest.raises(ValueError, match=r"parts\[1\]"):
        M.join([p, p])
    with pytest.raises(TypeError, match="factors"):
        Product([Euclidean(3), "S3"])
    with pytest.raises(ValueError):
        Product([])
    assert R3S1().ambient_dim == 5 and R3S3(antipodal=True).factors[1].antipodal


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_bad_dimensions(bad):
    with pytest.raises(ValueError, match="n must be a positive int"):
        Sphere(bad)
    with pytest.raises(ValueError, match="n must be a positive int"):
        Euclidean(bad)


@pytest.mark.parametrize("n", [2, 3])
def test_sphere_against_geoopt(n):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        geoopt = pytest.importorskip("geoopt")
        G = geoopt.Sphere()
    S = Sphere(n)
    x = S.random(50, generator=34, dtype=torch.float64)
    y = S.random(50, generator=35, dtype=torch.float64)
    u = S.randn_tangent(x, generator=36)
    v = S.randn_tangent(x, generator=37)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.testing.assert_close(S.expmap(x, u), G.expmap(x, u))
        torch.testing.assert_close(S.logmap(x, y), G.logmap(x, y))
        torch.testing.assert_close(S.dist(x, y), G.dist(x, y))
        torch.testing.assert_close(S.retr(x, u), G.retr(x, u))
        torch.testing.assert_close(S.proju(x, v), G.proju(x, v))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_sphere_transport_solves_parallel_transport_ode(n):
    """Independent oracle: integrate v' = -<v, g'> g along g(t) = exp_x(t u) with RK4.

    (geoopt's Sphere.transp is a projection, not parallel transport, so it cannot serve.)
    """
    S = Sphere(n)
    x = S.random(10, generator=38, dtype=torch.float64)
    u = 2.0 * S.randn_tangent(x, generator=39) / math.sqrt(n)
    v = S.randn_tangent(x, generator=40)

    def rhs(t: float, w: torch.Tensor) -> torch.Tensor:
        nu = u.norm(dim=-1, keepdim=True)
        e = u / nu
        dgamma = nu * (-x * torch.sin(t * nu) + e * torch.cos(t * nu))
        gamma = S.expmap(x, t * u)
        return -(w * dgamma).sum(-1, keepdim=True) * gamma

    w, steps = v.clone(), 400
    h = 1.0 / steps
    for i in range(steps):
        t = i * h
        k1 = rhs(t, w)
        k2 = rhs(t + h / 2, w + h / 2 * k1)
        k3 = rhs(t + h / 2, w + h / 2 * k2)
        k4 = rhs(t + h, w + h * k3)
        w = w + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    y = S.expmap(x, u)
    torch.testing.assert_close(S.transp(x, y, v), w, atol=1e-8, rtol=0)


def test_nested_product_checks_every_factor():
    M = Product([R3S3(), Sphere(2)])
    assert M.ambient_dim == 10 and M.dim == 8
    x = M.random(3, generator=41, dtype=torch.float64)
    M.check_point(x)
    for col in (4, 8):  # the inner product's sphere, then the outer sphere
        bad = x.clone()
        bad[:, col] += 0.5
        with pytest.raises(ValueError, match="unit sphere"):
            M.check_point(bad)
    with pytest.raises(ValueError, match="tangent"):
        M.check_vector(x, x)
    y = M.random(3, generator=42, dtype=torch.float64)
    torch.testing.assert_close(M.expmap(x, M.logmap(x, y)), y)
