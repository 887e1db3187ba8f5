"""Toy problems with closed-form posteriors (the seed's Ch. 9 Appendix B, and one on R^3 x S^3).

They exercise the whole inference core -- simulator, NRE training, posterior,
geodesic HMC, MMD and expected coverage -- where the right answer is known.

Sphere problem (``problem="s1"`` or ``"s3"``), exactly as the seed states it:
    theta ~ Uniform(S^d),  x | theta ~ vMF(mean=theta, kappa=20),
so the posterior for the uniform prior is p(theta | x) = vMF(theta; mean=x, kappa).

Product problem (``problem="r3s3"``): theta = (t, q) on R^3 x S^3 with
    t ~ N(0, s0^2 I_3),  q ~ Uniform(S^3),
    x = (x_t, x_q),  x_t | t ~ N(t, s^2 I_3),  x_q | q ~ vMF(q, kappa),
so the posterior factorises: t | x ~ N(x_t s0^2 / (s0^2 + s^2), s0^2 s^2 / (s0^2 + s^2) I)
and q | x ~ vMF(x_q, kappa).

The learned posterior is p(theta) r(theta, x) with r an MLP ratio (3 x 64,
ReLU, as the seed); it is sampled with geodesic HMC and compared with exact
posterior samples by MMD, and calibrated by expected coverage over many
observations.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import torch
from torch.utils.data import DataLoader, TensorDataset

from bayesgrasp.distributions import ProductDistribution, UniformSphere, VonMisesFisher
from bayesgrasp.geometry.manifolds import Euclidean, Manifold, Product, Sphere
from bayesgrasp.inference.diagnostics import expected_coverage, mmd
from bayesgrasp.inference.hmc import GeodesicHMC
from bayesgrasp.inference.posterior import Posterior
from bayesgrasp.nre.estimators import RatioEstimator
from bayesgrasp.nre.losses import NRELoss
from bayesgrasp.nre.training import fit
from bayesgrasp.rng import SeedLike, torch_generator

PROBLEMS = ("s1", "s3", "r3s3")


@dataclass
class ToyConfig:
    """Budget and settings of a toy run.  Defaults are the reduced budget that
    finishes on the 2-core CPU; ``ToyConfig.seed_budget(problem)`` gives the
    seed's (1e6 samples, batch 8000, 50 epochs, 100 chains, 2000 transitions,
    1000 burn-in, eps 0.01, L 20)."""

    problem: str = "s3"
    kappa: float = 20.0
    n_train: int = 200_000
    n_val: int = 20_000
    batch_size: int = 8000
    epochs: int = 20
    lr: float = 1e-3
    hidden: tuple[int, ...] = (64, 64, 64)
    n_chains: int = 100
    n_samples: int = 500
    burn_in: int = 300
    step_size: float = 0.01
    n_leapfrog: int = 20
    n_observations: int = 10
    n_coverage: int = 200
    coverage_chains: int = 1
    coverage_samples: int = 200
    coverage_burn_in: int = 200
    prior_std: float = 1.0  # s0, r3s3 only
    noise_std: float = 0.3  # s, r3s3 only
    seed: int = 0

    def __post_init__(self) -> None:
        if self.problem not in PROBLEMS:
            raise ValueError(f"problem must be one of {PROBLEMS}, got {self.problem!r}")
        if not self.kappa > 0:
            raise ValueError(f"kappa must be > 0, got {self.kappa}")
        for name in ("n_train", "batch_size", "epochs", "n_chains", "n_samples", "n_observations"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")

    @classmethod
    def tiny_budget(cls, problem: str) -> "ToyConfig":
        """Seconds, for smoke tests: numbers from it mean nothing."""
        return cls(
            problem=problem, n_train=4000, n_val=1000, batch_size=500, epochs=2, n_chains=8,
            n_samples=30, burn_in=30, n_leapfrog=5, n_observations=2, n_coverage=20,
            coverage_samples=20, coverage_burn_in=20,
        )

    @classmethod
    def seed_budget(cls, problem: str) -> "ToyConfig":
        return cls(
            problem=problem, n_train=1_000_000, n_val=50_000, batch_size=8000, epochs=50,
            n_chains=100, n_samples=1000, burn_in=1000, n_observations=10,
        )


class ToyProblem:
    """Simulator, prior and exact posterior of one toy problem."""

    def __init__(self, problem: str, kappa: float = 20.0, prior_std: float = 1.0,
                 noise_std: float = 0.3) -> None:
        if problem not in PROBLEMS:
            raise ValueError(f"problem must be one of {PROBLEMS}, got {problem!r}")
        self.problem = problem
        self.kappa = float(kappa)
        self.prior_std = float(prior_std)
        self.noise_std = float(noise_std)
        if problem == "r3s3":
            self.manifold: Manifold = Product([Euclidean(3), Sphere(3)])
            self.prior = ProductDistribution([_Gaussian(3, prior_std), UniformSphere(3)])
        else:
            d = 1 if problem == "s1" else 3
            self.manifold = Sphere(d)
            self.prior = UniformSphere(d)
        self.theta_dim = self.manifold.ambient_dim
        self.x_dim = self.theta_dim

    def simulate(self, theta: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """x ~ p(x | theta); theta (N, D) -> x (N, D)."""
        if self.problem == "r3s3":
            t, q = theta[..., :3], theta[..., 3:]
            x_t = t + self.noise_std * torch.randn(t.shape, generator=generator, dtype=t.dtype)
            x_q = VonMisesFisher(q, torch.full(q.shape[:-1], self.kappa, dtype=q.dtype)).sample(
                generator=generator)
            return torch.cat([x_t, x_q], dim=-1)
        conc = torch.full(theta.shape[:-1], self.kappa, dtype=theta.dtype)
        return VonMisesFisher(theta, conc).sample(generator=generator)

    def sample_joint(self, n: int, generator: torch.Generator,
                     dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        theta = self.prior.sample((n,), generator=generator).to(dtype)
        return theta, self.simulate(theta, generator)

    def posterior_sample(self, x: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
        """Exact posterior samples for one observation x (D,) -> (n, D)."""
        if self.problem == "r3s3":
            s0, s = self.prior_std**2, self.noise_std**2
            mean = x[:3] * s0 / (s0 + s)
            std = math.sqrt(s0 * s / (s0 + s))
            t = mean + std * torch.randn((n, 3), generator=generator, dtype=x.dtype)
            q = VonMisesFisher(x[3:].expand(n, 4), torch.full((n,), self.kappa, dtype=x.dtype)).sample(
                generator=generator)
            return torch.cat([t, q], dim=-1)
        conc = torch.full((n,), self.kappa, dtype=x.dtype)
        return VonMisesFisher(x.expand(n, x.shape[-1]), conc).sample(generator=generator)

    def true_log_posterior(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Exact log p(theta | x), theta (*, D), x broadcastable -> (*,)."""
        if self.problem == "r3s3":
            s0, s = self.prior_std**2, self.noise_std**2
            mean = x[..., :3] * s0 / (s0 + s)
            var = s0 * s / (s0 + s)
            lp_t = -0.5 * ((theta[..., :3] - mean) ** 2).sum(-1) / var - 1.5 * math.log(2 * math.pi * var)
            q_x = x[..., 3:].expand_as(theta[..., 3:])
            lp_q = VonMisesFisher(q_x, torch.full(q_x.shape[:-1], self.kappa, dtype=theta.dtype)).log_prob(
                theta[..., 3:])
            return lp_t + lp_q
        x = x.expand_as(theta)
        conc = torch.full(theta.shape[:-1], self.kappa, dtype=theta.dtype)
        return VonMisesFisher(x, conc).log_prob(theta)


class _Gaussian(torch.distributions.Distribution):
    """Isotropic N(0, std^2 I_n) with generator-driven sampling (torch's Normal uses the global RNG)."""

    arg_constraints: dict = {}
    has_rsample = True

    def __init__(self, n: int, std: float) -> None:
        self.n, self.std = int(n), float(std)
        super().__init__(batch_shape=torch.Size(), event_shape=torch.Size([n]), validate_args=False)

    def rsample(self, sample_shape: torch.Size = torch.Size(), generator: SeedLike | None = None
                ) -> torch.Tensor:
        g = torch_generator(generator)  # type: ignore[arg-type]
        return self.std * torch.randn((*sample_shape, self.n), generator=g)

    def sample(self, sample_shape: torch.Size = torch.Size(), generator: SeedLike | None = None
               ) -> torch.Tensor:
        with torch.no_grad():
            return self.rsample(sample_shape, generator)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return (-0.5 * (value / self.std) ** 2).sum(-1) - self.n * math.log(self.std * math.sqrt(2 * math.pi))


@dataclass
class ToyResult:
    """What ``run_toy`` measured.  ``mmd_linear`` is the seed's statistic
    (squared distance between sample means); ``mmd_gaussian`` a characteristic
    kernel MMD^2 with the median bandwidth."""

    config: dict
    mmd_linear: list[float]
    mmd_gaussian: list[float]
    mmd_linear_exact: list[float]  # the same statistic between two exact sample sets: the noise floor
    coverage_levels: list[float]
    coverage: list[float]
    acceptance: float
    train_time_s: float
    hmc_time_s: float
    coverage_time_s: float
    final_val_loss: float
    epochs_run: int
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        def med(v: list[float]) -> float:
            return float(torch.tensor(v).median())
        return {
            "problem": self.config["problem"],
            "mmd_linear_median": med(self.mmd_linear),
            "mmd_linear_mean": float(sum(self.mmd_linear) / len(self.mmd_linear)),
            "mmd_linear_exact_floor": med(self.mmd_linear_exact),
            "mmd_gaussian_median": med(self.mmd_gaussian),
            "acceptance": self.acceptance,
            "train_time_s": self.train_time_s,
            "hmc_time_s": self.hmc_time_s,
        }

    def to_dict(self) -> dict:
        return asdict(self)


Progress = Callable[[str, dict], None]


def train_ratio(problem: ToyProblem, config: ToyConfig, generator: torch.Generator,
                progress: Progress | None = None) -> tuple[RatioEstimator, object]:
    """Simulate (theta, x) pairs and train the MLP ratio with the NRE loss."""
    theta, x = problem.sample_joint(config.n_train + config.n_val, generator)
    train = TensorDataset(theta[: config.n_train], x[: config.n_train])
    val = TensorDataset(theta[config.n_train:], x[config.n_train:])
    loader_gen = torch.Generator().manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
    train_loader = DataLoader(train, batch_size=config.batch_size, shuffle=True, generator=loader_gen,
                              drop_last=True)
    # Even an unshuffled loader draws a base seed per epoch: give it a generator too.
    val_loader = DataLoader(val, batch_size=config.batch_size,
                            generator=torch.Generator().manual_seed(config.seed))
    estimator = RatioEstimator(problem.theta_dim, problem.x_dim, hidden=config.hidden, seed=config.seed)

    def report(epoch: int, train_loss: float, val_loss: float | None) -> None:
        if progress is not None:
            progress("train", {"epoch": epoch, "epochs": config.epochs, "train_loss": train_loss,
                               "val_loss": val_loss})

    history = fit(NRELoss(estimator), train_loader, val_loader, epochs=config.epochs, lr=config.lr,
                  progress=report)
    return estimator, history


def _posterior_for(problem: ToyProblem, estimator: RatioEstimator, x: torch.Tensor) -> Posterior:
    """Posterior with one observation per chain: x (C, X) aligned with the chains."""
    def log_ratio(theta: torch.Tensor) -> torch.Tensor:
        return estimator(theta, x)
    return Posterior(problem.prior, log_ratio, problem.manifold)


def run_toy(config: ToyConfig, progress: Progress | None = None) -> ToyResult:
    """Train, sample with geodesic HMC, and compare with the exact posterior."""
    torch_gen = torch_generator(config.seed)
    problem = ToyProblem(config.problem, config.kappa, config.prior_std, config.noise_std)

    t0 = time.perf_counter()
    estimator, history = train_ratio(problem, config, torch_gen, progress)
    train_time = time.perf_counter() - t0
    estimator.eval()
    for p in estimator.parameters():
        p.requires_grad_(False)

    # MMD on n_observations fresh observations, all chains of all observations at once.
    _, x_obs = problem.sample_joint(config.n_observations, torch_gen)
    x_chains = x_obs.repeat_interleave(config.n_chains, dim=0)  # (O * C, X)
    post = _posterior_for(problem, estimator, x_chains)
    init = problem.prior.sample((x_chains.shape[0],), generator=torch_gen)
    hmc = GeodesicHMC(post, step_size=config.step_size, n_leapfrog=config.n_leapfrog)
    t0 = time.perf_counter()
    res = hmc.sample(init, config.n_samples, burn_in=config.burn_in, generator=torch_gen,
                     progress=None if progress is None else
                     (lambda i, n: progress("hmc", {"step": i, "steps": n})))
    hmc_time = time.perf_counter() - t0
    samples = res.samples.reshape(config.n_samples, config.n_observations, config.n_chains, -1)
    mmd_lin, mmd_gauss, mmd_floor = [], [], []
    n_ref = config.n_samples * config.n_chains
    for o in range(config.n_observations):
        approx = samples[:, o].reshape(-1, problem.theta_dim)
        exact = problem.posterior_sample(x_obs[o], n_ref, torch_gen)
        exact2 = problem.posterior_sample(x_obs[o], n_ref, torch_gen)
        mmd_lin.append(float(mmd(approx, exact, kernel="linear", unbiased=False)))
        sub = torch.randperm(n_ref, generator=torch_gen)[:2000]
        mmd_gauss.append(float(mmd(approx[sub], exact[sub], kernel="gaussian")))
        mmd_floor.append(float(mmd(exact2, exact, kernel="linear", unbiased=False)))

    # Expected coverage over n_coverage (theta*, x) pairs.
    t0 = time.perf_counter()
    theta_true, x_cov = problem.sample_joint(config.n_coverage, torch_gen)
    xc = x_cov.repeat_interleave(config.coverage_chains, dim=0)
    post_c = _posterior_for(problem, estimator, xc)
    init_c = problem.prior.sample((xc.shape[0],), generator=torch_gen)
    res_c = GeodesicHMC(post_c, step_size=config.step_size, n_leapfrog=config.n_leapfrog).sample(
        init_c, config.coverage_samples, burn_in=config.coverage_burn_in, generator=torch_gen)
    cov_samples = res_c.samples.reshape(config.coverage_samples, config.n_coverage,
                                        config.coverage_chains, -1)
    cov_samples = cov_samples.permute(1, 0, 2, 3).reshape(config.n_coverage, -1, problem.theta_dim)

    def log_post(theta: torch.Tensor) -> torch.Tensor:
        # theta (N, K, D): row i is evaluated under observation i.
        return estimator(theta, x_cov.unsqueeze(1)) + problem.prior.log_prob(theta)

    levels = torch.linspace(0.05, 0.95, 19)
    coverage = expected_coverage(log_post, theta_true, cov_samples, levels=levels)
    coverage_time = time.perf_counter() - t0

    val_losses = [v for v in history.val_loss if math.isfinite(v)]
    return ToyResult(
        config=asdict(config), mmd_linear=mmd_lin, mmd_gaussian=mmd_gauss, mmd_linear_exact=mmd_floor,
        coverage_levels=levels.tolist(), coverage=[float(c) for c in coverage],
        acceptance=float(res.acceptance_rate.mean()), train_time_s=train_time, hmc_time_s=hmc_time,
        coverage_time_s=coverage_time, final_val_loss=float(val_losses[-1]) if val_losses else float("nan"),
        epochs_run=len(history.train_loss),
    )
