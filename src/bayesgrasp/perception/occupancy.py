"""Convolutional occupancy network on three canonical feature planes (seed Ch. 9-10).

The occupancy likelihood p(o = 1 | x, P) of a point x given a point cloud P
follows the convolutional occupancy network of Peng et al. (2020) as the seed
uses it:

1. a ResNet-PointNet with local pooling maps every point of P to a feature;
2. the features are averaged (scatter-mean) into the cells of three canonical
   planes xy, xz, yz of the workspace at resolution R;
3. a small 2-D U-Net (weights shared by the three planes) turns them into the
   feature planes c_xy, c_xz, c_yz, each (B, C, R, R);
4. psi(P, x) = c_xy(x) + c_xz(x) + c_yz(x), the sum of bilinear samples at the
   projections of x;
5. a ResNet-style MLP conditioned on psi(P, x) gives the occupancy logit.

The feature planes, their layout and the workspace bounds live in
:mod:`bayesgrasp.perception.feature_planes`; the loss, IoU and training loop in
:mod:`bayesgrasp.perception.occupancy_fit`; analytic training scenes in
:mod:`bayesgrasp.perception.occupancy_synthetic` (their old names here still work).

Translation equivariance (what is exact and what is not).  By default the
PointNet sees each point's offset inside its cell (``point_input="local"``),
not its absolute position, and the decoder sees psi only
(``use_position=False``).  Then, for a translation of the whole cloud by an
integer number of cells along the plane axes, with every point staying inside
the bounds:

- the scatter planes (before the U-Net) shift by the same number of cells,
  exactly, everywhere; a plane that does not contain the translated axis (yz
  for a shift in x) does not change at all;
- the U-Net output shifts exactly only for shifts by multiples of
  2 ** depth (max-pooling aliases other shifts) and only in cells whose
  receptive field (:attr:`UNet2d.receptive_radius` cells) does not reach the
  zero padding at the border in either cloud;
- psi and the occupancy then satisfy psi(P + t, x + t) = psi(P, x) wherever
  both sampling points read such cells.
Shifts by fractions of a cell are only approximately equivariant (the scatter
grid quantises).  ``point_input="global"`` (absolute coordinates, as in Peng et
al.) or ``use_position=True`` trades this equivariance for absolute position
information.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp._checks import check_finite, check_shape, check_tensor
from bayesgrasp.models.checkpoint import register_checkpointable
from bayesgrasp.perception.feature_planes import (
    PLANE_AXES,
    PLANE_NAMES,
    TABLE_Z,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    FeaturePlanes,
)
from bayesgrasp.perception.occupancy_inference import DecoderWeights, decoder_log_occupancy

__all__ = [
    "WORKSPACE_LOW",
    "WORKSPACE_HIGH",
    "TABLE_Z",
    "PLANE_NAMES",
    "PLANE_AXES",
    "FeaturePlanes",
    "ResnetBlockFC",
    "LocalPoolPointNet",
    "UNet2d",
    "OccupancyEncoder",
    "OccupancyDecoder",
    "ConvOccupancyNetwork",
]

_MOVED: dict[str, str] = {
    "occupancy_loss": "bayesgrasp.perception.occupancy_fit",
    "occupancy_iou": "bayesgrasp.perception.occupancy_fit",
    "train_occupancy": "bayesgrasp.perception.occupancy_fit",
    "SyntheticOccupancyData": "bayesgrasp.perception.occupancy_synthetic",
    "make_synthetic_occupancy_data": "bayesgrasp.perception.occupancy_synthetic",
}
"""Names that moved out of this module -> their module (the old import path still works)."""


def __getattr__(name: str) -> Any:
    """The moved names of :data:`_MOVED`, imported from their new module on first use."""
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _check_bounds(low: Sequence[float], high: Sequence[float]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    low_t = tuple(float(v) for v in low)
    high_t = tuple(float(v) for v in high)
    if len(low_t) != 3 or len(high_t) != 3:
        raise ValueError(f"bounds must have 3 entries each, got low={low!r}, high={high!r}")
    if not all(math.isfinite(v) for v in low_t + high_t):
        raise ValueError(f"bounds must be finite, got low={low!r}, high={high!r}")
    if not all(h > lo for lo, h in zip(low_t, high_t)):
        raise ValueError(f"bounds need high > low on every axis, got low={low!r}, high={high!r}")
    return low_t, high_t


def _check_points(points: object, name: str) -> torch.Tensor:
    points = check_tensor(points, name)
    check_shape(points, (None, None, 3), name)
    if points.shape[1] == 0:
        raise ValueError(f"{name} must hold at least one point, got shape {tuple(points.shape)}")
    return check_finite(points, name)



def _cell_indices(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor, resolution: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-axis cell index (clamped to the grid) and in-cell offset in [-1/2, 1/2)."""
    scaled = (x - low) / (high - low) * resolution
    cell = torch.floor(scaled)
    offset = scaled - cell - 0.5
    index = cell.long().clamp_(0, resolution - 1)
    return index, offset


def _plane_index(index: torch.Tensor, name: str, resolution: int) -> torch.Tensor:
    """Flattened cell index (row * R + column) of every point in plane ``name``."""
    w_axis, h_axis = PLANE_AXES[name]
    return index[..., h_axis] * resolution + index[..., w_axis]


def _scatter(features: torch.Tensor, flat_index: torch.Tensor, cells: int, reduce: str) -> torch.Tensor:
    """(B, N, C) features, (B, N) cell ids -> (B, C, cells) pooled ('mean' or 'amax')."""
    batch, _, channels = features.shape
    if reduce == "amax" and not (torch.is_grad_enabled() and features.requires_grad):
        # Inference: index_reduce_ over (cells, C) rows is ~3x faster than scatter_reduce over the
        # transposed (C, N) layout, and a maximum has no rounding, so the values are the same bits.
        # (Training keeps scatter_reduce: its gradient among tied maxima is the one the shipped
        # weights were trained with.)
        offsets = (torch.arange(batch, device=flat_index.device) * cells)[:, None]
        rows = features.new_zeros(batch * cells, channels)
        with warnings.catch_warnings():  # "index_reduce() is in beta": the amax reduction is what we need
            warnings.simplefilter("ignore", UserWarning)
            rows.index_reduce_(0, (flat_index + offsets).reshape(-1), features.reshape(-1, channels), "amax",
                               include_self=False)
        return rows.reshape(batch, cells, channels).transpose(1, 2)
    src = features.transpose(1, 2)
    idx = flat_index.unsqueeze(1).expand(-1, channels, -1)
    out = src.new_zeros(batch, channels, cells)
    # include_self=False: empty cells keep 0; occupied ones pool only their points.
    return out.scatter_reduce(2, idx, src, reduce=reduce, include_self=False)


class ResnetBlockFC(nn.Module):
    """Fully connected residual block: x + fc1(relu(fc0(relu(x)))), with a projected shortcut."""

    def __init__(self, size_in: int, size_out: int | None = None, size_hidden: int | None = None) -> None:
        super().__init__()
        size_out = size_in if size_out is None else size_out
        size_hidden = min(size_in, size_out) if size_hidden is None else size_hidden
        self.fc_0 = nn.Linear(size_in, size_hidden)
        self.fc_1 = nn.Linear(size_hidden, size_out)
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)
        # Start each block near the identity so deep stacks train from step 0.
        nn.init.zeros_(self.fc_1.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(*, size_in) -> (*, size_out)."""
        dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
        x_s = x if self.shortcut is None else self.shortcut(x)
        return x_s + dx


class LocalPoolPointNet(nn.Module):
    """ResNet-PointNet whose pooling is local: max over the points of the same plane cell.

    After every block but the last, each point's feature is concatenated with
    the sum over the three planes of the max-pooled feature of its cell, so a
    point learns from its neighbours only (which keeps the encoder
    translation-equivariant on the cell grid).
    """

    def __init__(self, in_dim: int = 3, hidden: int = 32, out_dim: int = 32, n_blocks: int = 3) -> None:
        super().__init__()
        if n_blocks < 1:
            raise ValueError(f"n_blocks must be >= 1, got {n_blocks}")
        self.fc_pos = nn.Linear(in_dim, 2 * hidden)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * hidden, hidden) for _ in range(n_blocks)])
        self.fc_c = nn.Linear(hidden, out_dim)

    def forward(self, point_input: torch.Tensor, plane_index: dict[str, torch.Tensor], cells: int) -> torch.Tensor:
        """(B, N, in_dim) inputs, per-plane (B, N) cell ids -> (B, N, out_dim) point features."""
        net = self.blocks[0](self.fc_pos(point_input))
        for block in self.blocks[1:]:
            pooled = 0
            for flat in plane_index.values():
                cell_max = _scatter(net, flat, cells, "amax")  # (B, H, cells)
                idx = flat.unsqueeze(1).expand(-1, net.shape[-1], -1)
                pooled = pooled + torch.gather(cell_max, 2, idx).transpose(1, 2)
            net = block(torch.cat([net, pooled], dim=-1))
        return self.fc_c(net)


class UNet2d(nn.Module):
    """A small 2-D U-Net: 3x3 convs (zero padding) + ReLU, max-pool down, transposed conv up.

    ``channels[l]`` is the width at level l; depth = len(channels) - 1
    down-samplings, so the input side must be divisible by 2 ** depth.  No
    normalisation layers: the output for one plane depends on that plane only
    (batched == per-item, train == eval).
    """

    def __init__(self, in_channels: int, out_channels: int, channels: Sequence[int] = (32, 64, 64)) -> None:
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if len(channels) < 1 or min(channels) < 1:
            raise ValueError(f"channels must be a non-empty sequence of positive ints, got {channels!r}")
        self.depth = len(channels) - 1

        def double_conv(c_in: int, c_out: int) -> nn.Sequential:
            return nn.Sequential(
                nn.Conv2d(c_in, c_out, 3, padding=1), nn.ReLU(),
                nn.Conv2d(c_out, c_out, 3, padding=1), nn.ReLU(),
            )

        self.down = nn.ModuleList()
        c_prev = in_channels
        for c in channels:
            self.down.append(double_conv(c_prev, c))
            c_prev = c
        self.up = nn.ModuleList()
        self.up_convs = nn.ModuleList()
        for level in reversed(range(self.depth)):
            self.up.append(nn.ConvTranspose2d(channels[level + 1], channels[level], 2, stride=2))
            self.up_convs.append(double_conv(2 * channels[level], channels[level]))
        self.head = nn.Conv2d(channels[0], out_channels, 1)

    @property
    def receptive_radius(self) -> int:
        """Cells (at input resolution) an output cell can see on each side; an upper bound.

        Two 3x3 convs at level l add 2 * 2**l; a pool or an up-sampling
        between levels l and l+1 adds at most 2**l each.
        """
        radius = 0
        for level in range(self.depth + 1):
            radius += 2 * 2**level  # encoder convs
            if level < self.depth:
                radius += 2 * 2**level  # pool down + transposed conv up
                radius += 2 * 2**level  # decoder convs
        return radius

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, R, R) -> (B, out_channels, R, R)."""
        factor = 2**self.depth
        if x.shape[-1] % factor or x.shape[-2] % factor:
            raise ValueError(
                f"plane side must be divisible by 2**depth = {factor}, got {tuple(x.shape[-2:])}"
            )
        skips = []
        for level, block in enumerate(self.down):
            x = block(x)
            if level < self.depth:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for up, conv in zip(self.up, self.up_convs):
            x = conv(torch.cat([up(x), skips.pop()], dim=1))
        return self.head(x)


class OccupancyEncoder(nn.Module):
    """Point cloud (B, N, 3) [+ TSDF (B, 1, T, T, T)] -> :class:`FeaturePlanes` (B, C, R, R).

    Args:
        feature_dim: C, channels of every plane.
        resolution: R, plane cells per side (divisible by 2 ** U-Net depth).
        hidden: PointNet width.
        n_blocks: PointNet residual blocks.
        unet_channels: U-Net widths per level (empty tuple: no U-Net).
        low, high: workspace bounds (metres); default the 0.3 m benchmark cube.
        point_input: "local" (offset inside the cell; translation-equivariant
            on the cell grid) or "global" (normalised absolute coordinates).
        tsdf_resolution: T when a TSDF volume is also given (else None).  The
            TSDF must be indexed ``[b, 0, ix, iy, iz]`` over the same bounds
            (``TSDFVolume.vgn_grid()[None]`` of ``perception.tsdf`` is);
            for each plane its column along the normal axis is mixed by a 1x1
            conv into C channels, resampled to R x R and added to the scattered
            point features before the U-Net.
    """

    def __init__(
        self,
        feature_dim: int = 32,
        resolution: int = 40,
        hidden: int = 32,
        n_blocks: int = 3,
        unet_channels: Sequence[int] = (32, 64, 64),
        low: Sequence[float] = WORKSPACE_LOW,
        high: Sequence[float] = WORKSPACE_HIGH,
        point_input: str = "local",
        tsdf_resolution: int | None = None,
    ) -> None:
        super().__init__()
        for name, value in (("feature_dim", feature_dim), ("resolution", resolution), ("hidden", hidden)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if point_input not in ("local", "global"):
            raise ValueError(f"point_input must be 'local' or 'global', got {point_input!r}")
        self.low_bounds, self.high_bounds = _check_bounds(low, high)
        self.feature_dim = feature_dim
        self.resolution = resolution
        self.point_input = point_input
        self.tsdf_resolution = tsdf_resolution
        self.unet_channels = tuple(int(c) for c in unet_channels)
        self.pointnet = LocalPoolPointNet(3, hidden, feature_dim, n_blocks)
        self.unet = UNet2d(feature_dim, feature_dim, self.unet_channels) if self.unet_channels else None
        if self.unet is not None and resolution % (2**self.unet.depth):
            raise ValueError(
                f"resolution {resolution} must be divisible by 2**{self.unet.depth} for the U-Net"
            )
        if tsdf_resolution is not None:
            if not isinstance(tsdf_resolution, int) or tsdf_resolution < 1:
                raise ValueError(f"tsdf_resolution must be a positive int or None, got {tsdf_resolution!r}")
            self.tsdf_proj = nn.ModuleDict(
                {name: nn.Conv2d(tsdf_resolution, feature_dim, 1) for name in PLANE_NAMES}
            )
        else:
            self.tsdf_proj = None
        self.register_buffer("low", torch.tensor(self.low_bounds), persistent=False)
        self.register_buffer("high", torch.tensor(self.high_bounds), persistent=False)

    def _tsdf_planes(self, tsdf: torch.Tensor) -> dict[str, torch.Tensor]:
        # (B, 1, X, Y, Z) -> per plane (B, T_normal, H, W) with the plane's (H, W) layout.
        vol = tsdf[:, 0]
        views = {
            "xy": vol.permute(0, 3, 2, 1),  # channels z, rows y, cols x
            "xz": vol.permute(0, 2, 3, 1),  # channels y, rows z, cols x
            "yz": vol.permute(0, 1, 3, 2),  # channels x, rows z, cols y
        }
        out = {}
        for name, view in views.items():
            mixed = self.tsdf_proj[name](view)
            if mixed.shape[-1] != self.resolution:
                # Both grids are cell-centred over the same bounds: align_corners=False.
                mixed = F.interpolate(mixed, size=(self.resolution, self.resolution), mode="bilinear", align_corners=False)
            out[name] = mixed
        return out

    def scatter_planes(self, points: torch.Tensor, tsdf: torch.Tensor | None = None) -> FeaturePlanes:
        """Planes before the U-Net: per-point features scatter-averaged into cells.

        Args:
            points: (B, N, 3) workspace points (metres); points outside the
                bounds are clamped into the border cells.
            tsdf: (B, 1, T, T, T) when the encoder was built with a TSDF size.

        Returns:
            FeaturePlanes with (B, C, R, R) planes.
        """
        points = _check_points(points, "points")
        if (tsdf is None) != (self.tsdf_proj is None):
            raise ValueError(
                "tsdf must be given exactly when the encoder was built with tsdf_resolution "
                f"(tsdf_resolution={self.tsdf_resolution}, tsdf given: {tsdf is not None})"
            )
        low = self.low.to(points.dtype)
        high = self.high.to(points.dtype)
        r = self.resolution
        index, offset = _cell_indices(points, low, high, r)
        plane_index = {name: _plane_index(index, name, r) for name in PLANE_NAMES}
        if self.point_input == "local":
            net_in = offset
        else:
            net_in = 2.0 * (points - low) / (high - low) - 1.0
        feats = self.pointnet(net_in, plane_index, r * r)
        planes = {
            name: _scatter(feats, flat, r * r, "mean").reshape(points.shape[0], -1, r, r)
            for name, flat in plane_index.items()
        }
        if tsdf is not None:
            tsdf = check_tensor(tsdf, "tsdf")
            t = self.tsdf_resolution
            check_shape(tsdf, (points.shape[0], 1, t, t, t), "tsdf")
            check_finite(tsdf, "tsdf")
            for name, extra in self._tsdf_planes(tsdf.to(points.dtype)).items():
                planes[name] = planes[name] + extra
        return FeaturePlanes(planes["xy"], planes["xz"], planes["yz"], low, high)

    def forward(self, points: torch.Tensor, tsdf: torch.Tensor | None = None) -> FeaturePlanes:
        """(B, N, 3) points [, (B, 1, T, T, T) TSDF] -> FeaturePlanes (B, C, R, R)."""
        planes = self.scatter_planes(points, tsdf)
        if self.unet is None:
            return planes
        # One U-Net call for the three planes: stack them along the batch axis.
        batch = planes.batch_size
        stacked = self.unet(torch.cat([planes.xy, planes.xz, planes.yz], dim=0))
        xy, xz, yz = stacked.split(batch, dim=0)
        return FeaturePlanes(xy, xz, yz, planes.low, planes.high)


class OccupancyDecoder(nn.Module):
    """FeaturePlanes + query points (B, M, 3) -> occupancy logits (B, M).

    A residual MLP whose every block adds a linear map of psi(P, x) to its
    state (conditioning as in Peng et al.).  With ``use_position`` the
    normalised position also enters (breaks translation equivariance).
    """

    def __init__(self, feature_dim: int = 32, hidden: int = 32, n_blocks: int = 3, use_position: bool = False) -> None:
        super().__init__()
        if n_blocks < 1:
            raise ValueError(f"n_blocks must be >= 1, got {n_blocks}")
        self.feature_dim = feature_dim
        self.hidden = hidden
        self.use_position = bool(use_position)
        self.fc_p = nn.Linear(3, hidden) if self.use_position else None
        self.fc_c = nn.ModuleList([nn.Linear(feature_dim, hidden) for _ in range(n_blocks)])
        self.blocks = nn.ModuleList([ResnetBlockFC(hidden) for _ in range(n_blocks)])
        self.fc_out = nn.Linear(hidden, 1)

    def forward_features(self, psi: torch.Tensor, x_normalized: torch.Tensor | None = None) -> torch.Tensor:
        """psi (*, C) [, normalised x (*, 3)] -> logits (*,)."""
        if self.fc_p is not None:
            if x_normalized is None:
                raise ValueError("x_normalized is required when use_position=True")
            net = self.fc_p(x_normalized)
        else:
            net = psi.new_zeros(*psi.shape[:-1], self.hidden)
        for fc_c, block in zip(self.fc_c, self.blocks):
            net = block(net + fc_c(psi))
        return self.fc_out(F.relu(net)).squeeze(-1)

    def forward(self, planes: FeaturePlanes, x: torch.Tensor) -> torch.Tensor:
        """planes (B, C, R, R), x (B, M, 3) or (M, 3) -> logits (B, M)."""
        if planes.channels != self.feature_dim:
            raise ValueError(f"planes have {planes.channels} channels, the decoder expects {self.feature_dim}")
        x = planes.check_queries(x)
        u = planes.normalize(x)
        return self.forward_features(planes.sample_normalized(u), u)


@register_checkpointable("ConvOccupancyNetwork")
class ConvOccupancyNetwork(nn.Module):
    """Convolutional occupancy network: p(o = 1 | x, P) = sigmoid(decoder(encoder(P), x)).

    Encode an observation once (:meth:`encode`), then query many points; all
    query methods are differentiable in ``x`` (for MAP and HMC on the
    occupancy prior p(x | o = 1, P) ~ p(o = 1 | x, P) p(x)).

    Keyword arguments are those of :class:`OccupancyEncoder` plus
    ``decoder_hidden``, ``decoder_blocks`` and ``use_position`` of
    :class:`OccupancyDecoder`, and ``init_seed``, the seed of the initial
    weights (the global RNG is neither read nor advanced).
    """

    def __init__(
        self,
        feature_dim: int = 32,
        resolution: int = 40,
        hidden: int = 32,
        n_blocks: int = 3,
        unet_channels: Sequence[int] = (32, 64, 64),
        low: Sequence[float] = WORKSPACE_LOW,
        high: Sequence[float] = WORKSPACE_HIGH,
        point_input: str = "local",
        tsdf_resolution: int | None = None,
        decoder_hidden: int = 32,
        decoder_blocks: int = 3,
        use_position: bool = False,
        init_seed: int = 0,
    ) -> None:
        super().__init__()
        if isinstance(init_seed, bool) or not isinstance(init_seed, int):
            raise TypeError(f"init_seed must be an int, got {type(init_seed).__name__}")
        self._config: dict[str, Any] = {
            "feature_dim": feature_dim,
            "resolution": resolution,
            "hidden": hidden,
            "n_blocks": n_blocks,
            "unet_channels": [int(c) for c in unet_channels],
            "low": [float(v) for v in low],
            "high": [float(v) for v in high],
            "point_input": point_input,
            "tsdf_resolution": tsdf_resolution,
            "decoder_hidden": decoder_hidden,
            "decoder_blocks": decoder_blocks,
            "use_position": bool(use_position),
            "init_seed": init_seed,
        }
        # torch's layer initialisers draw from the global RNG: draw them from a
        # forked state seeded with init_seed, so construction is reproducible
        # and leaves the caller's global RNG untouched.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            self.encoder = OccupancyEncoder(
                feature_dim, resolution, hidden, n_blocks, unet_channels, low, high, point_input, tsdf_resolution
            )
            self.decoder = OccupancyDecoder(feature_dim, decoder_hidden, decoder_blocks, use_position)

    def get_config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments (for checkpoints)."""
        return dict(self._config)

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> ConvOccupancyNetwork:
        return cls(**config)

    def encode(self, points: torch.Tensor, tsdf: torch.Tensor | None = None) -> FeaturePlanes:
        """(B, N, 3) points [, (B, 1, T, T, T) TSDF] -> FeaturePlanes (B, C, R, R)."""
        return self.encoder(points, tsdf)

    def logits(self, planes: FeaturePlanes, x: torch.Tensor) -> torch.Tensor:
        """Occupancy logits (B, M) at x (B, M, 3) or (M, 3)."""
        return self.decoder(planes, x)

    def occupancy(self, planes: FeaturePlanes, x: torch.Tensor) -> torch.Tensor:
        """p(o = 1 | x, P) in [0, 1], shape (B, M)."""
        return torch.sigmoid(self.logits(planes, x))

    def log_occupancy(self, planes: FeaturePlanes, x: torch.Tensor) -> torch.Tensor:
        """log p(o = 1 | x, P) (B, M), via logsigmoid (finite for any logit).

        Differentiable in ``x``; outside the workspace bounds the planes are
        read at the border, so the gradient there only comes from
        ``use_position`` (zero by default): keep x in the bounds by the prior.
        """
        return F.logsigmoid(self.logits(planes, x))

    def log_occupancy_evaluator(self, planes: FeaturePlanes) -> Callable[[torch.Tensor], torch.Tensor]:
        """``log_occupancy(planes, x)`` for inference against fixed planes: x (B, M, 3) -> (B, M).

        The values are those of :meth:`log_occupancy` bit for bit; the gradient flows to ``x``
        only (the parameters and planes are read detached, once, here), through one autograd
        node with a hand-written backward (:mod:`bayesgrasp.perception.occupancy_inference`),
        several times cheaper per call than recording the decoder (MAP steps, HMC).  A decoder
        with ``use_position`` falls back to :meth:`log_occupancy` on detached planes.  Build a
        new evaluator after changing the weights.
        """
        if not isinstance(planes, FeaturePlanes):
            raise TypeError(f"planes must be FeaturePlanes, got {type(planes).__name__}")
        dec = self.decoder
        if dec.fc_p is not None or any(block.shortcut is not None for block in dec.blocks):
            fixed = planes.map(lambda p: p.detach())
            return lambda x: self.log_occupancy(fixed, x)
        weights = DecoderWeights(
            fc_c=tuple((fc.weight.detach(), fc.bias.detach()) for fc in dec.fc_c),
            blocks=tuple((b.fc_0.weight.detach(), b.fc_0.bias.detach(), b.fc_1.weight.detach(), b.fc_1.bias.detach())
                         for b in dec.blocks),
            out=(dec.fc_out.weight.detach(), dec.fc_out.bias.detach()),
            hidden=dec.hidden,
        )
        fixed = planes.map(lambda p: p.detach())
        stacked = fixed.stack()
        low, high = fixed.low, fixed.high

        def log_occupancy(x: torch.Tensor) -> torch.Tensor:
            if fixed.channels != dec.feature_dim:
                raise ValueError(f"planes have {fixed.channels} channels, the decoder expects {dec.feature_dim}")
            return decoder_log_occupancy(fixed.check_queries(x), weights, stacked, low, high)

        return log_occupancy

    def forward(self, points: torch.Tensor, x: torch.Tensor, tsdf: torch.Tensor | None = None) -> torch.Tensor:
        """points (B, N, 3), queries (B, M, 3) -> logits (B, M)."""
        return self.logits(self.encode(points, tsdf), x)

