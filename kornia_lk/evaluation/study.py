"""Basin studies over frame pairs: every ordered pair, every pyramid, per level and coarse to fine, saved as JSON."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from itertools import permutations
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kornia_lk.evaluation.basin import ConvergenceBasin, convergence_basin
from kornia_lk.lk import LucasKanade
from kornia_lk.warps import Warp

__all__ = ["basin_record", "basin_study", "write_json_atomic"]


def write_json_atomic(path: str | Path, document: Any) -> None:
    """Write JSON to ``path`` through a temporary file and a rename, so an interrupted run leaves no half file."""
    path = Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "w") as stream:
            json.dump(document, stream, indent=1)
            stream.write("\n")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _entries(success: Tensor, area: Tensor, names: Sequence[str], strides: Sequence, rows: Sequence[int]) -> list:
    return [
        {
            "level": index + 1,
            "name": names[index],
            "stride": list(strides[index]),
            "area": float(area[index]),
            "success": success[index].tolist(),
        }
        for index in rows
    ]


def basin_record(basin: ConvergenceBasin) -> dict[str, Any]:
    """The JSON form of a basin: ``levels`` (``level`` 1 is the finest) and ``whole``.

    Each entry holds ``level``, ``name``, ``stride``, ``area`` (fraction of grid points that converged) and
    ``success`` (the 2-D boolean grid, rows along the first axis).
    """
    record: dict[str, Any] = {
        "levels": _entries(basin.success, basin.area, basin.names, basin.strides, list(basin.levels)),
        "values": [v.tolist() for v in basin.values],
        "axes": list(basin.axes),
        "threshold": basin.threshold,
    }
    if basin.whole_success is not None:
        record["whole"] = {"area": float(basin.whole_area), "success": basin.whole_success.tolist()}
    return record


def basin_study(
    frames: Mapping[str, Tensor],
    pyramids: Mapping[str, Callable[[Tensor], Sequence]],
    warp: Warp,
    truth: Tensor,
    out: str | Path,
    progress: Callable[[str], None] | None = None,
    **basin_options,
) -> dict[str, Any]:
    """Convergence basins of every ordered pair of ``frames`` (template, reference) for every pyramid.

    The JSON document ``out/basins.json`` is rewritten atomically after every pair and method, so an interrupted
    study keeps what it finished and never leaves a half-written file.

    Args:
        frames: name -> ``(1, 3, H, W)`` image in ``[0, 1]``, all the same size.
        pyramids: method name -> pyramid module.
        warp: the warp model (e.g. :class:`~kornia_lk.warps.Rotation`).
        truth: ``(P,)`` ground-truth parameters of every pair (identity for a static camera).
        out: output folder (created).
        progress: called with a label before each pair and method.
        **basin_options: :func:`~kornia_lk.evaluation.convergence_basin` options (``values``, ``range``, ``n``,
            ``iterations``, ``threshold``, ``axes``, ...).

    Returns:
        ``{"pairs": {"template->reference": {method: basin_record}}, "settings": ...}``.
    """
    if len(frames) < 2:
        raise ValueError(f"frames must hold at least two images, got {len(frames)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        key: (value if isinstance(value, (int, float, str)) else str(value)) for key, value in basin_options.items()
    }
    document: dict[str, Any] = {"settings": {**settings, "warp": warp.name}, "pairs": {}}
    with torch.no_grad():
        for method, pyramid in pyramids.items():
            lk = LucasKanade(warp, pyramid=pyramid)
            levels = {name: lk.levels(image) for name, image in frames.items()}
            for template, reference in permutations(frames, 2):
                pair = f"{template}->{reference}"
                if progress is not None:
                    progress(f"{pair} {method}")
                basin = convergence_basin(levels[template], levels[reference], warp, truth, **basin_options)
                document["pairs"].setdefault(pair, {})[method] = basin_record(basin)
                write_json_atomic(out / "basins.json", document)
    return document
