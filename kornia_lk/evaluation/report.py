"""Tables of basin studies (the JSON documents of :func:`~kornia_lk.evaluation.study.basin_study`).

Levels of different pyramids are compared at equal resolution, as the paper does: a level's resolution group is
its stride rounded to a power of two, so the RGB and SIFT levels of stride 4 sit next to VGG-16's ``relu3_1`` to
``relu3_3``. Within a method, levels are matched across pairs and studies by their 0-based index (finest first) and
shown by the name they have in the first record (``relu4_3``, ``level0``; a benchmark whose level names hold the
image size, such as ECC's ``224x224``, keeps one row per level); the whole coarse-to-fine schedule is the row named
``whole``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["level_group", "mean_areas", "study_markdown", "study_methods"]


def level_group(entry: Mapping[str, Any]) -> int:
    """Resolution group of a level entry: ``log2`` of its largest stride, rounded (0 is full resolution)."""
    return round(math.log2(max(max(entry["stride"]), 1e-9)))


def study_methods(document: Mapping[str, Any], methods: Sequence[str] | None = None) -> list[str]:
    """``methods`` if given, else every method of the document's pairs in the order they first appear."""
    if methods is not None:
        return list(methods)
    found: list[str] = []
    for record in document["pairs"].values():
        found += [method for method in record if method not in found]
    return found


def _runs(result: Mapping[str, Any]) -> list[tuple[int | None, Mapping[str, Any]]]:
    """A method's record as ``(level, entry)``: the levels (0-based, finest first), then ``whole`` (``None``)."""
    runs: list[tuple[int | None, Mapping[str, Any]]] = list(enumerate(result["levels"]))
    if "whole" in result:
        runs.append((None, {"name": "whole", "stride": None, **result["whole"]}))
    return runs


def mean_areas(document: Mapping[str, Any], same_frame: bool = False) -> list[dict[str, Any]]:
    """Mean basin area per method and level over the study's pairs.

    Args:
        document: a basin study document.
        same_frame: average over the pairs whose template and reference are the same frame (controls) instead
            of the pairs of different frames.

    Returns:
        One row per method (sorted by name) and level (finest first, then ``whole``): ``method``, ``level``
        (0-based index, ``None`` for ``whole``), ``name`` (the level's name in the first pair that has it,
        ``"whole"`` for the coarse-to-fine schedule), ``stride``, ``group`` (:func:`level_group`; ``None`` for
        ``whole``), ``mean``, ``min``, ``max`` and ``pairs``.
    """
    collected: dict[tuple[str, int | None], dict[str, Any]] = {}
    for pair, record in document["pairs"].items():
        template, reference = pair.split("->")
        if (template == reference) != same_frame:
            continue
        for method, result in record.items():
            for level, entry in _runs(result):
                row = collected.setdefault(
                    (method, level),
                    {"method": method, "name": entry["name"], "level": level, "stride": entry["stride"], "areas": []},
                )
                row["areas"].append(entry["area"])
    rows = []
    for row in sorted(collected.values(), key=lambda row: (row["method"], _position(row))):
        areas = row.pop("areas")
        group = None if row["level"] is None else level_group(row)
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

    Rows are method and level (finest first); the ``whole`` row is the coarse-to-fine schedule.
    """
    names = list(documents)
    tables = {name: {(r["method"], r["level"]): r for r in mean_areas(doc)} for name, doc in documents.items()}
    rows: dict[tuple[str, int | None], dict[str, Any]] = {}
    for table in tables.values():
        rows |= {key: row for key, row in table.items() if key not in rows}
    order = study_methods(next(iter(documents.values())), methods)
    order += sorted({method for method, _ in rows} - set(order))
    lines = [
        "| method | level | stride | " + " | ".join(names) + " | mean |",
        "|---|---|---|" + "---|" * (len(names) + 1),
    ]
    for method in order:
        keys = sorted((key for key in rows if key[0] == method), key=lambda key: _position(rows[key]))
        for key in keys:
            row = rows[key]
            values = [tables[name][key]["mean"] if key in tables[name] else None for name in names]
            present = [v for v in values if v is not None]
            stride = "-" if row["level"] is None else f"{max(row['stride']):g}"
            cells = [f"{v:.2f}" if v is not None else "" for v in values]
            mean = f"{sum(present) / len(present):.2f}" if present else ""
            lines.append(f"| {method} | {row['name']} | {stride} | " + " | ".join(cells) + f" | {mean} |")
    return "\n".join(lines)


def _position(row: Mapping[str, Any]) -> float:
    """Sort key of a table row: its level index, the whole schedule last."""
    return math.inf if row["level"] is None else row["level"]
