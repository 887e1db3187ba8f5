"""bayesgrasp.benchmark: the clutter-removal benchmark (planner interface, baselines, metrics).

- :mod:`~bayesgrasp.benchmark.planner`: ``PlannerOutput`` and the planner interface (any
  callable observation -> ranked grasps; the one ``Observation`` and ``Grasp`` types of
  :mod:`bayesgrasp.planning` re-exported; ``SimulatorState`` only for ``privileged`` planners);
- :mod:`~bayesgrasp.benchmark.vgn`: VGN re-implemented, loading the public weights
  from ``../shared/baselines`` at run time;
- :mod:`~bayesgrasp.benchmark.heuristic`: the surface-normal antipodal heuristic;
- :mod:`~bayesgrasp.benchmark.metrics`: per-grasp / per-round CSV logs, GSR, DR;
- :mod:`~bayesgrasp.benchmark.rounds`: the round loop on seeded packed / pile scenes.
"""

from bayesgrasp.benchmark.heuristic import AntipodalHeuristicPlanner, HandGeometry, antipodal_grasps
from bayesgrasp.benchmark.metrics import (
    GraspRecord,
    PlannerSummary,
    RoundRecord,
    SeedMetrics,
    markdown_table,
    read_grasp_log,
    read_round_log,
    seed_metrics,
    summarize,
)
from bayesgrasp.benchmark.planner import Grasp, Observation, Planner, PlannerOutput, planner_name, run_planner
from bayesgrasp.benchmark.rounds import RoundConfig, run_benchmark, run_round, scene_seed
from bayesgrasp.benchmark.vgn import VGNNet, VGNPlanner, default_weights_path, load_vgn_weights, vgn_postprocess

__all__ = [
    "AntipodalHeuristicPlanner", "HandGeometry", "antipodal_grasps",
    "GraspRecord", "PlannerSummary", "RoundRecord", "SeedMetrics", "markdown_table",
    "read_grasp_log", "read_round_log", "seed_metrics", "summarize",
    "Grasp", "Observation", "Planner", "PlannerOutput", "planner_name", "run_planner",
    "RoundConfig", "run_benchmark", "run_round", "scene_seed",
    "VGNNet", "VGNPlanner", "default_weights_path", "load_vgn_weights", "vgn_postprocess",
]
