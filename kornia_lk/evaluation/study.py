"""Basin studies over frame pairs: every ordered pair, every pyramid, per level and coarse to fine, saved as JSON."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from itertools import product
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kornia_lk.evaluation.basin import ConvergenceBasin, convergence_basin
from kornia_lk.io import write_json_atomic
from kornia_lk.lk import LucasKanade
from kornia_lk.pyramids import CroppedPyramid, make_pyramid
from kornia_lk.warps import Warp

__all__ = ["basin_record", "basin_study", "blurred_pairs", "study_pyramids"]


def study_pyramids(names: Sequence[str], weights: str | None = "hed", crop: int = 0) -> dict[str, Callable]:
    """The pyramids of a basin study by name: ``rgb`` / ``gray`` / ``sift`` with five levels down to 8 pixels (at
    224x224: 224 ... 14, every resolution of VGG-16's levels) and ``vgg16`` with all 13 levels, whose levels of
    at least 16 pixels lose ``crop`` pixels of border (:class:`~kornia_lk.pyramids.CroppedPyramid`) if given."""
    pyramids = {
        name: make_pyramid(name, **({"weights": weights} if name == "vgg16" else {"num_levels": 5, "min_size": 8}))
        for name in names
    }
    if crop and "vgg16" in pyramids:
        pyramids["vgg16"] = CroppedPyramid(pyramids["vgg16"], crop)
    return pyramids


def blurred_pairs(frames: dict[str, Tensor], sigma: float) -> list[tuple[str, str]]:
    """Add to ``frames`` a Gaussian-blurred copy of each (``"<name>_blur<sigma>"``, reflected borders, kernel of
    ``2 ceil(3 sigma) + 1`` pixels) and return the pairs (frame, copy) and (copy, frame): the blur experiment."""
    from kornia.filters import gaussian_blur2d

    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    size = 2 * math.ceil(3 * sigma) + 1
    pairs = []
    for name in list(frames):
        blurred = f"{name}_blur{sigma:g}"
        frames[blurred] = gaussian_blur2d(frames[name], (size, size), (sigma, sigma), "reflect")
        pairs += [(name, blurred), (blurred, name)]
    return pairs


def _entries(basin: ConvergenceBasin) -> list:
    return [
        {
            "name": basin.names[index],
            "stride": list(basin.strides[index]),
            "area": float(basin.area[index]),
            "success": basin.success[index].tolist(),
            "mean_iterations": float(basin.iterations[index].double().mean()),
        }
        for index in basin.levels
    ]


def basin_record(basin: ConvergenceBasin) -> dict[str, Any]:
    """The JSON form of a basin: ``levels`` (the levels that ran alone, finest first) and ``whole``.

    Each entry of ``levels`` holds ``name`` (the level's name), ``stride``, ``area`` (fraction of grid points that
    converged), ``success`` (the 2-D boolean grid, rows along the first axis) and ``mean_iterations`` (per start);
    ``whole`` holds ``area``, ``success`` and ``mean_iterations`` of the coarse-to-fine schedule.
    """
    record: dict[str, Any] = {
        "levels": _entries(basin),
        "values": [v.tolist() for v in basin.values],
        "axes": list(basin.axes),
        "threshold": basin.threshold,
    }
    if basin.whole_success is not None:
        record["whole"] = {
            "area": float(basin.whole_area),
            "success": basin.whole_success.tolist(),
            "mean_iterations": float(basin.whole_iterations.double().mean()),
        }
    return record


def basin_study(
    frames: Mapping[str, Tensor],
    pyramids: Mapping[str, Callable[[Tensor], Sequence]],
    warp: Warp,
    truth: Tensor,
    out: str | Path,
    progress: Callable[[str], None] | None = None,
    pairs: Sequence[tuple[str, str]] | None = None,
    settings: Mapping[str, Any] | None = None,
    **basin_options,
) -> dict[str, Any]:
    """Convergence basins of ordered pairs of ``frames`` (template, reference) for every pyramid.

    The JSON document ``out/basins.json`` is rewritten atomically after every pair and method, so an interrupted
    study keeps what it finished and never leaves a half-written file. Its ``settings`` hold the basin options, the
    given ``settings``, the warp's name and ``size``, the frames' ``[height, width]``. It also records, per method,
    the seconds spent extracting features and running the basins (``timing``: wall-clock ``*_s`` and this process's
    CPU time ``*_cpu_s``, all threads, which other jobs on a shared machine inflate less).

    Args:
        frames: name -> ``(1, 3, H, W)`` image in ``[0, 1]``, all the same size.
        pyramids: method name -> pyramid module.
        warp: the warp model (e.g. :class:`~kornia_lk.warps.Rotation`).
        truth: ``(P,)`` ground-truth parameters of every pair (identity for a static camera).
        out: output folder (created).
        progress: called with a label before each pair and method.
        pairs: ``(template, reference)`` names; default every ordered pair, a frame with itself included (its basin
            is the control: only the warp differs).
        settings: further settings to record in the document (e.g. ``fov``); numbers, strings and ``None`` are
            recorded as they are, other values as their ``str``.
        **basin_options: :func:`~kornia_lk.evaluation.convergence_basin` options (``values``, ``extent``, ``n``,
            ``iterations``, ``threshold``, ``axes``, ...).

    Returns:
        ``{"pairs": {"template->reference": {method: basin_record}}, "settings": ..., "timing": ...}``.
    """
    if len(frames) < 1 or (pairs is None and len(frames) < 2):
        raise ValueError(f"frames must hold at least two images, got {len(frames)}")
    pairs = list(product(frames, repeat=2)) if pairs is None else [tuple(pair) for pair in pairs]
    missing = sorted({name for pair in pairs for name in pair} - set(frames))
    if missing or not pairs:
        raise ValueError(f"pairs must name frames of `frames`; unknown: {missing or 'no pairs given'}")
    sizes = sorted({tuple(image.shape[-2:]) for image in frames.values()})
    if len(sizes) != 1:
        raise ValueError(f"frames must all be of one size, got (height, width) {sizes}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        key: (value if isinstance(value, (int, float, str)) or value is None else str(value))
        for key, value in {**basin_options, **(settings or {})}.items()
    }
    settings |= {"warp": warp.name, "size": list(sizes[0])}
    document: dict[str, Any] = {"settings": settings, "pairs": {}, "timing": {}}
    with torch.no_grad():
        for method, pyramid in pyramids.items():
            lk = LucasKanade(warp, pyramid=pyramid)
            used = {name for pair in pairs for name in pair}
            started, cpu = time.perf_counter(), time.process_time()
            levels = {name: lk.levels(image) for name, image in frames.items() if name in used}
            timing = {
                "features_s": time.perf_counter() - started,
                "features_cpu_s": time.process_time() - cpu,
                "frames": len(levels),
                "basins_s": 0.0,
                "basins_cpu_s": 0.0,
            }
            document["timing"][method] = timing
            for template, reference in pairs:
                pair = f"{template}->{reference}"
                if progress is not None:
                    progress(f"{pair} {method}")
                started, cpu = time.perf_counter(), time.process_time()
                basin = convergence_basin(levels[template], levels[reference], warp, truth, **basin_options)
                timing["basins_s"] += time.perf_counter() - started
                timing["basins_cpu_s"] += time.process_time() - cpu
                document["pairs"].setdefault(pair, {})[method] = basin_record(basin)
                write_json_atomic(out / "basins.json", document)
    return document
