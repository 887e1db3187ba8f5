"""bayesgrasp: grasp planning by Bayesian inference through physics simulation.

A grasp pose h lives on a product manifold (R^3 x S^3 for 6-DoF, R^3 x S^1 for
top-down grasps).  A simulator defines the likelihood of a successful lift;
neural ratio estimators learn r(S | h, obs) from simulated data; a posterior is
a prior plus that ratio; MAP, geodesic HMC and the benchmark consume it.

Subpackages mirror the method: ``geometry`` (manifolds, rotations),
``distributions`` (priors), ``nre`` (estimators, losses, training),
``inference`` (posterior, MAP, HMC, diagnostics), ``sim``, ``data``,
``perception``, ``planning``, ``benchmark``, ``viz`` and ``cli``.

The library never prints; the command line shows progress.
"""

__version__ = "0.1.0"
