"""The seed's Ch. 7 study: multi-fingered grasping from a depth image (``bayesgrasp study ch7``).

Modules: :mod:`.config` (settings, budgets), :mod:`.prior` (p(h)), :mod:`.scene`
(one scene, its observation, the lift test), :mod:`.data` (training shards),
:mod:`.training` (the factorised ratio), :mod:`.strategies` (Table 1's rows),
:mod:`.evaluate` (attempts), :mod:`.report` (the table), :mod:`.pipeline`
(:func:`run_ch7`, resumable).
"""

from bayesgrasp.experiments.ch7.config import BUDGETS, Ch7Config, budget_config
from bayesgrasp.experiments.ch7.pipeline import STAGES, export_planner, load_models, run_ch7

__all__ = ["BUDGETS", "Ch7Config", "budget_config", "STAGES", "export_planner", "load_models", "run_ch7"]
