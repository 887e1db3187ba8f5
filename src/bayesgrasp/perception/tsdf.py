"""TSDF fusion of depth views into a voxel grid, batched in PyTorch.

The grid covers the cube ``origin + [0, size]^3`` (default: the clutter
benchmark's 0.30 m workspace) with ``resolution^3`` voxels; voxel ``(i, j, k)``
is x, y, z in that order and its centre is ``origin + (index + 0.5) * voxel_size``.
The default 40^3 grid has 7.5 mm voxels and a truncation of 4 voxels (3 cm),
the VGN/GIGA setting the seed's Ch. 8 uses; ``resolution=120`` (2.5 mm) is the
finer grid the seed uses for collision checks.

Integration (KinectFusion-style, projective): each voxel centre is projected
into every view, the depth at the nearest pixel gives the signed distance
along the viewing ray ``sdf = (depth - z) * |ray|`` (positive in front of the
surface), voxels with ``sdf >= -truncation`` are updated with
``min(sdf / truncation, 1)`` by a weighted running average (optionally
down-weighting observations behind a surface, ``behind_weight="linear"``). A voxel is
*observed* once its weight is > 0. Voxels deeper than the truncation behind a
surface stay unobserved (unknown), as they should.

Encodings:

- :meth:`TSDFVolume.signed_distance`: the raw value in ``[-1, 1]`` (fraction of
  the truncation), NaN (or a fill value) where unobserved;
- :meth:`TSDFVolume.vgn_grid`: VGN's network input, ``(tsdf + 1) / 2`` where
  observed and ``-0.98 <= tsdf < 0.98`` (near a surface), 0 elsewhere — the
  rule of Open3D's ``extract_voxel_point_cloud`` that VGN's grid is read from;
- :meth:`TSDFVolume.voxel_states`: unknown / free / occupied labels;
- :meth:`TSDFVolume.surface_points`: zero crossings between neighbouring
  observed voxels, linearly interpolated.

Why not Open3D (VGN's and the seed's choice): its wheel is 400 MB, needs the
system library libusb-1.0 and, to import at all, plotly and dash; it has no
batched torch path and it is a compiled extension (see the field
conventions). The fusion here is ~100 lines of torch. With the default
``behind_weight="constant"`` it follows Open3D's ``UniformTSDFVolume``
(nearest-pixel projection, ray-distance sdf, ``sdf >= -truncation`` updates,
voxel centres at ``(index + 0.5) * voxel_size``): on six 640x480 views of a
box and a sphere, its :meth:`TSDFVolume.vgn_grid` had the same support as
Open3D 0.20's voxel grid at 40^3 and a median difference of 5e-6 (checked by
an optional test that runs where open3d imports).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from bayesgrasp.perception.depth import ArrayLike, check_intrinsics, check_transform, validate_depth
from bayesgrasp.perception.pointcloud import TABLE_HEIGHT, WORKSPACE_SIZE, ObjectBox, object_box, remove_table
from bayesgrasp.perception.segmentation import euclidean_clusters

#: Labels of :meth:`TSDFVolume.voxel_states`.
UNKNOWN, FREE, OCCUPIED = 0, 1, 2
#: Open3D's (and so VGN's) bound on |tsdf| for a voxel to count as near a surface.
VGN_SURFACE_BAND = 0.98

__all__ = [
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "TSDFVolume",
    "fuse_views",
    "object_box_from_tsdf",
]


class TSDFVolume:
    """A truncated signed distance grid fused from depth views.

    Args:
        size: side of the cube (m).
        resolution: voxels per side (40 for the network, 120 for collisions).
        truncation: truncation distance (m); default 4 voxels.
        origin: ``(3,)`` the cube's minimum corner in the world frame.
        dtype: torch float dtype of the grids.
        device: torch device.
        max_chunk: most ``views x voxels`` processed at once (bounds memory).
        behind_weight: ``"constant"`` (Open3D's rule, so VGN's trained weights
            see the input they expect) weighs every update 1; ``"linear"``
            ramps the weight of observations behind a surface from 1 at one
            voxel deep to 0 at the truncation. Those observations only bound
            the distance, and in a surface's shadow they wrongly mark free
            voxels next to thin objects as occupied; ``"linear"`` keeps a 40^3
            grid's object boxes within a few mm (see the tests).

    Attributes:
        tsdf: ``(R, R, R)`` running mean of ``sdf / truncation`` (0 where unobserved).
        weight: ``(R, R, R)`` accumulated weights (0 = unobserved).
    """

    def __init__(
        self,
        size: float = WORKSPACE_SIZE,
        resolution: int = 40,
        *,
        truncation: float | None = None,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        max_chunk: int = 1 << 22,
        behind_weight: Literal["constant", "linear"] = "constant",
    ) -> None:
        if not (np.isfinite(size) and size > 0):
            raise ValueError(f"size must be finite and > 0, got {size}")
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 2:
            raise ValueError(f"resolution must be an int >= 2, got {resolution!r}")
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self.size = float(size)
        self.resolution = int(resolution)
        self.voxel_size = self.size / self.resolution
        self.truncation = 4.0 * self.voxel_size if truncation is None else float(truncation)
        if not (np.isfinite(self.truncation) and self.truncation > 0):
            raise ValueError(f"truncation must be finite and > 0, got {truncation}")
        o = np.asarray(origin, dtype=np.float64)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise ValueError(f"origin must be 3 finite numbers, got {origin!r}")
        if behind_weight not in ("constant", "linear"):
            raise ValueError(f"behind_weight must be 'constant' or 'linear', got {behind_weight!r}")
        self.behind_weight = behind_weight
        if max_chunk < 1:
            raise ValueError(f"max_chunk must be >= 1, got {max_chunk}")
        self.origin = torch.as_tensor(o, dtype=dtype, device=device)
        self.dtype, self.device, self.max_chunk = dtype, torch.device(device or "cpu"), int(max_chunk)
        shape = (self.resolution,) * 3
        self.tsdf = torch.zeros(shape, dtype=dtype, device=self.device)
        self.weight = torch.zeros(shape, dtype=dtype, device=self.device)
        self._centers: torch.Tensor | None = None

    # ------------------------------------------------------------------ geometry

    def voxel_centers(self) -> torch.Tensor:
        """``(R, R, R, 3)`` world coordinates of the voxel centres (index order x, y, z)."""
        if self._centers is None:
            r = (torch.arange(self.resolution, dtype=self.dtype, device=self.device) + 0.5) * self.voxel_size
            gx, gy, gz = torch.meshgrid(r, r, r, indexing="ij")
            self._centers = torch.stack([gx, gy, gz], dim=-1) + self.origin
        return self._centers

    def reset(self) -> None:
        """Forget every view."""
        self.tsdf.zero_()
        self.weight.zero_()

    # --------------------------------------------------------------- integration

    def integrate(
        self,
        depth: ArrayLike,
        K: ArrayLike,
        T_world_camera: ArrayLike,
        *,
        units: Literal["m", "mm"] = "m",
        weight: float = 1.0,
        max_depth: float | None = None,
    ) -> TSDFVolume:
        """Fuse one or several depth views.

        Args:
            depth: ``(H, W)`` or ``(B, H, W)`` z-depth (see
                :func:`~bayesgrasp.perception.depth.validate_depth`; missing = NaN/0).
            K: ``(3, 3)`` (shared) or ``(B, 3, 3)`` intrinsics.
            T_world_camera: ``(4, 4)`` or ``(B, 4, 4)`` camera-to-world transforms.
            units: depth units.
            weight: weight of each view in the running average, > 0.
            max_depth: depth beyond this (m) is treated as missing.

        Returns:
            ``self`` (updated in place). The result does not depend on how the
            views are split into calls: B views at once equal B single calls.
        """
        if not (np.isfinite(weight) and weight > 0):
            raise ValueError(f"weight must be finite and > 0, got {weight}")
        d = validate_depth(depth, units=units)
        d = (d if isinstance(d, torch.Tensor) else torch.from_numpy(d)).to(self.device, self.dtype)
        if d.dim() == 2:
            d = d[None]
        B, H, W = d.shape
        if max_depth is not None:
            if not max_depth > 0:
                raise ValueError(f"max_depth must be > 0, got {max_depth}")
            d = torch.where(d <= max_depth, d, torch.full_like(d, float("nan")))
        d = torch.nan_to_num(d, nan=float("-inf"))
        Kt = check_intrinsics(K)
        Kt = (Kt[None].expand(B, 3, 3) if Kt.dim() == 2 else Kt).to(self.device, self.dtype)
        T = check_transform(T_world_camera)
        T = T[None] if T.dim() == 2 else T
        if Kt.shape[0] != B or T.shape[0] != B:
            raise ValueError(
                f"batch sizes differ: depth has {B} view(s), K {Kt.shape[0]}, T_world_camera {T.shape[0]}"
            )
        T_camera_world = torch.linalg.inv(T).to(self.device, self.dtype)
        centers = self.voxel_centers().reshape(-1, 3)
        n_vox = centers.shape[0]
        sum_obs = torch.zeros(n_vox, dtype=self.dtype, device=self.device)
        count = torch.zeros(n_vox, dtype=self.dtype, device=self.device)
        per = max(1, self.max_chunk // n_vox)
        vox_chunk = min(n_vox, self.max_chunk)
        for b0 in range(0, B, per):
            b1 = min(B, b0 + per)
            for v0 in range(0, n_vox, vox_chunk):
                v1 = min(n_vox, v0 + vox_chunk)
                obs, w = self._observe(centers[v0:v1], d[b0:b1], Kt[b0:b1], T_camera_world[b0:b1])
                sum_obs[v0:v1] += weight * (obs * w).sum(0)
                count[v0:v1] += weight * w.sum(0)
                del obs, w
        w_old = self.weight.reshape(-1)
        w_new = w_old + count
        seen = count > 0
        fused = (self.tsdf.reshape(-1) * w_old + sum_obs) / torch.where(seen, w_new, torch.ones_like(w_new))
        self.tsdf = torch.where(seen, fused, self.tsdf.reshape(-1)).reshape(self.tsdf.shape)
        self.weight = w_new.reshape(self.weight.shape)
        return self

    def _observe(
        self, centers: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T_camera_world: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Truncated observations ``(b, V)`` and their weights ``(b, V)`` (0 = no update).

        ``depth`` holds -inf where missing, so one ``sdf >= -truncation`` test
        rejects missing pixels too. Written with few full-grid temporaries: on
        a 120^3 grid every elementwise pass costs milliseconds.
        """
        b, H, W = depth.shape
        R, t = T_camera_world[:, :3, :3], T_camera_world[:, :3, 3]
        pc = torch.baddbmm(t[:, None, :], centers.expand(b, -1, -1), R.transpose(1, 2))
        x, y, z = pc.unbind(-1)
        in_front = z > 1e-6
        inv_z = torch.where(in_front, z, torch.ones_like(z)).reciprocal_()
        x = x.mul(inv_z)
        y = y.mul(inv_z)
        fx, s, cx = K[:, None, 0, 0], K[:, None, 0, 1], K[:, None, 0, 2]
        fy, cy = K[:, None, 1, 1], K[:, None, 1, 2]
        ui = torch.round(x * fx + y * s + cx)
        vi = torch.round(y * fy + cy)
        inside = in_front & (ui >= 0) & (ui <= W - 1) & (vi >= 0) & (vi <= H - 1)
        flat = torch.where(inside, vi.mul_(W).add_(ui), torch.zeros_like(ui)).long()
        dz = torch.gather(depth.reshape(b, -1), 1, flat)
        # Distance along the ray, not along z, so the band is one truncation thick in space.
        ray = x.mul_(x).add_(y.mul_(y)).add_(1.0).sqrt_()
        sdf = dz.sub_(z).mul_(ray)
        upd = inside & (sdf >= -self.truncation)
        obs = sdf.div_(self.truncation).clamp_(max=1.0).mul_(upd)
        w = upd.to(self.dtype)
        if self.behind_weight == "linear":
            # Behind a surface a ray only bounds the distance (the voxel may lie outside the
            # object, in the surface's shadow): trust it less the deeper it is.
            d_vox = self.voxel_size / self.truncation
            ramp = ((obs + 1.0) / max(1.0 - d_vox, 1e-12)).clamp_(0.0, 1.0)
            w = torch.where(obs < -d_vox, w * ramp, w)
        return obs, w

    # ------------------------------------------------------------------- outputs

    @property
    def observed(self) -> torch.Tensor:
        """``(R, R, R)`` bool: voxels seen by at least one view."""
        return self.weight > 0

    def signed_distance(self, fill: float = float("nan")) -> torch.Tensor:
        """``(R, R, R)`` TSDF in ``[-1, 1]`` (fraction of the truncation); ``fill`` where unobserved."""
        return torch.where(self.observed, self.tsdf, torch.full_like(self.tsdf, fill))

    def vgn_grid(self) -> torch.Tensor:
        """``(1, R, R, R)`` VGN input: ``(tsdf + 1) / 2`` near surfaces, 0 elsewhere.

        "Near a surface" is Open3D's rule ``-0.98 <= tsdf < 0.98`` on observed
        voxels; free space far from surfaces (tsdf = 1) and unknown voxels are 0.
        """
        near = self.observed & (self.tsdf >= -VGN_SURFACE_BAND) & (self.tsdf < VGN_SURFACE_BAND)
        return torch.where(near, 0.5 * (self.tsdf + 1.0), torch.zeros_like(self.tsdf))[None]

    def voxel_states(self) -> torch.Tensor:
        """``(R, R, R)`` int8: ``UNKNOWN`` (0), ``FREE`` (1, tsdf > 0) or ``OCCUPIED`` (2, tsdf <= 0)."""
        states = torch.full(self.tsdf.shape, UNKNOWN, dtype=torch.int8, device=self.device)
        states[self.observed & (self.tsdf > 0)] = FREE
        states[self.observed & (self.tsdf <= 0)] = OCCUPIED
        return states

    def voxel_points(self, state: int) -> torch.Tensor:
        """``(M, 3)`` centres of the voxels in ``state`` (UNKNOWN, FREE or OCCUPIED)."""
        if state not in (UNKNOWN, FREE, OCCUPIED):
            raise ValueError(f"state must be UNKNOWN (0), FREE (1) or OCCUPIED (2), got {state!r}")
        return self.voxel_centers()[self.voxel_states() == state]

    def surface_points(self) -> torch.Tensor:
        """``(M, 3)`` zero crossings of the TSDF between observed neighbours along x, y and z.

        A crossing lies between voxels ``a`` and ``b`` (face neighbours, both
        observed, opposite signs, neither clamped at +1) at
        ``c_a + t (c_b - c_a)``, ``t = tsdf_a / (tsdf_a - tsdf_b)``.
        """
        c, t, obs = self.voxel_centers(), self.tsdf, self.observed
        out = []
        for axis in range(3):
            n = self.resolution - 1
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(0, n), slice(1, n + 1)
            ta, tb = t[tuple(a)], t[tuple(b)]
            # A clamped +1 carries no distance, only "far in front": no crossing position from it.
            ok = obs[tuple(a)] & obs[tuple(b)] & ((ta > 0) != (tb > 0)) & (ta < 1) & (tb < 1)
            ta, tb = ta[ok], tb[ok]
            frac = (ta / (ta - tb)).unsqueeze(-1)
            ca, cb = c[tuple(a)][ok], c[tuple(b)][ok]
            out.append(ca + frac * (cb - ca))
        return torch.cat(out, dim=0)


def fuse_views(
    depths: ArrayLike,
    K: ArrayLike,
    T_world_cameras: ArrayLike,
    *,
    resolution: int = 40,
    size: float = WORKSPACE_SIZE,
    truncation: float | None = None,
    units: Literal["m", "mm"] = "m",
    dtype: torch.dtype = torch.float32,
    behind_weight: Literal["constant", "linear"] = "constant",
) -> TSDFVolume:
    """Fuse ``(B, H, W)`` depth views with ``(B, 4, 4)`` poses into a new :class:`TSDFVolume`."""
    vol = TSDFVolume(size, resolution, truncation=truncation, dtype=dtype, behind_weight=behind_weight)
    return vol.integrate(depths, K, T_world_cameras, units=units)


def object_box_from_tsdf(
    volume: TSDFVolume,
    *,
    table_height: float = TABLE_HEIGHT,
    table_eps: float | None = None,
    cluster_radius: float | None = None,
    min_cluster_size: int = 10,
    method: Literal["min_area", "pca"] = "min_area",
) -> ObjectBox:
    """Box and 4-D pose of the largest object on the table, from the TSDF's surface.

    The surface points above ``table_height + table_eps`` (default eps: one
    voxel) are clustered with link distance ``cluster_radius`` (default 1.5
    voxels) and the largest cluster is boxed by
    :func:`~bayesgrasp.perception.pointcloud.object_box`.

    Raises:
        ValueError: no surface point above the table.
    """
    eps = volume.voxel_size if table_eps is None else table_eps
    radius = 1.5 * volume.voxel_size if cluster_radius is None else cluster_radius
    pts = volume.surface_points().detach().cpu().numpy().astype(np.float64)
    pts, _ = remove_table(pts, table_height, eps)
    if pts.shape[0] == 0:
        raise ValueError("the TSDF has no surface above the table: nothing to box")
    labels = euclidean_clusters(pts, radius, min_size=min_cluster_size)
    if labels.max(initial=-1) < 0:
        raise ValueError(f"no surface cluster of >= {min_cluster_size} points above the table")
    return object_box(pts[labels == 0], table_height=table_height, method=method)
