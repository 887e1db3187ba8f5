"""The seed's learned object / background segmenter: a small 2-D U-Net on depth.

The seed (Ch. 9-10, Fig. 2) removes the background of the noisy depth image
with a U-Net before building the point cloud.  This module holds that model
(trained only on simulated depth) and its shipped checkpoint; the other concepts
around it have their own modules (their old names here still work):

- :class:`UNetSegmenter`: a U-Net (Ronneberger et al. 2015) in plain PyTorch,
  ``levels`` down/up stages of two 3x3 conv + GroupNorm + ReLU blocks with skip
  connections, mapping a depth image to a per-pixel logit of "any object"
  (binary: object vs table / background).
- :func:`~bayesgrasp.perception.segmenter_data.render_segmentation_data`: renders
  packed / pile scenes with the simulator from random views, optionally corrupts them with the ``dex`` or
  ``kinect`` noise models, and labels each pixel from the renderer's body-id
  mask (object bodies -> 1, table / nothing -> 0).
- :func:`~bayesgrasp.perception.segmenter_training.train_segmenter`: a seeded
  training loop (Adam, BCE + soft Dice, random flips), and the shipped recipe;
- :mod:`~bayesgrasp.perception.segmenter_evaluation`: mask IoU, the geometric
  baseline (``plane_cluster_mask``) and ``evaluate_segmenters``;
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
from collections.abc import Sequence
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
from bayesgrasp.rng import torch_generator

__all__ = [
    "DEFAULT_CHECKPOINT",
    "DEPTH_RANGE",
    "INPUT_SIZE",
    "UNetSegmenter",
    "default_checkpoint_path",
    "load_default_segmenter",
]

_MOVED: dict[str, str] = {
    "NOISE_MODELS": "bayesgrasp.perception.segmenter_data",
    "SegmentationData": "bayesgrasp.perception.segmenter_data",
    "render_segmentation_data": "bayesgrasp.perception.segmenter_data",
    "POS_WEIGHT": "bayesgrasp.perception.segmenter_training",
    "TrainingLog": "bayesgrasp.perception.segmenter_training",
    "train_segmenter": "bayesgrasp.perception.segmenter_training",
    "DEFAULT_RECIPE": "bayesgrasp.perception.segmenter_training",
    "reproduce_default_checkpoint": "bayesgrasp.perception.segmenter_training",
    "mask_iou": "bayesgrasp.perception.segmenter_evaluation",
    "plane_cluster_mask": "bayesgrasp.perception.segmenter_evaluation",
    "evaluate_segmenters": "bayesgrasp.perception.segmenter_evaluation",
}
"""Names that moved out of this module -> their module (the old import path still works)."""


def __getattr__(name: str) -> Any:
    """The moved names of :data:`_MOVED`, imported from their new module on first use."""
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Workspace depth range (near, far) in metres used to normalise channel 1.
DEPTH_RANGE = (0.2, 1.2)
#: Network input size (height, width): the benchmark camera at 1/4 scale.
INPUT_SIZE = (120, 160)
#: Scale (m) of the median-relative relief channel.
RELIEF_SCALE = 0.1
#: Stem of the shipped checkpoint inside the package.
DEFAULT_CHECKPOINT = "unet_segmenter"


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



def default_checkpoint_path() -> Path:
    """Stem of the shipped checkpoint (``.../bayesgrasp/models/unet_segmenter``)."""
    return Path(str(resources.files("bayesgrasp"))) / "models" / DEFAULT_CHECKPOINT


def load_default_segmenter() -> UNetSegmenter:
    """The shipped checkpoint, checksum-verified by :func:`bayesgrasp.models.checkpoint.load`."""
    model = load_checkpoint(default_checkpoint_path())
    if not isinstance(model, UNetSegmenter):
        raise TypeError(f"the shipped segmenter checkpoint holds a {type(model).__name__}")
    return model.eval()
