"""Evaluation tools: cost landscapes and convergence basins over a grid of warp parameters, and their plots."""

from __future__ import annotations

from kornia_lk.evaluation.basin import ConvergenceBasin, convergence_basin
from kornia_lk.evaluation.landscape import CostLandscape, axis_labels, cost_landscape, grid_values, parameter_grid
from kornia_lk.evaluation.plots import plot_basin, plot_landscape

__all__ = [
    "ConvergenceBasin",
    "CostLandscape",
    "axis_labels",
    "convergence_basin",
    "cost_landscape",
    "grid_values",
    "parameter_grid",
    "plot_basin",
    "plot_landscape",
]
