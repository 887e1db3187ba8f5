"""Toy problems: exact posteriors are right, and the pipeline learns them."""

import math

import pytest
import torch

from bayesgrasp.experiments.toy import ToyConfig, ToyProblem, run_toy, train_ratio


@pytest.mark.parametrize("problem", ["s1", "s3", "r3s3"])
def test_exact_posterior_sampler_matches_its_density(problem):
    """Samples of the exact posterior have the mean resultant length of vMF(x, kappa)."""
    g = torch.Generator().manual_seed(0)
    tp = ToyProblem(problem, kappa=20.0)
    _, x = tp.sample_joint(1, g, dtype=torch.float64)
    s = tp.posterior_sample(x[0], 20000, g)
    q, xq = (s[:, 3:], x[0, 3:]) if problem == "r3s3" else (s, x[0])
    d = q.shape[-1]
    # E[x^T theta] for vMF on S^{d-1}: I_{d/2}(k) / I_{d/2-1}(k).
    from scipy.special import ive

    expected = ive(d / 2, 20.0) / ive(d / 2 - 1, 20.0)
    assert float((q @ xq).mean()) == pytest.approx(expected, abs=0.01)
    # The density is normalised: mean of p / p_uniform under uniform draws ~ 1 (S^1 checked exactly).
    if problem == "s1":
        a = torch.linspace(-math.pi, math.pi, 20001, dtype=torch.float64)[:-1]
        theta = torch.stack([a.cos(), a.sin()], -1)
        integral = tp.true_log_posterior(theta, x[0]).exp().mean() * 2 * math.pi
        assert float(integral) == pytest.approx(1.0, abs=1e-6)
    if problem == "r3s3":
        assert float(s[:, :3].mean(0).sub(x[0, :3] / 1.09).norm()) < 0.02


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="problem"):
        ToyConfig(problem="s2")
    with pytest.raises(ValueError, match="kappa"):
        ToyConfig(kappa=0.0)


def test_trained_ratio_peaks_at_the_observation_s1():
    """A briefly trained ratio is maximal near theta = x (the true posterior mode)."""
    cfg = ToyConfig(problem="s1", n_train=30000, n_val=3000, batch_size=1000, epochs=4, seed=0)
    tp = ToyProblem("s1")
    g = torch.Generator().manual_seed(0)
    est, hist = train_ratio(tp, cfg, g)
    assert hist.val_loss[-1] < 2 * math.log(2) - 0.3  # well below chance
    a = torch.linspace(-math.pi, math.pi, 721)[:-1]
    grid = torch.stack([a.cos(), a.sin()], -1)
    errors = []
    for ax in (0.3, 2.0, -1.5, 3.0):
        x = torch.tensor([math.cos(ax), math.sin(ax)])
        with torch.no_grad():
            best = a[est(grid, x).argmax()]
        errors.append(abs(math.remainder(float(best) - ax, 2 * math.pi)))
    assert max(errors) < 0.35, errors


def test_tiny_run_end_to_end_reports_everything():
    cfg = ToyConfig.tiny_budget("s3")
    res = run_toy(cfg)
    assert len(res.mmd_linear) == 2 and all(math.isfinite(v) for v in res.mmd_linear)
    # The noise floor: two exact sample sets of one posterior, n = chains x samples each. On S^3
    # E||mean_1 - mean_2||^2 = 2 tr(Cov) / n <= 2 / n, so a floor ten times that means the two
    # sets were not of the same posterior (or the statistic is not the one reported).
    n_ref = cfg.n_samples * cfg.n_chains
    assert len(res.mmd_linear_exact) == 2
    assert all(0.0 <= f <= 10 * 2 / n_ref for f in res.mmd_linear_exact), res.mmd_linear_exact
    assert res.summary()["mmd_linear_exact_floor"] == min(res.mmd_linear_exact)  # torch's median of two: the lower
    assert len(res.mmd_gaussian) == 2 and all(math.isfinite(v) for v in res.mmd_gaussian)
    assert len(res.coverage) == len(res.coverage_levels) == 19
    assert all(0.0 <= c <= 1.0 for c in res.coverage)
    assert 0.0 < res.acceptance <= 1.0


@pytest.mark.slow
def test_reduced_budget_s1_reaches_small_mmd():
    """At the reduced budget the learned posterior is the exact one in its means, in its shape, and
    in its credible regions (docs/BENCHMARKS.md, toy problems: measured 0.00003 / 0.00009 / within
    0.03 of the diagonal)."""
    res = run_toy(ToyConfig(problem="s1"))
    summary = res.summary()
    # Means: the seed's linear statistic below the seed's own reported 0.0028, a bound the
    # exact-vs-exact noise floor leaves resolvable (the floor is well below it).
    assert summary["mmd_linear_median"] < 0.0028, summary
    assert summary["mmd_linear_exact_floor"] < 0.0028 / 10, summary
    # Shape: a characteristic (Gaussian-kernel) MMD^2, which a posterior with the right mean but
    # the wrong spread fails (the tiny budget's barely trained ratio scores ~0.5).
    assert summary["mmd_gaussian_median"] < 0.003, summary
    # Calibration: expected coverage on the diagonal (Monte Carlo error ~0.035 at 200 pairs).
    gaps = [abs(c - lv) for c, lv in zip(res.coverage, res.coverage_levels)]
    assert len(gaps) == 19 and max(gaps) < 0.12, list(zip(res.coverage_levels, res.coverage))
