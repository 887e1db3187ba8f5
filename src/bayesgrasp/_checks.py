"""Input validation shared by every module: clear errors on bad input.

Each check raises ``ValueError`` (or ``TypeError`` for a wrong type) with a
message that names the argument and says what was expected and what came.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import torch

#: Set inside :func:`trusted_values`: the value checks below return at once.
_VALUES_TRUSTED: contextvars.ContextVar[bool] = contextvars.ContextVar("bayesgrasp_values_trusted", default=False)


@contextmanager
def trusted_values() -> Iterator[None]:
    """Inside the block, skip the checks of *values* (finite entries, points on their manifold, non-zero
    quaternions); type and shape checks stay.

    Why: the MAP planner evaluates the posterior a few hundred times per plan on points it made itself
    (prior draws, retracted optimiser iterates). Each value check reads a tensor back to Python
    (``bool(torch.isfinite(x).all())``, ~20-100 us), together ~9 % of a 6-DoF plan's CPU
    (docs/BENCHMARKS.md 12.9). The public entry points check their inputs before entering the block,
    and the planner checks its optimised points after it (the optimiser returns each start's best
    point seen). Per thread / task (a ``contextvars.ContextVar``); nests.
    """
    token = _VALUES_TRUSTED.set(True)
    try:
        yield
    finally:
        _VALUES_TRUSTED.reset(token)


def values_trusted() -> bool:
    """True inside :func:`trusted_values`."""
    return _VALUES_TRUSTED.get()


def check_tensor(value: object, name: str) -> torch.Tensor:
    """Return ``value`` if it is a floating-point tensor, else raise TypeError."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
    return value


def check_finite(value: torch.Tensor, name: str) -> torch.Tensor:
    """Raise ValueError if ``value`` holds NaN or infinite entries (not checked inside :func:`trusted_values`)."""
    if _VALUES_TRUSTED.get():
        return value
    if not bool(torch.isfinite(value).all()):
        bad = int((~torch.isfinite(value)).sum())
        raise ValueError(f"{name} holds {bad} non-finite value(s) (NaN or inf)")
    return value


def check_last_dim(value: torch.Tensor, size: int, name: str) -> torch.Tensor:
    """Raise ValueError unless ``value.shape[-1] == size``."""
    if value.dim() == 0 or value.shape[-1] != size:
        raise ValueError(
            f"{name} must have shape (..., {size}), got {tuple(value.shape)}"
        )
    return value


def check_shape(value: torch.Tensor, shape: Sequence[int | None], name: str) -> torch.Tensor:
    """Raise ValueError unless ``value`` matches ``shape`` (``None`` = any size)."""
    ok = value.dim() == len(shape) and all(
        s is None or s == v for s, v in zip(shape, value.shape)
    )
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(value.shape)}")
    return value


def check_positive(value: float | torch.Tensor, name: str) -> None:
    """Raise ValueError unless every entry of ``value`` is finite and > 0."""
    t = torch.as_tensor(value)
    if not bool(torch.isfinite(t).all()) or not bool((t > 0).all()):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """The broadcast of integer shapes, as ``torch.broadcast_shapes``; RuntimeError when they do not broadcast.

    Plain Python on purpose: ``torch.broadcast_shapes`` goes through ``torch._refs`` (30-100 us a
    call here, and its first call imports sympy, ~0.5 s), a cost the MAP optimiser paid several
    times per step (docs/BENCHMARKS.md section 12.8).
    """
    ndim = max((len(s) for s in shapes), default=0)
    out = [1] * ndim
    for shape in shapes:
        offset = ndim - len(shape)
        for i, size in enumerate(shape):
            size = int(size)
            if size < 0:
                raise RuntimeError(f"broadcast_shapes: negative size in {tuple(shape)}")
            j = offset + i
            if size == 1 or size == out[j]:
                continue
            if out[j] != 1:
                raise RuntimeError(
                    f"Shape mismatch: objects cannot be broadcast to a single shape: {[tuple(s) for s in shapes]}"
                )
            out[j] = size
    return torch.Size(out)
