"""Matplotlib figures of cost landscapes and convergence basins (matplotlib is imported only when called)."""

from __future__ import annotations

import math
import os
import sys
from typing import Any

from kornia_lk.evaluation.basin import ConvergenceBasin
from kornia_lk.evaluation.landscape import CostLandscape

__all__ = ["plot_basin", "plot_landscape"]


def _pyplot() -> Any:
    """``matplotlib.pyplot``, selecting the non-interactive Agg backend only when no backend was chosen."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
        chosen = getattr(matplotlib.rcParams, "_get_backend_or_none", lambda: None)()
        if chosen is None:
            matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_landscape(landscape: CostLandscape, level: int = 0, ax: Any = None, kind: str = "heatmap") -> Any:
    """Draw one level of a cost landscape.

    Args:
        landscape: the :class:`~kornia_lk.evaluation.CostLandscape`.
        level: level index (0-based, finest first).
        ax: matplotlib axes to draw in (3-D axes for ``"surface"``); ``None`` makes a new figure.
        kind: ``"heatmap"`` (cost image with the grid centre marked) or ``"surface"`` (3-D surface).

    Returns:
        The axes drawn in (its figure is ``ax.figure``).
    """
    if kind not in ("heatmap", "surface"):
        raise ValueError(f"kind must be 'heatmap' or 'surface', got {kind!r}")
    if not 0 <= level < landscape.costs.shape[0]:
        raise ValueError(f"level must be in [0, {landscape.costs.shape[0]}), got {level}")
    plt = _pyplot()
    costs = landscape.costs[level].detach().cpu().double().numpy().T  # rows: axis b, columns: axis a
    a = landscape.values[0].detach().cpu().double().numpy()
    b = landscape.values[1].detach().cpu().double().numpy()
    title = f"cost, {landscape.names[level]} (stride {landscape.strides[level][0]:g})"
    if kind == "heatmap":
        if ax is None:
            _, ax = plt.subplots(figsize=(4.5, 4))
        image = ax.pcolormesh(a, b, costs, shading="nearest", cmap="viridis")
        ax.figure.colorbar(image, ax=ax)
        ax.plot([0.0], [0.0], marker="+", color="w", markersize=10)
        ax.set_aspect("equal")
    else:
        if ax is None:
            fig = plt.figure(figsize=(5, 4))
            ax = fig.add_subplot(projection="3d")
        if not hasattr(ax, "plot_surface"):
            raise ValueError("kind='surface' needs 3-D axes (add_subplot(projection='3d'))")
        import numpy as np

        grid_a, grid_b = np.meshgrid(a, b)
        ax.plot_surface(grid_a, grid_b, costs, cmap="viridis", linewidth=0)
        ax.set_zlabel("cost")
    ax.set_xlabel(f"{landscape.labels[0]} offset")
    ax.set_ylabel(f"{landscape.labels[1]} offset")
    ax.set_title(title)
    return ax


def plot_basin(basin: ConvergenceBasin, ax: Any = None, whole: bool = True) -> Any:
    """Small multiples of the success masks: one panel per level that ran alone, then the whole schedule.

    Args:
        basin: the :class:`~kornia_lk.evaluation.ConvergenceBasin`.
        ax: ``None`` (a new figure) or a sequence of at least as many axes as panels.
        whole: add the coarse-to-fine panel where it was run.

    Returns:
        The figure.
    """
    plt = _pyplot()
    panels = [(basin.success[level], basin.area[level], basin.names[level]) for level in basin.levels]
    if whole and basin.whole_success is not None:
        panels.append((basin.whole_success, basin.whole_area, "whole"))
    if not panels:
        raise ValueError("the basin holds no runs to plot")
    if ax is None:
        columns = min(len(panels), 4)
        rows = math.ceil(len(panels) / columns)
        fig, axes = plt.subplots(rows, columns, figsize=(2.6 * columns, 2.6 * rows), squeeze=False)
        axes = list(axes.ravel())
        for extra in axes[len(panels) :]:
            extra.set_visible(False)
    else:
        axes = list(ax) if not hasattr(ax, "imshow") else [ax]
        if len(axes) < len(panels):
            raise ValueError(f"{len(panels)} panels need as many axes, got {len(axes)}")
        fig = axes[0].figure
    a = basin.values[0].detach().cpu().double().numpy()
    b = basin.values[1].detach().cpu().double().numpy()
    for axis, (mask, area, name) in zip(axes, panels, strict=False):
        axis.pcolormesh(a, b, mask.detach().cpu().double().numpy().T, shading="nearest", cmap="Greens", vmin=0, vmax=1)
        axis.plot([0.0], [0.0], marker="+", color="r", markersize=8)
        axis.set_title(f"{name}: {100 * float(area):.0f}%", fontsize=9)
        axis.set_aspect("equal")
        axis.set_xlabel(basin.labels[0], fontsize=8)
        axis.set_ylabel(basin.labels[1], fontsize=8)
        axis.tick_params(labelsize=7)
    fig.suptitle(f"convergence basin (error < {basin.threshold:g})", fontsize=10)
    fig.tight_layout()
    return fig
