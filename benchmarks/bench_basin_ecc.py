"""Benchmark: convergence basins of OpenCV ECC on the grids of ``kornia-lk basin``, from the same starting warps.

Usage::

    .venv/bin/python benchmarks/bench_basin_ecc.py --out DIR [--scenes chamonix,courbevoie,mexico] [--blur]
                                                   [--grid 11] [--iterations 1000] [--eps 1e-6] [--workers 1]
                                                   [--markdown FILE]

Lighting study: three frames of each static webcam scene (``../shared/data/webcam``), resized to 224x224 as
``kornia-lk basin`` resizes them, every ordered pair (template -> reference). The truth is the identity rotation of
``Rotation(intrinsics_from_fov(60, 224, 224))``; the starts are the library's pan/tilt grid over +-0.2 rad
(``parameter_grid(zeros(3), (1, 0), grid_values(None, 0.2, N))``), each started at ``H0 = warp.matrix(start)``. A start
succeeds when the rotation nearest to ECC's final homography (``warp.from_matrix``) is within 0.07 rad of the truth;
a start where ECC raises (no convergence, the correlation would decrease) fails.

``--blur`` adds (a) a courbevoie frame against a Gaussian-blurred copy of itself (kernel 25, sigma 4), both orders,
on the same rotation grid, and (b) Oxford ``bikes`` image 1 -> 6 (defocus) at 320x224 with the ground truth
``H1to6p``: a homography grid of +-40 px on the translation parameters around the truth, success = mean corner
error < 3 px.

ECC is ``cv2.findTransformECC(template, reference, W, MOTION_HOMOGRAPHY)`` on gray images (``W`` maps template
pixels to reference pixels, the library's convention) with ``--iterations`` and ``--eps``, ``gaussFiltSize`` as
``bench_align``. It runs on each level of a halving pyramid (``cv2.resize`` ``INTER_AREA``: 224, 112, 56, 28 and 14
for 224x224) alone, with ``H0`` expressed in the level's pixels, and coarse to fine ("whole") over the levels of the
library's RGB pyramid (``ImagePyramid`` stops before a side drops below 20: 224 to 28).

Writes ``DIR/ecc_basins.json`` (rewritten atomically after each pair, in the layout of ``kornia-lk basin`` with the
method ``ecc``) and prints the mean basin area per scene, level and whole; ``--markdown`` writes the tables too.

This script is longer than 400 lines because it runs the whole basin study for OpenCV ECC (grids and starts shared
with the library's study, per-level and coarse-to-fine runs, worker processes, the JSON document and its tables) in
one place, so that its settings can be read against the library's.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import platform
import signal
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from itertools import permutations
from pathlib import Path
from typing import Any

import cv2
import kornia
import numpy as np
import torch
from _common import (
    BASIN,
    DATA_ROOT,
    Report,
    load_average,
    load_resized,
)
from ecc import (
    ECC_GAUSS,
    ecc_coarse_to_fine,
    ecc_levels,
    ecc_pyramid,
    ecc_refine,
    gray_numpy,
    level_frames,
    resize_frame,
)
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import warp_perspective
from torch import Tensor
from tqdm import tqdm

from kornia_lk.evaluation import grid_values, parameter_grid
from kornia_lk.geometry import corner_error
from kornia_lk.io import load_image, load_matrix, write_json_atomic
from kornia_lk.warps import Homography, Rotation, Warp, intrinsics_from_fov

WEBCAM = DATA_ROOT / "webcam"
BIKES = DATA_ROOT / "oxford" / "bikes"
#: Rotation grid: pan (axis 1) and tilt (axis 0) offsets within +-ROTATION_EXTENT rad; success below the threshold.
ROTATION_AXES, ROTATION_EXTENT, ROTATION_THRESHOLD = (1, 0), 0.2, 0.07
#: The Gaussian kernel of the blurred copy of ``BASIN.blur_frame`` (pixels of the 224x224 frame; that of the
#: library's study, ``2 ceil(3 sigma) + 1``).
BLUR_KERNEL = 25
#: bikes: the homography grid's axes (translation x, y).
BIKES_AXES = (2, 5)
#: Single levels run: the image and four halvings (224x224 -> 14x14).
LEVELS = 5
#: Smallest side of the library's RGB pyramid (``ImagePyramid``'s ``min_size``): the levels of the whole schedule.
LIBRARY_MIN_SIDE = 20
#: Sanity checks: ECC from the truth on an identical pair, and from the identity on a rendered rotation, must end
#: within this many radians of the truth.
CHECK_TOLERANCE = 1e-3
#: The rendered rotation of the convention check (axis-angle, radians).
RENDERED_ROTATION = (0.02, -0.04, 0.01)


# ---------------------------------------------------------------------------------------------------------------------
# pairs
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class BasinPair:
    """One ordered pair (template -> reference) with the grid of starting warps around its ground truth.

    Attributes:
        name: ``"template->reference"``.
        group: the scene (lighting study) or ``"blur"``.
        template: ``(H, W)`` float32 gray template.
        reference: ``(H, W)`` float32 gray reference.
        warp: the warp model of the grid, in the images' pixels.
        truth: ``(P,)`` float64 ground-truth parameters (template -> reference).
        axes: the two parameter indices offset.
        values: ``(Na,)``, ``(Nb,)`` offsets along them.
        threshold: success threshold of ``warp.error``.
        units: the units of ``warp.error``: ``"rad"`` or ``"px"``.
    """

    name: str
    group: str
    template: np.ndarray
    reference: np.ndarray
    warp: Warp
    truth: Tensor
    axes: tuple[int, int]
    values: tuple[Tensor, Tensor]
    threshold: float
    units: str

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` of the images."""
        return self.template.shape[0], self.template.shape[1]

    def starts(self) -> Tensor:
        """``(Na * Nb, P)`` starting parameters, row-major (:func:`~kornia_lk.evaluation.parameter_grid`)."""
        return parameter_grid(self.truth, self.axes, self.values)

    def truth_matrix(self) -> Tensor:
        """``(3, 3)`` ground-truth pixel matrix, template -> reference."""
        return self.warp.matrix(self.truth[None])[0]

    def errors(self, matrices: Tensor) -> tuple[Tensor, Tensor]:
        """``warp.error`` of the warp nearest to each pixel matrix ``(B, 3, 3)``, and the mean corner error (px)."""
        height, width = self.size
        params = self.warp.from_matrix(matrices)
        error = self.warp.error(params, self.truth.expand(params.shape[0], -1), height, width)
        return error, corner_error(matrices, self.truth_matrix(), height, width)


def rotation_warp(size: tuple[int, int] = BASIN.size) -> Rotation:
    """The study's rotation warp for frames of ``size`` ``(h, w)``: intrinsics of a ``BASIN.fov`` degree camera,
    float64."""
    return Rotation(intrinsics_from_fov(BASIN.fov, *size, dtype=torch.float64))


def rotation_pairs(frames: dict[str, np.ndarray], group: str, n: int) -> list[BasinPair]:
    """Every ordered pair of ``frames`` (name -> gray image) on the rotation grid around the identity."""
    warp = rotation_warp(next(iter(frames.values())).shape[:2])
    values = grid_values(None, ROTATION_EXTENT, n, torch.zeros((), dtype=torch.float64))
    truth = torch.zeros(3, dtype=torch.float64)
    return [
        BasinPair(
            f"{a}->{b}", group, frames[a], frames[b], warp, truth, ROTATION_AXES, values, ROTATION_THRESHOLD, "rad"
        )
        for a, b in permutations(frames, 2)
    ]


def scene_frames(scene: str) -> dict[str, Tensor]:
    """The study's three RGB frames of ``scene``, resized: stem -> ``(1, 3, h, w)`` (``BASIN.size``)."""
    return {stem: load_resized(WEBCAM / scene / f"{stem}.png", BASIN.size) for stem in BASIN.frames[scene]}


def lighting_pairs(scene: str, n: int) -> list[BasinPair]:
    """The six ordered pairs of the scene's frames."""
    return rotation_pairs({stem: gray_numpy(rgb) for stem, rgb in scene_frames(scene).items()}, scene, n)


def blur_pairs(n: int) -> list[BasinPair]:
    """A frame against its blurred copy (both orders, rotation grid) and bikes 1 -> 6 (homography grid)."""
    scene, stem = BASIN.blur_frame
    sharp = load_resized(WEBCAM / scene / f"{stem}.png", BASIN.size)
    blurred = gaussian_blur2d(
        sharp, (BLUR_KERNEL, BLUR_KERNEL), (BASIN.blur_sigma, BASIN.blur_sigma), border_type="reflect"
    )
    frames = {f"{scene}_sharp": gray_numpy(sharp), f"{scene}_blur": gray_numpy(blurred)}
    pairs = rotation_pairs(frames, "blur", n)

    height, width = BASIN.bikes_size
    images = [load_image(BIKES / f"img{i}.ppm") for i in (1, 6)]
    full_height, full_width = images[0].shape[-2:]
    scale = resize_frame(full_width, full_height, width, height)
    truth_matrix = np.linalg.inv(scale) @ load_matrix(BIKES / "H1to6p").double().numpy() @ scale
    warp = Homography()
    truth = warp.from_matrix(torch.from_numpy(truth_matrix)[None])[0]
    gray = [gray_numpy(load_resized(BIKES / f"img{i}.ppm", BASIN.bikes_size)) for i in (1, 6)]
    values = grid_values(None, BASIN.bikes_extent, n, truth)
    pairs.append(
        BasinPair("bikes1->bikes6", "blur", *gray, warp, truth, BIKES_AXES, values, BASIN.bikes_threshold, "px")
    )
    return pairs


# ---------------------------------------------------------------------------------------------------------------------
# ECC from one start (runs in worker processes)
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class EccSettings:
    """ECC settings of every run: iteration cap and eps per level, ``gaussFiltSize``, levels of the whole run."""

    iterations: int
    eps: float
    gauss: int
    whole_levels: int


@dataclass
class StartResult:
    """ECC's final matrices (finest pixels, template -> reference) from one start; ``None`` where ECC raised.

    Attributes:
        levels: one per single-level run, finest first.
        whole: the coarse-to-fine run (``None`` if any level raised).
        whole_skip_failed: the coarse-to-fine run that keeps the previous warp where a level raised.
        whole_failed: the levels (0 = finest) that raised in that run.
    """

    levels: list[np.ndarray | None]
    whole: np.ndarray | None
    whole_skip_failed: np.ndarray
    whole_failed: list[int]


def single_level(
    template: np.ndarray, reference: np.ndarray, init: np.ndarray, frame: np.ndarray, settings: EccSettings
) -> np.ndarray | None:
    """ECC on one level from ``init`` (finest pixels; ``frame`` maps level pixels to them); ``None`` if it raised."""
    start = np.linalg.inv(frame) @ init @ frame
    try:
        refined = ecc_refine(template, reference, start, settings.iterations, settings.eps, settings.gauss)
    except cv2.error:
        return None
    return frame @ refined @ np.linalg.inv(frame)


def run_start(task: tuple[list[np.ndarray], list[np.ndarray], np.ndarray, EccSettings]) -> StartResult:
    """Every single-level run and the coarse-to-fine run of ECC from one start ``(templates, references, H0, s)``."""
    templates, references, init, settings = task
    frames = level_frames(templates)
    levels = [
        single_level(tpl, ref, init, frame, settings)
        for tpl, ref, frame in zip(templates, references, frames, strict=True)
    ]
    count = settings.whole_levels
    whole, failed = ecc_coarse_to_fine(
        templates[:count], references[:count], init, settings.iterations, settings.eps, settings.gauss, True
    )
    return StartResult(levels, None if failed else whole, whole, failed)


def _init_worker() -> None:
    """Worker processes: one OpenCV thread each, and Ctrl-C is left to the main process."""
    cv2.setNumThreads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ---------------------------------------------------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------------------------------------------------
def _grid(values: Tensor, shape: tuple[int, int]) -> list[list[float | None]]:
    """A 2-D list of floats with ``None`` for NaN (JSON has no NaN)."""
    return [[None if math.isnan(v) else v for v in row] for row in values.view(shape).tolist()]


def _median(values: Tensor) -> float | None:
    finite = values[torch.isfinite(values)]
    return float(finite.median()) if finite.numel() else None


def grid_entry(pair: BasinPair, matrices: list[np.ndarray | None]) -> dict[str, Any]:
    """Basin area, success grid and errors of the final matrices of every start (``None``: ECC raised)."""
    shape = (pair.values[0].numel(), pair.values[1].numel())
    ran = [index for index, matrix in enumerate(matrices) if matrix is not None]
    error = torch.full((len(matrices),), math.nan, dtype=torch.float64)
    corners = error.clone()
    if ran:
        stacked = torch.from_numpy(np.stack([matrices[index] for index in ran]))
        error[ran], corners[ran] = pair.errors(stacked)
    success = (error < pair.threshold).view(shape)
    return {
        "area": float(success.double().mean()),
        "success": success.tolist(),
        "raised": len(matrices) - len(ran),
        "median_error": _median(error),
        "median_corner_error": _median(corners),
        "error": _grid(error, shape),
        "corner_error": _grid(corners, shape),
    }


def level_name(image: np.ndarray) -> str:
    """``"HxW"`` of a level."""
    return f"{image.shape[0]}x{image.shape[1]}"


def pair_record(pair: BasinPair, templates: list[np.ndarray], results: list[StartResult], seconds: float) -> dict:
    """The JSON record of one pair: ``levels`` (finest first, named ``HxW``), ``whole`` and the grid's settings."""
    levels = []
    for index, (template, frame) in enumerate(zip(templates, level_frames(templates), strict=True)):
        entry = grid_entry(pair, [result.levels[index] for result in results])
        stride = [float(frame[0, 0]), float(frame[1, 1])]
        levels.append({"name": level_name(template), "stride": stride, **entry})
    whole = grid_entry(pair, [result.whole for result in results])
    skip_failed = grid_entry(pair, [result.whole_skip_failed for result in results])
    names = [level_name(template) for template in templates]
    skip_failed["raised_levels"] = [[names[level] for level in result.whole_failed] for result in results]
    return {
        "levels": levels,
        "whole": whole,
        "whole_skip_failed": skip_failed,
        "values": [v.tolist() for v in pair.values],
        "axes": list(pair.axes),
        "threshold": pair.threshold,
        "units": pair.units,
        "warp": pair.warp.name,
        "truth": pair.truth.tolist(),
        "seconds": seconds,
    }


# ---------------------------------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------------------------------
def pyramids(pair: BasinPair) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The ``LEVELS``-level ``INTER_AREA`` pyramids of the pair's template and reference."""
    return ecc_pyramid(pair.template, LEVELS, "area"), ecc_pyramid(pair.reference, LEVELS, "area")


def settings_for(pair: BasinPair, iterations: int, eps: float) -> EccSettings:
    """ECC settings; the whole run covers the levels of the library's RGB pyramid for the pair's size."""
    return EccSettings(iterations, eps, ECC_GAUSS, min(LEVELS, ecc_levels(*pair.size, LIBRARY_MIN_SIDE)))


def run_pair(
    pair: BasinPair, settings: EccSettings, mapper: Callable[..., Iterator[StartResult]], step: Callable[[], None]
) -> tuple[list[np.ndarray], list[StartResult]]:
    """ECC from every start of the pair's grid; ``mapper`` maps :func:`run_start` over tasks (in order)."""
    templates, references = pyramids(pair)
    inits = pair.warp.matrix(pair.starts()).numpy()
    results = []
    for result in mapper(run_start, [(templates, references, init, settings) for init in inits]):
        results.append(result)
        step()
    return templates, results


def sanity_checks(frames: dict[str, Tensor], settings: EccSettings) -> list[dict[str, Any]]:
    """ECC from the truth on identical pairs, and from the identity on a rendered rotation, on every level.

    The rendered reference is ``warp_perspective(template, H)`` with ``H = K R K^-1`` (template -> reference
    pixels, ``reference(H x) = template(x)``), so ECC should return ``R``; the angle to ``R^-1`` is shown too (a
    convention error would land there).
    """
    warp = rotation_warp()
    identity = torch.zeros(1, 3, dtype=torch.float64)
    checks = []
    for name, rgb in frames.items():
        gray = ecc_pyramid(gray_numpy(rgb), LEVELS, "area")
        checks.append(_check(f"identical pair {name}, from the truth", gray, gray, warp, identity, identity, settings))
    name, rgb = next(iter(frames.items()))
    rotation = torch.tensor([RENDERED_ROTATION], dtype=torch.float64)
    matrix = warp.matrix(rotation)
    rendered = warp_perspective(rgb.double(), matrix, BASIN.size, align_corners=True, padding_mode="border")
    template, reference = (ecc_pyramid(gray_numpy(image), LEVELS, "area") for image in (rgb, rendered.float()))
    label = f"rendered rotation {list(RENDERED_ROTATION)} of {name}, from the identity"
    checks.append(_check(label, template, reference, warp, identity, rotation, settings))
    return checks


def _check(
    label: str,
    templates: list[np.ndarray],
    references: list[np.ndarray],
    warp: Rotation,
    start: Tensor,
    truth: Tensor,
    settings: EccSettings,
) -> dict[str, Any]:
    """ECC from ``start`` on every level and coarse to fine; rotation errors (rad) to ``truth`` and to its inverse."""
    result = run_start((templates, references, warp.matrix(start)[0].numpy(), settings))
    runs = {level_name(image): matrix for image, matrix in zip(templates, result.levels, strict=True)}
    runs["whole"] = result.whole
    errors, inverse = {}, {}
    for run, matrix in runs.items():
        if matrix is None:
            errors[run] = inverse[run] = None
            continue
        params = warp.from_matrix(torch.from_numpy(matrix)[None])
        errors[run] = float(warp.error(params, truth)[0])
        inverse[run] = float(warp.error(params, -truth)[0])
    finest, whole = errors[level_name(templates[0])], errors["whole"]
    passed = all(e is not None and e < CHECK_TOLERANCE for e in (finest, whole))
    return {"check": label, "error_rad": errors, "error_to_inverse_rad": inverse, "passed": passed}


# ---------------------------------------------------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------------------------------------------------
def _level_headers(document: dict[str, Any], pairs: list[str]) -> list[str]:
    return [entry["name"] for entry in document["pairs"][pairs[0]]["ecc"]["levels"]]


def report_tables(document: dict[str, Any], groups: dict[str, list[str]], report: Report) -> None:
    """Mean basin area per scene (levels, whole), then every pair (areas, raised starts)."""
    lighting = {group: names for group, names in groups.items() if group != "blur" and names}
    if lighting:
        first = next(iter(lighting.values()))
        headers = ["scene", "pairs", *_level_headers(document, first), "whole", "whole*"]
        rows = [_mean_row(document, group, names) for group, names in lighting.items()]
        all_names = [name for names in lighting.values() for name in names]
        if len(lighting) > 1:
            rows.append(_mean_row(document, "all", all_names))
        report.table("ECC basin area (fraction of the grid), mean over ordered pairs", headers, rows)
    for group, names in groups.items():
        if names:
            headers = ["pair", *_level_headers(document, names), "whole", "whole*", "raised (finest..coarsest, whole)"]
            report.table(f"{group}: ECC basin area per pair", headers, [_pair_row(document, name) for name in names])


def _mean_row(document: dict[str, Any], label: str, names: list[str]) -> list[object]:
    records = [document["pairs"][name]["ecc"] for name in names]
    levels = [statistics.mean(r["levels"][i]["area"] for r in records) for i in range(len(records[0]["levels"]))]
    whole = statistics.mean(r["whole"]["area"] for r in records)
    skip = statistics.mean(r["whole_skip_failed"]["area"] for r in records)
    return [label, len(names), *levels, whole, skip]


def _pair_row(document: dict[str, Any], name: str) -> list[object]:
    record = document["pairs"][name]["ecc"]
    raised = ",".join(str(entry["raised"]) for entry in record["levels"]) + f"; {record['whole']['raised']}"
    areas = [entry["area"] for entry in record["levels"]]
    return [name, *areas, record["whole"]["area"], record["whole_skip_failed"]["area"], raised]


def report_checks(checks: list[dict[str, Any]], report: Report) -> None:
    """The sanity checks: error per run (rad), pass flag."""
    runs = list(checks[0]["error_rad"])
    rows = [
        [check["check"], *(_value(check["error_rad"][run]) for run in runs), "pass" if check["passed"] else "FAIL"]
        for check in checks
    ]
    title = f"Sanity checks: rotation error (rad) of ECC's result; pass = finest level and whole < {CHECK_TOLERANCE:g}"
    report.table(title, ["check", *runs, "result"], rows)
    rendered = checks[-1]
    report.note(
        "rendered rotation, angle to the inverse rotation (a convention error would end there): "
        + ", ".join(f"{run} {_value(value)}" for run, value in rendered["error_to_inverse_rad"].items())
    )


def _value(value: float | None) -> object:
    return "raised" if value is None else float(f"{value:.3g}")


# ---------------------------------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------------------------------
def parse_scenes(text: str) -> list[str]:
    """``"chamonix,mexico"`` -> ``["chamonix", "mexico"]``; ``""`` -> ``[]``."""
    scenes = [item.strip() for item in text.split(",") if item.strip()]
    unknown = [scene for scene in scenes if scene not in BASIN.frames]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown scenes {unknown}; expected a subset of {', '.join(BASIN.frames)}")
    return scenes


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder (DIR/ecc_basins.json)")
    parser.add_argument("--scenes", type=parse_scenes, default=list(BASIN.frames), help="comma-separated webcam scenes")
    parser.add_argument("--blur", action="store_true", help="add the blur pairs (blurred copy, bikes 1 -> 6)")
    parser.add_argument("--grid", type=int, default=11, help="grid points per axis (default: %(default)s)")
    parser.add_argument("--iterations", type=int, default=1000, help="ECC iteration cap per level (default: 1000)")
    parser.add_argument("--eps", type=float, default=1e-6, help="ECC eps (default: %(default)g)")
    parser.add_argument("--workers", type=int, default=1, help="processes running starts in parallel (default: 1)")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the printed tables to this file")
    return parser


def missing_data(scenes: list[str], blur: bool) -> list[Path]:
    """The input files that are not there."""
    files = [WEBCAM / scene / f"{stem}.png" for scene in scenes for stem in BASIN.frames[scene]]
    if blur:
        files += [WEBCAM / BASIN.blur_frame[0] / f"{BASIN.blur_frame[1]}.png", BIKES / "img1.ppm", BIKES / "img6.ppm"]
        files.append(BIKES / "H1to6p")
    return [path for path in files if not path.is_file()]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status (130 when interrupted)."""
    args = build_parser().parse_args(argv)
    if args.grid < 1 or args.iterations < 1 or args.workers < 1:
        print("--grid, --iterations and --workers must be >= 1", file=sys.stderr)
        return 2
    missing = missing_data(args.scenes, args.blur)
    if missing:
        print(f"SKIPPED: input data not found under {DATA_ROOT.resolve()}: {[str(p) for p in missing[:3]]} ...")
        return 0
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    started = time.perf_counter()
    load_start = load_average()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "ecc_basins.json"

    pairs = [pair for scene in args.scenes for pair in lighting_pairs(scene, args.grid)]
    pairs += blur_pairs(args.grid) if args.blur else []
    if not pairs:
        print("nothing to do: no --scenes and no --blur", file=sys.stderr)
        return 2
    checks = sanity_checks(
        scene_frames(args.scenes[0] if args.scenes else BASIN.blur_frame[0]),
        settings_for(pairs[0], args.iterations, args.eps),
    )
    document: dict[str, Any] = {
        "settings": {
            "method": "cv2.findTransformECC, MOTION_HOMOGRAPHY, gray (ITU-R 601), TERM_CRITERIA_COUNT | EPS",
            "iterations": args.iterations,
            "eps": args.eps,
            "gauss_filt_size": ECC_GAUSS,
            "grid": args.grid,
            "levels": LEVELS,
            "downsample": "cv2.resize INTER_AREA, halving; level name HxW",
            "whole": f"coarse to fine over the levels with sides >= {LIBRARY_MIN_SIDE} (the library's RGB pyramid), "
            "each from the previous level's result; 'whole' fails if any level raises, 'whole_skip_failed' keeps "
            "the previous warp and goes on",
            "lighting": {
                "warp": "rotation",
                "fov_degrees": BASIN.fov,
                "size": list(BASIN.size),
                "extent": ROTATION_EXTENT,
                "axes": list(ROTATION_AXES),
                "threshold_rad": ROTATION_THRESHOLD,
                "frames": {scene: BASIN.frames[scene] for scene in args.scenes},
            },
            "blur": {
                "blurred_copy": f"{BASIN.blur_frame[0]}/{BASIN.blur_frame[1]}, gaussian_blur2d kernel "
                f"{BLUR_KERNEL} sigma {BASIN.blur_sigma}, reflect",
                "bikes": f"img1 -> img6 at {BASIN.bikes_size[1]}x{BASIN.bikes_size[0]} (WxH), homography, axes "
                f"{list(BIKES_AXES)} +-{BASIN.bikes_extent} px around H1to6p, threshold {BASIN.bikes_threshold} px "
                "corner error",
            }
            if args.blur
            else None,
            "errors": "error: warp.error of warp.from_matrix(final H) (rad for rotations, px for the homography); "
            "corner_error: mean corner error (px) of the final H to the truth; None where ECC raised; median_* over "
            "the starts where ECC returned",
            "workers": args.workers,
            "opencv": cv2.__version__,
            "torch": torch.__version__,
            "kornia": kornia.__version__,
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
        },
        "checks": checks,
        "pairs": {},
    }
    report = Report()
    report.heading("OpenCV ECC convergence basins")
    report_checks(checks, report)
    groups: dict[str, list[str]] = {}
    starts = pairs[0].starts().shape[0]
    bar = tqdm(total=len(pairs) * starts, desc="ecc basins", unit="start")
    pool = multiprocessing.get_context("spawn").Pool(args.workers, _init_worker) if args.workers > 1 else None
    mapper = (lambda fn, tasks: pool.imap(fn, tasks)) if pool is not None else map
    try:
        for pair in pairs:
            bar.set_postfix_str(pair.name)
            pair_started = time.perf_counter()
            templates, results = run_pair(pair, settings_for(pair, args.iterations, args.eps), mapper, bar.update)
            record = pair_record(pair, templates, results, time.perf_counter() - pair_started)
            document["pairs"][pair.name] = {"ecc": record}
            groups.setdefault(pair.group, []).append(pair.name)
            write_json_atomic(path, document)
    except KeyboardInterrupt:
        bar.close()
        if pool is not None:
            pool.terminate()
        print(f"interrupted: {path} holds the {len(document['pairs'])} pairs finished so far", file=sys.stderr)
        return 130
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    bar.close()

    report_tables(document, groups, report)
    seconds = time.perf_counter() - started
    load_end = load_average()
    document["settings"].update(total_seconds=seconds, load_average_start=load_start, load_average_end=load_end)
    write_json_atomic(path, document)
    report.note(
        "whole: coarse to fine over the library's levels (sides >= 20); fails when any level raises. whole*: a level "
        "that raises keeps the warp it started from.",
        f"{args.iterations} iterations per level, eps {args.eps:g}, gaussFiltSize {ECC_GAUSS}, {args.workers} "
        f"worker(s); total {seconds:.0f} s; load average {load_start[0]:.2f} at start, {load_end[0]:.2f} at end "
        f"({os.cpu_count()} cores)",
    )
    print(f"wrote {path}")
    if args.markdown is not None:
        report.write_markdown(args.markdown)
        print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
