"""Independent product of distributions over a product manifold.

A grasp prior p(h) = p(x) p(q) on R^3 x S^3 is the product of a position and
an orientation factor; a point is their concatenation on the last axis
(x, y, z, qx, qy, qz, qw), matching ``bayesgrasp.geometry.Product``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch.distributions import Distribution, constraints

from bayesgrasp._checks import broadcast_shapes, check_last_dim, check_tensor
from bayesgrasp.distributions.uniform import _as_sample_shape, _resolve_generator
from bayesgrasp.rng import SeedLike

__all__ = ["ProductDistribution"]


class ProductDistribution(Distribution):
    """Independent factors concatenated on the last axis.

    Args:
        parts: distributions with event_shape (n_i,) whose ``sample`` (and,
            for ``rsample``, ``rsample``) accept ``generator=`` (every
            distribution in :mod:`bayesgrasp.distributions` does).
        manifold: optional product manifold (duck-typed: ``ambient_dim`` and
            ``split(x)``) used to split points; without it points are split
            by the parts' event sizes, in order.

    batch_shape is the broadcast of the parts' batch shapes, event_shape
    (sum n_i,). ``log_prob`` sums the factors' log densities; ``sample`` and
    ``rsample`` draw each factor in order from the one generator and
    concatenate.
    """

    arg_constraints: dict = {}
    support = constraints.real_vector

    def __init__(self, parts: Sequence[Distribution], manifold: Any | None = None) -> None:
        parts = list(parts)
        if not parts:
            raise ValueError("parts must hold at least one distribution")
        for i, p in enumerate(parts):
            if not isinstance(p, Distribution):
                raise TypeError(
                    f"parts[{i}] must be a torch Distribution, got {type(p).__name__}"
                )
            if len(p.event_shape) != 1:
                raise ValueError(
                    f"parts[{i}] must have a 1-D event_shape (n,), got {tuple(p.event_shape)}"
                )
        sizes = [int(p.event_shape[0]) for p in parts]
        try:
            batch_shape = broadcast_shapes(*(p.batch_shape for p in parts))
        except RuntimeError as exc:
            raise ValueError(
                "parts have batch shapes that do not broadcast: "
                f"{[tuple(p.batch_shape) for p in parts]}"
            ) from exc
        total = sum(sizes)
        if manifold is not None:
            ambient = getattr(manifold, "ambient_dim", None)
            if ambient != total or not callable(getattr(manifold, "split", None)):
                raise ValueError(
                    f"manifold must have ambient_dim == {total} (sum of the parts' event "
                    f"sizes {sizes}) and a split(x) method, got {manifold!r}"
                )
        self.parts = parts
        self.sizes = sizes
        self.manifold = manifold
        self.has_rsample = all(p.has_rsample for p in parts)
        super().__init__(batch_shape, torch.Size([total]), validate_args=False)

    def split(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(*, sum n_i) -> [(*, n_1), (*, n_2), ...]."""
        x = check_tensor(x, "x")
        check_last_dim(x, self.event_shape[0], "x")
        if self.manifold is not None:
            return list(self.manifold.split(x))
        return list(torch.split(x, self.sizes, dim=-1))

    def join(self, parts: Sequence[torch.Tensor]) -> torch.Tensor:
        """Inverse of :meth:`split`: concatenate on the last axis."""
        return torch.cat(list(parts), dim=-1)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*, sum n_i) -> (*,): sum of the factors' log densities."""
        pieces = self.split(value)
        total = None
        for p, v in zip(self.parts, pieces):
            lp = p.log_prob(v)
            total = lp if total is None else total + lp
        return total

    def _draw(self, sample_shape, generator, method: str) -> torch.Tensor:
        g = _resolve_generator(generator, self._device())
        shape = _as_sample_shape(sample_shape)
        out = []
        for p in self.parts:
            s = getattr(p, method)(shape, generator=g)
            # Left-pad the part's batch dims (after the sample dims) to broadcast.
            pad = len(self.batch_shape) - len(p.batch_shape)
            s = s.reshape(*shape, *([1] * pad), *p.batch_shape, s.shape[-1])
            out.append(s.expand(*shape, *self.batch_shape, s.shape[-1]))
        return torch.cat(out, dim=-1)

    def _device(self) -> torch.device:
        for p in self.parts:
            for name in ("loc", "locs", "low", "device"):
                t = getattr(p, name, None)
                if isinstance(t, torch.Tensor):
                    return t.device
                if isinstance(t, torch.device):
                    return t
        return torch.device("cpu")

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Draws (*sample_shape, *batch_shape, sum n_i)."""
        with torch.no_grad():
            return self._draw(sample_shape, generator, "sample")

    def rsample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Reparameterised draws; every part must support ``rsample``."""
        if not self.has_rsample:
            names = [type(p).__name__ for p in self.parts if not p.has_rsample]
            raise NotImplementedError(f"rsample needs every part to have rsample; {names} do not")
        return self._draw(sample_shape, generator, "rsample")

    def entropy(self) -> torch.Tensor:
        """Sum of the factors' entropies: batch_shape."""
        return sum(p.entropy() for p in self.parts)  # type: ignore[return-value]

    def __repr__(self) -> str:
        return f"ProductDistribution({', '.join(type(p).__name__ for p in self.parts)})"
