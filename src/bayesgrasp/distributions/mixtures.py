"""Antipodally symmetric mixtures of power spherical distributions.

A unit quaternion q and -q are the same rotation, so an orientation prior on
S^3 must satisfy p(q) = p(-q). The seed (Ch. 7 eq. 1, Ch. 8 eq. 4) builds it
from K modes mu_k, each symmetrised over +-mu_k:

    p(q) = sum_k w_k [PS(q; mu_k, kappa_k) / 2 + PS(q; -mu_k, kappa_k) / 2].

Quaternions are x, y, z, w (Hamilton product). A gripper "pointing down"
maps its +z approach axis to world -z.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import Distribution

from bayesgrasp._checks import check_finite, check_tensor
from bayesgrasp.distributions.power_spherical import (
    PowerSpherical,
    _check_loc,
    _check_scale,
    power_spherical_log_normalizer,
)
from bayesgrasp.distributions.uniform import (
    _as_sample_shape,
    _check_point,
    _resolve_generator,
    unit_sphere,
)
from bayesgrasp.geometry.rotations import axis_angle_to_quat_xyzw, quat_xyzw_multiply
from bayesgrasp.rng import SeedLike

__all__ = [
    "AntipodalPowerSphericalMixture",
    "seed_ch7_orientation_prior",
    "seed_ch8_orientation_prior",
    "seed_ch7_orientation_modes",
    "seed_ch8_orientation_modes",
]


class AntipodalPowerSphericalMixture(Distribution):
    """Mixture of K antipodally symmetrised power spherical modes on S^{d-1}.

    Args:
        locs: (K, d) unit mode directions mu_k.
        scale: concentration kappa > 0, a float, 0-dim or (K,) tensor.
        weights: (K,) positive mixture weights (normalised here), or None
            for uniform weights 1/K.
        validate_args: check values passed to ``log_prob``.

    batch_shape is (), event_shape (d,). ``log_prob(q) == log_prob(-q)``
    exactly. Sampling picks a component by its weight, draws from
    PS(mu_k, kappa_k) and flips the sign with probability 1/2; it is not
    reparameterised (the component choice is discrete).
    """

    arg_constraints: dict = {}
    support = unit_sphere
    has_rsample = False

    def __init__(
        self,
        locs: torch.Tensor,
        scale: torch.Tensor | float,
        weights: torch.Tensor | None = None,
        validate_args: bool = True,
    ) -> None:
        locs = _check_loc(locs, "locs")
        if locs.dim() != 2:
            raise ValueError(f"locs must have shape (K, d), got {tuple(locs.shape)}")
        k, d = locs.shape
        scale = _check_scale(scale, locs)
        if scale.dim() > 1 or (scale.dim() == 1 and scale.shape[0] != k):
            raise ValueError(
                f"scale must be a scalar or have shape ({k},), got {tuple(scale.shape)}"
            )
        if weights is None:
            weights = torch.full((k,), 1.0 / k, dtype=locs.dtype, device=locs.device)
        weights = check_tensor(weights, "weights")
        if weights.shape != (k,):
            raise ValueError(f"weights must have shape ({k},), got {tuple(weights.shape)}")
        check_finite(weights, "weights")
        if not bool((weights > 0).all()):
            raise ValueError("weights must be > 0 (drop a component instead of a zero weight)")
        self.locs = locs / torch.linalg.vector_norm(locs, dim=-1, keepdim=True)
        self.scale = scale.to(locs.dtype).expand(k)
        self.weights = (weights / weights.sum()).to(locs.dtype)
        self._validate_values = bool(validate_args)
        super().__init__(torch.Size(), torch.Size([d]), validate_args=False)

    @property
    def n_components(self) -> int:
        """K."""
        return self.locs.shape[0]

    def component_log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """log[PS(q; mu_k)/2 + PS(q; -mu_k)/2] per mode: (*, d) -> (*, K)."""
        if self._validate_values:
            _check_point(value, self.event_shape[0], "value")
        dot = (value.unsqueeze(-2) * self.locs).sum(-1)
        log_norm = power_spherical_log_normalizer(self.scale, self.event_shape[0])
        lp_plus = self.scale * torch.log1p(dot.clamp_min(-1.0))
        lp_minus = self.scale * torch.log1p((-dot).clamp_min(-1.0))
        return torch.logaddexp(lp_plus, lp_minus) - math.log(2.0) - log_norm

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*, d) unit vectors -> (*,)."""
        return torch.logsumexp(torch.log(self.weights) + self.component_log_prob(value), -1)

    def sample(
        self,
        sample_shape: torch.Size | tuple[int, ...] = torch.Size(),
        generator: SeedLike | None = None,
    ) -> torch.Tensor:
        """Draws (*sample_shape, d)."""
        g = _resolve_generator(generator, self.locs.device)
        shape = _as_sample_shape(sample_shape)
        n = math.prod(shape)
        d = self.event_shape[0]
        with torch.no_grad():
            if n == 0:
                return self.locs.new_empty(*shape, d)
            idx = torch.multinomial(self.weights, n, replacement=True, generator=g)
            x = PowerSpherical(self.locs[idx], self.scale[idx], validate_args=False).sample(
                generator=g
            )
            flip = torch.rand(n, generator=g, dtype=x.dtype, device=x.device) < 0.5
            x = torch.where(flip.unsqueeze(-1), -x, x)
            return x.reshape(*shape, d)

    @property
    def mean(self) -> torch.Tensor:
        """Zero: every mode is symmetrised over +-mu."""
        return torch.zeros_like(self.locs[0])

    def __repr__(self) -> str:
        return (
            f"AntipodalPowerSphericalMixture(K={self.n_components}, d={self.event_shape[0]})"
        )


# --------------------------------------------------------------------------- mode tables


def _quat_xyzw_axis_angle(axis: tuple[float, float, float], angle: float) -> torch.Tensor:
    return axis_angle_to_quat_xyzw(torch.tensor(axis, dtype=torch.float64),
                                   torch.tensor(angle, dtype=torch.float64))


def _canonical(q: torch.Tensor) -> torch.Tensor:
    # Pick the representative with w >= 0 so mode tables are reproducible;
    # the mixture is symmetric, so the choice does not change the density.
    return torch.where(q[..., 3:4] < 0, -q, q)


def seed_ch7_orientation_modes(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 4 modes of the seed's Ch. 7 prior as quat_xyzw: (4, 4).

    Mode k = R_z(k pi/2) * R_x(pi): the gripper points down (its +z approach
    axis maps to world -z) and the four modes are yawed 90 degrees apart
    about the world z axis (k = 0..3).
    """
    down = _quat_xyzw_axis_angle((1.0, 0.0, 0.0), math.pi)
    modes = [
        quat_xyzw_multiply(_quat_xyzw_axis_angle((0.0, 0.0, 1.0), k * math.pi / 2), down)
        for k in range(4)
    ]
    return _canonical(torch.stack(modes)).to(dtype)


def seed_ch8_orientation_modes(dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The 20 modes of the seed's Ch. 8 prior as quat_xyzw: (20, 4).

    Ch. 8 (Sec. IV-A, Fig. 3) names 5 main approach directions, one top-down
    and four side approaches, each also rotated by pi/2 about the approach
    axis, for 20 modes in all. Here the 5 main modes are

    - top-down: R_x(pi), approach axis (gripper +z) -> world -z;
    - side j = 0..3: R_z(j pi/2) * R_y(pi/2), approach axis -> world
      +x, +y, -x, -y (horizontal; the gripper's x axis stays vertical);

    and each main mode m gives four modes m * R_z(k pi/2), k = 0..3 (a
    rotation about the gripper's own approach axis, which keeps the approach
    direction and turns the closing direction by 90 degrees). Rows 0-3 are
    the top-down modes (they equal the Ch. 7 modes as rotations), rows
    4(j+1) .. 4(j+1)+3 the side approach j.
    """
    mains = [_quat_xyzw_axis_angle((1.0, 0.0, 0.0), math.pi)]
    side = _quat_xyzw_axis_angle((0.0, 1.0, 0.0), math.pi / 2)
    for j in range(4):
        mains.append(
            quat_xyzw_multiply(_quat_xyzw_axis_angle((0.0, 0.0, 1.0), j * math.pi / 2), side)
        )
    modes = [
        quat_xyzw_multiply(m, _quat_xyzw_axis_angle((0.0, 0.0, 1.0), k * math.pi / 2))
        for m in mains
        for k in range(4)
    ]
    return _canonical(torch.stack(modes)).to(dtype)


def seed_ch7_orientation_prior(
    kappa: float = 30.0, dtype: torch.dtype = torch.float32
) -> AntipodalPowerSphericalMixture:
    """The seed's Ch. 7 orientation prior: 4 symmetrised modes, kappa 30, equal weights.

    See :func:`seed_ch7_orientation_modes` for the mode layout.
    """
    return AntipodalPowerSphericalMixture(seed_ch7_orientation_modes(dtype), kappa)


def seed_ch8_orientation_prior(
    kappa: float = 8.0, dtype: torch.dtype = torch.float32
) -> AntipodalPowerSphericalMixture:
    """The seed's Ch. 8 orientation prior: 20 symmetrised modes, kappa 8, equal weights.

    See :func:`seed_ch8_orientation_modes` for the mode layout.
    """
    return AntipodalPowerSphericalMixture(seed_ch8_orientation_modes(dtype), kappa)
