"""Ratio networks of the seed's Ch. 7: multi-fingered grasping from one depth image.

The hand configuration is h = (x, q, g): the grasp frame's position x in R^3
(world frame, metres), its orientation q in S^3 (quat_xyzw, q ~ -q) and the
grasp type g in {0: basic, 1: wide, 2: pinch} (:data:`GRASP_TYPES`).  In
tensors h is ``(*, 8)``: ``[x (3), q (4), g (1, a float holding the index)]``.

Ch. 7 factorises the likelihood-to-evidence ratio as
``r(S, i | h) = r(S | h) r(i | S=1, h)`` with one network per factor:

- :class:`SuccessRatio`: the grasp-only success classifier.  It is trained as a
  *balanced* classifier of S given h (equal numbers of successes and failures
  per batch), whose logit l(h) estimates log p(h | S=1) / p(h | S=0); with the
  base rate pi = p(S=1) of the training data, log r(S=1 | h) =
  l - log(pi e^l + 1 - pi) exactly (Bayes), which :meth:`SuccessRatio.forward`
  returns.  (The seed trains it with shuffled (S, h) negatives; with a base rate
  below 1 % a balanced classifier sees its rare successes far more often.)
- :class:`ImageRatio`: r(i | S=1, h), a CNN embedding of the preprocessed depth
  image (:func:`preprocess_depth`) joined with the hand encoding; trained with
  :class:`~bayesgrasp.nre.losses.NRELoss` on successful tuples only.
- :class:`StateRatio`: r(z | S=1, h) for the "full observation" variant, z a
  vector of the scene's true state (object pose, size, friction); an MLP,
  trained like the image factor.

Every network encodes h as the seed's 13-vector (:class:`HandEncoding`): x
scaled to [-1, 1] by the prior's box, the flattened rotation matrix R(q) (so
q and -q give the same input) and a learned 1-D embedding of g.  Weights are
drawn from ``seed`` (never the global RNG).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from bayesgrasp._checks import broadcast_shapes, check_finite, check_tensor
from bayesgrasp.geometry.rotations import quat_xyzw_to_matrix
from bayesgrasp.models.checkpoint import register_checkpointable
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = [
    "GRASP_TYPES",
    "HAND_DIM",
    "DEPTH_RANGE",
    "preprocess_depth",
    "HandEncoding",
    "SuccessRatio",
    "ImageRatio",
    "StateRatio",
    "grasp_type_index",
]

#: Grasp types of the three-finger hand, in index order (``sim.gripper.TF_SPREAD``'s keys).
GRASP_TYPES: tuple[str, ...] = ("basic", "wide", "pinch")
#: Size of h: x (3) + quat_xyzw (4) + grasp-type index (1).
HAND_DIM = 8
#: Depths (m) mapped to [0.45, 1] by :func:`preprocess_depth`; nearer or farther are clipped.
DEPTH_RANGE = (0.3, 1.0)


def grasp_type_index(name: str) -> int:
    """Index of grasp type ``name`` in :data:`GRASP_TYPES` (ValueError naming the known types)."""
    if name not in GRASP_TYPES:
        raise ValueError(f"grasp type must be one of {GRASP_TYPES}, got {name!r}")
    return GRASP_TYPES.index(name)


def preprocess_depth(depth: torch.Tensor, depth_range: tuple[float, float] = DEPTH_RANGE) -> torch.Tensor:
    """The seed's image preprocessing: depth (*, H, W) metres -> (*, H, W) in {0} U [0.45, 1].

    Missing pixels (0, NaN or inf) become 0; a valid depth d becomes
    0.45 + 0.55 * clip((d - near) / (far - near), 0, 1).
    """
    check_tensor(depth, "depth")
    if depth.dim() < 2:
        raise ValueError(f"depth must have shape (*, H, W), got {tuple(depth.shape)}")
    near, far = float(depth_range[0]), float(depth_range[1])
    if not (0 <= near < far):
        raise ValueError(f"depth_range must satisfy 0 <= near < far, got {depth_range!r}")
    d = depth.to(torch.float32)
    valid = torch.isfinite(d) & (d > 0)
    scaled = 0.45 + 0.55 * ((torch.nan_to_num(d, nan=near, posinf=far) - near) / (far - near)).clamp(0.0, 1.0)
    return torch.where(valid, scaled, torch.zeros_like(scaled))


def _init_(modules: Sequence[nn.Module], seed: SeedLike, gain: float = 1.0) -> None:
    """Draw weights and biases uniform(+-gain/sqrt(fan_in)) from ``seed`` (gain 1: PyTorch's default law;
    sqrt(6): He's, which keeps a deep conv stack's activations from shrinking to nothing)."""
    g = torch_generator(seed)
    with torch.no_grad():
        for m in modules:
            for name, p in m.named_parameters(recurse=False):
                if isinstance(m, nn.Embedding):
                    p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
                    continue
                fan_in = m.weight.shape[1] * (m.weight[0, 0].numel() if m.weight.dim() > 2 else 1)
                bound = (gain if name == "weight" else 1.0) / math.sqrt(fan_in)
                p.copy_((2.0 * torch.rand(p.shape, generator=g, dtype=p.dtype) - 1.0) * bound)


def _mlp(widths: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        if i:
            layers.append(nn.SiLU())
        layers.append(nn.utils.skip_init(nn.Linear, a, b))
    return nn.Sequential(*layers)


def _check_box(low: Sequence[float], high: Sequence[float]) -> tuple[list[float], list[float]]:
    lo, hi = [float(v) for v in low], [float(v) for v in high]
    if len(lo) != 3 or len(hi) != 3 or not all(math.isfinite(v) for v in lo + hi) or not all(a < b for a, b in zip(lo, hi)):
        raise ValueError(f"low/high must be 3 finite numbers with low < high, got {low!r}, {high!r}")
    return lo, hi


def _check_hand(theta: torch.Tensor) -> torch.Tensor:
    check_tensor(theta, "theta")
    if theta.dim() < 1 or theta.shape[-1] != HAND_DIM:
        raise ValueError(f"theta (h = x, quat_xyzw, grasp type) must have shape (*, {HAND_DIM}), got {tuple(theta.shape)}")
    return theta


class HandEncoding(nn.Module):
    """h (*, 8) -> the seed's 13-vector (*, 13): box-scaled x, flattened R(q), embedded g.

    Args:
        low, high: the prior's position box (3 numbers each, metres).
        seed: for the grasp-type embedding's initial values.
    """

    out_features = 13

    def __init__(self, low: Sequence[float], high: Sequence[float], *, seed: SeedLike = 0) -> None:
        super().__init__()
        lo, hi = _check_box(low, high)
        self.register_buffer("low", torch.tensor(lo, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(hi, dtype=torch.float32))
        self.grasp_type = nn.utils.skip_init(nn.Embedding, len(GRASP_TYPES), 1)
        _init_([self.grasp_type], seed)

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """(*, 8) -> (*, 13)."""
        _check_hand(theta)
        t = theta.to(self.low.dtype)
        x = 2.0 * (t[..., :3] - self.low) / (self.high - self.low) - 1.0
        q = t[..., 3:7]
        R = quat_xyzw_to_matrix(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)).flatten(-2)
        g = t[..., 7].round().long()
        if bool(((g < 0) | (g >= len(GRASP_TYPES))).any()):
            raise ValueError(f"theta[..., 7] must hold grasp-type indices 0..{len(GRASP_TYPES) - 1}")
        return torch.cat([x, R, self.grasp_type(g)], dim=-1)


@register_checkpointable("SuccessRatio")
class SuccessRatio(nn.Module):
    """r(S=1 | h): the grasp-only success classifier (2 hidden layers on the 13-vector).

    Args:
        low, high: the prior's position box.
        hidden: widths of the hidden layers (the seed: 2 layers).
        base_rate: p(S=1) of the training data (set by the trainer: :meth:`set_base_rate`).
        seed: initial weights.
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], hidden: Sequence[int] = (128, 128),
                 base_rate: float = 0.5, *, seed: SeedLike = 0) -> None:
        super().__init__()
        self.hidden = tuple(int(h) for h in hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must hold widths >= 1, got {hidden!r}")
        g = torch_generator(seed)
        self.encoding = HandEncoding(low, high, seed=int(torch.randint(0, 2**31, (1,), generator=g)))
        self.net = _mlp([HandEncoding.out_features, *self.hidden, 1])
        _init_([m for m in self.net if isinstance(m, nn.Linear)], g)
        self.register_buffer("base_rate", torch.tensor(0.5))
        self.set_base_rate(base_rate)

    def set_base_rate(self, base_rate: float) -> None:
        """Set p(S=1) of the training data, 0 < base_rate < 1."""
        if not (0.0 < float(base_rate) < 1.0):
            raise ValueError(f"base_rate must lie in (0, 1), got {base_rate!r}")
        self.base_rate.fill_(float(base_rate))

    def logit(self, theta: torch.Tensor) -> torch.Tensor:
        """Balanced classifier logit l(h) = log p(h | S=1) / p(h | S=0): (*, 8) -> (*,)."""
        return self.net(self.encoding(theta)).squeeze(-1)

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        """log r(S=1 | h) = log p(S=1 | h) / p(S=1): (*, 8) -> (*,)."""
        lg = self.logit(theta)
        pi = self.base_rate.to(lg.dtype)
        # log(pi e^l + 1 - pi), stable for large |l|.
        return lg - torch.logaddexp(torch.log(pi) + lg, torch.log1p(-pi))

    def log_success_probability(self, theta: torch.Tensor) -> torch.Tensor:
        """log p(S=1 | h) = log r(S=1 | h) + log p(S=1): (*, 8) -> (*,)."""
        return self(theta) + torch.log(self.base_rate)

    def get_config(self) -> dict[str, Any]:
        return {"low": self.encoding.low.tolist(), "high": self.encoding.high.tolist(),
                "hidden": list(self.hidden), "base_rate": float(self.base_rate)}


class _ObservationRatio(nn.Module):
    """Shared head: [hand encoding, observation embedding] -> 2 hidden layers -> log r."""

    def _build_head(self, embed_dim: int, hidden: Sequence[int], seed: SeedLike) -> None:
        self.hidden = tuple(int(h) for h in hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must hold widths >= 1, got {hidden!r}")
        self.x_embedded_features = int(embed_dim)
        self.head = _mlp([HandEncoding.out_features + embed_dim, *self.hidden, 1])
        _init_([m for m in self.head if isinstance(m, nn.Linear)], seed)

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def forward_embedded(self, theta: torch.Tensor, x_embedded: torch.Tensor) -> torch.Tensor:
        """log r for h (*a, 8) and embedded observations (*b, E) -> broadcast(*a, *b)."""
        t = self.encoding(theta)
        e = x_embedded.to(t.dtype)
        batch = broadcast_shapes(t.shape[:-1], e.shape[:-1])
        t = t.expand(*batch, t.shape[-1])
        e = e.expand(*batch, e.shape[-1])
        return self.head(torch.cat([t, e], dim=-1)).squeeze(-1)

    def forward(self, theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """log r(obs | S=1, h) for h (*a, 8) and observations (*b, *event) -> broadcast(*a, *b)."""
        return self.forward_embedded(theta, self.embed_x(x))


@register_checkpointable("ImageRatio")
class ImageRatio(_ObservationRatio):
    """r(i | S=1, h): depth-image factor (4 conv layers + FC embedding, 2 FC layers on [h, emb]).

    Args:
        low, high: the prior's position box.
        image_shape: (H, W) of the preprocessed image the network takes.
        channels: the 4 conv layers' widths (3x3, stride 2).
        embed_dim: size of the image embedding.
        hidden: the head's hidden widths.
        seed: initial weights.
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], image_shape: Sequence[int] = (60, 80),
                 channels: Sequence[int] = (8, 16, 32, 32), embed_dim: int = 64,
                 hidden: Sequence[int] = (128, 128), *, seed: SeedLike = 0) -> None:
        super().__init__()
        self.image_shape = tuple(int(v) for v in image_shape)
        self.channels = tuple(int(c) for c in channels)
        if len(self.image_shape) != 2 or min(self.image_shape) < 16:
            raise ValueError(f"image_shape must be (H, W) with H, W >= 16, got {image_shape!r}")
        if len(self.channels) != 4 or min(self.channels) < 1:
            raise ValueError(f"channels must hold 4 widths >= 1, got {channels!r}")
        g = torch_generator(seed)
        self.encoding = HandEncoding(low, high, seed=int(torch.randint(0, 2**31, (1,), generator=g)))
        convs: list[nn.Module] = []
        c_in = 1
        for c in self.channels:
            convs += [nn.utils.skip_init(nn.Conv2d, c_in, c, 3, stride=2, padding=1), nn.SiLU()]
            c_in = c
        self.conv = nn.Sequential(*convs)
        h, w = self.image_shape
        for _ in range(4):
            h, w = (h + 1) // 2, (w + 1) // 2
        self.fc = nn.utils.skip_init(nn.Linear, c_in * h * w, int(embed_dim))
        _init_([m for m in self.conv if isinstance(m, nn.Conv2d)] + [self.fc], g, gain=math.sqrt(6.0))
        self._build_head(int(embed_dim), hidden, g)

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """Preprocessed images (*, H, W) -> embeddings (*, E)."""
        check_tensor(x, "x")
        if x.dim() < 2 or tuple(x.shape[-2:]) != self.image_shape:
            raise ValueError(f"x must be preprocessed images of shape (*, {self.image_shape[0]}, "
                             f"{self.image_shape[1]}), got {tuple(x.shape)}")
        check_finite(x, "x")
        batch = x.shape[:-2]
        # Centred input (missing pixels 0 -> -0.5, the scene's depths -0.05 .. 0.5).
        flat = x.reshape(-1, 1, *self.image_shape).to(self.fc.weight.dtype) - 0.5
        e = torch.nn.functional.silu(self.fc(self.conv(flat).flatten(1)))
        return e.reshape(*batch, -1)

    def get_config(self) -> dict[str, Any]:
        return {"low": self.encoding.low.tolist(), "high": self.encoding.high.tolist(),
                "image_shape": list(self.image_shape), "channels": list(self.channels),
                "embed_dim": self.x_embedded_features, "hidden": list(self.hidden)}


@register_checkpointable("StateRatio")
class StateRatio(_ObservationRatio):
    """r(z | S=1, h): the full-observation factor on a state vector z (*, state_dim).

    ``mean``/``std`` standardise z (set from the training data); an MLP embeds it.

    Args:
        low, high: the prior's position box.
        state_dim: size of z.
        embed_dim, hidden: embedding size and the head's hidden widths.
        seed: initial weights.
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], state_dim: int, embed_dim: int = 64,
                 hidden: Sequence[int] = (128, 128), *, seed: SeedLike = 0) -> None:
        super().__init__()
        if isinstance(state_dim, bool) or not isinstance(state_dim, int) or state_dim < 1:
            raise ValueError(f"state_dim must be an int >= 1, got {state_dim!r}")
        self.state_dim = state_dim
        g = torch_generator(seed)
        self.encoding = HandEncoding(low, high, seed=int(torch.randint(0, 2**31, (1,), generator=g)))
        self.register_buffer("mean", torch.zeros(state_dim))
        self.register_buffer("std", torch.ones(state_dim))
        self.embed = _mlp([state_dim, int(embed_dim), int(embed_dim)])
        _init_([m for m in self.embed if isinstance(m, nn.Linear)], g)
        self._build_head(int(embed_dim), hidden, g)

    def set_standardisation(self, z: torch.Tensor) -> None:
        """Standardise inputs by the mean and std of training states ``z`` (N, state_dim)."""
        check_tensor(z, "z")
        if z.dim() != 2 or z.shape[1] != self.state_dim or z.shape[0] < 2:
            raise ValueError(f"z must have shape (N >= 2, {self.state_dim}), got {tuple(z.shape)}")
        self.mean.copy_(z.mean(0))
        self.std.copy_(z.std(0).clamp_min(1e-6))

    def embed_x(self, x: torch.Tensor) -> torch.Tensor:
        """States (*, state_dim) -> embeddings (*, E)."""
        check_tensor(x, "x")
        if x.dim() < 1 or x.shape[-1] != self.state_dim:
            raise ValueError(f"x must have shape (*, {self.state_dim}), got {tuple(x.shape)}")
        check_finite(x, "x")
        z = (x.to(self.mean.dtype) - self.mean) / self.std
        return torch.nn.functional.silu(self.embed(z))

    def get_config(self) -> dict[str, Any]:
        return {"low": self.encoding.low.tolist(), "high": self.encoding.high.tolist(),
                "state_dim": self.state_dim, "embed_dim": self.x_embedded_features, "hidden": list(self.hidden)}
