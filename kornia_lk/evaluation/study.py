"""Basin studies over frame pairs: every ordered pair, every pyramid, per level and coarse to fine, saved as JSON."""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable, Mapping, Sequence
from itertools import product
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kornia_lk.evaluation import basin as basin_module
from kornia_lk.evaluation.basin import ConvergenceBasin, check_basin_settings, convergence_basin
from kornia_lk.evaluation.landscape import _check_number, _check_warp, grid_values
from kornia_lk.io import check_writable, write_json_atomic
from kornia_lk.lk import LucasKanade
from kornia_lk.pyramids import CroppedPyramid, make_pyramid
from kornia_lk.warps import Warp

__all__ = ["basin_record", "basin_study", "blurred_pairs", "study_pyramids"]


def study_pyramids(
    names: Sequence[str], weights: str | None = "hed", crop: int = 0, precision: str | None = None
) -> dict[str, Callable]:
    """The pyramids of a basin study by name: ``rgb`` / ``gray`` / ``sift`` with five levels down to 8 pixels (at
    224x224: 224 ... 14, every resolution of VGG-16's levels) and ``vgg16`` with all 13 levels at feature
    ``precision`` (``None``: the library's default), whose levels of at least 16 pixels lose ``crop`` pixels of
    border (:class:`~kornia_lk.pyramids.CroppedPyramid`) if given. Modules come in eval mode: a study aligns, it
    does not train."""
    vgg = {"weights": weights, "precision": precision}
    pyramids = {
        name: make_pyramid(name, **(vgg if name == "vgg16" else {"num_levels": 5, "min_size": 8})) for name in names
    }
    if crop and "vgg16" in pyramids:
        pyramids["vgg16"] = CroppedPyramid(pyramids["vgg16"], crop)
    return {name: p.eval() if isinstance(p, torch.nn.Module) else p for name, p in pyramids.items()}


def blurred_pairs(frames: dict[str, Tensor], sigma: float) -> list[tuple[str, str]]:
    """Add to ``frames`` a Gaussian-blurred copy of each (``"<name>_blur<sigma>"``, reflected borders, kernel of
    ``2 ceil(3 sigma) + 1`` pixels) and return the pairs (frame, copy) and (copy, frame): the blur experiment."""
    from kornia.filters import gaussian_blur2d

    sigma = _check_number(sigma, "sigma", minimum=0.0, above=True)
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


def _check_frame(image: object, name: str) -> None:
    """A study frame: a ``(1, C, H, W)`` float tensor with values in ``[0, 1]`` (up to ``1e-3``); errors name it."""
    if not isinstance(image, Tensor) or image.ndim != 4 or image.shape[0] != 1 or min(image.shape) < 1:
        shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
        raise ValueError(f"frames[{name!r}] must be a (1, C, H, W) image tensor, got {shape}")
    if not image.is_floating_point():
        raise ValueError(f"frames[{name!r}] must be a floating-point image in [0, 1], got {image.dtype}")
    low, high = torch.aminmax(torch.nan_to_num(image.detach(), nan=0.5))
    if float(low) < -1e-3 or float(high) > 1.0 + 1e-3:
        raise ValueError(f"frames[{name!r}] values must lie in [0, 1], got [{float(low):.3g}, {float(high):.3g}]")


def _check_basin_options(options: Mapping[str, Any]) -> None:
    """The grid and scalar settings among ``options``, checked as :func:`convergence_basin` will check them (with
    its defaults), before any features are computed."""
    defaults = inspect.signature(basin_module.convergence_basin).parameters
    names = ("iterations", "threshold", "chunk_size", "stall", "stall_window", "image_size")
    check_basin_settings(*(options.get(name, defaults[name].default) for name in names))
    grid_values(*(options.get(name, defaults[name].default) for name in ("values", "extent", "n")))


def _output_folder(out: str | Path) -> Path:
    """The study's folder, created, after checking that ``basins.json`` can be written there (before any work)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        check_writable(out / "basins.json")
    except FileExistsError:
        raise NotADirectoryError(f"out {out}: exists and is not a folder") from None
    except OSError as error:
        raise type(error)(f"out {out}: cannot write the study there: {error.strerror or error}") from None
    return out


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
        out: output folder (created; checked writable before any work).
        progress: called with a label before each pair and method.
        pairs: ``(template, reference)`` names; default every ordered pair, a frame with itself included (its basin
            is the control: only the warp differs).
        settings: further settings to record in the document (e.g. ``fov``); numbers, strings and ``None`` are
            recorded as they are, other values as their ``str``.
        **basin_options: :func:`~kornia_lk.evaluation.convergence_basin` options (``values``, ``extent``, ``n``,
            ``iterations``, ``threshold``, ``axes``, ...).

    Returns:
        ``{"pairs": {"template->reference": {method: basin_record}}, "settings": ..., "timing": ...}``.

    Raises:
        ValueError: frames that are not ``(1, C, H, W)`` float images in ``[0, 1]`` of one size, unknown pair
            names, a bad basin option (see :func:`~kornia_lk.evaluation.convergence_basin`).
        OSError: ``out`` cannot be created or written in (``PermissionError``, ``NotADirectoryError``), raised before
            any basin runs.
    """
    if not isinstance(frames, Mapping):
        raise TypeError(f"frames must be a mapping of name -> (1, 3, H, W) image, got {type(frames).__name__}")
    if len(frames) < 1 or (pairs is None and len(frames) < 2):
        raise ValueError(f"frames must hold at least two images, got {len(frames)}")
    for name, image in frames.items():
        _check_frame(image, name)
    if not isinstance(pyramids, Mapping) or not all(callable(p) for p in pyramids.values()):
        raise ValueError("pyramids must be a mapping of method name -> pyramid module")
    _check_warp(warp)
    pairs = list(product(frames, repeat=2)) if pairs is None else [tuple(pair) for pair in pairs]
    missing = sorted({name for pair in pairs for name in pair} - set(frames))
    if missing or not pairs or any(len(pair) != 2 for pair in pairs):
        raise ValueError(f"pairs must be (template, reference) names of `frames`; unknown: {missing or 'no pairs'}")
    sizes = sorted({tuple(image.shape[-2:]) for image in frames.values()})
    if len(sizes) != 1:
        raise ValueError(f"frames must all be of one size, got (height, width) {sizes}")
    _check_basin_options(basin_options)
    out = _output_folder(out)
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
