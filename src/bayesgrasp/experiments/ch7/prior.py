"""The Ch. 7 prior p(h) = U_box(x) p(q) U(g) and its support, from :mod:`bayesgrasp.planning.multifinger`
(the planner and the study use one prior)."""

from bayesgrasp.planning.multifinger import PriorSupport, join_hand, pose_prior, sample_hands

__all__ = ["pose_prior", "PriorSupport", "sample_hands", "join_hand"]
