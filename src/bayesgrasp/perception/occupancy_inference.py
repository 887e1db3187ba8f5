"""The occupancy decoder's log p(o = 1 | x, P) for inference, with a hand-written gradient in x.

MAP planning and posterior sampling evaluate the occupancy prior at a few points per call and
need its gradient with respect to the points only (the network and the observation's planes are
constants there).  Recording ~40 autograd nodes per call and walking them back costs more than
the arithmetic (docs/BENCHMARKS.md section 12.10), so :func:`decoder_log_occupancy` runs the
decoder of :class:`~bayesgrasp.perception.occupancy.OccupancyDecoder` with the same operations
in the same order (the values are equal bit for bit) as one autograd node whose backward is
written out: the residual MLP's transposed products and ReLU masks, then one
``grid_sampler_2d_backward`` for the three planes
(:func:`~bayesgrasp.perception.feature_planes.sample_stacked_backward`).

Plain tensor maths on the decoder's weights, so :mod:`bayesgrasp.perception.occupancy` builds on
it (:meth:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork.log_occupancy_evaluator`), not
the other way round.  Why not ``torch.func`` or ``torch.compile``: the first records the same
graph, the second needs a C++ compiler at run time.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from bayesgrasp.perception.feature_planes import sample_stacked, sample_stacked_backward

__all__ = ["DecoderWeights", "decoder_log_occupancy"]


@dataclass(frozen=True, eq=False)
class DecoderWeights:
    """The decoder's parameters, read detached (inference: no gradient reaches them).

    Attributes:
        fc_c: per block (W (H, C), b (H,)) of the map of psi added to the state.
        blocks: per block (W0 (H, H), b0, W1 (H, H), b1) of ``x + fc_1(relu(fc_0(relu(x))))``.
        out: (W (1, H), b (1,)).
        hidden: H.
    """

    fc_c: tuple[tuple[torch.Tensor, torch.Tensor], ...]
    blocks: tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], ...]
    out: tuple[torch.Tensor, torch.Tensor]
    hidden: int


def _forward(x: torch.Tensor, w: DecoderWeights, stacked: torch.Tensor, low: torch.Tensor, high: torch.Tensor,
             keep: bool) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """log p (B, M) at x (B, M, 3), and (when ``keep``) what the backward reads."""
    u = 2.0 * (x - low) / (high - low) - 1.0
    psi = sample_stacked(stacked, u)  # (B, M, C)
    net = psi.new_zeros(*psi.shape[:-1], w.hidden)
    saved: list[torch.Tensor] = [u]
    for (wc, bc), (w0, b0, w1, b1) in zip(w.fc_c, w.blocks):
        y = net + F.linear(psi, wc, bc)
        z0 = F.linear(F.relu(y), w0, b0)
        net = y + F.linear(F.relu(z0), w1, b1)
        if keep:
            saved += [y, z0]
    logit = F.linear(F.relu(net), *w.out).squeeze(-1)
    if keep:
        saved += [net, logit]
    return F.logsigmoid(logit), (saved if keep else None)


class _DecoderLogOccupancy(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, w, stacked, low, high):  # type: ignore[override]
        out, saved = _forward(x, w, stacked, low, high, keep=True)
        ctx.w, ctx.stacked, ctx.scale = w, stacked, 2.0 / (high - low)
        ctx.save_for_backward(*saved)  # type: ignore[arg-type]
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        w: DecoderWeights = ctx.w
        u, *rest = ctx.saved_tensors
        net, logit = rest[-2], rest[-1]
        # d logsigmoid(z) / dz = sigmoid(-z)
        g_logit = grad * torch.sigmoid(-logit)
        g = (g_logit.unsqueeze(-1) * w.out[0][0]) * (net > 0)  # d net (B, M, H)
        g_psi = None
        for i in reversed(range(len(w.blocks))):
            y, z0 = rest[2 * i], rest[2 * i + 1]
            w0, _, w1, _ = w.blocks[i]
            g_z0 = (g @ w1) * (z0 > 0)
            g = g + (g_z0 @ w0) * (y > 0)  # d y: the skip plus the residual branch
            g_c = g @ w.fc_c[i][0]
            g_psi = g_c if g_psi is None else g_psi + g_c
        g_u = sample_stacked_backward(ctx.stacked, u, g_psi)
        return g_u * ctx.scale, None, None, None, None


def decoder_log_occupancy(x: torch.Tensor, weights: DecoderWeights, stacked: torch.Tensor, low: torch.Tensor,
                          high: torch.Tensor) -> torch.Tensor:
    """log p(o = 1 | x, P) of the decoder at x (B, M, 3) -> (B, M), differentiable in x only.

    Args:
        x: (B, M, 3) workspace points, the dtype of the weights (no checks here).
        weights: the decoder's (:meth:`~bayesgrasp.perception.occupancy.ConvOccupancyNetwork.log_occupancy_evaluator`).
        stacked: the observation's planes, :meth:`~bayesgrasp.perception.feature_planes.FeaturePlanes.stack`.
        low, high: (3,) workspace bounds of the planes.

    Returns:
        (B, M); equal bit for bit to ``ConvOccupancyNetwork.log_occupancy``.  With autograd on
        and ``x.requires_grad``, one node whose backward gives d/dx; otherwise nothing is kept.
    """
    if torch.is_grad_enabled() and x.requires_grad:
        return _DecoderLogOccupancy.apply(x, weights, stacked, low, high)
    return _forward(x, weights, stacked, low, high, keep=False)[0]
