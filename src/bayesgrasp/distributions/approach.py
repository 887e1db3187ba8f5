"""A prior on grasp orientations that prefers approaching from above: von Mises-Fisher on the approach axis.

A 6-DoF grasp's orientation q (unit quaternion x, y, z, w on S^3) carries its approach axis
a(q) = R(q) e_z (the gripper frame's +z, palm to fingertips) and a roll about it.
:class:`ApproachVonMisesFisher` is the law whose approach axis is von Mises-Fisher on S^2 about
a mean direction d (default straight down, (0, 0, -1)) with concentration kappa, and whose roll
is uniform:

    p(q) = (4 pi / area(S^3)) vMF_{S^2}(a(q); d, kappa)     (density on S^3, w.r.t. its area)

so that kappa -> 0 is the uniform orientation prior, and the approach axis of a draw is exactly
vMF-distributed (the uniform law on S^3 pushes forward to the uniform law on S^2, and the roll
about a given axis is uniform under it).  The mean of a . d is coth(kappa) - 1 / kappa (0.80 at
kappa 5, 0.90 at kappa 10).

Why: on the standard benchmark the MAP grasps whose approach leans more than ~37 degrees from
vertical (a . d < 0.8) succeeded 38-53 % of the time against 53-70 % for the others, while the
ratio models predicted the same success for both (docs/BENCHMARKS.md 11.12).  Measured there:
with the weighted-NRE model ``grasp6_r1`` the prior changes nothing (its tilted grasps went to
objects where a vertical one fails as often); with the success classifier ``grasp6_r3`` it is what
turns the classifier's better discrimination into more successful grasps (+0.23 successes per round).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch.distributions import Distribution

from bayesgrasp.distributions.uniform import log_sphere_area, unit_sphere
from bayesgrasp.distributions.von_mises_fisher import VonMisesFisher
from bayesgrasp.geometry.rotations import quat_xyzw_multiply, quat_xyzw_to_matrix
from bayesgrasp.rng import SeedLike, torch_generator

__all__ = ["ApproachVonMisesFisher", "approach_axis"]


def approach_axis(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """a(q) = R(q) e_z, the approach axis of orientations (*, 4) -> (*, 3) (q normalised first)."""
    return quat_xyzw_to_matrix(quat_xyzw)[..., :, 2]


class ApproachVonMisesFisher(Distribution):
    """Orientations on S^3 whose approach axis is vMF(direction, kappa) on S^2, roll uniform (module docstring).

    Args:
        kappa: concentration > 0 of the approach axis about ``direction``.
        direction: (3,) mean approach direction (normalised; default straight down).
        dtype: of the samples.
    """

    arg_constraints: dict = {}
    support = unit_sphere
    has_rsample = False

    def __init__(self, kappa: float, direction: Sequence[float] = (0.0, 0.0, -1.0), *,
                 dtype: torch.dtype = torch.float64) -> None:
        if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or not (math.isfinite(kappa) and kappa > 0):
            raise ValueError(f"kappa must be a finite number > 0, got {kappa!r}")
        d = torch.tensor([float(v) for v in direction], dtype=torch.float64)
        if d.shape != (3,) or not bool(torch.isfinite(d).all()) or float(d.norm()) < 1e-9:
            raise ValueError(f"direction must be a non-zero 3-vector, got {direction!r}")
        self.kappa = float(kappa)
        self.direction = d / d.norm()
        self.dtype = dtype
        self.axis_law = VonMisesFisher(self.direction, self.kappa)
        # log of the density of a(q) relative to the uniform law on S^2, less kappa a . d:
        # log(4 pi C_3(kappa)) with C_3 = kappa / (4 pi sinh kappa), written stably for large kappa.
        self._log_c = math.log(2.0 * self.kappa) - self.kappa - math.log1p(-math.exp(-2.0 * self.kappa))
        self._log_area = log_sphere_area(3)
        super().__init__(torch.Size(), torch.Size([4]), validate_args=False)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """(*, 4) unit quaternions -> (*,) log density on S^3 (normalised); differentiable in q."""
        a = approach_axis(value)
        return (self.kappa * (a * self.direction.to(a.dtype)).sum(-1) + self._log_c) - self._log_area

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = torch.Size(), generator: SeedLike | None = None) -> torch.Tensor:
        """Exact draws (*sample_shape, 4): the axis from the vMF, a uniform roll, a random sign."""
        if generator is None:
            raise TypeError("sample needs generator (an int seed or torch.Generator); bayesgrasp never uses the global RNG")
        g = torch_generator(generator)
        shape = torch.Size(sample_shape)
        n = math.prod(shape)
        with torch.no_grad():
            a = self.axis_law.sample((n,), generator=g).to(torch.float64)  # (n, 3)
            roll = torch.rand(n, generator=g, dtype=torch.float64) * (2.0 * math.pi)
            sign = torch.where(torch.rand(n, generator=g, dtype=torch.float64) < 0.5, -1.0, 1.0)
            q = _quat_with_approach(a, roll) * sign[:, None]
        return q.to(self.dtype).reshape(*shape, 4)

    def __repr__(self) -> str:
        return f"ApproachVonMisesFisher(kappa={self.kappa}, direction={self.direction.tolist()})"


def _quat_with_approach(a: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (n, 4) with R(q) e_z = a (n, 3) and roll ``roll`` (n,) about it.

    q = q_turn (d0 -> a) * q_flip (e_z -> d0 = -e_z, half a turn about x) * q_roll (about z); the turn
    from -e_z is singular only for a = +e_z (an approach from below), handled by a turn about x.
    """
    n = a.shape[0]
    d0 = torch.tensor([0.0, 0.0, -1.0], dtype=a.dtype)
    axis = torch.linalg.cross(d0.expand(n, 3), a)
    w = 1.0 + (a * d0).sum(-1)
    q_turn = torch.cat([axis, w[:, None]], dim=-1)
    up = w < 1e-9  # a = -d0: half a turn about x
    q_turn = torch.where(up[:, None], torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=a.dtype), q_turn)
    q_turn = q_turn / q_turn.norm(dim=-1, keepdim=True)
    q_flip = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=a.dtype).expand(n, 4)
    q_roll = torch.stack([torch.zeros_like(roll), torch.zeros_like(roll), torch.sin(roll / 2), torch.cos(roll / 2)], dim=-1)
    q = quat_xyzw_multiply(quat_xyzw_multiply(q_turn, q_flip), q_roll)
    return q / q.norm(dim=-1, keepdim=True)
