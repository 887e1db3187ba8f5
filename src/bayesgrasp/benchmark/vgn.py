"""VGN (Volumetric Grasping Network, Breyer et al., CoRL 2020) re-implemented as a baseline planner.

Written from the architecture facts in ``shared/baselines/README.md`` so that
the public pretrained state dict ``vgn_conv.pth`` loads into it key for key:

- input: a TSDF grid ``(B, 1, 40, 40, 40)`` in VGN's encoding ``(tsdf + 1) / 2``
  near surfaces, 0 elsewhere (:meth:`bayesgrasp.perception.tsdf.TSDFVolume.vgn_grid`);
- encoder: Conv3d 1->16 (k5), 16->32 (k3), 32->64 (k3), stride 2, ReLU
  (40 -> 20 -> 10 -> 5);
- decoder: conv 64->64 (k3), nearest x2, conv 64->32 (k3), x2, conv 32->16
  (k5), x2 (to 40^3), ReLU after every conv, "same" padding throughout;
- heads (k5 on 16 channels): grasp quality (sigmoid), rotation (quaternion
  x, y, z, w, L2-normalised), opening width (linear, in voxels).

Post-processing (VGN's detection rule): Gaussian smoothing (sigma 1) of the
quality, only voxels in free space next to a surface, widths in [1, 7] cm,
quality >= 0.90, and non-maximum suppression by a 4^3 max filter. Voxel index
``(i, j, k)`` maps to the position ``index * 0.0075 m`` in the workspace frame
(VGN's convention; note it is half a voxel below the voxel *centre* that
:class:`~bayesgrasp.perception.tsdf.TSDFVolume` uses, and the weights were
trained with it).

The weights are data, never shipped: they are read at run time from
``$BAYESGRASP_VGN_WEIGHTS`` or ``<repo root>/../shared/baselines/vgn_conv.pth``
(or a path argument).
"""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import nn

from bayesgrasp._shared import shared_path
from bayesgrasp.benchmark.planner import Grasp, Observation, PlannerOutput
from bayesgrasp.rng import NumpySeedLike, SeedLike, numpy_rng, torch_generator

__all__ = [
    "VGN_GRID_SIZE",
    "VGN_SHA256",
    "VGN_VOXEL_SIZE",
    "VGNNet",
    "VGNPlanner",
    "check_state_dict",
    "default_weights_path",
    "load_vgn_weights",
    "vgn_postprocess",
]

#: Voxels per side of VGN's grid and their size (m): the 0.30 m workspace at 40^3.
VGN_GRID_SIZE = 40
VGN_VOXEL_SIZE = 0.3 / 40
#: sha256 of the public ``vgn_conv.pth`` described in ``shared/baselines/README.md``.
VGN_SHA256 = "ba3391d0805e9c9b178cd18106866313cee808ff2b654f689663e92a814cec4b"
#: Environment variable that overrides the weights' location.
WEIGHTS_ENV = "BAYESGRASP_VGN_WEIGHTS"


def default_weights_path() -> Path:
    """``$BAYESGRASP_VGN_WEIGHTS`` if set, else ``baselines/vgn_conv.pth`` in the shared folder
    (:func:`bayesgrasp._shared.shared_root`: ``$BAYESGRASP_SHARED`` or ``shared/`` beside the checkout)."""
    env = os.environ.get(WEIGHTS_ENV)
    if env:
        return Path(env)
    return shared_path("baselines", "vgn_conv.pth")


def _conv(c_in: int, c_out: int, k: int, stride: int = 1) -> nn.Conv3d:
    # "Same" padding: odd kernels, pad k // 2 keeps the size at stride 1 and halves it at stride 2.
    # skip_init: nn.Conv3d would draw its weights from torch's global RNG; VGNNet draws them from a seed.
    return nn.utils.skip_init(nn.Conv3d, c_in, c_out, kernel_size=k, stride=stride, padding=k // 2)


class _Encoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv1 = _conv(1, 16, 5, stride=2)
        self.conv2 = _conv(16, 32, 3, stride=2)
        self.conv3 = _conv(32, 64, 3, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        return F.relu(self.conv3(x))


class _Decoder(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv1 = _conv(64, 64, 3)
        self.conv2 = _conv(64, 32, 3)
        self.conv3 = _conv(32, 16, 5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(F.relu(self.conv1(x)), scale_factor=2, mode="nearest")
        x = F.interpolate(F.relu(self.conv2(x)), scale_factor=2, mode="nearest")
        return F.interpolate(F.relu(self.conv3(x)), scale_factor=2, mode="nearest")


class VGNNet(nn.Module):
    """The VGN fully convolutional network (313,238 parameters).

    ``forward(grid (B, 1, 40, 40, 40)) -> (quality (B, 1, 40, 40, 40) in (0, 1),
    quat_xyzw (B, 4, 40, 40, 40) unit norm along dim 1, width (B, 1, 40, 40, 40)
    in voxels)``. Any grid side divisible by 8 works; VGN's weights expect 40.
    Parameter names match the public state dict (``encoder.conv1.weight`` ...
    ``conv_width.bias``).

    Args:
        seed: int or torch.Generator for the initial weights (uniform
            +-1/sqrt(fan_in)); they are normally replaced by
            :func:`load_vgn_weights`.
    """

    def __init__(self, seed: SeedLike = 0) -> None:
        super().__init__()
        self.encoder = _Encoder()
        self.decoder = _Decoder()
        self.conv_qual = _conv(16, 1, 5)
        self.conv_rot = _conv(16, 4, 5)
        self.conv_width = _conv(16, 1, 5)
        self.reset_parameters(seed)

    def reset_parameters(self, seed: SeedLike) -> None:
        """Draw every weight and bias uniformly in +-1/sqrt(fan_in) from ``seed``."""
        g = torch_generator(seed)
        with torch.no_grad():
            for m in self.modules():
                if isinstance(m, nn.Conv3d):
                    bound = 1.0 / math.sqrt(m.weight[0].numel())
                    for p in (m.weight, m.bias):
                        u = torch.rand(p.shape, generator=g, dtype=p.dtype, device=p.device)
                        p.copy_((2.0 * u - 1.0) * bound)

    def forward(self, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not isinstance(grid, torch.Tensor) or not grid.is_floating_point():
            raise TypeError(f"grid must be a floating-point torch.Tensor, got {type(grid).__name__}")
        if grid.dim() != 5 or grid.shape[1] != 1 or any(s % 8 for s in grid.shape[2:]):
            raise ValueError(f"grid must have shape (B, 1, R, R, R) with R divisible by 8, got {tuple(grid.shape)}")
        h = self.decoder(self.encoder(grid))
        quality = torch.sigmoid(self.conv_qual(h))
        quat_xyzw = F.normalize(self.conv_rot(h), dim=1)
        width = self.conv_width(h)
        return quality, quat_xyzw, width


def load_vgn_weights(
    net: VGNNet | None = None,
    path: str | os.PathLike[str] | None = None,
    *,
    verify_sha256: bool | None = None,
) -> VGNNet:
    """Load a VGN state dict into ``net`` (a new :class:`VGNNet` if None), checking every key and shape.

    Args:
        net: the network to fill.
        path: the ``.pth`` file; default :func:`default_weights_path`.
        verify_sha256: compare the file's sha256 with :data:`VGN_SHA256`;
            None does so exactly when ``path`` is the default shared file.

    Returns:
        ``net`` in eval mode with the weights loaded.

    Raises:
        FileNotFoundError: no file at the path (names the path and the env variable).
        ValueError: checksum mismatch, a file that is not a state dict of tensors,
            or any missing / unexpected key or shape mismatch (all are listed).
    """
    net = VGNNet() if net is None else net
    if not isinstance(net, VGNNet):
        raise TypeError(f"net must be a VGNNet, got {type(net).__name__}")
    default = path is None
    p = default_weights_path() if default else Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"VGN weights not found at {p} (set ${WEIGHTS_ENV} or pass a path; "
            "the file is shared/baselines/vgn_conv.pth, never committed to the repo)"
        )
    if verify_sha256 if verify_sha256 is not None else (default and WEIGHTS_ENV not in os.environ):
        digest = hashlib.sha256(p.read_bytes()).hexdigest()
        if digest != VGN_SHA256:
            raise ValueError(f"VGN weights at {p} have sha256 {digest}, expected {VGN_SHA256}")
    # weights_only: the file is a plain state dict of tensors; never unpickle arbitrary objects.
    try:
        state = torch.load(p, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f"{p} is not a readable torch state dict of tensors: {exc}") from exc
    check_state_dict(net, state, source=str(p))
    net.load_state_dict(state, strict=True)
    return net.eval()


def check_state_dict(net: nn.Module, state: object, source: str = "state dict") -> None:
    """Raise ValueError listing every missing / unexpected key and every shape or dtype mismatch."""
    if not isinstance(state, Mapping):
        raise ValueError(f"{source} is not a state dict (got {type(state).__name__})")
    expected = net.state_dict()
    problems = []
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing:
        problems.append(f"missing keys {missing}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected}")
    for key in sorted(set(expected) & set(state)):
        value = state[key]
        if not isinstance(value, torch.Tensor):
            problems.append(f"{key} is a {type(value).__name__}, not a tensor")
        elif tuple(value.shape) != tuple(expected[key].shape):
            problems.append(f"{key} has shape {tuple(value.shape)}, expected {tuple(expected[key].shape)}")
        elif not value.is_floating_point():
            problems.append(f"{key} has dtype {value.dtype}, expected floating point")
    if problems:
        raise ValueError(f"{source} does not match the VGN architecture: " + "; ".join(problems))


def _as_grid(grid: object, name: str = "grid") -> np.ndarray:
    if isinstance(grid, torch.Tensor):
        grid = grid.detach().cpu().numpy()
    g = np.asarray(grid, dtype=np.float32)
    if g.ndim == 4 and g.shape[0] == 1:
        g = g[0]
    if g.shape != (VGN_GRID_SIZE,) * 3:
        raise ValueError(f"{name} must have shape (1, 40, 40, 40) or (40, 40, 40), got {np.shape(grid)}")
    if not np.isfinite(g).all():
        raise ValueError(f"{name} holds non-finite values (VGN's encoding puts 0 in unobserved voxels)")
    if g.min() < 0.0 or g.max() > 1.0:
        raise ValueError(
            f"{name} must be in VGN's (tsdf + 1) / 2 encoding, values in [0, 1]; got [{g.min()}, {g.max()}]"
        )
    return g


def vgn_postprocess(
    grid: np.ndarray,
    quality: np.ndarray,
    quat_xyzw: np.ndarray,
    width: np.ndarray,
    *,
    threshold: float = 0.90,
    min_width: float = 0.01,
    max_width: float = 0.07,
    voxel_size: float = VGN_VOXEL_SIZE,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    max_grasps: int | None = None,
    voxel_offset: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """VGN's detection rule on the network's output volumes.

    Args:
        grid: ``(R, R, R)`` network input in the (tsdf + 1) / 2 encoding.
        quality: ``(R, R, R)`` grasp quality in [0, 1].
        quat_xyzw: ``(4, R, R, R)`` orientations.
        width: ``(R, R, R)`` opening widths in voxels.
        threshold: minimum smoothed quality.
        min_width, max_width: accepted opening widths (m).
        voxel_size: voxel side (m); positions are ``origin + (index + voxel_offset) * voxel_size``.
        max_grasps: keep at most this many (best first).
        voxel_offset: 0 is VGN's rule (``index * voxel_size``); 0.5 would put
            grasps at the voxel centres of the input TSDF instead.

    Returns:
        positions ``(N, 3)`` m, quats ``(N, 4)`` unit (x, y, z, w), widths ``(N,)`` m,
        scores ``(N,)`` in [0, 1], sorted by non-increasing score.
    """
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    if not 0.0 <= min_width < max_width:
        raise ValueError(f"need 0 <= min_width < max_width, got {min_width}, {max_width}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    q = ndimage.gaussian_filter(np.asarray(quality, dtype=np.float64), sigma=1.0, mode="nearest")
    # Free space next to a surface: the observed band in front of it (tsdf > 0, encoded > 0.5)
    # grown by two voxels, never into the band behind a surface (0 < encoded < 0.5).
    outside = grid > 0.5
    inside = (grid > 0.001) & (grid < 0.5)
    valid = ndimage.binary_dilation(outside, iterations=2, mask=~inside)
    q[~valid] = 0.0
    w_vox = np.asarray(width, dtype=np.float64)
    q[(w_vox < min_width / voxel_size) | (w_vox > max_width / voxel_size)] = 0.0
    q[q < threshold] = 0.0
    peaks = (q > 0.0) & (q == ndimage.maximum_filter(q, size=4))
    idx = np.argwhere(peaks)
    scores = q[peaks]
    order = np.argsort(-scores, kind="stable")
    if max_grasps is not None:
        order = order[: int(max_grasps)]
    idx, scores = idx[order], scores[order]
    quats = np.asarray(quat_xyzw, dtype=np.float64)[:, idx[:, 0], idx[:, 1], idx[:, 2]].T.reshape(-1, 4)
    quats = quats / np.linalg.norm(quats, axis=1, keepdims=True).clip(min=1e-12)
    positions = np.asarray(origin, dtype=np.float64) + (idx.astype(np.float64) + voxel_offset) * voxel_size
    widths = w_vox[idx[:, 0], idx[:, 1], idx[:, 2]] * voxel_size
    return positions, quats, widths, np.clip(scores, 0.0, 1.0)


class VGNPlanner:
    """VGN as a benchmark planner: TSDF grid -> ranked grasps.

    Args:
        weights: path of ``vgn_conv.pth`` (default :func:`default_weights_path`),
            or an already loaded :class:`VGNNet`.
        device: torch device for the network.
        threshold, min_width, max_width, max_grasps, voxel_offset: see :func:`vgn_postprocess`.
        selection: which peak the benchmark executes: ``"best"`` (default: grasps ranked by
            quality, deterministic) or ``"random"`` (VGN's own benchmark code shuffles its peaks
            above the threshold and executes the first: a uniformly random peak, returned alone;
            reported as ``vgn-random``).
        seed: seeds the shuffle of ``selection="random"`` (int or numpy Generator; required there).

    Call it on an :class:`~bayesgrasp.benchmark.planner.Observation` (its fused
    TSDF is used) or on a grid ``(1, 40, 40, 40)`` in the (tsdf + 1) / 2 encoding.
    ``planning_time_s`` covers the forward pass and the post-processing, not the
    TSDF fusion (shared by every planner that reads the TSDF).
    """

    name = "vgn"

    def __init__(
        self,
        weights: str | os.PathLike[str] | VGNNet | None = None,
        *,
        device: torch.device | str = "cpu",
        threshold: float = 0.90,
        min_width: float = 0.01,
        max_width: float = 0.07,
        max_grasps: int | None = None,
        voxel_offset: float = 0.0,
        selection: str = "best",
        seed: NumpySeedLike | None = None,
    ) -> None:
        if selection not in ("best", "random"):
            raise ValueError(f"selection must be 'best' or 'random', got {selection!r}")
        if selection == "random" and seed is None:
            raise ValueError("selection='random' needs a seed (int or numpy Generator)")
        self.selection = selection
        self.rng = numpy_rng(seed) if selection == "random" else None
        if selection == "random":
            self.name = "vgn-random"
        self.voxel_offset = float(voxel_offset)
        self.net = weights if isinstance(weights, VGNNet) else load_vgn_weights(path=weights)
        self.net = self.net.to(device).eval()
        self.device = torch.device(device)
        self.threshold, self.min_width, self.max_width = threshold, min_width, max_width
        self.max_grasps = max_grasps

    @torch.no_grad()
    def predict(self, grid: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw network volumes for one grid: quality ``(40,)*3``, quat ``(4, 40, 40, 40)``, width ``(40,)*3`` (voxels)."""
        g = _as_grid(grid)
        x = torch.from_numpy(g)[None, None].to(self.device)
        quality, quat, width = self.net(x)
        return quality[0, 0].cpu().numpy(), quat[0].cpu().numpy(), width[0, 0].cpu().numpy()

    def plan_grid(self, grid: object) -> PlannerOutput:
        """Ranked grasps for a grid ``(1, 40, 40, 40)`` (timed: forward + post-processing)."""
        g = _as_grid(grid)
        t0 = time.perf_counter()
        quality, quat, width = self.predict(g)
        pos, quats, widths, scores = vgn_postprocess(
            g, quality, quat, width, threshold=self.threshold, min_width=self.min_width,
            max_width=self.max_width, max_grasps=self.max_grasps, voxel_offset=self.voxel_offset,
        )
        if self.rng is not None and len(scores):
            # VGN's rule: one uniformly random peak (the output holds just that grasp, keeping the
            # ranked-output contract; its score is its quality).
            k = int(self.rng.integers(len(scores)))
            pos, quats, widths, scores = pos[k:k + 1], quats[k:k + 1], widths[k:k + 1], scores[k:k + 1]
        grasps = tuple(
            Grasp.from_pose(p, q, float(w), float(s), self.name) for p, q, w, s in zip(pos, quats, widths, scores)
        )
        elapsed = time.perf_counter() - t0
        return PlannerOutput(grasps, scores, elapsed)

    def __call__(self, observation: Observation | np.ndarray | torch.Tensor) -> PlannerOutput:
        if isinstance(observation, Observation):
            return self.plan_grid(observation.tsdf().vgn_grid())
        return self.plan_grid(observation)
