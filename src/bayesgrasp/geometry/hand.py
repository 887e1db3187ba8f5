"""The Franka Panda hand's geometry in its grasp frame: the one source of hand numbers.

Pure data (metres), low in the layers so that the prior
(:mod:`bayesgrasp.distributions.occupancy_prior`), the grasp model
(:mod:`bayesgrasp.planning.posterior`), the baselines
(:mod:`bayesgrasp.benchmark.prior_planner`, :mod:`bayesgrasp.benchmark.heuristic`),
the figures (:mod:`bayesgrasp.viz.frames`) and the simulated hand
(:class:`bayesgrasp.sim.gripper.PandaHand`, which is built from these numbers)
agree.  Grasp frame: origin at the palm centre between the finger bases (the
TCP), +z approach, +y closing axis, fingertips at z = +:data:`PANDA_FINGER_DEPTH`.
"""

from __future__ import annotations

__all__ = [
    "PANDA_COLLISION_MARGIN",
    "PANDA_FINGER_BASE_Z",
    "PANDA_FINGER_DEPTH",
    "PANDA_FINGER_HALF_WIDTH",
    "PANDA_FINGER_LENGTH",
    "PANDA_MAX_OPENING",
    "PANDA_PALM_Z",
]

PANDA_MAX_OPENING: float = 0.08
"""Distance between the open fingers' inner faces."""
PANDA_FINGER_DEPTH: float = 0.05
"""Fingertip z in the grasp frame: the distance from the TCP (palm centre) to the
closed fingertip pads along +z (the prior's fingertip offset)."""
PANDA_FINGER_HALF_WIDTH: float = 0.0105
"""Half the finger's width along x (mesh bounds +-0.0105)."""
PANDA_FINGER_BASE_Z: float = 0.0584
"""Finger joint origin above the flange (``pybullet_data`` meshes)."""
PANDA_FINGER_LENGTH: float = 0.0538
"""Finger length (``pybullet_data`` meshes)."""
PANDA_PALM_Z: float = 0.0660
"""Lowest face of the palm (hand mesh max z), flange frame."""
PANDA_COLLISION_MARGIN: float = 0.0011
"""PyBullet's convex hulls of the Panda meshes stand ~1.1 mm proud of the mesh
(measured with ray tests): the pads' collision faces are at +-(0.04 - 0.0011)
when open and a held object of width w reads w + 2.2 mm."""
