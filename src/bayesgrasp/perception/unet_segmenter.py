"""The seed's learned object / background segmenter: a small 2-D U-Net on depth.

The seed (Ch. 9-10, Fig. 2) removes the background of the noisy depth image
with a U-Net before building the point cloud.  This module holds that model,
trained only on simulated depth:

- :class:`UNetSegmenter`: a U-Net (Ronneberger et al. 2015) in plain PyTorch,
  ``levels`` down/up stages of two 3x3 conv + GroupNorm + ReLU blocks with skip
  connections, mapping a depth image to a per-pixel logit of "any object"
  (binary: object vs table / background).
- :func:`render_segmentation_data`: renders packed / pile scenes with the
  simulator from random views, optionally corrupts them with the ``dex`` or
  ``kinect`` noise models, and labels each pixel from the renderer's body-id
  mask (object bodies -> 1, table / nothing -> 0).
- :func:`train_segmenter`: a seeded training loop (Adam, BCE + soft Dice,
  random flips).
- :meth:`UNetSegmenter.segment`: depth ``(H, W)`` -> bool mask ``(H, W)`` at
  the input resolution; :func:`load_default_segmenter` loads the shipped
  checkpoint ``bayesgrasp/models/unet_segmenter.{pt,json}`` (checksum verified).

Input encoding (any resolution; validated with
:func:`bayesgrasp.perception.depth.validate_depth`, metres, missing = NaN):
the image is resampled to ``input_size`` (default 120 x 160, i.e. the
benchmark camera at 1/4 scale) by valid-pixel-weighted area averaging, then
three channels are formed:

1. ``(d - near) / (far - near)`` clipped to [0, 1], with the workspace depth
   range ``depth_range = (near, far) = (0.2, 1.2)`` m (every benchmark view
   sees the table between ~0.3 and ~1.0 m);
2. ``(d - median(d)) / 0.1`` clipped to [-3, 3]: relief relative to the
   image's median depth (the table), invariant to the camera distance;
3. the valid-pixel indicator.

Missing pixels are 0 in channels 1-2.  Output probabilities are bilinearly
upsampled back to ``(H, W)``; :meth:`~UNetSegmenter.segment` additionally
marks missing pixels as background (they have no 3-D point to keep).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from bayesgrasp.models.checkpoint import load as load_checkpoint
from bayesgrasp.models.checkpoint import register_checkpointable
from bayesgrasp.perception.depth import validate_depth
from bayesgrasp.rng import NumpySeedLike, SeedLike, numpy_rng, torch_generator

__all__ = [
    "DEFAULT_CHECKPOINT",
    "DEPTH_RANGE",
    "INPUT_SIZE",
    "SegmentationData",
    "TrainingLog",
    "UNetSegmenter",
    "evaluate_segmenters",
    "load_default_segmenter",
    "reproduce_default_checkpoint",
    "mask_iou",
    "plane_cluster_mask",
    "render_segmentation_data",
    "train_segmenter",
]

#: Workspace depth range (near, far) in metres used to normalise channel 1.
DEPTH_RANGE = (0.2, 1.2)
#: Network input size (height, width): the benchmark camera at 1/4 scale.
INPUT_SIZE = (120, 160)
#: Scale (m) of the median-relative relief channel.
RELIEF_SCALE = 0.1
#: Stem of the shipped checkpoint inside the package.
DEFAULT_CHECKPOINT = "unet_segmenter"

NOISE_MODELS = ("none", "dex", "kinect")
#: Default BCE weight of object pixels in :func:`train_segmenter`.
POS_WEIGHT = 5.0


def _check_int(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class _DoubleConv(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, groups: int) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
            nn.GroupNorm(min(groups, c_out), c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.GroupNorm(min(groups, c_out), c_out),
            nn.ReLU(inplace=True),
        )


@register_checkpointable("UNetSegmenter")
class UNetSegmenter(nn.Module):
    """Binary object / background U-Net on depth images.

    Args:
        base_channels: channels of the first stage; stage ``i`` has
            ``base_channels * 2**i``.
        levels: number of 2x down-sampling stages; both entries of
            ``input_size`` must be divisible by ``2**levels``.
        input_size: ``(height, width)`` the image is resampled to.
        depth_range: ``(near, far)`` metres for the absolute-depth channel.
        groups: GroupNorm groups (GroupNorm, not BatchNorm, so a single image
            at inference sees exactly the training-time normalisation).
        seed: int seed for the initial weights (the global RNG is never used).
    """

    in_channels = 3

    def __init__(
        self,
        base_channels: int = 8,
        levels: int = 3,
        input_size: Sequence[int] = INPUT_SIZE,
        depth_range: Sequence[float] = DEPTH_RANGE,
        groups: int = 4,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.base_channels = _check_int(base_channels, "base_channels", 1)
        self.levels = _check_int(levels, "levels", 1)
        self.groups = _check_int(groups, "groups", 1)
        self.seed = _check_int(seed, "seed", 0)
        if len(input_size) != 2:
            raise ValueError(f"input_size must be (height, width), got {input_size!r}")
        h, w = (_check_int(v, "input_size", 1) for v in input_size)
        if h % (2**self.levels) or w % (2**self.levels):
            raise ValueError(
                f"input_size {tuple(input_size)} must be divisible by 2**levels = {2**self.levels}"
            )
        self.input_size = (h, w)
        near, far = (float(v) for v in depth_range)
        if not (math.isfinite(near) and math.isfinite(far) and 0 <= near < far):
            raise ValueError(f"depth_range must be finite with 0 <= near < far, got {depth_range!r}")
        self.depth_range = (near, far)

        chans = [self.base_channels * 2**i for i in range(self.levels + 1)]
        self.down = nn.ModuleList()
        c_prev = self.in_channels
        for c in chans:
            self.down.append(_DoubleConv(c_prev, c, self.groups))
            c_prev = c
        self.upsample = nn.ModuleList()
        self.up = nn.ModuleList()
        for c_skip in reversed(chans[:-1]):
            self.upsample.append(nn.ConvTranspose2d(c_prev, c_skip, 2, stride=2))
            self.up.append(_DoubleConv(2 * c_skip, c_skip, self.groups))
            c_prev = c_skip
        self.head = nn.Conv2d(c_prev, 1, 1)
        self._init_weights(self.seed)

    def _init_weights(self, seed: int) -> None:
        g = torch_generator(seed)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                fan_in = m.weight[0].numel() if isinstance(m, nn.Conv2d) else m.weight.shape[0] * 4
                with torch.no_grad():
                    # He init for ReLU stages, drawn from our own generator.
                    m.weight.copy_(torch.randn(m.weight.shape, generator=g) * math.sqrt(2.0 / fan_in))
                    if m.bias is not None:
                        m.bias.zero_()

    def get_config(self) -> dict[str, Any]:
        """Constructor arguments (JSON-serialisable), used by checkpoint.save."""
        return {
            "base_channels": self.base_channels,
            "levels": self.levels,
            "input_size": list(self.input_size),
            "depth_range": list(self.depth_range),
            "groups": self.groups,
            "seed": self.seed,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> UNetSegmenter:
        """Inverse of :meth:`get_config`."""
        return cls(**config)

    # ---------------------------------------------------------------- network

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits of "object".  ``x``: ``(B, 3, h, w)`` encoded input (see
        :meth:`encode`) -> ``(B, h, w)``; ``h, w`` divisible by ``2**levels``."""
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"x must be a (B, {self.in_channels}, h, w) tensor, got "
                             f"{tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__}")
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < self.levels:
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for upsample, block, skip in zip(self.upsample, self.up, reversed(skips)):
            x = block(torch.cat([upsample(x), skip], dim=1))
        return self.head(x)[:, 0]

    # ------------------------------------------------------------- encoding

    def encode(self, depth: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Depth ``(H, W)`` or ``(B, H, W)`` metres -> network input ``(B, 3, h, w)``.

        The depth is validated (:func:`validate_depth`: millimetres passed as
        metres, empty or all-missing images are refused), resampled to
        ``input_size`` and encoded as described in the module docstring.
        """
        d = validate_depth(depth, units="m")
        d = d if isinstance(d, torch.Tensor) else torch.from_numpy(d)
        d = d.to(dtype=self.head.weight.dtype, device=self.head.weight.device)
        if d.ndim == 2:
            d = d[None]
        return _encode(d, self.input_size, self.depth_range)

    def predict_proba(self, depth: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Per-pixel object probability at the input resolution.

        ``depth``: ``(H, W)`` or ``(B, H, W)`` metres -> float32 tensor of the
        same shape, values in [0, 1].  Runs without autograd, in eval mode.
        """
        x = self.encode(depth)
        shape = tuple(depth.shape[-2:])
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                logits = self(x)
                if tuple(logits.shape[-2:]) != shape:
                    logits = F.interpolate(logits[:, None], size=shape, mode="bilinear",
                                           align_corners=False)[:, 0]
                prob = torch.sigmoid(logits).to(torch.float32)
        finally:
            self.train(was_training)
        return prob if depth.ndim == 3 else prob[0]

    def segment(self, depth: np.ndarray | torch.Tensor, threshold: float = 0.5) -> np.ndarray:
        """Object mask: ``(H, W)`` (or ``(B, H, W)``) depth, metres -> bool array of the same shape.

        A pixel is an object pixel when its probability exceeds ``threshold``
        and its depth is valid.
        """
        if not (isinstance(threshold, (int, float)) and 0.0 < float(threshold) < 1.0):
            raise ValueError(f"threshold must be in (0, 1), got {threshold!r}")
        prob = self.predict_proba(depth).cpu().numpy()
        d = validate_depth(depth, units="m")
        d = d.detach().cpu().numpy() if isinstance(d, torch.Tensor) else d
        return (prob > float(threshold)) & np.isfinite(d)


def _encode(d: torch.Tensor, size: tuple[int, int], depth_range: tuple[float, float]) -> torch.Tensor:
    """``(B, H, W)`` float32 metres with NaN missing -> ``(B, 3, h, w)``."""
    valid = torch.isfinite(d).to(d.dtype)
    filled = torch.nan_to_num(d, nan=0.0)
    if tuple(d.shape[-2:]) != tuple(size):
        # Average only valid pixels so missing ones (0) never drag depths down.
        num = F.interpolate((filled * valid)[:, None], size=size, mode="area")[:, 0]
        den = F.interpolate(valid[:, None], size=size, mode="area")[:, 0]
        valid = (den > 0.5).to(d.dtype)
        filled = torch.where(valid > 0, num / den.clamp_min(1e-6), torch.zeros_like(num))
    near, far = depth_range
    absolute = ((filled - near) / (far - near)).clamp(0.0, 1.0) * valid
    medians = []
    for b in range(filled.shape[0]):
        vals = filled[b][valid[b] > 0]
        medians.append(vals.median() if vals.numel() else filled.new_zeros(()))
    median = torch.stack(medians)[:, None, None]
    relief = ((filled - median) / RELIEF_SCALE).clamp(-3.0, 3.0) * valid
    return torch.stack([absolute, relief, valid], dim=1)


# ------------------------------------------------------------------ metrics


def mask_iou(pred: np.ndarray | torch.Tensor, target: np.ndarray | torch.Tensor) -> float:
    """Intersection over union of two bool masks of equal shape (1.0 when both are empty)."""
    p = np.asarray(pred.cpu() if isinstance(pred, torch.Tensor) else pred).astype(bool)
    t = np.asarray(target.cpu() if isinstance(target, torch.Tensor) else target).astype(bool)
    if p.shape != t.shape:
        raise ValueError(f"pred {p.shape} and target {t.shape} must have the same shape")
    union = int((p | t).sum())
    return 1.0 if union == 0 else float((p & t).sum()) / union


def plane_cluster_mask(
    depth: np.ndarray,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    *,
    rng: NumpySeedLike,
    **segment_kwargs: Any,
) -> np.ndarray:
    """Pixel mask of the geometric (RANSAC table plane + Euclidean clusters) segmenter.

    The baseline the U-Net is compared with: back-projects ``depth`` ``(H, W)``
    with ``K`` ``(3, 3)`` and ``T_world_camera`` ``(4, 4)``, runs
    :func:`bayesgrasp.perception.segmentation.segment_objects` (``rng`` for
    RANSAC, other keywords forwarded) and marks the pixels whose points landed
    in an object cluster.  Returns ``(H, W)`` bool.
    """
    from scipy.spatial import cKDTree

    from bayesgrasp.perception.depth import depth_to_point_map
    from bayesgrasp.perception.segmentation import segment_objects

    d = validate_depth(np.asarray(depth), units="m")
    pmap = depth_to_point_map(d, K, T_world_camera)
    flat = pmap.reshape(-1, 3)
    valid = np.isfinite(flat).all(axis=1)
    mask = np.zeros(flat.shape[0], dtype=bool)
    seg = segment_objects(flat[valid], rng=rng, **segment_kwargs)
    if seg.objects:
        kept = np.concatenate(seg.objects)
        # Object points are copies of point-map rows: match them back exactly.
        dist, _ = cKDTree(kept).query(flat[valid], k=1)
        mask[np.flatnonzero(valid)] = dist < 1e-7
    return mask.reshape(d.shape)


# --------------------------------------------------------------------- data


@dataclass(frozen=True)
class SegmentationData:
    """Rendered training / evaluation images.

    Attributes:
        depth: ``(N, H, W)`` float32 metres, NaN = missing (after noise).
        mask: ``(N, H, W)`` bool, True where an object body is seen and the
            (noisy) depth is valid.
        scene_seed: ``(N,)`` int64 seed of the scene each image came from.
        noise: ``(N,)`` str noise model of each image (``none``/``dex``/``kinect``).
        K: ``(3, 3)`` float64 intrinsics (shared).
        T_world_camera: ``(N, 4, 4)`` float64 extrinsics.
    """

    depth: np.ndarray
    mask: np.ndarray
    scene_seed: np.ndarray
    noise: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` cache (compressed)."""
        np.savez_compressed(path, depth=self.depth, mask=self.mask, scene_seed=self.scene_seed,
                            noise=self.noise.astype("U8"), K=self.K, T_world_camera=self.T_world_camera)

    @classmethod
    def load(cls, path: str | Path) -> SegmentationData:
        """Read a cache written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            return cls(z["depth"], z["mask"], z["scene_seed"], z["noise"], z["K"], z["T_world_camera"])

    @classmethod
    def concatenate(cls, parts: Sequence[SegmentationData]) -> SegmentationData:
        """Stack several data sets rendered with the same intrinsics."""
        if not parts:
            raise ValueError("parts must not be empty")
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("depth", "mask", "scene_seed", "noise")), parts[0].K,
                   np.concatenate([p.T_world_camera for p in parts]))


def _scene_seed(seed: int, index: int) -> int:
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint32)[0]
    return int(state)


def render_segmentation_data(
    n_scenes: int,
    seed: int,
    *,
    views_per_scene: int = 4,
    kinds: Sequence[str] = ("packed", "pile"),
    object_set: str = "random_urdfs_train",
    noise: Sequence[str] = NOISE_MODELS,
    scale: float = 0.25,
    polar: tuple[float, float] = (0.0, math.pi / 3),
    renderer: str = "tiny",
    progress: Callable[[int, int], None] | None = None,
) -> SegmentationData:
    """Render labelled depth images of simulated clutter.

    Scene ``i`` is ``generate_scene(kinds[i % len(kinds)], s_i, ...)`` with
    ``s_i`` derived from ``(seed, i)``; it is seen from ``views_per_scene``
    random views (radius 0.48-0.72 m, polar angle in ``polar``) with the
    benchmark camera at ``scale`` (0.25: 160 x 120); each view gets a noise
    model cycling through ``noise``, with noise seeded from ``s_i``.

    Args:
        n_scenes: number of scenes (>= 1).
        seed: int seed; same arguments give the same images.
        progress: optional ``progress(done, total)`` per scene.

    Returns:
        :class:`SegmentationData` with ``n_scenes * views_per_scene`` images.
    """
    from bayesgrasp.sim import World, generate_scene, get_object_set, render
    from bayesgrasp.sim import noise as noise_models
    from bayesgrasp.sim.camera import CameraIntrinsics, random_views

    n_scenes = _check_int(n_scenes, "n_scenes", 1)
    views_per_scene = _check_int(views_per_scene, "views_per_scene", 1)
    seed = _check_int(seed, "seed", 0)
    for k in noise:
        if k not in NOISE_MODELS:
            raise ValueError(f"noise entries must be in {NOISE_MODELS}, got {k!r}")
    if not noise or not kinds:
        raise ValueError("noise and kinds must not be empty")
    objects = get_object_set(object_set)
    K = CameraIntrinsics.benchmark().scaled(scale)
    depths, masks, seeds, noises, Ts = [], [], [], [], []
    for i in range(n_scenes):
        s = _scene_seed(seed, i)
        rng = numpy_rng(s)
        with World(renderer=renderer) as world:
            generate_scene(kinds[i % len(kinds)], s, objects, world=world)
            bodies = world.bodies
            for j, T in enumerate(random_views(rng, views_per_scene, polar=polar)):
                frame = render(world, K, T)
                kind = noise[(i * views_per_scene + j) % len(noise)]
                d = frame.depth
                if kind == "dex":
                    d = noise_models.dex(d, rng)
                elif kind == "kinect":
                    d = noise_models.kinect(d, rng, fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy)
                d = np.where(np.isfinite(d) & (d > 0), d, np.nan).astype(np.float32)
                depths.append(d)
                masks.append(np.isin(frame.segmentation, bodies) & np.isfinite(d))
                seeds.append(s)
                noises.append(kind)
                Ts.append(np.asarray(T, dtype=np.float64))
        if progress is not None:
            progress(i + 1, n_scenes)
    return SegmentationData(np.stack(depths), np.stack(masks), np.asarray(seeds, dtype=np.int64),
                            np.asarray(noises, dtype="U8"), K.K, np.stack(Ts))


# ----------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainingLog:
    """Per-step loss, final wall time (s) and the number of steps."""

    loss: list[float]
    seconds: float
    steps: int


def _loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, pos_weight: float) -> torch.Tensor:
    # Plain BCE under-segments: objects are ~1-5 % of the pixels.  Up-weighting
    # them and adding soft Dice (overlap, blind to the imbalance) fixes that.
    # pos_weight 1 takes the unweighted kernel: bitwise what the shipped recipe used.
    pw = None if pos_weight == 1.0 else logits.new_tensor(pos_weight)
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none", pos_weight=pw)
    bce = (bce * valid).sum() / valid.sum().clamp_min(1.0)
    p = torch.sigmoid(logits) * valid
    inter = (p * target).sum(dim=(1, 2))
    dice = 1.0 - (2 * inter + 1.0) / (p.sum(dim=(1, 2)) + target.sum(dim=(1, 2)) + 1.0)
    return bce + dice.mean()


def train_segmenter(
    data: SegmentationData,
    *,
    steps: int = 2000,
    batch_size: int = 8,
    lr: float = 2e-3,
    seed: SeedLike = 0,
    model: UNetSegmenter | None = None,
    crop: Sequence[int] | None = (64, 96),
    pos_weight: float = POS_WEIGHT,
    time_limit_s: float | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[UNetSegmenter, TrainingLog]:
    """Train a :class:`UNetSegmenter` on ``data`` (Adam, cosine learning-rate decay).

    Batches are drawn with replacement from ``data`` by ``seed``'s generator,
    flipped left-right / up-down at random (a mirrored depth image is the
    image of a mirrored scene), and cropped to ``crop`` ``(h, w)`` (divisible
    by ``2**levels``; None trains on whole images) after encoding, so the
    relief channel still refers to the whole image's median.  ``model`` defaults to ``UNetSegmenter(seed=0)``.
    ``time_limit_s`` stops early (making the result machine-dependent; None
    for reproducible checkpoints).  ``pos_weight`` up-weights object pixels
    (~1-5 % of all) in the BCE term; 1 leaves BCE unweighted, as the shipped
    recipe does.  ``progress(step, loss)`` is called per step.

    Returns:
        ``(model, TrainingLog)``; the model is left in eval mode.
    """
    if not isinstance(data, SegmentationData) or len(data) == 0:
        raise TypeError("data must be a non-empty SegmentationData")
    steps = _check_int(steps, "steps", 1)
    batch_size = _check_int(batch_size, "batch_size", 1)
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be finite and > 0, got {lr!r}")
    if not (isinstance(pos_weight, (int, float)) and math.isfinite(pos_weight) and pos_weight > 0):
        raise ValueError(f"pos_weight must be finite and > 0, got {pos_weight!r}")
    pw = float(pos_weight)
    g = torch_generator(seed)
    net = model if model is not None else UNetSegmenter(seed=0)
    dtype = net.head.weight.dtype
    x_all = _encode(torch.from_numpy(np.ascontiguousarray(data.depth)).to(dtype), net.input_size,
                    net.depth_range)
    y_all = torch.from_numpy(np.ascontiguousarray(data.mask)).to(dtype)
    if tuple(y_all.shape[-2:]) != net.input_size:
        y_all = (F.interpolate(y_all[:, None], size=net.input_size, mode="area")[:, 0] > 0.5).float()
    H, W = net.input_size
    crop_hw = None
    if crop is not None:
        crop_hw = tuple(_check_int(v, "crop", 1) for v in crop)
        if len(crop_hw) != 2 or crop_hw[0] > H or crop_hw[1] > W or any(v % 2**net.levels for v in crop_hw):
            raise ValueError(f"crop must be (h, w) <= {net.input_size}, divisible by {2**net.levels}; got {crop!r}")
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=lr * 0.02)
    net.train()
    losses: list[float] = []
    t0 = time.perf_counter()
    step = 0
    for step in range(1, steps + 1):
        idx = torch.randint(len(data), (batch_size,), generator=g)
        x, y = x_all[idx], y_all[idx]
        if crop_hw is not None:
            r0 = int(torch.randint(H - crop_hw[0] + 1, (1,), generator=g))
            c0 = int(torch.randint(W - crop_hw[1] + 1, (1,), generator=g))
            x = x[..., r0:r0 + crop_hw[0], c0:c0 + crop_hw[1]]
            y = y[..., r0:r0 + crop_hw[0], c0:c0 + crop_hw[1]]
        flips = torch.rand(2, generator=g)
        if flips[0] < 0.5:
            x, y = x.flip(-1), y.flip(-1)
        if flips[1] < 0.5:
            x, y = x.flip(-2), y.flip(-2)
        loss = _loss(net(x), y, x[:, 2], pw)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(step, losses[-1])
        if time_limit_s is not None and time.perf_counter() - t0 > time_limit_s:
            break
    net.eval()
    return net, TrainingLog(losses, time.perf_counter() - t0, step)


# --------------------------------------------------------------- checkpoint


def default_checkpoint_path() -> Path:
    """Stem of the shipped checkpoint (``.../bayesgrasp/models/unet_segmenter``)."""
    return Path(str(resources.files("bayesgrasp"))) / "models" / DEFAULT_CHECKPOINT


def load_default_segmenter() -> UNetSegmenter:
    """The shipped checkpoint, checksum-verified by :func:`bayesgrasp.models.checkpoint.load`."""
    model = load_checkpoint(default_checkpoint_path())
    if not isinstance(model, UNetSegmenter):
        raise TypeError(f"the shipped segmenter checkpoint holds a {type(model).__name__}")
    return model.eval()


#: The shipped checkpoint's recipe (see docs/BENCHMARKS.md (section 4)).
DEFAULT_RECIPE: dict[str, Any] = {
    "data_seed": 0,
    "n_scenes": 300,
    "views_per_scene": 4,
    "object_set": "random_urdfs_train",
    "model_seed": 0,
    "train_seed": 0,
    "steps": 3000,
    "batch_size": 8,
    "lr": 2e-3,
    "crop": [64, 96],
    "pos_weight": 1.0,
}


def reproduce_default_checkpoint(
    out_stem: str | Path,
    *,
    cache: str | Path | None = None,
    recipe: dict[str, Any] | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> dict[str, Any]:
    """Render the training set, train and save the default segmenter.

    ``cache`` (an ``.npz`` path) stores the rendered images and is reused when
    it exists.  For bitwise-identical weights run single-threaded
    (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``) on the same CPU
    and torch build.  Returns a summary with the checkpoint's sha256, the
    number of images and the render / train wall times (s).
    """
    from bayesgrasp.models.checkpoint import read_metadata, save

    r = dict(DEFAULT_RECIPE if recipe is None else recipe)
    t0 = time.perf_counter()
    if cache is not None and Path(cache).exists():
        data = SegmentationData.load(cache)
    else:
        data = render_segmentation_data(r["n_scenes"], r["data_seed"], views_per_scene=r["views_per_scene"],
                                        object_set=r["object_set"])
        if cache is not None:
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            data.save(cache)
    render_s = time.perf_counter() - t0
    model = UNetSegmenter(seed=r["model_seed"])
    model, log = train_segmenter(data, steps=r["steps"], batch_size=r["batch_size"], lr=r["lr"],
                                 seed=r["train_seed"], model=model, crop=r["crop"],
                                 pos_weight=r["pos_weight"], progress=progress)
    save(model, out_stem)
    return {"sha256": read_metadata(out_stem)["sha256"], "images": len(data), "render_s": render_s,
            "train_s": log.seconds, "final_loss": float(np.mean(log.loss[-100:]))}


def evaluate_segmenters(
    model: UNetSegmenter,
    data: SegmentationData,
    *,
    plane_rng: NumpySeedLike | None = 0,
) -> dict[str, Any]:
    """Object-mask IoU of the U-Net (and, unless ``plane_rng`` is None, of
    :func:`plane_cluster_mask`) on every image of ``data``.

    An image on which the baseline cannot fit a table plane counts as "no
    object found" for it; images without any valid depth pixel are skipped.

    Returns ``{"skipped": int, "unet_iou": (N',), "plane_iou": (N',) | None, "unet_s_per_image",
    "plane_s_per_image"}`` with per-image IoUs as numpy arrays and mean wall
    times per image (s).
    """
    unet, plane = [], []
    t_unet = t_plane = 0.0
    g = None if plane_rng is None else numpy_rng(plane_rng)
    skipped = 0
    for i in range(len(data)):
        if not np.isfinite(data.depth[i]).any():
            # validate_depth refuses an image with no depth at all (Kinect noise
            # can drop every pixel of a close view): nothing to segment.
            skipped += 1
            continue
        t = time.perf_counter()
        pred = model.segment(data.depth[i])
        t_unet += time.perf_counter() - t
        unet.append(mask_iou(pred, data.mask[i]))
        if g is not None:
            t = time.perf_counter()
            try:
                base = plane_cluster_mask(data.depth[i], data.K, data.T_world_camera[i], rng=g)
            except ValueError:
                # Too few points in the workspace crop to fit a table (e.g. Kinect
                # noise dropped them): the baseline finds no object.
                base = np.zeros(data.mask[i].shape, dtype=bool)
            t_plane += time.perf_counter() - t
            plane.append(mask_iou(base, data.mask[i]))
    n = max(len(data) - skipped, 1)
    return {
        "skipped": skipped,
        "unet_iou": np.asarray(unet),
        "plane_iou": np.asarray(plane) if g is not None else None,
        "unet_s_per_image": t_unet / n,
        "plane_s_per_image": t_plane / n if g is not None else None,
    }
