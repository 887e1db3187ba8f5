"""Diagnostics for posterior samples: MMD, expected coverage, effective sample size.

Points of a manifold are compared in their ambient coordinates (a quaternion
is its 4-vector; a planar angle is (cos a, sin a)).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import math

import torch

from bayesgrasp._checks import check_finite, check_tensor
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "mmd",
    "hpd_ranks",
    "expected_coverage",
    "coverage_curve",
    "grid_hpd_ranks",
    "coverage_from_ranks",
    "coverage_band",
    "effective_sample_size",
]


def _check_2d(x: object, name: str) -> torch.Tensor:
    x = check_tensor(x, name)
    if x.dim() != 2:
        raise ValueError(f"{name} must have shape (N, D), got {tuple(x.shape)}")
    check_finite(x, name)
    return x


# --------------------------------------------------------------------------- MMD


def _median_bandwidth(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    z = torch.cat([x, y])
    d2 = torch.cdist(z, z).pow(2)
    off = ~torch.eye(z.shape[0], dtype=torch.bool, device=z.device)
    h = torch.sqrt(torch.median(d2[off]))
    # All points equal: any bandwidth gives the same (zero) discrepancy.
    return torch.where(h > 0, h, torch.ones_like(h))


def mmd(
    x: torch.Tensor,
    y: torch.Tensor,
    kernel: str = "gaussian",
    bandwidth: float | None = None,
    unbiased: bool = True,
) -> torch.Tensor:
    """Squared maximum mean discrepancy MMD^2 between samples x and y.

    Args:
        x: (N, D) samples (ambient coordinates of manifold points).
        y: (M, D) samples.
        kernel: ``"gaussian"``: k(a, b) = exp(-|a - b|^2 / (2 h^2));
            ``"linear"``: k(a, b) = a^T b (the "identity kernel" of the seed's
            Ch. 9 App. B). With the linear kernel the biased estimator is
            exactly |mean(x) - mean(y)|^2, the squared distance between the
            two ambient means; on a sphere it compares the first moments
            (mean direction times mean resultant length), so it is blind to
            differences in shape that keep the mean.
        bandwidth: h > 0 for the Gaussian kernel; None uses the median
            heuristic, h = median pairwise distance of the pooled sample.
        unbiased: True gives the U-statistic (drops the i = j terms of the
            within-sample sums; unbiased, can be slightly negative; needs
            N, M >= 2); False the V-statistic (biased upwards, >= 0).

    Returns:
        0-dim tensor MMD^2. The Gaussian kernel costs O((N + M)^2) time and
        memory: subsample large chains first. The linear kernel is O(N + M).
    """
    x = _check_2d(x, "x")
    y = _check_2d(y, "y")
    if x.shape[1] != y.shape[1]:
        raise ValueError(
            f"x and y must have the same dimension D, got {x.shape[1]} and {y.shape[1]}"
        )
    n, m = x.shape[0], y.shape[0]
    if unbiased and (n < 2 or m < 2):
        raise ValueError(f"the unbiased MMD needs N, M >= 2 samples, got N={n}, M={m}")
    if n < 1 or m < 1:
        raise ValueError(f"x and y must hold at least one sample, got N={n}, M={m}")
    dtype = torch.promote_types(x.dtype, y.dtype)
    x, y = x.to(dtype), y.to(dtype)

    if kernel == "linear":
        sx, sy = x.sum(0), y.sum(0)
        if not unbiased:
            return (sx / n - sy / m).pow(2).sum()
        # sum_{i != j} x_i^T x_j = |sum_i x_i|^2 - sum_i |x_i|^2, in O(N).
        kxx = (sx.pow(2).sum() - x.pow(2).sum()) / (n * (n - 1))
        kyy = (sy.pow(2).sum() - y.pow(2).sum()) / (m * (m - 1))
        kxy = (sx * sy).sum() / (n * m)
        return kxx + kyy - 2.0 * kxy
    if kernel != "gaussian":
        raise ValueError(f"kernel must be 'gaussian' or 'linear', got {kernel!r}")

    if bandwidth is None:
        h = _median_bandwidth(x, y)
    else:
        if not (float(bandwidth) > 0 and torch.isfinite(torch.tensor(float(bandwidth)))):
            raise ValueError(f"bandwidth must be finite and > 0, got {bandwidth!r}")
        h = torch.tensor(float(bandwidth), dtype=dtype, device=x.device)

    def gram(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.exp(-torch.cdist(a, b).pow(2) / (2.0 * h * h))

    kxx, kyy, kxy = gram(x, x), gram(y, y), gram(x, y)
    if unbiased:
        # Subtract the computed diagonals (cdist's matmul path leaves them a
        # rounding error away from 1) so the U-statistic is exact.
        sxx = (kxx.sum() - kxx.diagonal().sum()) / (n * (n - 1))
        syy = (kyy.sum() - kyy.diagonal().sum()) / (m * (m - 1))
    else:
        sxx = kxx.sum() / (n * n)
        syy = kyy.sum() / (m * m)
    return sxx + syy - 2.0 * kxy.mean()


# --------------------------------------------------------------------------- coverage


def hpd_ranks(
    log_prob_fn: Callable[[torch.Tensor], torch.Tensor],
    theta_true: torch.Tensor,
    samples: torch.Tensor,
) -> torch.Tensor:
    """Mass of the smallest HPD region that contains theta_true, per pair.

    For pair i the estimate is r_i = (1/S) #{s : log p_i(samples[i, s]) >
    log p_i(theta_true[i])}: the fraction of posterior draws that are more
    probable than the true value (Hermans et al. 2022, "A trust crisis in
    simulation-based inference?"). theta_true[i] lies in the level-alpha
    highest-posterior-density region iff r_i < alpha.

    Args:
        log_prob_fn: maps theta (N, K, D) to (N, K), where row i is the
            approximate posterior log density p_i(theta | x_i) of pair i
            (close over the N observations and broadcast them).
        theta_true: (N, D) values that generated the observations.
        samples: (N, S, D) draws from each approximate posterior.

    Returns:
        (N,) ranks in [0, 1].
    """
    theta_true = check_tensor(theta_true, "theta_true")
    samples = check_tensor(samples, "samples")
    if theta_true.dim() != 2:
        raise ValueError(f"theta_true must have shape (N, D), got {tuple(theta_true.shape)}")
    n, d = theta_true.shape
    if samples.dim() != 3 or samples.shape[0] != n or samples.shape[2] != d:
        raise ValueError(
            f"samples must have shape ({n}, S, {d}) to match theta_true, "
            f"got {tuple(samples.shape)}"
        )
    if samples.shape[1] < 1:
        raise ValueError("samples must hold at least one draw per pair (S >= 1)")
    check_finite(theta_true, "theta_true")
    check_finite(samples, "samples")
    theta = torch.cat([theta_true.unsqueeze(1).to(samples.dtype), samples], dim=1)
    with torch.no_grad():
        lp = log_prob_fn(theta)
    if not isinstance(lp, torch.Tensor) or lp.shape != theta.shape[:2]:
        got = tuple(lp.shape) if isinstance(lp, torch.Tensor) else type(lp).__name__
        raise ValueError(f"log_prob_fn must return shape {tuple(theta.shape[:2])}, got {got}")
    if bool(torch.isnan(lp).any()):
        raise ValueError("log_prob_fn returned NaN")
    lp_true, lp_samples = lp[:, :1], lp[:, 1:]
    return (lp_samples > lp_true).to(torch.float64).mean(1)


def _check_levels(levels: Sequence[float] | torch.Tensor) -> torch.Tensor:
    lv = torch.as_tensor(levels, dtype=torch.float64).reshape(-1)
    if lv.numel() == 0 or not bool(((lv >= 0) & (lv <= 1)).all()):
        raise ValueError(f"levels must be non-empty credibility levels in [0, 1], got {levels!r}")
    return lv


def expected_coverage(
    log_prob_fn: Callable[[torch.Tensor], torch.Tensor],
    theta_true: torch.Tensor,
    samples: torch.Tensor,
    levels: Sequence[float] | torch.Tensor = (0.5, 0.68, 0.9, 0.95),
) -> torch.Tensor:
    """Empirical expected coverage of HPD regions at each credibility level.

    coverage(alpha) = (1/N) #{i : r_i < alpha} with r_i from
    :func:`hpd_ranks`. A calibrated posterior gives coverage(alpha) ~ alpha;
    an overconfident (too narrow) one falls below the diagonal, a
    conservative (too wide) one lies above it.

    Args:
        log_prob_fn, theta_true (N, D), samples (N, S, D): as in :func:`hpd_ranks`.
        levels: (L,) credibility levels in [0, 1].

    Returns:
        (L,) float64 coverage per level. Its Monte Carlo error is about
        sqrt(alpha (1 - alpha) / N), plus a bias of at most 1/S.
    """
    lv = _check_levels(levels)
    r = hpd_ranks(log_prob_fn, theta_true, samples)
    return (r.unsqueeze(0) < lv.unsqueeze(1).to(r.device)).to(torch.float64).mean(1)


def coverage_curve(
    log_prob_fn: Callable[[torch.Tensor], torch.Tensor],
    theta_true: torch.Tensor,
    samples: torch.Tensor,
    n_levels: int = 101,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(levels (n_levels,), coverage (n_levels,)) on an even grid of [0, 1], for plotting."""
    if isinstance(n_levels, bool) or not isinstance(n_levels, int) or n_levels < 2:
        raise ValueError(f"n_levels must be an int >= 2, got {n_levels!r}")
    lv = torch.linspace(0.0, 1.0, n_levels, dtype=torch.float64)
    r = hpd_ranks(log_prob_fn, theta_true, samples)
    cov = (r.unsqueeze(0) < lv.unsqueeze(1)).to(torch.float64).mean(1)
    # The region of level 1 is the whole space: it always covers.
    cov[-1] = 1.0
    return lv, cov


def grid_hpd_ranks(
    log_mass: torch.Tensor,
    posterior: torch.Tensor,
    cell: torch.Tensor,
    generator: SeedLike,
) -> torch.Tensor:
    """HPD rank of the true cell under a posterior on a finite grid, exactly.

    The discrete counterpart of :func:`hpd_ranks`, with no sampling error: for
    pair i, with m the normalised masses of posterior ``posterior[i]`` and c
    its true cell ``cell[i]``,

        r_i = sum_{j : m_j > m_c} m_j + u_i sum_{j : m_j = m_c} m_j,

    u_i ~ U(0, 1) from ``generator``.  The randomised tie term (a randomised
    probability integral transform) makes r exactly U(0, 1) when the true cells
    are drawn from the same posterior, so a calibrated grid posterior gives the
    diagonal even with ties (flat regions, such as cells that never succeed)
    and with coarse cells; without it a discrete rank is conservative by up to
    one cell's mass.  Cells all have the same volume (a regular grid), so mass
    order is density order.

    Args:
        log_mass: (P, G) unnormalised log masses of P posteriors over G cells
            (-inf allowed: zero mass; each row needs one finite entry).
        posterior: (N,) int index in [0, P) of the posterior each pair is scored under.
        cell: (N,) int index in [0, G) of each pair's true cell.
        generator: seed or torch.Generator for the tie-breaking draws.

    Returns:
        (N,) float64 ranks in [0, 1]; the true cell lies in the level-alpha HPD
        region iff r_i < alpha.
    """
    log_mass = check_tensor(log_mass, "log_mass")
    if log_mass.dim() != 2 or log_mass.shape[1] < 1:
        raise ValueError(f"log_mass must have shape (P, G) with G >= 1, got {tuple(log_mass.shape)}")
    if bool(torch.isnan(log_mass).any()) or bool((log_mass == math.inf).any()):
        raise ValueError("log_mass must not hold NaN or +inf")
    p_count, g_count = log_mass.shape
    for name, idx, hi in (("posterior", posterior, p_count), ("cell", cell, g_count)):
        if not isinstance(idx, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(idx).__name__}")
        if idx.dim() != 1 or idx.is_floating_point() or idx.dtype == torch.bool:
            raise ValueError(f"{name} must be a 1-D integer tensor, got {idx.dtype} {tuple(idx.shape)}")
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= hi):
            raise ValueError(f"{name} indices must lie in [0, {hi}), got [{int(idx.min())}, {int(idx.max())}]")
    if posterior.shape != cell.shape:
        raise ValueError(f"posterior and cell must have the same shape, got {tuple(posterior.shape)} "
                         f"and {tuple(cell.shape)}")
    lm = log_mass.detach().to(torch.float64)
    if not bool(torch.isfinite(lm).any(1).all()):
        raise ValueError("every posterior row of log_mass needs at least one finite entry")
    m = torch.softmax(lm, dim=1)  # (P, G)
    above = torch.empty_like(m)
    tie = torch.empty_like(m)
    for p in range(p_count):
        # Group equal log masses (exact ties, -inf included), then the mass
        # strictly above a group is the sum over the groups sorted before it.
        values, inverse = torch.unique(lm[p], return_inverse=True)  # ascending
        group_mass = torch.zeros(values.numel(), dtype=torch.float64).index_add_(0, inverse, m[p])
        strictly_above = group_mass.flip(0).cumsum(0).flip(0) - group_mass
        above[p] = strictly_above[inverse]
        tie[p] = group_mass[inverse]
    u = torch.rand(cell.shape, generator=torch_generator(generator), dtype=torch.float64)
    r = above[posterior, cell] + u * tie[posterior, cell]
    return r.clamp(0.0, 1.0)


def coverage_from_ranks(ranks: torch.Tensor, levels: Sequence[float] | torch.Tensor) -> torch.Tensor:
    """Empirical expected coverage (1/N) #{i : r_i < alpha} per level: ranks (N,), levels (L,) -> (L,) float64."""
    ranks = check_tensor(ranks, "ranks")
    if ranks.dim() != 1 or ranks.numel() < 1:
        raise ValueError(f"ranks must have shape (N,) with N >= 1, got {tuple(ranks.shape)}")
    lv = _check_levels(levels)
    r = ranks.detach().to(torch.float64)
    return (r.unsqueeze(0) < lv.unsqueeze(1)).to(torch.float64).mean(1)


def coverage_band(levels: Sequence[float] | torch.Tensor, n: int, z: float = 1.96
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Monte Carlo band of a calibrated posterior's empirical coverage from n independent pairs.

    Under calibration #{i : r_i < alpha} ~ Binomial(n, alpha); the band is
    alpha +- z sqrt(alpha (1 - alpha) / n), clipped to [0, 1] (z = 1.96: 95 %,
    pointwise).  levels (L,) -> (low (L,), high (L,)) float64.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if not (math.isfinite(z) and z > 0):
        raise ValueError(f"z must be finite and > 0, got {z!r}")
    lv = _check_levels(levels)
    half = z * torch.sqrt(lv * (1.0 - lv) / n)
    return (lv - half).clamp(0.0, 1.0), (lv + half).clamp(0.0, 1.0)


# --------------------------------------------------------------------------- ESS


def effective_sample_size(chains: torch.Tensor) -> torch.Tensor:
    """Effective sample size per dimension of several Markov chains.

    Multi-chain estimator (Geyer's initial monotone sequence, as in Stan):
    per-chain autocovariances by FFT are combined into
    rho_t = 1 - (W - mean_c gamma_{c,t}) / var_plus, with W the mean
    within-chain variance and var_plus = (n - 1) / n W + B / n (B the
    between-chain variance of the chain means). The sums P_k = rho_{2k} +
    rho_{2k+1} are truncated at the first negative one and made
    non-increasing; tau = -1 + 2 sum_k P_k and ESS = n C / tau. Antithetic
    chains (tau < 1) give ESS > n C.

    Args:
        chains: (n, C, D): n draws of C chains in D dimensions (n >= 4).

    Returns:
        (D,) float64 ESS. A dimension with zero variance returns NaN.
    """
    chains = check_tensor(chains, "chains")
    if chains.dim() != 3:
        raise ValueError(f"chains must have shape (n, C, D), got {tuple(chains.shape)}")
    n, c, d = chains.shape
    if n < 4 or c < 1:
        raise ValueError(f"chains needs n >= 4 draws and C >= 1 chains, got {tuple(chains.shape)}")
    check_finite(chains, "chains")
    x = chains.detach().to(torch.float64)
    mean_c = x.mean(0)  # (C, D)
    xc = x - mean_c
    # Zero-padded FFT gives the linear (not circular) autocovariance.
    nfft = 1 << (2 * n - 1).bit_length()
    f = torch.fft.rfft(xc, n=nfft, dim=0)
    acov = torch.fft.irfft(f * f.conj(), n=nfft, dim=0)[:n] / n  # (n, C, D), biased
    w = (acov[0] * n / max(n - 1, 1)).mean(0)  # within-chain variance (D,)
    b = mean_c.var(0, unbiased=True) * n if c > 1 else torch.zeros_like(w)
    var_plus = (n - 1) / n * w + b / n
    rho = 1.0 - (w - acov.mean(1)) / var_plus  # (n, D)
    rho[0] = 1.0
    n_pairs = n // 2
    p = rho[: 2 * n_pairs].reshape(n_pairs, 2, d).sum(1)  # (n_pairs, D)
    ess = torch.empty(d, dtype=torch.float64, device=x.device)
    for j in range(d):
        pj = p[:, j]
        neg = (pj < 0).nonzero()
        k = int(neg[0]) if neg.numel() else n_pairs
        if k == 0:
            k = 1
        mono = torch.cummin(pj[:k], dim=0).values
        tau = -1.0 + 2.0 * mono.sum()
        # Guard against a near-zero tau from sampling noise (Stan's cap).
        tau = torch.clamp(tau, min=1.0 / torch.log10(torch.tensor(float(n * c))).clamp_min(1.0))
        ess[j] = n * c / tau
    ess = torch.where(var_plus > 0, ess, torch.full_like(ess, float("nan")))
    return ess
