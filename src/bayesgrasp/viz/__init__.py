"""bayesgrasp.viz: figures of grasp posteriors, scenes and diagnostics (matplotlib, no display).

- ``posterior``: :func:`corner_plot` (position), :func:`orientation_plot`
  (approach direction on a Mollweide map + q components), :func:`angle_plot`
  (4-DoF angle, pi-symmetric), :func:`posterior_figure` (both).
- ``scene``: :func:`scene_figure` (depth / RGB with projected gripper
  schematics and samples), :func:`workspace_figure` (top-down point cloud).
- ``frames``: the numbers behind them (longitude/latitude of directions,
  spherical KDE, gripper segments), drawing nothing.
- ``coverage``: :func:`plot_coverage` (expected-coverage diagnostic).
- ``calibration``: :func:`reliability_figure`, :func:`reliability_comparison`
  (reliability diagrams with the ECE).

Every figure function returns a :class:`matplotlib.figure.Figure` (built
without pyplot) and saves it when given ``path``.
"""

from bayesgrasp.viz.calibration import reliability_comparison, reliability_figure
from bayesgrasp.viz.coverage import plot_coverage
from bayesgrasp.viz.frames import (
    approach_directions,
    canonicalize_quat_xyzw,
    direction_to_lonlat,
    gripper_segments,
    spherical_kde,
)
from bayesgrasp.viz.posterior import (
    angle_plot,
    antipodal_mean_axis,
    corner_plot,
    credible_thresholds,
    orientation_plot,
    posterior_figure,
)
from bayesgrasp.viz.scene import (
    draw_grasps,
    project_grasp_origins,
    project_gripper_segments,
    project_points,
    scene_figure,
    workspace_figure,
)

__all__ = [
    "reliability_comparison",
    "reliability_figure",
    "plot_coverage",
    "approach_directions",
    "canonicalize_quat_xyzw",
    "direction_to_lonlat",
    "gripper_segments",
    "spherical_kde",
    "angle_plot",
    "antipodal_mean_axis",
    "corner_plot",
    "credible_thresholds",
    "orientation_plot",
    "posterior_figure",
    "draw_grasps",
    "project_grasp_origins",
    "project_gripper_segments",
    "project_points",
    "scene_figure",
    "workspace_figure",
]
