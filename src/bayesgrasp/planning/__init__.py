"""bayesgrasp.planning: from an observation to ranked grasps by Bayesian inference.

- :class:`Observation`: depth image(s) + K + T_world_camera (+ T_world_workspace).
- :class:`GraspModel`: occupancy network + grasp ratio ensemble + prior settings.
- :class:`GraspPosterior`: p(h | S = 1, o = 1, P) ~ r(S = 1 | h, o, P) p(h | o = 1, P)
  for one observation (encoded once).
- :class:`Grasp`: a grasp pose ``T_world_grasp`` with its width, score and probabilities (the one grasp type).
- :func:`plan`: MAP by the seed's Ch. 10 recipe, ranked alternatives, posterior samples;
  ``plan(..., amortised=head)``: amortised MAP (:class:`AmortisedHead`, :func:`plan_amortised`).
"""

from bayesgrasp.planning.amortised import AmortisedHead, AmortisedModelMismatchError
from bayesgrasp.planning.grasp import Grasp
from bayesgrasp.planning.observation import EmptyObservationError, Observation
from bayesgrasp.planning.planner import (
    GraspPlan,
    grasp_pose_workspace,
    plan,
    plan_amortised,
    plan_posterior,
)
from bayesgrasp.planning.posterior import (
    GraspModel,
    GraspPosterior,
    SuccessRateEstimate,
)

__all__ = [
    "AmortisedHead",
    "AmortisedModelMismatchError",
    "EmptyObservationError",
    "Grasp",
    "GraspModel",
    "GraspPlan",
    "GraspPosterior",
    "Observation",
    "SuccessRateEstimate",
    "grasp_pose_workspace",
    "plan",
    "plan_amortised",
    "plan_posterior",
]
