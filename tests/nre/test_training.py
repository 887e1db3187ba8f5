"""fit(): learning an analytic ratio, early stopping, skipped non-finite steps, resume."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from bayesgrasp.models.checkpoint import load
from bayesgrasp.nre.estimators import RatioEstimator
from bayesgrasp.nre.losses import NRELoss
from bayesgrasp.nre.training import TrainingHistory, fit

S = 0.5  # simulator noise


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _simulate(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """theta ~ N(0, 1), x | theta ~ N(theta, S^2)."""
    g = _gen(seed)
    theta = torch.randn(n, 1, generator=g)
    return theta, theta + S * torch.randn(n, 1, generator=g)


def _exact_log_r(theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    lik = torch.distributions.Normal(theta[..., 0], S).log_prob(x[..., 0])
    return lik - torch.distributions.Normal(0.0, math.sqrt(1 + S * S)).log_prob(x[..., 0])


def _loader(n: int, seed: int, batch: int, shuffle: bool = True) -> DataLoader:
    return DataLoader(TensorDataset(*_simulate(n, seed)), batch_size=batch, shuffle=shuffle, generator=_gen(seed + 100))


def test_training_learns_the_analytic_log_ratio() -> None:
    est = RatioEstimator(1, 1, hidden=(32, 32), seed=0)
    loss = NRELoss(est)
    calls: list[tuple[int, float, float]] = []
    hist = fit(
        loss,
        _loader(4096, seed=1, batch=128),
        _loader(1024, seed=2, batch=512, shuffle=False),
        epochs=6,
        lr=3e-3,
        scheduler="cosine",
        progress=lambda e, tr, va: calls.append((e, tr, va)),
    )
    assert isinstance(hist, TrainingHistory) and hist.stop_reason == "epochs"
    assert [c[0] for c in calls] == list(range(6)) and len(hist.val_loss) == 6
    assert hist.n_skipped_nonfinite == 0 and hist.n_steps == 6 * 32
    assert hist.val_loss[hist.best_epoch] == min(hist.val_loss)
    # the exact ratio's loss on the same val set bounds what can be reached
    theta, x = _simulate(1024, seed=2)
    with torch.no_grad():
        exact_val = NRELoss(_Exact())(theta, x).item()
    assert hist.train_loss[-1] < hist.train_loss[0]
    assert hist.val_loss[hist.best_epoch] < exact_val + 0.05
    assert hist.val_loss[hist.best_epoch] < 2 * math.log(2) - 0.3
    pts = torch.tensor([[0.0, 0.0], [0.5, 0.4], [-0.6, -0.3], [1.0, 0.8], [0.0, 0.7], [-1.0, 0.0]])
    with torch.no_grad():
        learned = est(pts[:, :1], pts[:, 1:])
    exact = _exact_log_r(pts[:, :1], pts[:, 1:])
    assert (learned - exact).abs().max() < 0.4, (learned, exact)


class _Exact(nn.Module):
    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return _exact_log_r(*torch.broadcast_tensors(theta, x))


class QuadLoss(nn.Module):
    """((w - target)^2) summed, batch-mean; ``singular=True`` adds sqrt(0) (finite loss, NaN gradient)."""

    def __init__(self) -> None:
        super().__init__()
        self.w = nn.Parameter(torch.zeros(2))

    def forward(self, target: torch.Tensor, singular: bool = False) -> torch.Tensor:
        loss = ((self.w - target) ** 2).sum(-1).mean()
        if singular:
            loss = loss + torch.sqrt((self.w - self.w.detach()).pow(2).sum())
        return loss


def _quad_batches(values: list[float]) -> list[dict]:
    return [{"target": torch.full((4, 2), v)} for v in values]


def test_early_stopping_restores_the_best_weights() -> None:
    model = QuadLoss()
    seen: dict[int, torch.Tensor] = {}

    def record(epoch: int, train: float, val: float) -> None:
        seen[epoch] = model.w.detach().clone()

    # train pulls w toward +1, validation wants -1: val loss only gets worse after epoch 0
    hist = fit(model, _quad_batches([1.0] * 3), _quad_batches([-1.0]), epochs=50, lr=0.05, patience=3, progress=record)
    assert hist.stop_reason == "early_stopping"
    assert len(hist.val_loss) == 4 and hist.best_epoch == 0
    assert all(b > a for a, b in zip(hist.val_loss, hist.val_loss[1:]))
    assert torch.equal(model.w.detach(), seen[0])
    assert not torch.equal(seen[3], seen[0])


def test_non_finite_steps_are_skipped_without_touching_weights() -> None:
    clean = _quad_batches([1.0, 2.0])
    nan_batch = {"target": torch.full((4, 2), float("nan"))}
    singular = {"target": torch.full((4, 2), 3.0), "singular": True}
    ref, model = QuadLoss(), QuadLoss()
    h_ref = fit(ref, clean, epochs=3, lr=0.1)
    h = fit(model, [clean[0], nan_batch, singular, clean[1]], epochs=3, lr=0.1)
    assert h.n_skipped_nonfinite == 6 and h_ref.n_skipped_nonfinite == 0
    assert torch.isfinite(model.w).all()
    assert torch.equal(model.w, ref.w)
    assert h.train_loss == pytest.approx(h_ref.train_loss)


def test_overflowing_nre_batch_is_skipped() -> None:
    theta, x = _simulate(64, seed=3)
    huge = torch.full_like(x, 3e38)  # finite input, but the network overflows to inf
    batches = [(theta[:32], x[:32]), (theta[32:], huge[32:]), (theta[32:], x[32:])]
    est_a, est_b = RatioEstimator(1, 1, hidden=(8,), seed=1), RatioEstimator(1, 1, hidden=(8,), seed=1)
    h = fit(NRELoss(est_a), batches, epochs=2)
    fit(NRELoss(est_b), [batches[0], batches[2]], epochs=2)
    assert h.n_skipped_nonfinite == 2
    for a, b in zip(est_a.parameters(), est_b.parameters()):
        assert torch.equal(a, b)


def test_resume_after_interruption_matches_an_uninterrupted_run(tmp_path) -> None:
    def run(est_seed: int, stem, interrupt_after: int | None = None, resume: bool = False):
        est = RatioEstimator(1, 1, hidden=(16,), seed=est_seed)

        def progress(epoch: int, train: float, val: float) -> None:
            if interrupt_after is not None and epoch == interrupt_after:
                raise KeyboardInterrupt

        hist = fit(
            NRELoss(est),
            _loader(512, seed=4, batch=64),
            _loader(128, seed=5, batch=64),
            epochs=4,
            lr=5e-3,
            scheduler="cosine",
            checkpoint_path=stem,
            resume=resume,
            progress=progress,
        )
        return est, hist

    est_a, hist_a = run(0, tmp_path / "a")
    with pytest.raises(KeyboardInterrupt):
        run(0, tmp_path / "b", interrupt_after=1)
    assert (tmp_path / "b.last.pt").exists()
    est_b, hist_b = run(7, tmp_path / "b", resume=True)  # different init: weights must come from the file
    for (k, a), b in zip(est_a.state_dict().items(), est_b.state_dict().values()):
        assert torch.equal(a, b), k
    assert hist_b.train_loss == hist_a.train_loss and hist_b.val_loss == hist_a.val_loss
    assert hist_b.best_epoch == hist_a.best_epoch
    # the best checkpoint rebuilds the returned (best) estimator
    best = load(tmp_path / "a.best")
    theta, x = _simulate(16, seed=6)
    assert torch.equal(best(theta, x), est_a(theta, x))
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError, match="optimizer"):
        fit(NRELoss(est_b), _loader(64, 4, 32), epochs=5, optimizer="sgd", checkpoint_path=tmp_path / "a", resume=True)


def test_plateau_scheduler_lowers_the_learning_rate() -> None:
    hist = fit(QuadLoss(), _quad_batches([1.0] * 3), _quad_batches([-1.0]), epochs=6, lr=0.05, scheduler="plateau")
    assert hist.lr[0] == pytest.approx(0.05) and hist.lr[-1] == pytest.approx(0.025)


def test_fit_leaves_the_global_rng_alone() -> None:
    before = torch.random.get_rng_state()
    est = RatioEstimator(1, 1, hidden=(8,), seed=2)
    fit(NRELoss(est), _loader(128, seed=7, batch=32), _loader(64, seed=8, batch=32), epochs=2)
    assert torch.equal(torch.random.get_rng_state(), before)


def test_max_steps_and_argument_checks() -> None:
    model = QuadLoss()
    h = fit(model, _quad_batches([1.0] * 4), epochs=10, max_steps=6)
    assert h.stop_reason == "max_steps" and h.n_steps == 6 and len(h.train_loss) == 2
    with pytest.raises(ValueError, match="val_loader"):
        fit(model, _quad_batches([1.0]), epochs=2, patience=2)
    with pytest.raises(ValueError, match="epochs"):
        fit(model, _quad_batches([1.0]), epochs=0)
    with pytest.raises(ValueError, match="optimizer"):
        fit(model, _quad_batches([1.0]), epochs=1, optimizer="lbfgs")
    with pytest.raises(ValueError, match="scheduler"):
        fit(model, _quad_batches([1.0]), epochs=1, scheduler="step")
    with pytest.raises(ValueError, match="checkpoint_path"):
        fit(model, _quad_batches([1.0]), epochs=1, resume=True)
    with pytest.raises(ValueError, match="clip_norm"):
        fit(model, _quad_batches([1.0]), epochs=1, clip_norm=0.0)
