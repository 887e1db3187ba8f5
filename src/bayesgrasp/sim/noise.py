"""Depth-image noise models.  Every function takes a numpy Generator (or int seed).

Inputs are (H, W) depth images in metres; 0 marks a missing pixel (no
return) and stays missing.  Outputs are new float32 arrays (inputs are never
modified).

- :func:`gaussian`: i.i.d. additive N(0, sigma^2) on valid pixels.
- :func:`dex`: the clutter benchmark's ("dex", GIGA) model: the whole image
  multiplied by one Gamma(shape 1000, scale 0.001) draw (mean 1, sd ~3 %);
  then with probability 0.5, N(0, 0.005^2) noise drawn on an (h/4, w/4) grid
  and upsampled bilinearly is added.
- :func:`kinect`: a structured-light (Kinect v1-like) model: depth ->
  disparity ``f * b / z`` (baseline 7.5 cm), Gaussian disparity noise
  (sd 1/6 px), quantisation to 1/8 pixel, back to depth; pixels go missing
  outside the 0.5-4 m working range, at depth discontinuities (the
  projector's shadow: a jump of more than 1 cm within the 3x3 neighbourhood)
  and at grazing angles (surface normal more than 80 deg from the viewing
  ray).  Missing pixels are 0 by default, or NaN with ``missing=np.nan``.
"""

from __future__ import annotations

import math

import numpy as np

from bayesgrasp.rng import NumpySeedLike, numpy_rng


def _check_depth(depth: np.ndarray, name: str = "depth") -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"{name} must have shape (H, W), got {d.shape}")
    if not np.issubdtype(d.dtype, np.floating):
        raise TypeError(f"{name} must be a float array in metres, got dtype {d.dtype}")
    if not np.isfinite(d).all():
        raise ValueError(f"{name} holds non-finite values; mark missing pixels with 0")
    if (d < 0).any():
        raise ValueError(f"{name} holds negative depths")
    if d.max(initial=0.0) > 100.0:
        raise ValueError(
            f"{name} holds depths up to {d.max():.1f}: expected metres (uint16 millimetres?)"
        )
    return d.astype(np.float64)


def _check_nonneg(value: float, name: str) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


def gaussian(depth: np.ndarray, rng: NumpySeedLike, sigma: float = 0.001) -> np.ndarray:
    """Add i.i.d. N(0, ``sigma``^2) metres to every valid pixel.  (H, W) -> (H, W) float32."""
    d = _check_depth(depth)
    _check_nonneg(sigma, "sigma")
    g = numpy_rng(rng)
    valid = d > 0
    out = d + g.normal(0.0, sigma, size=d.shape) * valid
    # Noise may not push a valid pixel to "missing" or behind the camera.
    out = np.where(valid, np.maximum(out, 1e-6), 0.0)
    return out.astype(np.float32)


def upsample_bilinear(grid: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of ``grid`` (h, w) to ``shape`` (H, W), pixel-centre aligned."""
    grid = np.asarray(grid, dtype=np.float64)
    if grid.ndim != 2:
        raise ValueError(f"grid must have shape (h, w), got {grid.shape}")
    H, W = shape
    h, w = grid.shape

    def coords(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
        x = np.clip(x, 0.0, n_in - 1)
        i0 = np.floor(x).astype(int)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, x - i0

    r0, r1, fr = coords(H, h)
    c0, c1, fc = coords(W, w)
    top = grid[r0][:, c0] * (1 - fc) + grid[r0][:, c1] * fc
    bot = grid[r1][:, c0] * (1 - fc) + grid[r1][:, c1] * fc
    return top * (1 - fr)[:, None] + bot * fr[:, None]


def dex(
    depth: np.ndarray,
    rng: NumpySeedLike,
    *,
    gamma_shape: float = 1000.0,
    gamma_scale: float = 0.001,
    gp_sigma: float = 0.005,
    gp_prob: float = 0.5,
    grid_factor: int = 4,
) -> np.ndarray:
    """The benchmark's "dex" noise: one multiplicative Gamma draw, then with
    probability ``gp_prob`` correlated additive noise.  (H, W) -> (H, W) float32.

    The correlated part is N(0, ``gp_sigma``^2) on an
    ``(ceil(H / grid_factor), ceil(W / grid_factor))`` grid, upsampled bilinearly.
    """
    d = _check_depth(depth)
    for name, v in (("gamma_shape", gamma_shape), ("gamma_scale", gamma_scale)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    _check_nonneg(gp_sigma, "gp_sigma")
    if not (0.0 <= gp_prob <= 1.0):
        raise ValueError(f"gp_prob must be in [0, 1], got {gp_prob!r}")
    if int(grid_factor) != grid_factor or grid_factor < 1:
        raise ValueError(f"grid_factor must be a positive integer, got {grid_factor!r}")
    g = numpy_rng(rng)
    valid = d > 0
    out = d * g.gamma(gamma_shape, gamma_scale)
    if g.uniform() < gp_prob:
        H, W = d.shape
        grid = g.normal(0.0, gp_sigma, size=(-(-H // grid_factor), -(-W // grid_factor)))
        out = out + upsample_bilinear(grid, (H, W))
    out = np.where(valid, np.maximum(out, 1e-6), 0.0)
    return out.astype(np.float32)


def _normals_cos(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """|cos| of the angle between the surface normal and the viewing ray, per pixel."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], axis=-1)
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    rn = np.linalg.norm(pts, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs((n * pts).sum(-1)) / (nn * rn)
    return np.nan_to_num(cos, nan=1.0)


def kinect(
    depth: np.ndarray,
    rng: NumpySeedLike,
    *,
    fx: float = 525.0,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    baseline: float = 0.075,
    sigma_disparity: float = 1.0 / 6.0,
    subpixel: float = 1.0 / 8.0,
    min_range: float = 0.5,
    max_range: float = 4.0,
    edge_jump: float = 0.01,
    max_incidence_deg: float = 80.0,
    missing: float = 0.0,
) -> np.ndarray:
    """Kinect v1-like structured-light noise (see module docstring).  (H, W) -> (H, W) float32.

    Args:
        depth: (H, W) metres, 0 = missing.
        rng: numpy Generator or int seed.
        fx, fy, cx, cy: intrinsics in pixels (``fy`` defaults to ``fx``, the
            principal point to the image centre); use the camera that rendered
            ``depth``.
        baseline: projector-camera baseline, metres.
        sigma_disparity: disparity noise sd, pixels (0 disables it).
        subpixel: disparity quantum, pixels.
        min_range, max_range: working range, metres.
        edge_jump: a pixel whose 3x3 neighbourhood spans more than this depth
            (metres) is lost in the projector's shadow.
        max_incidence_deg: larger viewing-ray / normal angles are lost.
        missing: value for lost pixels (0 or NaN).
    """
    d = _check_depth(depth)
    for name, v in (("fx", fx), ("baseline", baseline), ("subpixel", subpixel),
                    ("max_range", max_range), ("edge_jump", edge_jump)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    _check_nonneg(sigma_disparity, "sigma_disparity")
    _check_nonneg(min_range, "min_range")
    if not (0.0 < max_incidence_deg <= 90.0):
        raise ValueError(f"max_incidence_deg must be in (0, 90], got {max_incidence_deg!r}")
    if not (missing == 0.0 or math.isnan(missing)):
        raise ValueError(f"missing must be 0 or NaN, got {missing!r}")
    H, W = d.shape
    fy = fx if fy is None else fy
    cx = (W - 1) / 2 if cx is None else cx
    cy = (H - 1) / 2 if cy is None else cy
    g = numpy_rng(rng)
    valid = (d >= min_range) & (d <= max_range) & (d > 0)
    # Shadows and grazing angles are decided on the clean geometry, as the
    # projector sees it.
    pad = np.pad(d, 1, mode="edge")
    win = np.stack([pad[i:i + H, j:j + W] for i in range(3) for j in range(3)])
    edge = (win.max(0) - win.min(0)) > edge_jump
    grazing = _normals_cos(d, fx, fy, cx, cy) < math.cos(math.radians(max_incidence_deg))
    valid &= ~edge & ~grazing
    fb = fx * baseline
    with np.errstate(divide="ignore"):
        disparity = np.where(valid, fb / np.where(d > 0, d, 1.0), 0.0)
    disparity = disparity + g.normal(0.0, sigma_disparity, size=d.shape) * valid
    disparity = np.round(disparity / subpixel) * subpixel
    valid &= disparity > 0
    out = np.full(d.shape, missing, dtype=np.float64)
    out[valid] = fb / disparity[valid]
    # Quantisation can carry a pixel just past the range limits.
    valid_out = valid & (out >= min_range) & (out <= max_range)
    out[valid & ~valid_out] = missing
    return out.astype(np.float32)
