"""Calibration of predicted probabilities: reliability, expected calibration error, recalibration maps.

A predictor of a binary outcome reports p_i for events whose outcomes are
y_i in {0, 1}.  It is calibrated when P(y = 1 | p) = p.  This module measures
that and fits monotone maps g with g(p) calibrated on held-out data:

- :func:`expected_calibration_error` bins p into ``n_bins`` equal-width bins
  of [0, 1] (bin k holds k / n_bins <= p < (k + 1) / n_bins, p = 1 in the
  last) and returns a :class:`Reliability`: the ECE
  sum_k (n_k / n) |observed_k - mean_predicted_k| and the per-bin counts,
  mean predicted probabilities and observed rates (a reliability diagram,
  :func:`bayesgrasp.viz.calibration.reliability_figure`).
- :class:`TemperatureCalibrator`: g(p) = sigmoid(logit(p) / T + b), Platt
  scaling on the logit with a = 1 / T (``fit_bias=False``: b = 0, pure
  temperature scaling).  Fitted by minimising the Bernoulli negative
  log-likelihood (deterministic, L-BFGS-B over (log T, b)).  Two parameters:
  little data suffices, and the map is smooth and strictly increasing, so the
  ranking of grasps is kept.  It can only undo a miscalibration of that
  shape (a logit off by a factor and a shift).
- :class:`IsotonicCalibrator`: the non-decreasing step function closest to
  the labels in least squares (pool-adjacent-violators, written here),
  interpolated linearly between the fitted points.  No shape is assumed, so
  it needs more data, and ties can merge grasps the raw p ranked apart.

Both have ``fit(p, y)``, ``__call__(p)`` (floats, NumPy arrays or torch
tensors of any shape; the same kind, shape, and for a tensor dtype and device
come back) and ``to_dict()`` / :func:`calibrator_from_dict` for storing the
fitted map in a JSON (e.g. a checkpoint's config, where the checkpoint's
checksum covers it).  Fitting is deterministic; :func:`split_groups` splits
held-out data by group (scene) with a seeded generator.

Bad input is refused with a ``ValueError`` naming the argument: a shape other
than (n,), NaN or infinite values, p outside [0, 1], labels other than 0/1
(bool, integer or float 0.0 / 1.0), p and y of different lengths, fewer than
:data:`MIN_SAMPLES` samples or only one class in ``fit``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from bayesgrasp.rng import NumpySeedLike, numpy_rng

__all__ = [
    "MIN_SAMPLES",
    "Calibrator",
    "IsotonicCalibrator",
    "Reliability",
    "TemperatureCalibrator",
    "as_calibrator",
    "calibrator_from_dict",
    "expected_calibration_error",
    "split_groups",
]

MIN_SAMPLES = 20
"""Fewest (p, y) pairs :meth:`Calibrator.fit` accepts (both classes must occur too)."""

FORMAT_VERSION = 1
"""Version of the dictionaries written by ``to_dict`` (read back by :func:`calibrator_from_dict`)."""

_P = TypeVar("_P", float, np.ndarray, torch.Tensor)


# --------------------------------------------------------------------- checks
def _as_numpy(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be array-like, got {type(value).__name__}") from err


def _check_probabilities(p: Any, name: str = "p", *, flat: bool = True) -> np.ndarray:
    """``p`` as float64, checked: (n,) when ``flat`` (else any shape), finite, within [0, 1]."""
    a = _as_numpy(p, name)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{name} must hold real numbers, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if flat and a.ndim != 1:
        raise ValueError(f"{name} must have shape (n,), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds {int((~np.isfinite(a)).sum())} non-finite value(s) (NaN or inf)")
    if a.size and (a.min() < 0.0 or a.max() > 1.0):
        raise ValueError(f"{name} must lie in [0, 1], got values in [{a.min():.6g}, {a.max():.6g}]")
    return a


def _check_labels(y: Any, n: int, name: str = "y") -> np.ndarray:
    """``y`` as float64 0.0 / 1.0, shape (n,)."""
    a = _as_numpy(y, name)
    if a.ndim != 1:
        raise ValueError(f"{name} must have shape (n,), got {a.shape}")
    if a.shape[0] != n:
        raise ValueError(f"{name} has {a.shape[0]} labels for {n} probabilities")
    if not (a.dtype == bool or np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"{name} must hold 0/1 labels, got dtype {a.dtype}")
    a = a.astype(np.float64)
    bad = ~((a == 0.0) | (a == 1.0))
    if bad.any():
        raise ValueError(f"{name} must hold labels 0 or 1 only, got {int(bad.sum())} other value(s), "
                         f"e.g. {a[bad][0]!r}")
    return a


def _check_fit_data(p: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
    pa = _check_probabilities(p, "p")
    ya = _check_labels(y, pa.shape[0])
    if pa.shape[0] < MIN_SAMPLES:
        raise ValueError(f"fit needs at least {MIN_SAMPLES} samples, got {pa.shape[0]}")
    k = int(ya.sum())
    if k == 0 or k == ya.shape[0]:
        raise ValueError(f"fit needs both outcomes, got {k} successes of {ya.shape[0]}")
    return pa, ya


# ----------------------------------------------------------------- reliability
@dataclass(frozen=True)
class Reliability:
    """Binned calibration of predictions p against outcomes y (a reliability diagram).

    Attributes:
        ece: expected calibration error sum_k (n_k / n) |observed_rate_k - mean_predicted_k|.
        edges: (n_bins + 1,) bin edges 0, 1 / n_bins, ..., 1.
        counts: (n_bins,) samples per bin (int64).
        mean_predicted: (n_bins,) mean p in each bin (NaN where empty).
        observed_rate: (n_bins,) mean y in each bin (NaN where empty).
        n: number of samples.
    """

    ece: float
    edges: np.ndarray
    counts: np.ndarray
    mean_predicted: np.ndarray
    observed_rate: np.ndarray
    n: int

    @property
    def n_bins(self) -> int:
        return int(self.counts.shape[0])

    def __float__(self) -> float:
        return self.ece

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the ECE and per-bin lists (empty bins as None)."""
        def clean(a: np.ndarray) -> list[float | None]:
            return [None if not math.isfinite(v) else float(v) for v in a]

        return {"ece": self.ece, "n": self.n, "edges": [float(v) for v in self.edges],
                "counts": [int(v) for v in self.counts], "mean_predicted": clean(self.mean_predicted),
                "observed_rate": clean(self.observed_rate)}


def bin_indices(p: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin of each p in [0, 1]: floor(p * n_bins), p = 1 in the last bin.  (n,) -> (n,) int64."""
    return np.minimum(np.floor(p * n_bins).astype(np.int64), n_bins - 1)


def expected_calibration_error(p: Any, y: Any, n_bins: int = 10) -> Reliability:
    """ECE and the reliability diagram of predictions ``p`` (n,) for outcomes ``y`` (n,) with equal-width bins.

    Args:
        p: (n,) predicted probabilities in [0, 1].
        y: (n,) outcomes, 0/1 (bool, int or float).
        n_bins: number of equal-width bins of [0, 1] (default 10).

    Returns:
        :class:`Reliability`; ``float(result)`` is the ECE.

    Raises:
        ValueError: bad shapes, non-finite p, p outside [0, 1], labels not 0/1,
            no samples, or ``n_bins`` not a positive int.
    """
    if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 1:
        raise ValueError(f"n_bins must be a positive int, got {n_bins!r}")
    n_bins = int(n_bins)
    pa = _check_probabilities(p, "p")
    ya = _check_labels(y, pa.shape[0])
    if pa.shape[0] == 0:
        raise ValueError("p must hold at least one prediction")
    idx = bin_indices(pa, n_bins)
    counts = np.bincount(idx, minlength=n_bins).astype(np.int64)
    sum_p = np.bincount(idx, weights=pa, minlength=n_bins)
    sum_y = np.bincount(idx, weights=ya, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = np.where(counts > 0, sum_p / counts, np.nan)
        rate = np.where(counts > 0, sum_y / counts, np.nan)
    ece = float(np.abs(sum_y - sum_p).sum() / pa.shape[0])
    return Reliability(ece, np.linspace(0.0, 1.0, n_bins + 1), counts, mean_p, rate, int(pa.shape[0]))


def split_groups(groups: Any, fraction: float = 0.5, *, rng: NumpySeedLike) -> tuple[np.ndarray, np.ndarray]:
    """Split samples by group (e.g. scene) into a fitting and an evaluation part, seeded.

    Args:
        groups: (n,) group id of each sample (any hashable numbers).
        fraction: share of the distinct groups put in the fitting part (rounded, at least 1 and
            at most all but one).
        rng: seed or numpy Generator of the group permutation.

    Returns:
        (fit_mask, eval_mask): (n,) bool, complementary; no group is in both.

    Raises:
        ValueError: ``groups`` not (n,), fewer than 2 groups, or ``fraction`` outside (0, 1).
    """
    g = _as_numpy(groups, "groups")
    if g.ndim != 1:
        raise ValueError(f"groups must have shape (n,), got {g.shape}")
    if not (isinstance(fraction, (int, float)) and 0.0 < fraction < 1.0):
        raise ValueError(f"fraction must be in (0, 1), got {fraction!r}")
    uniq = np.unique(g)
    if uniq.shape[0] < 2:
        raise ValueError(f"groups must hold at least 2 distinct groups, got {uniq.shape[0]}")
    k = min(max(int(round(fraction * uniq.shape[0])), 1), uniq.shape[0] - 1)
    chosen = numpy_rng(rng).permutation(uniq.shape[0])[:k]
    fit = np.isin(g, uniq[chosen])
    return fit, ~fit


# ----------------------------------------------------------------- calibrators
class Calibrator(ABC):
    """A fitted monotone map [0, 1] -> [0, 1] of predicted probabilities."""

    kind: str = ""

    def __init__(self) -> None:
        self.n_fit: int = 0

    @property
    def fitted(self) -> bool:
        return self.n_fit > 0

    @abstractmethod
    def fit(self, p: Any, y: Any) -> Calibrator:
        """Fit on predictions ``p`` (n,) and outcomes ``y`` (n,); returns ``self``."""

    @abstractmethod
    def _apply(self, p: np.ndarray) -> np.ndarray:
        """The map on float64 values in [0, 1], any shape."""

    @abstractmethod
    def _params(self) -> dict[str, Any]:
        """The fitted parameters (JSON-ready)."""

    @classmethod
    @abstractmethod
    def _from_params(cls, data: Mapping[str, Any]) -> Calibrator:
        """Rebuild from :meth:`_params` (validated)."""

    def __call__(self, p: _P) -> _P:
        """Calibrated probabilities of ``p`` (float, ndarray or tensor, any shape, in [0, 1]).

        Returns the same kind: a float for a float, a float64 ndarray for an
        array, a tensor of ``p``'s dtype and device for a tensor.

        Raises:
            RuntimeError: not fitted.
            ValueError: non-finite values or values outside [0, 1].
        """
        if not self.fitted:
            raise RuntimeError(f"{type(self).__name__} is not fitted: call fit(p, y) or load one with calibrator_from_dict")
        a = _check_probabilities(p, "p", flat=False)
        out = np.clip(self._apply(a), 0.0, 1.0)
        if isinstance(p, torch.Tensor):
            dtype = p.dtype if p.is_floating_point() else torch.float64
            return torch.as_tensor(out, dtype=dtype, device=p.device)
        if isinstance(p, np.ndarray):
            return out
        return float(out) if out.ndim == 0 else out  # type: ignore[return-value]

    def to_dict(self) -> dict[str, Any]:
        """``{"kind", "format_version", "n_fit", ...parameters}``, JSON-ready; :func:`calibrator_from_dict` reads it.

        Raises:
            RuntimeError: not fitted.
        """
        if not self.fitted:
            raise RuntimeError(f"{type(self).__name__} is not fitted: nothing to store")
        return {"kind": self.kind, "format_version": FORMAT_VERSION, "n_fit": self.n_fit, **self._params()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibrator:
        """Rebuild a fitted calibrator from :meth:`to_dict` (the kind must be this class's).

        Raises:
            ValueError: not a mapping, another kind or format version, or bad parameters.
        """
        out = calibrator_from_dict(data)
        if not isinstance(out, cls):
            raise ValueError(f"{cls.__name__}.from_dict got a {type(out).__name__} dictionary")
        return out


def _finite_number(data: Mapping[str, Any], key: str) -> float:
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"calibrator field {key!r} must be a finite number, got {v!r}")
    return float(v)


class TemperatureCalibrator(Calibrator):
    """g(p) = sigmoid(logit(p) / T + b): temperature scaling with a bias (Platt on the logit, a = 1 / T).

    Args:
        fit_bias: fit b too (default); False keeps b = 0 (pure temperature scaling).
        eps: p is clipped to [eps, 1 - eps] before the logit, so p = 0 and p = 1
            (the unlabelled model's min(1, r p) often reports 1) have finite logits.

    ``fit`` minimises the mean Bernoulli negative log-likelihood of the labels
    under g(p) with L-BFGS-B over (log T, b), T in [``T_BOUNDS``], |b| <= ``B_BOUND``
    (the NLL is convex in (1 / T, b); log T keeps T positive, hence g increasing).
    T > 1 undoes over-confidence (logits too large), T < 1 under-confidence.

    Attributes (after fit): ``temperature``, ``bias``, ``n_fit``, ``nll`` (mean NLL at the optimum).
    """

    kind = "temperature"
    T_BOUNDS = (1e-2, 1e2)
    B_BOUND = 50.0

    def __init__(self, *, fit_bias: bool = True, eps: float = 1e-6) -> None:
        super().__init__()
        if not (isinstance(eps, float) and 0.0 < eps < 0.5):
            raise ValueError(f"eps must be a float in (0, 0.5), got {eps!r}")
        self.fit_bias = bool(fit_bias)
        self.eps = eps
        self.temperature = 1.0
        self.bias = 0.0
        self.nll = math.nan

    def _logit(self, p: np.ndarray) -> np.ndarray:
        q = np.clip(p, self.eps, 1.0 - self.eps)
        return np.log(q) - np.log1p(-q)

    def fit(self, p: Any, y: Any) -> TemperatureCalibrator:
        """Fit T (and b) on predictions ``p`` (n,) and outcomes ``y`` (n,), n >= :data:`MIN_SAMPLES`.

        Raises:
            ValueError: bad input (module docstring), or the optimiser failed.
        """
        from scipy.optimize import minimize  # imported when fitting only (scipy.optimize is slow to import)

        pa, ya = _check_fit_data(p, y)
        z = self._logit(pa)

        def nll(params: np.ndarray) -> tuple[float, np.ndarray]:
            a = math.exp(-params[0])
            b = params[1] if self.fit_bias else 0.0
            s = a * z + b
            value = float(np.mean(np.logaddexp(0.0, s) - ya * s))
            r = 1.0 / (1.0 + np.exp(-s)) - ya  # d nll / d s per sample
            grad = np.array([-a * float(np.mean(r * z)), float(np.mean(r)) if self.fit_bias else 0.0])
            return value, grad

        log_t = (math.log(self.T_BOUNDS[0]), math.log(self.T_BOUNDS[1]))
        res = minimize(nll, np.zeros(2), jac=True, method="L-BFGS-B",
                       bounds=[log_t, (-self.B_BOUND, self.B_BOUND) if self.fit_bias else (0.0, 0.0)],
                       options={"maxiter": 500, "ftol": 1e-14, "gtol": 1e-10})
        if not np.isfinite(res.x).all() or not math.isfinite(float(res.fun)):
            raise ValueError(f"temperature fit failed: {res.message}")
        self.temperature = math.exp(float(res.x[0]))
        self.bias = float(res.x[1]) if self.fit_bias else 0.0
        self.nll = float(res.fun)
        self.n_fit = int(pa.shape[0])
        return self

    def _apply(self, p: np.ndarray) -> np.ndarray:
        s = self._logit(p) / self.temperature + self.bias
        return 0.5 * (1.0 + np.tanh(0.5 * s))  # sigmoid, without overflow

    def _params(self) -> dict[str, Any]:
        return {"temperature": self.temperature, "bias": self.bias, "fit_bias": self.fit_bias, "eps": self.eps}

    @classmethod
    def _from_params(cls, data: Mapping[str, Any]) -> TemperatureCalibrator:
        fit_bias = data.get("fit_bias")
        if not isinstance(fit_bias, bool):
            raise ValueError(f"calibrator field 'fit_bias' must be true or false, got {fit_bias!r}")
        out = cls(fit_bias=fit_bias, eps=_finite_number(data, "eps"))
        t, b = _finite_number(data, "temperature"), _finite_number(data, "bias")
        if t <= 0:
            raise ValueError(f"calibrator field 'temperature' must be > 0, got {t!r}")
        if not fit_bias and b != 0.0:
            raise ValueError(f"calibrator with fit_bias false must have bias 0, got {b!r}")
        out.temperature, out.bias = t, b
        return out


def pool_adjacent_violators(y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted isotonic (non-decreasing) least-squares fit of ``y`` (m,) in its given order.

    Args:
        y: (m,) values, ordered by the predictor.
        w: (m,) positive weights.

    Returns:
        (values, starts, stops): the fitted value of each block and its index
        range [start, stop) into ``y``; ``np.repeat(values, stops - starts)`` is the fit (m,).
    """
    values: list[float] = []
    weights: list[float] = []
    starts: list[int] = []
    for i in range(y.shape[0]):
        values.append(float(y[i]))
        weights.append(float(w[i]))
        starts.append(i)
        while len(values) > 1 and values[-2] > values[-1]:
            wv = weights[-2] + weights[-1]
            values[-2] = (weights[-2] * values[-2] + weights[-1] * values[-1]) / wv
            weights[-2] = wv
            values.pop()
            weights.pop()
            starts.pop()
    st = np.asarray(starts, dtype=np.int64)
    return np.asarray(values, dtype=np.float64), st, np.append(st[1:], y.shape[0])


class IsotonicCalibrator(Calibrator):
    """g = the non-decreasing fit of y on p (pool-adjacent-violators), linear between fitted points.

    ``fit`` averages the labels of equal p, runs PAV on the distinct p (weights:
    their counts) and keeps, per constant block, its first and last p with the
    block's value (the knots ``x``, ``y``); ``g(p)`` interpolates the knots
    linearly and is constant beyond the first and last (as scikit-learn's
    ``IsotonicRegression(out_of_bounds="clip")``).  g is non-decreasing, not
    strictly: grasps with different raw p can share a calibrated value.

    PAV is written here rather than taken from scikit-learn, which bayesgrasp
    does not depend on (a large dependency for thirty lines), or from
    ``scipy.optimize.isotonic_regression``, which needs SciPy >= 1.12 while
    bayesgrasp admits 1.11; the tests compare it with the latter where present.

    Attributes (after fit): ``x``, ``y`` (k,) knots, ``n_fit``.
    """

    kind = "isotonic"

    def __init__(self) -> None:
        super().__init__()
        self.x = np.zeros(0)
        self.y = np.zeros(0)

    def fit(self, p: Any, y: Any) -> IsotonicCalibrator:
        """Fit on predictions ``p`` (n,) and outcomes ``y`` (n,), n >= :data:`MIN_SAMPLES`.

        Raises:
            ValueError: bad input (module docstring).
        """
        pa, ya = _check_fit_data(p, y)
        ux, inverse, counts = np.unique(pa, return_inverse=True, return_counts=True)
        mean_y = np.bincount(inverse, weights=ya) / counts
        values, starts, stops = pool_adjacent_violators(mean_y, counts.astype(np.float64))
        xs, ys = [], []
        for v, a, b in zip(values, starts, stops):
            xs.append(ux[a])
            ys.append(v)
            if b - 1 > a:
                xs.append(ux[b - 1])
                ys.append(v)
        self.x, self.y = np.asarray(xs), np.asarray(ys)
        self.n_fit = int(pa.shape[0])
        return self

    def _apply(self, p: np.ndarray) -> np.ndarray:
        return np.interp(p, self.x, self.y)

    def _params(self) -> dict[str, Any]:
        return {"x": [float(v) for v in self.x], "y": [float(v) for v in self.y]}

    @classmethod
    def _from_params(cls, data: Mapping[str, Any]) -> IsotonicCalibrator:
        try:
            x = np.asarray(data.get("x"), dtype=np.float64)
            y = np.asarray(data.get("y"), dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"calibrator fields 'x' and 'y' must be lists of numbers: {err}") from err
        if x.ndim != 1 or y.shape != x.shape or x.shape[0] < 1:
            raise ValueError(f"calibrator fields 'x' and 'y' must be non-empty lists of one length, got {x.shape} and {y.shape}")
        for name, a in (("x", x), ("y", y)):
            if not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
                raise ValueError(f"calibrator field {name!r} must hold numbers in [0, 1]")
            if (np.diff(a) < 0).any():
                raise ValueError(f"calibrator field {name!r} must be non-decreasing")
        out = cls()
        out.x, out.y = x, y
        return out


_KINDS: dict[str, type[Calibrator]] = {"temperature": TemperatureCalibrator, "isotonic": IsotonicCalibrator}


def calibrator_from_dict(data: Mapping[str, Any]) -> Calibrator:
    """The fitted calibrator a ``to_dict()`` dictionary describes.

    Raises:
        ValueError: not a mapping, unknown ``kind``, another ``format_version``,
            ``n_fit`` not a positive int, or bad parameters.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"a calibrator dictionary must be a mapping, got {type(data).__name__}")
    kind = data.get("kind")
    if kind not in _KINDS:
        raise ValueError(f"unknown calibrator kind {kind!r}; known: {sorted(_KINDS)}")
    if data.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"calibrator format_version must be {FORMAT_VERSION}, got {data.get('format_version')!r}")
    n_fit = data.get("n_fit")
    if isinstance(n_fit, bool) or not isinstance(n_fit, int) or n_fit < 1:
        raise ValueError(f"calibrator field 'n_fit' must be a positive int, got {n_fit!r}")
    out = _KINDS[kind]._from_params(data)
    out.n_fit = n_fit
    return out


def as_calibrator(value: Calibrator | Mapping[str, Any] | None) -> Calibrator | None:
    """``None``, a fitted :class:`Calibrator`, or one rebuilt from its ``to_dict()`` mapping (a stored config).

    Raises:
        TypeError: anything else.
        ValueError: an unfitted calibrator or a bad dictionary (:func:`calibrator_from_dict`).
    """
    if value is None:
        return None
    if isinstance(value, Calibrator):
        if not value.fitted:
            raise ValueError(f"calibrator {type(value).__name__} is not fitted")
        return value
    if isinstance(value, Mapping):
        return calibrator_from_dict(value)
    raise TypeError(f"calibrator must be a Calibrator, its to_dict() mapping or None, got {type(value).__name__}")
