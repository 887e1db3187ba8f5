"""The seed's Ch. 8 study: scene-conditioned 6-DoF single-object grasping (``bayesgrasp study ch8``).

Modules: :mod:`.config` (settings, budgets), :mod:`.scene` (one scene, its TSDF, the lift
test), :mod:`.data` (training shards), :mod:`.training` (the ratio ensemble),
:mod:`.evaluate` (MAP, MLE and a prior sample, attempts), :mod:`.report` (the table),
:mod:`.pipeline` (:func:`run_ch8`, resumable).  The prior, the optimiser and the
shipped planner are :mod:`bayesgrasp.planning.scene6`; the network :mod:`bayesgrasp.nre.scene6`.
"""

from bayesgrasp.experiments.ch8.config import BUDGETS, Ch8Config, budget_config
from bayesgrasp.experiments.ch8.pipeline import STAGES, export_planner, load_ensemble, run_ch8

__all__ = ["BUDGETS", "Ch8Config", "budget_config", "STAGES", "export_planner", "load_ensemble", "run_ch8"]
