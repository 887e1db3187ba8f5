"""The three canonical feature planes of a point cloud and the workspace they tile.

:class:`FeaturePlanes` is what the occupancy encoder
(:class:`~bayesgrasp.perception.occupancy.OccupancyEncoder`) produces and what
every reader of the planes (the decoder, the grasp features, the grasp ratio
estimator) samples: psi(P, x) = c_xy(x) + c_xz(x) + c_yz(x), the sum of
bilinear samples at the projections of x.

Plane layout.  A plane is a (B, C, R, R) tensor whose last axis (W, columns)
is the first named coordinate and whose second-to-last axis (H, rows) the
second: ``xy[b, c, iy, ix]``, ``xz[b, c, iz, ix]``, ``yz[b, c, iz, iy]``.
Cell i of an axis covers [low + i d, low + (i + 1) d] with d = (high - low)/R,
so cell centres sit at low + (i + 1/2) d.  Sampling uses
``grid_sample(..., align_corners=False)``, for which normalised -1 and +1 are
the outer edges of the first and last cells: exactly this layout.  Queries
outside the bounds read the border values (``padding_mode="border"``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from bayesgrasp._checks import check_finite, check_last_dim, check_shape, check_tensor

__all__ = [
    "PLANE_AXES", "PLANE_NAMES", "TABLE_Z", "WORKSPACE_HIGH", "WORKSPACE_LOW", "FeaturePlanes",
    "sample_stacked", "sample_stacked_backward",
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
            # The plane's two coordinates (a copy, as list indexing made, without building an
            # index tensor from a Python list on every call).
            uv = torch.stack((flat[..., w_axis], flat[..., h_axis]), dim=-1)
            sampled = F.grid_sample(
                getattr(self, name), uv, mode="bilinear", padding_mode="border", align_corners=False
            )  # (B, C, P, 1)
            out = out + sampled
        out = out.squeeze(-1).transpose(1, 2)  # (B, P, C)
        return out.reshape(batch, *inner, self.channels)

    def stack(self) -> torch.Tensor:
        """The three planes along the batch axis, (3 B, C, R, R) in the order xy, xz, yz (a copy).

        What :func:`sample_stacked` reads: one ``grid_sample`` for all three planes
        instead of one per plane (the inference paths prepare it once per observation).
        """
        return torch.cat([self.xy, self.xz, self.yz], dim=0).contiguous()

    def sample(self, x: torch.Tensor) -> torch.Tensor:
        """Point-wise features psi(P, x) = c_xy(x) + c_xz(x) + c_yz(x).

        Args:
            x: (B, M, 3) or (M, 3) workspace points (metres).

        Returns:
            (B, M, C), differentiable in ``x``.
        """
        x = self.check_queries(x)
        return self.sample_normalized(self.normalize(x))



def _stacked_uv(grid: torch.Tensor) -> torch.Tensor:
    """Normalised points (B, P, 3) -> the three planes' sample coordinates (3 B, P, 1, 2), order xy, xz, yz."""
    flat = grid.unsqueeze(2)  # (B, P, 1, 3)
    return torch.cat([torch.stack((flat[..., w], flat[..., h]), dim=-1) for w, h in PLANE_AXES.values()], dim=0)


def sample_stacked(stacked: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """psi from stacked planes (:meth:`FeaturePlanes.stack`, (3 B, C, R, R)) at normalised points.

    Equal bit for bit to :meth:`FeaturePlanes.sample_normalized` (each batch entry of one
    ``grid_sample`` is computed as on its own, and the three samples are summed in the same
    order, xy + xz + yz), with one call instead of three.  Autograd differentiates it like any
    ``grid_sample``; the inference paths call it inside nodes whose gradient is
    :func:`sample_stacked_backward`.

    Args:
        stacked: (3 B, C, R, R).
        grid: (B, *S, 3) normalised coordinates ([-1, 1] inside the workspace).

    Returns:
        (B, *S, C).
    """
    batch = grid.shape[0]
    inner = grid.shape[1:-1]
    uv = _stacked_uv(grid.reshape(batch, -1, 3))
    out = F.grid_sample(stacked, uv, mode="bilinear", padding_mode="border", align_corners=False)  # (3 B, C, P, 1)
    xy, xz, yz = out.split(batch, dim=0)
    summed = (xy + xz) + yz
    return summed.squeeze(-1).transpose(1, 2).reshape(batch, *inner, stacked.shape[1])


def sample_stacked_backward(stacked: torch.Tensor, grid: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    """The gradient of ``(sample_stacked(stacked, grid) * grad).sum()`` with respect to ``grid``.

    The planes are constants here (no gradient to them).  Bilinear sampling with border
    padding, as in :func:`sample_stacked`: one ``grid_sampler_2d_backward`` for the three
    planes, and each coordinate's gradient summed over the two planes it appears in.

    Args:
        stacked: (3 B, C, R, R).
        grid: (B, *S, 3) normalised coordinates.
        grad: (B, *S, C) upstream gradient.

    Returns:
        (B, *S, 3).
    """
    batch = grid.shape[0]
    uv = _stacked_uv(grid.reshape(batch, -1, 3))
    g = grad.reshape(batch, -1, grad.shape[-1]).transpose(1, 2).unsqueeze(-1)  # (B, C, P, 1)
    g3 = g.repeat(3, 1, 1, 1)
    # interpolation 0: bilinear, padding 1: border (the codes of torch.nn.functional.grid_sample).
    _, g_uv = torch.ops.aten.grid_sampler_2d_backward(g3, stacked, uv, 0, 1, False, [False, True])
    g_xy, g_xz, g_yz = g_uv[:, :, 0, :].split(batch, dim=0)  # (B, P, 2) each: (w, h) coordinates
    out = torch.stack((g_xy[..., 0] + g_xz[..., 0], g_xy[..., 1] + g_yz[..., 0], g_xz[..., 1] + g_yz[..., 1]), dim=-1)
    return out.reshape(grid.shape)
