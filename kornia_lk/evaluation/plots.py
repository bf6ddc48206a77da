"""Matplotlib figures of cost landscapes, convergence basins and basin studies (matplotlib is imported only when
a figure is drawn).

Titles that carry file names are fitted to the width they are drawn in (:func:`wrap_title`: wrapped, and long
names shortened in the middle), and the study figure is laid out by matplotlib's constrained layout, so a title
never runs off the figure or over a neighbouring panel.
"""

from __future__ import annotations

import io
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from kornia_lk.evaluation.basin import ConvergenceBasin
from kornia_lk.evaluation.landscape import CostLandscape
from kornia_lk.evaluation.report import level_group, study_methods
from kornia_lk.io import write_atomic

__all__ = ["METHOD_COLOURS", "plot_basin", "plot_basin_study", "plot_landscape", "save_figure", "wrap_title"]

#: Bar colours per method: RGB red, SIFT green, CONV (VGG-16) blue, as in the paper.
METHOD_COLOURS = {"rgb": "tab:red", "gray": "tab:orange", "sift": "tab:green", "vgg16": "tab:blue", "ecc": "tab:purple"}


def _pyplot() -> Any:
    """``matplotlib.pyplot``, selecting the non-interactive Agg backend only when no backend was chosen."""
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
        chosen = getattr(matplotlib.rcParams, "_get_backend_or_none", lambda: None)()
        if chosen is None:
            matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: The mean width of a character of matplotlib's default font (DejaVu Sans) in ems, rounded up so that estimated
#: lines come out short rather than long.
_EM_PER_CHARACTER = 0.62


def _shorten(text: str, limit: int) -> str:
    """``text``, or its start and end around an ellipsis when it is longer than ``limit`` characters (file names of
    one sequence often differ only at the end)."""
    if len(text) <= limit:
        return text
    head = (limit - 1) // 2
    return text[:head] + "\u2026" + text[len(text) - (limit - 1 - head) :]


def _wrap(text: str, columns: int) -> list[str]:
    """``text`` in lines of at most ``columns`` characters, broken after spaces and the separators of file names
    (``/ _ -``, and ``.`` but not before a digit) where it can be, inside a name longer than a line where it must."""
    lines, line = [], ""
    for piece in re.split(r"(?<=[ /\\_-])|(?<=\.)(?!\d)", text):  # not inside a number such as 0.001
        if len((line + piece).rstrip()) <= columns:
            line += piece
            continue
        if line.strip():
            lines.append(line.rstrip())
        line = piece.lstrip()
        while len(line.rstrip()) > columns:
            lines.append(line[:columns])
            line = line[columns:]
    if line.strip():
        lines.append(line.rstrip())
    return lines


def wrap_title(
    parts: str | Sequence[str], width: float, fontsize: float, max_lines: int = 3, separator: str = " -> "
) -> str:
    """A title that fits ``width`` inches at ``fontsize`` points in at most ``max_lines`` lines.

    The text is wrapped after spaces and the separators of file names (``/ _ - .``, not inside a number), a name
    longer than a line broken inside; when it still needs more lines,
    each part is shortened in the middle (``start…end``) until it fits, so that both names of a pair stay
    readable.

    Args:
        parts: the title, or the names it joins with ``separator`` (each shortened on its own).
        width: the width available, in inches (e.g. a panel's width).
        fontsize: the title's font size in points.
        max_lines: the most lines the title may take.
        separator: what joins ``parts``.

    Returns:
        The title, its lines separated by newlines.

    Example:
        >>> print(wrap_title("frames from ../shared/data/webcam/courbevoie, 224x224", width=2.0, fontsize=8))
        frames from ../shared/data/
        webcam/courbevoie, 224x224
        >>> print(wrap_title(["webcam_" + "x" * 60 + "_day", "webcam_night"], width=2.0, fontsize=8, max_lines=2))
        webcam_xxxxxxxx…xxxxxxxxxxxx_
        day -> webcam_night
    """
    if width <= 0 or fontsize <= 0 or max_lines < 1:
        raise ValueError(f"width, fontsize and max_lines must be positive, got {width}, {fontsize}, {max_lines}")
    names = [parts] if isinstance(parts, str) else [str(part) for part in parts]
    columns = max(8, int(width * 72.0 / (fontsize * _EM_PER_CHARACTER)))
    limit = max([len(name) for name in names] + [1])
    while True:
        lines = _wrap(separator.join(_shorten(name, limit) for name in names), columns)
        if len(lines) <= max_lines or limit <= 5:
            return "\n".join(lines[:max_lines])
        limit = max(5, min(limit - 1, int(limit * 0.9)))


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


def _frames(pairs: Sequence[str]) -> tuple[list[str], list[str]]:
    templates, references = [], []
    for pair in pairs:
        template, reference = pair.split("->")
        templates += [template] if template not in templates else []
        references += [reference] if reference not in references else []
    return templates, references


def _image_width(size: Any) -> int | None:
    """The frames' width from a study's ``size`` setting: ``[height, width]``, an int (square frames, as older
    documents record it) or ``"HxW"``; ``None`` when it is none of these."""
    if isinstance(size, (int, float)) and not isinstance(size, bool):
        return int(size)
    if isinstance(size, (list, tuple)) and len(size) == 2:
        return int(size[1])
    if isinstance(size, str) and size.count("x") == 1 and size.replace("x", "").isdigit():
        return int(size.split("x")[1])
    return None


def _draw_pair(axis: Any, record: Mapping[str, Any], methods: Sequence[str], width: int | None) -> None:
    """Bars of one pair: resolution groups left to right (finest first), then the whole schedule."""
    groups = sorted(
        {level_group(entry) for method in methods if method in record for entry in record[method]["levels"]}
    )
    x, ticks, labels = 0.0, [], []
    for group in groups:
        start = x
        for method in methods:
            for entry in (e for e in record.get(method, {}).get("levels", []) if level_group(e) == group):
                axis.bar(x, entry["area"], width=0.9, color=METHOD_COLOURS.get(method, "tab:gray"))
                x += 1
        ticks.append((start + x - 1) / 2)
        labels.append(str(round(width / 2**group)) if width else f"1/{2**group}")
        x += 1
    start = x
    for method in methods:
        if "whole" in record.get(method, {}):
            axis.bar(x, record[method]["whole"]["area"], width=0.9, color=METHOD_COLOURS.get(method, "tab:gray"))
            x += 1
    ticks.append((start + x - 1) / 2)
    labels.append("c2f")
    axis.set_xticks(ticks, labels, fontsize=7)
    axis.set_ylim(0, 1.02)
    axis.tick_params(axis="y", labelsize=7)


def plot_basin_study(
    document: Mapping[str, Any],
    path: str | Path | None = None,
    methods: Sequence[str] | None = None,
    title: str | None = None,
    labels: Mapping[str, str] | None = None,
) -> Any:
    """The paper's figure: per ordered pair, per level, one bar per method (basin area as a fraction of the grid).

    Pairs are laid out as a grid, template frames down, reference frames across (cells of pairs not in the study
    stay empty). Within a pair, levels are grouped by resolution (label: level width in pixels when the
    document's settings hold the frames' ``size``), finest left; ``c2f`` is the whole coarse-to-fine schedule.

    Args:
        document: a basin study document (``{"pairs": {"t->r": {method: record}}, "settings": ...}``); records of
            other tools in the same layout (e.g. an ECC benchmark's) may be merged into its pairs.
        path: where to save the figure (PNG, PDF, ...; atomically, :func:`save_figure`); ``None`` only returns it.
        methods: methods to draw, in order; default all found.
        title: figure title.
        labels: frame name -> label for the panel titles (e.g. the lighting of each frame).

    Returns:
        The matplotlib figure.
    """
    plt = _pyplot()
    pairs = list(document["pairs"])
    if not pairs:
        raise ValueError("document holds no pairs")
    methods = study_methods(document, methods)
    templates, references = _frames(pairs)
    rows, cols = len(templates), len(references)
    width = _image_width(document.get("settings", {}).get("size"))
    panel = (3.4, 2.3)  # inches per pair
    figure, axes = plt.subplots(
        rows, cols, figsize=(panel[0] * cols, panel[1] * rows), squeeze=False, sharey=True, layout="constrained"
    )
    for axis in axes.flat:
        axis.set_visible(False)
    for pair in pairs:
        template, reference = pair.split("->")
        axis = axes[templates.index(template)][references.index(reference)]
        axis.set_visible(True)
        _draw_pair(axis, document["pairs"][pair], methods, width)
        names = (labels.get(template, template), labels.get(reference, reference)) if labels else (template, reference)
        axis.set_title(wrap_title(names, 0.85 * panel[0], 8), fontsize=8)
    for row in axes:
        row[0].set_ylabel("basin area", fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=METHOD_COLOURS.get(m, "tab:gray")) for m in methods]
    figure.legend(handles, methods, loc="outside lower center", fontsize=8, ncol=len(methods))
    if title:
        figure.suptitle(wrap_title(title, 0.95 * figure.get_figwidth(), 10), fontsize=10)
    if path is not None:
        save_figure(figure, path, dpi=110)
    return figure


def save_figure(figure: Any, path: str | Path, **savefig_options: Any) -> None:
    """Save a matplotlib figure atomically (:func:`kornia_lk.io.write_atomic`): it is drawn to memory in the format
    of ``path``'s extension (PNG, PDF, SVG, ...), then written, so an interruption leaves the whole file or none.

    Raises:
        ValueError: matplotlib knows no format for the extension.
        OSError: the file cannot be written.
    """
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in figure.canvas.get_supported_filetypes():
        supported = ", ".join(sorted(figure.canvas.get_supported_filetypes()))
        raise ValueError(
            f"path {path}: unknown figure format {kind or '(no extension)'!r}; expected one of {supported}"
        )
    buffer = io.BytesIO()
    figure.savefig(buffer, format=kind, **savefig_options)
    write_atomic(path, buffer.getvalue())
