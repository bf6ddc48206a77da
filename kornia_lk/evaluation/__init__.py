"""Evaluation tools: cost landscapes and convergence basins over a grid of warp parameters, basin studies over
frame pairs, their tables and their plots."""

from __future__ import annotations

from kornia_lk.evaluation.basin import ConvergenceBasin, check_basin_settings, convergence_basin
from kornia_lk.evaluation.landscape import CostLandscape, axis_labels, cost_landscape, grid_values, parameter_grid
from kornia_lk.evaluation.plots import METHOD_COLOURS, plot_basin, plot_basin_study, plot_landscape, save_figure
from kornia_lk.evaluation.report import level_group, mean_areas, study_markdown, study_methods
from kornia_lk.evaluation.study import basin_record, basin_study, blurred_pairs, study_pyramids

__all__ = [
    "METHOD_COLOURS",
    "ConvergenceBasin",
    "CostLandscape",
    "axis_labels",
    "basin_record",
    "basin_study",
    "blurred_pairs",
    "check_basin_settings",
    "convergence_basin",
    "cost_landscape",
    "grid_values",
    "level_group",
    "mean_areas",
    "parameter_grid",
    "plot_basin",
    "plot_basin_study",
    "plot_landscape",
    "save_figure",
    "study_markdown",
    "study_methods",
    "study_pyramids",
]
