"""Figures and tables of basin studies (the JSON documents of :func:`~kornia_lk.evaluation.study.basin_study`).

Levels of different pyramids are compared at equal resolution, as the paper does: a level's resolution group is
its stride rounded to a power of two, so the RGB and SIFT levels of stride 4 sit next to VGG-16's ``relu3_1`` to
``relu3_3``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["METHOD_COLOURS", "level_group", "mean_areas", "plot_basin_study", "study_markdown"]

#: Bar colours per method: RGB red, SIFT green, CONV (VGG-16) blue, as in the paper.
METHOD_COLOURS = {"rgb": "tab:red", "gray": "tab:orange", "sift": "tab:green", "vgg16": "tab:blue", "ecc": "tab:purple"}


def level_group(entry: Mapping[str, Any]) -> int:
    """Resolution group of a level entry: ``log2`` of its largest stride, rounded (0 is full resolution)."""
    return round(math.log2(max(max(entry["stride"]), 1e-9)))


def _frames(pairs: Sequence[str]) -> tuple[list[str], list[str]]:
    templates, references = [], []
    for pair in pairs:
        template, reference = pair.split("->")
        templates += [template] if template not in templates else []
        references += [reference] if reference not in references else []
    return templates, references


def _methods(document: Mapping[str, Any], methods: Sequence[str] | None) -> list[str]:
    if methods is not None:
        return list(methods)
    found: list[str] = []
    for record in document["pairs"].values():
        found += [method for method in record if method not in found]
    return found


def _draw_pair(axis: Any, record: Mapping[str, Any], methods: Sequence[str], size: int | None) -> None:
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
        labels.append(str(round(size / 2**group)) if size else f"1/{2**group}")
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
    document's settings hold ``size``), finest left; ``c2f`` is the whole coarse-to-fine schedule.

    Args:
        document: a basin study document (``{"pairs": {"t->r": {method: record}}, "settings": ...}``); records of
            other tools in the same layout (e.g. an ECC benchmark's) may be merged into its pairs.
        path: where to save the figure (PNG, PDF, ...); ``None`` only returns it.
        methods: methods to draw, in order; default all found.
        title: figure title.
        labels: frame name -> label for the panel titles (e.g. the lighting of each frame).

    Returns:
        The matplotlib figure.
    """
    from kornia_lk.evaluation.plots import _pyplot

    plt = _pyplot()
    pairs = list(document["pairs"])
    if not pairs:
        raise ValueError("document holds no pairs")
    methods = _methods(document, methods)
    templates, references = _frames(pairs)
    rows, cols = len(templates), len(references)
    size = document.get("settings", {}).get("size")
    size = int(size) if isinstance(size, (int, float)) else None
    figure, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.3 * rows), squeeze=False, sharey=True)
    for axis in axes.flat:
        axis.set_visible(False)
    for pair in pairs:
        template, reference = pair.split("->")
        axis = axes[templates.index(template)][references.index(reference)]
        axis.set_visible(True)
        _draw_pair(axis, document["pairs"][pair], methods, size)
        names = (labels.get(template, template), labels.get(reference, reference)) if labels else (template, reference)
        axis.set_title(" -> ".join(names), fontsize=8)
    for row in axes:
        row[0].set_ylabel("basin area", fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, color=METHOD_COLOURS.get(m, "tab:gray")) for m in methods]
    figure.legend(handles, methods, loc="upper right", fontsize=8, ncol=len(methods))
    if title:
        figure.suptitle(title, fontsize=10, x=0.02, ha="left")
    figure.tight_layout(rect=(0, 0, 1, 0.95))
    if path is not None:
        figure.savefig(path, dpi=110)
    return figure


def mean_areas(document: Mapping[str, Any], same_frame: bool = False) -> list[dict[str, Any]]:
    """Mean basin area per method and level over the study's pairs.

    Args:
        document: a basin study document.
        same_frame: average over the pairs whose template and reference are the same frame (controls) instead
            of the pairs of different frames.

    Returns:
        One row per method and level (and ``"whole"``): ``method``, ``level`` (1 is the finest), ``name``,
        ``stride``, ``group``, ``mean``, ``min``, ``max``, ``pairs``.
    """
    collected: dict[tuple[str, int], dict[str, Any]] = {}
    for pair, record in document["pairs"].items():
        template, reference = pair.split("->")
        if (template == reference) != same_frame:
            continue
        for method, result in record.items():
            entries = list(result["levels"]) + (
                [{"level": 0, "name": "whole", "stride": [0, 0], **result["whole"]}] if "whole" in result else []
            )
            for entry in entries:
                key = (method, entry["level"])
                row = collected.setdefault(
                    key,
                    {
                        "method": method,
                        "level": entry["level"],
                        "name": entry["name"],
                        "stride": entry["stride"],
                        "areas": [],
                    },
                )
                row["areas"].append(entry["area"])
    rows = []
    for (_, level), row in sorted(collected.items(), key=lambda item: (item[0][0], item[0][1] or 1e9)):
        areas = row.pop("areas")
        group = None if level == 0 else level_group(row)
        rows.append(
            {
                **row,
                "group": group,
                "mean": sum(areas) / len(areas),
                "min": min(areas),
                "max": max(areas),
                "pairs": len(areas),
            }
        )
    return rows


def study_markdown(documents: Mapping[str, Mapping[str, Any]], methods: Sequence[str] | None = None) -> str:
    """A markdown table of mean basin areas over the pairs of different frames, one column per study.

    Rows are method and level, grouped by resolution; the ``whole`` row is the coarse-to-fine schedule.
    """
    names = list(documents)
    tables = {name: {(r["method"], r["level"]): r for r in mean_areas(doc)} for name, doc in documents.items()}
    keys: list[tuple[str, int]] = []
    for table in tables.values():
        keys += [key for key in table if key not in keys]
    order = _methods(next(iter(documents.values())), methods) if methods is None else list(methods)
    order += sorted({key[0] for key in keys} - set(order))
    lines = [
        "| method | level | stride | " + " | ".join(names) + " | mean |",
        "|---|---|---|" + "---|" * (len(names) + 1),
    ]
    for method in order:
        method_keys = sorted((k for k in keys if k[0] == method), key=lambda k: k[1] or 1e9)
        for key in method_keys:
            row = next(table[key] for table in tables.values() if key in table)
            values = [tables[name][key]["mean"] if key in tables[name] else None for name in names]
            present = [v for v in values if v is not None]
            stride = "-" if key[1] == 0 else f"{max(row['stride']):g}"
            cells = [f"{v:.2f}" if v is not None else "" for v in values]
            mean = f"{sum(present) / len(present):.2f}" if present else ""
            lines.append(f"| {method} | {row['name']} | {stride} | " + " | ".join(cells) + f" | {mean} |")
    return "\n".join(lines)
