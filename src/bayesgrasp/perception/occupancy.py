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

Plane layout.  A plane is a (B, C, R, R) tensor whose last axis (W, columns)
is the first named coordinate and whose second-to-last axis (H, rows) the
second: ``xy[b, c, iy, ix]``, ``xz[b, c, iz, ix]``, ``yz[b, c, iz, iy]``.
Cell i of an axis covers [low + i d, low + (i + 1) d] with d = (high - low)/R,
so cell centres sit at low + (i + 1/2) d.  Sampling uses
``grid_sample(..., align_corners=False)``, for which normalised -1 and +1 are
the outer edges of the first and last cells: exactly this layout.  Queries
outside the bounds read the border values (``padding_mode="border"``).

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp._checks import check_finite, check_last_dim, check_positive, check_shape, check_tensor
from bayesgrasp.models.checkpoint import register_checkpointable
from bayesgrasp.rng import NumpySeedLike, SeedLike, numpy_rng, torch_generator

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
    "occupancy_loss",
    "occupancy_iou",
    "train_occupancy",
    "SyntheticOccupancyData",
    "make_synthetic_occupancy_data",
]

WORKSPACE_LOW: tuple[float, float, float] = (0.0, 0.0, 0.0)
"""Lower corner of the clutter benchmark's workspace (its origin), metres."""
WORKSPACE_HIGH: tuple[float, float, float] = (0.3, 0.3, 0.3)
"""Upper corner of the 0.3 m workspace cube, metres."""
TABLE_Z: float = 0.05
"""Height of the table top in the workspace frame, metres."""

PLANE_NAMES: tuple[str, str, str] = ("xy", "xz", "yz")
# Coordinate indices (W axis = columns, H axis = rows) of each plane.
PLANE_AXES: dict[str, tuple[int, int]] = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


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


@dataclass(eq=False)
class FeaturePlanes:
    """Three canonical feature planes of one batch of observations.

    Attributes:
        xy: (B, C, R, R), indexed ``[b, c, iy, ix]``.
        xz: (B, C, R, R), indexed ``[b, c, iz, ix]``.
        yz: (B, C, R, R), indexed ``[b, c, iz, iy]``.
        low: (3,) lower workspace corner (metres), same dtype/device as planes.
        high: (3,) upper workspace corner.
    """

    xy: torch.Tensor
    xz: torch.Tensor
    yz: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor

    def __post_init__(self) -> None:
        ref = check_tensor(self.xy, "xy")
        check_shape(ref, (None, None, None, None), "xy")
        if ref.shape[-1] != ref.shape[-2]:
            raise ValueError(f"planes must be square (B, C, R, R), got xy {tuple(ref.shape)}")
        for name in ("xz", "yz"):
            plane = check_tensor(getattr(self, name), name)
            if plane.shape != ref.shape:
                raise ValueError(
                    f"{name} must have the shape of xy {tuple(ref.shape)}, got {tuple(plane.shape)}"
                )
        for name in ("low", "high"):
            check_shape(check_tensor(getattr(self, name), name), (3,), name)
        if not bool((self.high > self.low).all()):
            raise ValueError(f"need high > low, got low={self.low.tolist()}, high={self.high.tolist()}")

    @property
    def batch_size(self) -> int:
        return int(self.xy.shape[0])

    @property
    def channels(self) -> int:
        return int(self.xy.shape[1])

    @property
    def resolution(self) -> int:
        return int(self.xy.shape[-1])

    @property
    def cell_size(self) -> torch.Tensor:
        """(3,) cell edge per axis, metres."""
        return (self.high - self.low) / self.resolution

    def plane(self, name: str) -> torch.Tensor:
        """The (B, C, R, R) plane called ``name`` ("xy", "xz" or "yz")."""
        if name not in PLANE_AXES:
            raise ValueError(f"name must be one of {PLANE_NAMES}, got {name!r}")
        return getattr(self, name)

    def map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> FeaturePlanes:
        """Apply ``fn`` to every plane (same bounds)."""
        return FeaturePlanes(fn(self.xy), fn(self.xz), fn(self.yz), self.low, self.high)

    def select(self, index: int | slice | torch.Tensor) -> FeaturePlanes:
        """Planes of a subset of the batch (an int keeps the batch axis)."""
        if isinstance(index, int):
            index = slice(index, index + 1)
        return self.map(lambda p: p[index])

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Workspace points (*, 3) -> grid_sample coordinates (*, 3), [-1, 1] inside."""
        return 2.0 * (x - self.low) / (self.high - self.low) - 1.0

    def check_queries(self, x: object, name: str = "x") -> torch.Tensor:
        """Validate query points: (B, M, 3), or (M, 3) shared by every observation.

        Returns:
            (B, M, 3), expanded (a view) when ``x`` was (M, 3).
        """
        x = check_tensor(x, name)
        check_last_dim(x, 3, name)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.batch_size, -1, -1)
        elif x.dim() != 3 or x.shape[0] != self.batch_size:
            raise ValueError(
                f"{name} must have shape (M, 3) or (B={self.batch_size}, M, 3), got {tuple(x.shape)}"
            )
        check_finite(x, name)
        if x.dtype != self.xy.dtype:
            raise TypeError(f"{name} has dtype {x.dtype}, the planes {self.xy.dtype}")
        return x

    def sample_normalized(self, grid: torch.Tensor) -> torch.Tensor:
        """psi at normalised coordinates: grid (B, *S, 3) -> (B, *S, C), no checks.

        One ``grid_sample`` per plane over all points at once; differentiable
        with respect to ``grid`` and the planes.
        """
        batch = grid.shape[0]
        inner = grid.shape[1:-1]
        flat = grid.reshape(batch, -1, 1, 3)
        out = 0
        for name, (w_axis, h_axis) in PLANE_AXES.items():
            uv = flat[..., [w_axis, h_axis]]
            sampled = F.grid_sample(
                getattr(self, name), uv, mode="bilinear", padding_mode="border", align_corners=False
            )  # (B, C, P, 1)
            out = out + sampled
        out = out.squeeze(-1).transpose(1, 2)  # (B, P, C)
        return out.reshape(batch, *inner, self.channels)

    def sample(self, x: torch.Tensor) -> torch.Tensor:
        """Point-wise features psi(P, x) = c_xy(x) + c_xz(x) + c_yz(x).

        Args:
            x: (B, M, 3) or (M, 3) workspace points (metres).

        Returns:
            (B, M, C), differentiable in ``x``.
        """
        x = self.check_queries(x)
        return self.sample_normalized(self.normalize(x))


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

    def forward(self, points: torch.Tensor, x: torch.Tensor, tsdf: torch.Tensor | None = None) -> torch.Tensor:
        """points (B, N, 3), queries (B, M, 3) -> logits (B, M)."""
        return self.logits(self.encode(points, tsdf), x)


def occupancy_loss(
    net: ConvOccupancyNetwork,
    points: torch.Tensor,
    queries: torch.Tensor,
    labels: torch.Tensor,
    tsdf: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean binary cross-entropy of the occupancy logits.

    Args:
        points: (B, N, 3) point clouds.
        queries: (B, M, 3) query points.
        labels: (B, M) occupancy in {0, 1} (float).
        tsdf: optional (B, 1, T, T, T).

    Returns:
        Scalar loss.
    """
    labels = check_tensor(labels, "labels")
    queries = check_tensor(queries, "queries")
    check_shape(queries, (points.shape[0], None, 3), "queries")
    check_shape(labels, tuple(queries.shape[:2]), "labels")
    if not bool(((labels == 0) | (labels == 1)).all()):
        raise ValueError("labels must be 0 or 1")
    logits = net(points, queries, tsdf)
    return F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype))


def occupancy_iou(prob: torch.Tensor, labels: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Intersection over union of {prob > threshold} and {labels == 1}, per item.

    Args:
        prob: (B, M) occupancy probabilities.
        labels: (B, M) in {0, 1}.

    Returns:
        (B,) IoU; an item with empty union scores 1.
    """
    check_shape(check_tensor(prob, "prob"), (None, None), "prob")
    check_shape(check_tensor(labels, "labels"), tuple(prob.shape), "labels")
    pred = prob > threshold
    true = labels > 0.5
    inter = (pred & true).sum(-1).to(prob.dtype)
    union = (pred | true).sum(-1).to(prob.dtype)
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union))


def train_occupancy(
    net: ConvOccupancyNetwork,
    data: torch.utils.data.Dataset,
    *,
    steps: int,
    generator: SeedLike,
    batch_size: int = 8,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    progress: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Fit ``net`` by Adam on the BCE of :func:`occupancy_loss`.

    Args:
        data: a dataset whose items are ``(points (N, 3), queries (M, 3),
            labels (M,))``, or with a fourth entry ``tsdf (1, T, T, T)`` for
            a TSDF-conditioned network, with the same N and M for every item
            (e.g. :class:`SyntheticOccupancyData`).
        steps: optimiser steps; each draws ``batch_size`` items uniformly with
            replacement using ``generator``.
        generator: torch.Generator or int seed (the only randomness).
        progress: called as ``progress(step, loss)`` after every step.

    Returns:
        The training loss of every step.  ``net`` is left in eval mode.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    check_positive(lr, "lr")
    n = len(data)  # type: ignore[arg-type]
    if n == 0:
        raise ValueError("data must hold at least one item")
    gen = torch_generator(generator)
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    dtype = next(net.parameters()).dtype
    history: list[float] = []
    net.train()
    for step in range(steps):
        idx = torch.randint(0, n, (batch_size,), generator=gen).tolist()
        items = [data[i] for i in idx]
        stacked = [torch.stack([it[k] for it in items]).to(dtype) for k in range(len(items[0]))]
        loss = occupancy_loss(net, *stacked)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        if progress is not None:
            progress(step, history[-1])
    net.eval()
    return history


# --------------------------------------------------------------------------
# Analytic synthetic scenes (training data with exact labels, for tests and
# for pre-training before simulated data exists).


@dataclass(eq=False)
class SyntheticOccupancyData(torch.utils.data.Dataset):
    """Stacked synthetic scenes; item i is ``(points[i], queries[i], labels[i])``.

    Attributes:
        points: (S, N, 3) visible-surface point clouds.
        queries: (S, M, 3) query points.
        labels: (S, M) analytic occupancy in {0, 1}.
        scenes: per scene, a list of object dicts (``kind`` "box" or
            "sphere", ``centre``, ``half_extents`` / ``radius``, ``yaw``).
    """

    points: torch.Tensor
    queries: torch.Tensor
    labels: torch.Tensor
    scenes: list[list[dict[str, Any]]]

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.points[i], self.queries[i], self.labels[i]


def _random_objects(rng: np.random.Generator, max_objects: int) -> list[dict[str, Any]]:
    objects = []
    for _ in range(int(rng.integers(1, max_objects + 1))):
        xy = rng.uniform(0.08, 0.22, size=2)
        if rng.random() < 0.5:
            half = rng.uniform(0.015, 0.045, size=3)
            centre = np.array([xy[0], xy[1], TABLE_Z + half[2]])
            objects.append({"kind": "box", "centre": centre, "half_extents": half, "yaw": float(rng.uniform(0, 2 * np.pi))})
        else:
            radius = float(rng.uniform(0.02, 0.04))
            centre = np.array([xy[0], xy[1], TABLE_Z + radius])
            objects.append({"kind": "sphere", "centre": centre, "radius": radius, "yaw": 0.0})
    return objects


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _inside(obj: dict[str, Any], p: np.ndarray) -> np.ndarray:
    """Boolean (K,) analytic inside test for points p (K, 3)."""
    d = p - obj["centre"]
    if obj["kind"] == "sphere":
        return np.einsum("ij,ij->i", d, d) <= obj["radius"] ** 2
    local = d @ _yaw_matrix(obj["yaw"])  # world -> object frame (R^T d)
    return np.all(np.abs(local) <= obj["half_extents"], axis=1)


def _surface_samples(obj: dict[str, Any], k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """k area-uniform surface points (k, 3) and outward normals (k, 3)."""
    if obj["kind"] == "sphere":
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        return obj["centre"] + obj["radius"] * n, n
    h = obj["half_extents"]
    # Face pairs normal to axis a have area 4 h_b h_c each.
    areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
    axis = rng.choice(3, size=k, p=areas / areas.sum())
    sign = rng.choice([-1.0, 1.0], size=k)
    local = rng.uniform(-1.0, 1.0, size=(k, 3)) * h
    local[np.arange(k), axis] = sign * h[axis]
    normal = np.zeros((k, 3))
    normal[np.arange(k), axis] = sign
    rot = _yaw_matrix(obj["yaw"])
    return obj["centre"] + local @ rot.T, normal @ rot.T


def make_synthetic_occupancy_data(
    n_scenes: int,
    *,
    rng: NumpySeedLike,
    n_points: int = 512,
    n_queries: int = 1024,
    max_objects: int = 3,
    near_surface_fraction: float = 0.5,
    near_surface_sigma: float = 0.01,
    eye: Sequence[float] = (0.15, -0.37, 0.40),
    dtype: torch.dtype = torch.float32,
) -> SyntheticOccupancyData:
    """Random boxes (yawed) and spheres resting on the table, with exact occupancy.

    Point clouds hold ``n_points`` points drawn (with replacement) from the
    object surfaces that face the camera at ``eye`` (default: the benchmark's
    single side view), above the table and outside every other object.
    Occlusion of one object by another is ignored.  Queries are uniform in
    the workspace (a fraction 1 - ``near_surface_fraction``) or surface
    points (any side) plus N(0, ``near_surface_sigma``^2) noise; labels come
    from the analytic inside tests.

    Args:
        n_scenes: S.
        rng: numpy Generator or int seed.

    Returns:
        SyntheticOccupancyData with points (S, n_points, 3), queries
        (S, n_queries, 3), labels (S, n_queries).
    """
    for name, value in (("n_scenes", n_scenes), ("n_points", n_points), ("n_queries", n_queries), ("max_objects", max_objects)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if not 0.0 <= near_surface_fraction <= 1.0:
        raise ValueError(f"near_surface_fraction must be in [0, 1], got {near_surface_fraction!r}")
    check_positive(near_surface_sigma, "near_surface_sigma")
    gen = numpy_rng(rng)
    eye_np = np.asarray(eye, dtype=float)
    low = np.asarray(WORKSPACE_LOW)
    high = np.asarray(WORKSPACE_HIGH)
    all_points, all_queries, all_labels, scenes = [], [], [], []
    for _ in range(n_scenes):
        objects = _random_objects(gen, max_objects)
        cloud = []
        for i, obj in enumerate(objects):
            p, nrm = _surface_samples(obj, 8 * n_points, gen)
            keep = (np.einsum("ij,ij->i", nrm, eye_np - p) > 0) & (p[:, 2] > TABLE_Z + 1e-4)
            for j, other in enumerate(objects):
                if j != i:
                    keep &= ~_inside(other, p)
            cloud.append(p[keep])
        cloud_np = np.concatenate(cloud)
        if len(cloud_np) == 0:  # cannot happen for objects above the table; guard anyway
            raise RuntimeError("a synthetic scene produced no visible surface point")
        cloud_np = cloud_np[gen.integers(0, len(cloud_np), size=n_points)]

        n_near = int(round(near_surface_fraction * n_queries))
        surface = np.concatenate([_surface_samples(o, n_near, gen)[0] for o in objects]) if n_near else np.zeros((0, 3))
        near = surface[gen.integers(0, len(surface), size=n_near)] + gen.normal(0, near_surface_sigma, size=(n_near, 3)) if n_near else surface
        uniform = gen.uniform(low, high, size=(n_queries - n_near, 3))
        queries = np.clip(np.concatenate([near, uniform]), low, high)
        labels = np.zeros(n_queries, dtype=bool)
        for obj in objects:
            labels |= _inside(obj, queries)
        all_points.append(cloud_np)
        all_queries.append(queries)
        all_labels.append(labels)
        scenes.append(objects)
    return SyntheticOccupancyData(
        torch.as_tensor(np.stack(all_points), dtype=dtype),
        torch.as_tensor(np.stack(all_queries), dtype=dtype),
        torch.as_tensor(np.stack(all_labels), dtype=dtype),
        scenes,
    )
