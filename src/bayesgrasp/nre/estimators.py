"""Ratio estimators: networks returning ``log r(theta, x) = log p(theta | x) / p(theta)``.

An estimator only maps inputs to ``log_r``; how it is trained lives in
:mod:`bayesgrasp.nre.losses`.

Size rule: ``theta_dim`` and ``x_dim`` are always the sizes of the *raw*
inputs (the last axis of ``theta``; the event shape of ``x``).  An embedding,
when given, must expose ``out_features`` (the size it feeds to the MLP) and,
if it has ``in_features``, that must equal the raw size.  So the same
``theta_dim=7`` describes an R^3 x S^3 grasp whether or not it is embedded.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from bayesgrasp._checks import broadcast_shapes, check_finite, check_last_dim, check_tensor
from bayesgrasp.rng import SeedLike, torch_generator
from bayesgrasp.models.checkpoint import (
    module_from_config,
    module_to_config,
    register_checkpointable,
)

ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
    "tanh": nn.Tanh,
    "leaky_relu": nn.LeakyReLU,
    "softplus": nn.Softplus,
}
"""Activations a checkpoint can name (classes built with default arguments)."""


def _activation_name(activation: type[nn.Module] | str) -> str:
    if isinstance(activation, str):
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        return activation
    for name, cls in ACTIVATIONS.items():
        if activation is cls:
            return name
    raise ValueError(
        f"activation must be one of {sorted(ACTIVATIONS)} (as a name or nn class), got {activation!r}"
    )


def _event_shape(x_dim: int | Sequence[int]) -> tuple[int, ...]:
    shape = (x_dim,) if isinstance(x_dim, int) else tuple(x_dim)
    if not shape or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in shape):
        raise ValueError(f"x_dim must be a positive int or a tuple of positive ints, got {x_dim!r}")
    return shape


def _check_embedding(emb: nn.Module | None, raw: int | None, name: str) -> None:
    if emb is None:
        return
    if not isinstance(emb, nn.Module):
        raise TypeError(f"{name} must be an nn.Module, got {type(emb).__name__}")
    out = getattr(emb, "out_features", None)
    if isinstance(out, bool) or not isinstance(out, int) or out < 1:
        raise TypeError(f"{name} ({type(emb).__name__}) needs a positive int attribute out_features")
    in_f = getattr(emb, "in_features", None)
    if raw is not None and in_f is not None and in_f != raw:
        raise ValueError(f"{name} takes {in_f} input features but the raw size is {raw}")


@register_checkpointable("RatioEstimator")
class RatioEstimator(nn.Module):
    """MLP on ``[embed_theta(theta), embed_x(x)]`` -> scalar ``log_r``.

    Args:
        theta_dim: size D of a raw theta (e.g. 7 for R^3 x S^3).
        x_dim: size X of a raw x, or its event shape (e.g. ``(1, 40, 40, 40)``
            for a voxel grid; a multi-axis x needs an ``x_embedding``).
        theta_embedding: module (*, D) -> (*, Ft) with ``out_features = Ft``.
        x_embedding: module (*, *x_event) -> (*, E) with ``out_features = E``.
        hidden: widths of the hidden layers (empty: a linear model).
        activation: an ``nn`` activation class or its name (see ACTIVATIONS).
        seed: int or torch.Generator for the initial weights (PyTorch's
            default uniform(+-1/sqrt(fan_in)) scheme).  Pass one for
            reproducible runs and distinct seeds for ensemble members; None
            falls back to torch's global RNG, as any ``nn.Module`` does.

    The first layer is split as ``W_theta t + W_x e + b`` (identical to one
    linear layer on the concatenation), so an x embedded once broadcasts
    against N thetas without being copied N times.
    """

    def __init__(
        self,
        theta_dim: int,
        x_dim: int | Sequence[int],
        *,
        theta_embedding: nn.Module | None = None,
        x_embedding: nn.Module | None = None,
        hidden: Sequence[int] = (64, 64, 64),
        activation: type[nn.Module] | str = nn.ReLU,
        seed: SeedLike | None = None,
    ) -> None:
        super().__init__()
        if isinstance(theta_dim, bool) or not isinstance(theta_dim, int) or theta_dim < 1:
            raise ValueError(f"theta_dim must be a positive int, got {theta_dim!r}")
        event = _event_shape(x_dim)
        if len(event) > 1 and x_embedding is None:
            raise ValueError(f"x_dim {event} has several axes: pass an x_embedding that flattens it")
        _check_embedding(theta_embedding, theta_dim, "theta_embedding")
        _check_embedding(x_embedding, event[0] if len(event) == 1 else None, "x_embedding")
        hidden = [int(h) for h in hidden]
        if any(h < 1 for h in hidden):
            raise ValueError(f"hidden widths must be >= 1, got {hidden}")
        self._activation = _activation_name(activation)

        self.theta_dim = theta_dim
        self.x_event_shape = event
        self.theta_embedding = theta_embedding
        self.x_embedding = x_embedding
        self.hidden = tuple(hidden)
        self.theta_features = theta_embedding.out_features if theta_embedding is not None else theta_dim
        self.x_embedded_features = x_embedding.out_features if x_embedding is not None else event[0]

        widths = [*hidden, 1]
        # skip_init: nn.Linear would otherwise draw its weights from torch's
        # global RNG; reset_parameters draws them from ``seed`` instead.
        linear = nn.utils.skip_init
        self.theta_in = linear(nn.Linear, self.theta_features, widths[0])
        self.x_in = linear(nn.Linear, self.x_embedded_features, widths[0], bias=False)
        act = ACTIVATIONS[self._activation]
        layers: list[nn.Module] = []
        for w_in, w_out in zip(widths[:-1], widths[1:]):
            layers += [act(), linear(nn.Linear, w_in, w_out)]
        self.trunk = nn.Sequential(*layers)
        self.reset_parameters(seed)

    def reset_parameters(self, seed: SeedLike | None = None) -> None:
        """Draw fresh weights and biases, uniform(+-1/sqrt(fan_in)), from ``seed``.

        The split first layer uses the fan-in of the concatenated input, so it
        is initialised exactly as one linear layer on ``[t, e]`` would be.
        """
        g = None if seed is None else torch_generator(seed)
        first_fan_in = self.theta_features + self.x_embedded_features
        linears = [self.theta_in, self.x_in, *[m for m in self.trunk if isinstance(m, nn.Linear)]]
        with torch.no_grad():
            for layer in linears:
                fan_in = first_fan_in if (layer is self.theta_in or layer is self.x_in) else layer.in_features
                bound = 1.0 / math.sqrt(fan_in)
                for p in (layer.weight, layer.bias):
                    if p is not None:
                        u = torch.rand(p.shape, generator=g, dtype=p.dtype, device=p.device)
                        p.copy_((2.0 * u - 1.0) * bound)

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """Encode observations once: x (*, *x_event) -> (*, E)."""
        check_tensor(x, "x")
        n_event = len(self.x_event_shape)
        if x.dim() < n_event or tuple(x.shape[x.dim() - n_event :]) != self.x_event_shape:
            raise ValueError(f"x must have shape (*, {', '.join(map(str, self.x_event_shape))}), got {tuple(x.shape)}")
        check_finite(x, "x")
        return self.x_embedding(x) if self.x_embedding is not None else x

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """log r for raw theta (*a, D) and embedded x (*b, E) -> (broadcast(*a, *b),)."""
        check_tensor(theta, "theta")
        check_last_dim(theta, self.theta_dim, "theta")
        check_finite(theta, "theta")
        check_tensor(x_embedded, "x_embedded")
        check_last_dim(x_embedded, self.x_embedded_features, "x_embedded")
        try:
            broadcast_shapes(theta.shape[:-1], x_embedded.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"theta batch shape {tuple(theta.shape[:-1])} does not broadcast with "
                f"x batch shape {tuple(x_embedded.shape[:-1])}"
            ) from err
        t = self.theta_embedding(theta) if self.theta_embedding is not None else theta
        h = self.theta_in(t) + self.x_in(x_embedded)
        return self.trunk(h).squeeze(-1)

    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log r(theta, x): theta (*a, D), x (*b, *x_event) -> (broadcast(*a, *b),).

        Many thetas against one observation: theta (N, D) with x (X,) or (1, X).
        """
        return self.forward_embedded(theta, self.embed_x(x))

    def get_config(self) -> dict[str, Any]:
        return {
            "theta_dim": self.theta_dim,
            "x_dim": self.x_event_shape[0] if len(self.x_event_shape) == 1 else list(self.x_event_shape),
            "theta_embedding": None if self.theta_embedding is None else module_to_config(self.theta_embedding),
            "x_embedding": None if self.x_embedding is None else module_to_config(self.x_embedding),
            "hidden": list(self.hidden),
            "activation": self._activation,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> RatioEstimator:
        theta_emb = config.get("theta_embedding")
        x_emb = config.get("x_embedding")
        return cls(
            config["theta_dim"],
            config["x_dim"],
            theta_embedding=None if theta_emb is None else module_from_config(theta_emb),
            x_embedding=None if x_emb is None else module_from_config(x_emb),
            hidden=config.get("hidden", (64, 64, 64)),
            activation=config.get("activation", "relu"),
            # The weights are overwritten by the checkpoint; a fixed seed keeps
            # rebuilding off torch's global RNG.
            seed=0,
        )
