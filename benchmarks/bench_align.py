"""Benchmark: ``kornia_lk.align`` against OpenCV ECC and kornia's ``ImageRegistrator``, and the cost of one
Lucas-Kanade iteration against the memory-bandwidth bound.

Usage::

    .venv/bin/python benchmarks/bench_align.py [--sizes 224x224,480x640] [--repeats N] [--device cpu|cuda]
                                               [--json FILE] [--markdown FILE] [--threads T]
                                               [--pairs graf,boat,leuven,bikes] [--only pairs|iteration]
                                               [--registrator-identity] [--compile | --only compile]

Part 1 aligns real Oxford pairs (image 1 -> image 2, ground truth ``H1to2p``) resized to each size (``HxW``); every
method starts from the same initial homography (the ground truth with its corners moved by a fixed, seeded random
offset) and is scored by wall time (median over repeats, after a warm-up) and mean corner error in pixels. Part 1b
splits one ``align`` call per level into the solver's setup (template side included) and its iterations, from the
``torch.profiler`` ranges ``kornia_lk.prepare`` and ``kornia_lk.iterate`` that the LK layer marks.

Part 2 times one inverse-compositional iteration on a 64-channel 224x224 level (``LucasKanade(iterations=1)
.align_levels`` on a prepared one-level template), compares it with the time needed just to stream the data it must
read (template, sampled reference and two gradient channels per feature channel) at the measured copy bandwidth, and
lists its most expensive operators (torch.profiler). Part 3 (``--compile`` or ``--only compile``; minutes of
compilation) compares ``torch.compile(LucasKanade.align_levels)`` with eager on one-level pyramids.

``--json`` writes every measured row, ``--markdown`` the printed tables and notes as Markdown (for a results page).

This script is longer than 400 lines because it is one results page's set of tables (accuracy and time per pair
against two peers, where one call spends its time, one iteration against the bandwidth bound) built on shared data
and one report; the code each table needs stays beside it.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import zlib
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from _common import DATA_ROOT, Report, environment, load_average, parse_sizes, synchronize, time_call, write_outputs
from ecc import ECC_EPS, ECC_GAUSS, ECC_ITERATIONS, ECC_MIN_SIDE, ecc_align, ecc_levels, gray_numpy, resize_frame
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import HomographyWarper, ImageRegistrator
from kornia.geometry.transform.image_registrator import Homography as RegistratorHomography
from torch import Tensor
from torch.profiler import ProfilerActivity, profile

import kornia_lk
from kornia_lk.geometry import apply_matrix, corner_error
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import ImagePyramid, PyramidLevel, resize_images

OXFORD = DATA_ROOT / "oxford"
DEFAULT_PAIRS = ("graf", "boat", "leuven", "bikes")
#: Each corner coordinate of the initial homography is moved by up to this fraction of the image width.
PERTURBATION = 0.04
#: Tuned kornia_lk settings: a looser step tolerance and no iterations on the coarsest level.
FAST_TOL = 0.03
FAST_LABEL = f"kornia_lk tuned (tol={FAST_TOL})"
NORMALISED_LABEL = "kornia_lk rgb-normalised"
#: Like for like with ECC, which aligns gray images: the gray pyramid, with the defaults and tuned.
GRAY = {"pyramid": "gray"}
GRAY_LABEL = "kornia_lk gray"
GRAY_FAST_LABEL = f"kornia_lk gray tuned (tol={FAST_TOL})"
#: Part 2's target: one 64-channel 224x224 iteration within this many times the copy-bandwidth bound.
ITERATION_TARGET = 3.0
#: Iterations timed beyond the first for part 2's steady per-iteration cost.
STEADY_ITERATIONS = 10
#: The ranges the LK layer marks for torch.profiler: a level's solver setup (template side included) and iterations.
PREPARE, ITERATE = "kornia_lk.prepare", "kornia_lk.iterate"


# ---------------------------------------------------------------------------------------------------------------------
# small utilities
# ---------------------------------------------------------------------------------------------------------------------
def homography_from_corners(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 homography (float64) mapping four points ``src`` onto ``dst`` (each ``(4, 2)``)."""
    rows, rhs = [], []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        rhs += [u, v]
    h = np.linalg.solve(np.asarray(rows, dtype=np.float64), np.asarray(rhs, dtype=np.float64))
    return np.append(h, 1.0).reshape(3, 3)


def pixel_error(estimate: np.ndarray | Tensor, truth: np.ndarray, height: int, width: int) -> float:
    """Mean corner error in pixels (``kornia_lk.geometry.corner_error``) of a template -> reference matrix."""
    est = torch.as_tensor(np.asarray(estimate.detach().cpu() if isinstance(estimate, Tensor) else estimate))
    est = est.to(torch.float64).reshape(1, 3, 3)
    if not torch.isfinite(est).all():
        return math.nan
    return float(corner_error(est, torch.from_numpy(truth), height, width)[0])


# ---------------------------------------------------------------------------------------------------------------------
# part 1: the methods
# ---------------------------------------------------------------------------------------------------------------------
def registrator_normalization(height: int, width: int) -> np.ndarray:
    """Pixels -> ``ImageRegistrator``'s normalised coordinates (``[-1, 1]``, ``align_corners=False``)."""
    return np.array([[2.0 / width, 0.0, 1.0 / width - 1.0], [0.0, 2.0 / height, 1.0 / height - 1.0], [0, 0, 1.0]])


class InitialisedHomography(RegistratorHomography):
    """kornia's learnable homography model, whose ``reset_model`` (called first thing by
    ``ImageRegistrator.register``) loads a given normalised matrix instead of the identity, for a warm start."""

    def __init__(self, matrix: Tensor | None = None) -> None:
        super().__init__()
        self.initial = matrix
        self.reset_model()

    def reset_model(self) -> None:
        """Load the initial matrix (the identity when none is set)."""
        initial = getattr(self, "initial", None)
        if initial is None:
            super().reset_model()
            return
        with torch.no_grad():
            self.model.copy_(initial.to(self.model))


def registrator_align(
    template: Tensor, reference: Tensor, init: np.ndarray | None, iterations: int
) -> tuple[np.ndarray, str]:
    """``ImageRegistrator("homography")`` with its defaults (Adam, lr 1e-3, L1, 5 levels), warm-started at ``init``.

    ``register(src, dst)`` fits the matrix ``M`` mapping normalised **dst** coordinates to normalised **src**
    coordinates (it warps ``src`` onto ``dst``). With ``dst`` = template and ``src`` = reference, ``M`` maps template
    to reference, and the pixel matrix is ``N^-1 M N`` (``N``: :func:`registrator_normalization`).
    """
    height, width = template.shape[-2:]
    norm = registrator_normalization(height, width)
    initial = None if init is None else torch.from_numpy(norm @ init @ np.linalg.inv(norm)).float()
    model = InitialisedHomography(initial)
    registrator = ImageRegistrator(model, warper=HomographyWarper, num_iterations=iterations).to(template.device)
    matrix = registrator.register(reference, template).detach().double().cpu().numpy()[0]
    return np.linalg.inv(norm) @ matrix @ norm, "ok"


def lk_result(template: Tensor, reference: Tensor, init: np.ndarray, options: dict) -> kornia_lk.AlignmentResult:
    """``kornia_lk.align(template, reference, warp="homography", init=init, **options)``, ``pyramid="rgb"`` unless
    ``options`` has one."""
    init_t = torch.from_numpy(init).to(template)[None]
    return kornia_lk.align(template, reference, warp="homography", init=init_t, **{"pyramid": "rgb", **options})


def lk_align(template: Tensor, reference: Tensor, init: np.ndarray, options: dict) -> tuple[np.ndarray, str]:
    """:func:`lk_result`'s matrix and a note: converged or not, iterations per level."""
    result = lk_result(template, reference, init, options)
    its = ",".join(str(int(n)) for n in result.iterations[0].tolist())
    note = f"{'conv' if bool(result.converged[0]) else 'NOT conv'}; it/level={its}"
    return result.matrix[0].detach().double().cpu().numpy(), note


def fast_options(template: Tensor) -> dict:
    """The tuned ``kornia_lk`` options: ``tol=FAST_TOL`` and the coarsest pyramid level skipped."""
    levels = len(ImagePyramid(mode="rgb")(template))
    return {"tol": FAST_TOL, "iterations": [50] * (levels - 1) + [0] if levels > 1 else 50}


@dataclass
class Pair:
    """One resized image pair with its ground truth and initial homography (pixels, template -> reference)."""

    name: str
    size: tuple[int, int]
    template: Tensor
    reference: Tensor
    truth: np.ndarray
    init: np.ndarray
    gray_template: np.ndarray = field(repr=False, default=None)
    gray_reference: np.ndarray = field(repr=False, default=None)


def load_pair(name: str, size: tuple[int, int], device: torch.device) -> Pair:
    """Oxford ``name`` image 1 -> 2 resized (antialiased) to ``size``, ground truth in the resized pixels."""
    folder = OXFORD / name
    images = [load_image(next(folder.glob(f"img{i}.p?m"))) for i in (1, 2)]
    truth_full = load_matrix(folder / "H1to2p").numpy()
    height0, width0 = images[0].shape[-2:]
    height, width = size
    resized = [resize_images(image, size).clamp(0.0, 1.0) for image in images]
    scale = resize_frame(width0, height0, width, height)
    truth = np.linalg.inv(scale) @ truth_full @ scale
    truth = truth / truth[2, 2]
    rng = np.random.default_rng(zlib.crc32(f"{name}-{height}x{width}".encode()))
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64)
    mapped = apply_matrix(torch.from_numpy(truth), torch.from_numpy(corners)).numpy()
    offset = rng.uniform(-PERTURBATION * width, PERTURBATION * width, size=(4, 2))
    init = homography_from_corners(corners, mapped + offset)
    pair = Pair(name, size, resized[0].to(device), resized[1].to(device), truth, init)
    pair.gray_template, pair.gray_reference = gray_numpy(resized[0]), gray_numpy(resized[1])
    return pair


def convention_checks(pairs: list[Pair], device: torch.device, reg_iterations: int) -> list[dict]:
    """Each method started from the ground truth must stay near it, and each must recover a synthetic warp."""
    checks = []
    for pair in pairs:
        height, width = pair.size
        try:
            drift = pixel_error(
                ecc_align(pair.gray_template, pair.gray_reference, pair.truth, ecc_levels(height, width)),
                pair.truth,
                height,
                width,
            )
        except cv2.error:
            drift = math.nan
        checks.append({"check": "ECC from ground truth", "pair": pair.name, "size": f"{height}x{width}", "err": drift})
    # synthetic: image 1 of the first pair warped by a known homography (reference(H x) = template(x))
    base = pairs[0]
    height, width = base.size
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64)
    rng = np.random.default_rng(7)
    truth = homography_from_corners(corners, corners + rng.uniform(-0.05 * width, 0.05 * width, size=(4, 2)))
    inverse = np.linalg.inv(truth)
    ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    points = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    src = apply_matrix(torch.from_numpy(inverse), torch.from_numpy(points)).numpy()  # where each reference px reads
    grid = torch.from_numpy(
        np.stack([src[:, 0] / (width - 1) * 2 - 1, src[:, 1] / (height - 1) * 2 - 1], 1).reshape(1, height, width, 2)
    ).float()
    template = base.template.cpu()
    reference = F.grid_sample(template, grid, mode="bilinear", padding_mode="border", align_corners=True)
    init = homography_from_corners(
        corners, apply_matrix(torch.from_numpy(truth), torch.from_numpy(corners)).numpy() + 0.02 * width
    )
    label = f"synthetic ({base.name} img1 warped, init {pixel_error(init, truth, height, width):.1f} px)"
    runs = {
        "kornia_lk (default)": lambda: lk_align(template.to(device), reference.to(device), init, {})[0],
        "ECC": lambda: ecc_align(gray_numpy(template), gray_numpy(reference), init, ecc_levels(height, width)),
        "ImageRegistrator": lambda: registrator_align(template.to(device), reference.to(device), init, reg_iterations)[
            0
        ],
    }
    for method, run in runs.items():
        try:
            err = pixel_error(run(), truth, height, width)
        except cv2.error:
            err = math.nan
        checks.append({"check": f"{method}: {label}", "pair": base.name, "size": f"{height}x{width}", "err": err})
    return checks


def bench_pairs(
    args: argparse.Namespace, device: torch.device, report: Report
) -> tuple[list[dict], list[dict], list[dict]] | None:
    """Part 1; ``None`` (after reporting why) when the Oxford data are not there."""
    missing = [p for p in args.pairs if not (OXFORD / p / "H1to2p").is_file()]
    if missing:
        report.line(
            f"SKIPPED part 1 (real pairs): Oxford data not found for {missing} under {OXFORD.resolve()} "
            "(expected PAIR/img1.p?m, PAIR/img2.p?m and PAIR/H1to2p)."
        )
        return None
    rows: list[dict] = []
    split: list[dict] = []
    pairs_by_size = {size: [load_pair(name, size, device) for name in args.pairs] for size in args.sizes}
    normalised = {"pyramid": ImagePyramid(normalize="std")}  # standardised per level and channel
    for size, pairs in pairs_by_size.items():
        height, width = size
        levels = ecc_levels(height, width)
        for index, pair in enumerate(pairs):
            warm = 1 if index == 0 else 0  # one warm-up per method and size, on the first pair
            tuned = fast_options(pair.template)
            methods: list[tuple[str, Callable[[], tuple[np.ndarray, str]], int, int]] = [
                ("kornia_lk default", lambda p=pair: lk_align(p.template, p.reference, p.init, {}), args.repeats, warm),
                (
                    FAST_LABEL,
                    lambda p=pair, o=tuned: lk_align(p.template, p.reference, p.init, o),
                    args.repeats,
                    warm,
                ),
                (
                    NORMALISED_LABEL,
                    lambda p=pair: lk_align(p.template, p.reference, p.init, normalised),
                    args.repeats,
                    warm,
                ),
                (GRAY_LABEL, lambda p=pair: lk_align(p.template, p.reference, p.init, GRAY), args.repeats, warm),
                (
                    GRAY_FAST_LABEL,
                    lambda p=pair, o=tuned: lk_align(p.template, p.reference, p.init, {**o, **GRAY}),
                    args.repeats,
                    warm,
                ),
                (
                    f"OpenCV ECC ({levels} levels)",
                    lambda p=pair, n=levels: (ecc_align(p.gray_template, p.gray_reference, p.init, n), "ok"),
                    args.repeats,
                    warm,
                ),
                (
                    "kornia ImageRegistrator",
                    lambda p=pair: registrator_align(p.template, p.reference, p.init, args.registrator_iterations),
                    args.registrator_repeats,
                    0,
                ),
            ]
            if args.registrator_identity:
                methods.append(
                    (
                        "kornia ImageRegistrator (identity)",
                        lambda p=pair: registrator_align(p.template, p.reference, None, args.registrator_iterations),
                        args.registrator_repeats,
                        0,
                    )
                )
            init_err = pixel_error(pair.init, pair.truth, height, width)
            rows.append(_row(pair, "initial homography H0", math.nan, init_err, "-"))
            for method, run, repeats, warmup in methods:
                try:
                    ms, (matrix, note) = time_call(run, repeats, device, warmup=warmup)
                    err = pixel_error(matrix, pair.truth, height, width)
                except cv2.error as error:
                    ms, err, note = math.nan, math.nan, f"FAILED: cv2.error {str(error).strip().splitlines()[-1][:60]}"
                rows.append(_row(pair, method, ms, err, note))
                print(f"  {pair.name} {height}x{width} {method}: {ms:.1f} ms, {err:.3f} px", file=sys.stderr)
    _add_ratios(rows)
    checks = convention_checks(pairs_by_size[args.sizes[0]], device, args.registrator_iterations)
    for size, pairs in pairs_by_size.items():
        for label, options in (("default", {}), ("tuned", fast_options(pairs[0].template))):
            for record in align_time_split(pairs[0], options, device):
                split.append({"pair": pairs[0].name, "size": f"{size[0]}x{size[1]}", "settings": label, **record})
    return rows, checks, split


def profiled_ranges(fn: Callable[[], object], device: torch.device) -> tuple[float, list[tuple[str, float]]]:
    """One call of ``fn`` under ``torch.profiler`` (CPU activity): its wall time in ms and the LK layer's ranges
    (``PREPARE``, ``ITERATE``) in the order they ran, with their durations in ms. The profiler records every
    operator, which slows the call down: compare ranges with the profiled call's time, not with an unprofiled one."""
    synchronize(device)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        fn()
        synchronize(device)
        total = (time.perf_counter() - start) * 1e3
    ranges = sorted((e for e in prof.events() if e.name in (PREPARE, ITERATE)), key=lambda e: e.time_range.start)
    return total, [(e.name, e.cpu_time_total / 1e3) for e in ranges]


def align_time_split(pair: Pair, options: dict, device: torch.device) -> list[dict]:
    """Where one ``kornia_lk.align`` call spends its time: per level that runs (coarsest first), the solver's setup
    (``kornia_lk.prepare``: the template side and the level's solver) and its iterations (``kornia_lk.iterate``),
    from one profiled call; the rest of that call; and the time of the same call without the profiler."""

    def run() -> kornia_lk.AlignmentResult:
        return lk_result(pair.template, pair.reference, pair.init, options)

    result = run()  # warm-up
    unprofiled, _ = time_call(run, 1, device, warmup=0)
    total, ranges = profiled_ranges(run, device)
    levels = ImagePyramid(mode="rgb")(pair.template)
    ran = [index for index in reversed(range(len(levels))) if int(result.iterations[0, index]) > 0]
    prepare = [ms for name, ms in ranges if name == PREPARE]
    iterate = [ms for name, ms in ranges if name == ITERATE]
    records = []
    for index, prepare_ms, iterate_ms in zip(ran, prepare, iterate, strict=True):
        height, width = levels[index].features.shape[-2:]
        iterations = int(result.iterations[0, index])
        records.append(
            {
                "level": f"{height}x{width}",
                "prepare_ms": prepare_ms,
                "iterate_ms": iterate_ms,
                "iterations": iterations,
                "ms_per_iteration": iterate_ms / iterations,
            }
        )
    inside = sum(r["prepare_ms"] + r["iterate_ms"] for r in records)
    records.append({"level": "rest (pyramids, checks, frames)", "prepare_ms": math.nan, "iterate_ms": total - inside})
    records.append({"level": "total align(), profiled", "prepare_ms": math.nan, "iterate_ms": total})
    records.append({"level": "total align(), not profiled", "prepare_ms": math.nan, "iterate_ms": unprofiled})
    return records


def _row(pair: Pair, method: str, ms: float, err: float, note: str) -> dict:
    return {
        "pair": f"{pair.name} 1->2",
        "size": f"{pair.size[0]}x{pair.size[1]}",
        "method": method,
        "time_ms": ms,
        "corner_error_px": err,
        "note": note,
    }


def _add_ratios(rows: list[dict]) -> None:
    """Per row: its time over ECC's and ImageRegistrator's over its own, for the same pair and size."""
    for row in rows:
        same = [r for r in rows if (r["pair"], r["size"]) == (row["pair"], row["size"])]
        ecc = next(r for r in same if r["method"].startswith("OpenCV ECC"))
        reg = next(r for r in same if r["method"] == "kornia ImageRegistrator")
        row["time_over_ecc"] = row["time_ms"] / ecc["time_ms"] if ecc["time_ms"] > 0 else math.nan
        row["registrator_over_time"] = reg["time_ms"] / row["time_ms"] if row["time_ms"] > 0 else math.nan
        if row["method"].startswith("kornia_lk"):
            acc = row["corner_error_px"] <= ecc["corner_error_px"] or math.isnan(ecc["corner_error_px"])
            row["targets"] = (
                f"err{'<=' if acc else '>'}ECC "
                f"t/ECC{'<=' if row['time_over_ecc'] <= 1.0 else '>'}1 "
                f"IR/t{'>=' if row['registrator_over_time'] >= 30 else '<'}30"
            )
        else:
            row["targets"] = ""


def pyramid_summary(pyramid: ImagePyramid, sizes: list[tuple[int, int]]) -> str:
    """How many levels ``pyramid`` makes at each size, and its coarsest level."""
    parts = []
    for height, width in sizes:
        levels = pyramid(torch.zeros(1, 3, height, width))
        coarse_h, coarse_w = levels[-1].features.shape[-2:]
        parts.append(f"{len(levels)} levels at {height}x{width} (coarsest {coarse_h}x{coarse_w})")
    return ", ".join(parts)


def print_pairs(
    rows: list[dict], checks: list[dict], split: list[dict], args: argparse.Namespace, report: Report
) -> None:
    """The tables of part 1."""
    headers = ["pair", "size", "method", "time ms", "err px", "t/t_ECC", "t_IR/t", "targets", "note"]
    table = [
        [
            r["pair"],
            r["size"],
            r["method"],
            r["time_ms"],
            r["corner_error_px"],
            "" if r["method"].startswith("initial") else f"{r['time_over_ecc']:.2f}x",
            "" if r["method"].startswith("initial") else f"{r['registrator_over_time']:.2f}x",
            r["targets"],
            r["note"],
        ]
        for r in rows
    ]
    report.table(
        "Part 1: real pairs, all methods from the same H0 (targets for kornia_lk: err <= ECC, t/t_ECC <= 1.0x, "
        f"t_IR/t >= 30x); time: median of {args.repeats} runs (one warm-up run per method and size, on the first "
        f"pair; ImageRegistrator: {args.registrator_repeats} run(s), no warm-up)",
        headers,
        table,
    )
    defaults = kornia_lk.LucasKanade()  # the library defaults, described as they are now
    pyramid = defaults.pyramid
    schedules = ", ".join(f"{fast_options(torch.zeros(1, 3, h, w))['iterations']} at {h}x{w}" for h, w in args.sizes)
    report.note(
        "kornia_lk default: align(t, r, warp='homography', pyramid='rgb', init=H0) with the library defaults: "
        f"tol={defaults.options.tol:g} level px, {defaults.iterations} it/level, ImagePyramid(num_levels="
        f"{pyramid.num_levels}, mode='{pyramid.mode}', min_size={pyramid.min_size}):\n"
        f"{pyramid_summary(pyramid, args.sizes)}; a stop test after every iteration on the CPU (every 4th on "
        "accelerators).",
        f"kornia_lk tuned: same with tol={FAST_TOL} and no iterations on the coarsest level (iterations {schedules}, "
        "finest first).",
        "kornia_lk rgb-normalised: same as default with pyramid=ImagePyramid(normalize='std'): every level "
        "standardised per channel,\ninvariant to a global gain and bias of each channel (leuven's exposure change).",
        "kornia_lk gray / gray tuned: default / tuned with pyramid='gray' (one luminance channel, as ECC aligns): "
        "the like-for-like rows for t/t_ECC.",
        f"OpenCV ECC: cv2.findTransformECC(gray1, gray2, W, MOTION_HOMOGRAPHY, COUNT|EPS {ECC_ITERATIONS} it / "
        f"eps {ECC_EPS:g}, gaussFiltSize {ECC_GAUSS}) per level of a cv2.pyrDown pyramid (coarsest side >= "
        f"{ECC_MIN_SIDE}), CPU.",
        f"ImageRegistrator: kornia defaults (Adam lr 1e-3, L1 loss, 5 levels, <= {args.registrator_iterations} "
        "it/level, tolerance 1e-4) on RGB, warm-started at H0 through a model whose reset_model() loads H0\n"
        "(register() always calls reset_model(), so a plain ImageRegistrator starts from the identity).",
        f"H0: ground truth with each corner coordinate moved by a seeded offset in +-{PERTURBATION:.0%} of the width.",
    )
    lk_rows = [r for r in rows if r["method"].startswith("kornia_lk")]
    summary = []
    for method in dict.fromkeys(r["method"] for r in lk_rows):
        for size in dict.fromkeys(r["size"] for r in lk_rows):
            sel = [r for r in lk_rows if (r["method"], r["size"]) == (method, size)]
            summary.append(
                [
                    method,
                    size,
                    _geomean([r["time_over_ecc"] for r in sel]),
                    _geomean([r["registrator_over_time"] for r in sel]),
                    f"{sum('err<=ECC' in r['targets'] for r in sel)}/{len(sel)}",
                ]
            )
    report.table(
        "Part 1 summary (geometric means over pairs)", ["method", "size", "t/t_ECC", "t_IR/t", "err<=ECC"], summary
    )
    report.table(
        "Convention checks (corner error in px; started from the ground truth or from a near init on a synthetic "
        "warp: small = conventions right)",
        ["check", "size", "err px"],
        [
            [c["check"] if "synthetic" in c["check"] else f"{c['check']} ({c['pair']})", c["size"], c["err"]]
            for c in checks
        ],
    )
    report.table(
        "Part 1b: where one kornia_lk.align call spends its time (first pair; torch.profiler ranges "
        f"{PREPARE} and {ITERATE} of one profiled call, which the profiler slows down)",
        ["pair", "size", "settings", "level", "prepare ms", "iterations", "iterate ms", "ms/iteration"],
        [
            [
                r["pair"],
                r["size"],
                r["settings"],
                r["level"],
                r["prepare_ms"],
                r.get("iterations", ""),
                r["iterate_ms"],
                r.get("ms_per_iteration", ""),
            ]
            for r in split
        ],
    )


def _geomean(values: list[float]) -> float:
    good = [v for v in values if v > 0 and math.isfinite(v)]
    return math.exp(sum(math.log(v) for v in good) / len(good)) if good else math.nan


# ---------------------------------------------------------------------------------------------------------------------
# part 2: one LK iteration
# ---------------------------------------------------------------------------------------------------------------------
def smooth_features(channels: int, height: int, width: int, device: torch.device, seed: int = 0) -> Tensor:
    """``(1, C, H, W)`` blurred noise in [0, 1]: random but smooth, like CNN features."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(1, channels, height, width, generator=generator)
    blurred = gaussian_blur2d(noise, (13, 13), (2.5, 2.5), border_type="reflect")
    low, high = blurred.amin(dim=(2, 3), keepdim=True), blurred.amax(dim=(2, 3), keepdim=True)
    return ((blurred - low) / (high - low)).to(device)


def make_level(channels: int, height: int, width: int, device: torch.device) -> tuple[PyramidLevel, PyramidLevel]:
    """A one-level pyramid of smooth features (stride 1: level pixels are input pixels) and its reference, the
    template moved by a small homography."""
    template = smooth_features(channels, height, width, device)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    truth = homography_from_corners(corners, corners + np.array([[1, -1], [-1, 2], [2, 1], [-1, -1]]) * 2 / width)
    points = torch.stack(torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij"))
    points = points.flip(0).permute(1, 2, 0).reshape(-1, 2).double()
    grid = apply_matrix(torch.from_numpy(np.linalg.inv(truth)), points).float().view(1, height, width, 2)
    reference = F.grid_sample(template, grid.to(device), mode="bilinear", padding_mode="border", align_corners=True)
    return tuple(PyramidLevel(features, (1.0, 1.0), (0.0, 0.0), "level0") for features in (template, reference))


def copy_bandwidth(device: torch.device, megabytes: int = 256, repeats: int = 7) -> float:
    """GB/s of ``dst.copy_(src)`` on float32 tensors of ``megabytes``, counting read + write bytes."""
    src = torch.ones(megabytes * 2**20 // 4, device=device)
    dst = torch.zeros_like(src)
    ms, _ = time_call(lambda: dst.copy_(src), repeats, device, warmup=2)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


def profile_iteration(iteration: Callable[[], object], device: torch.device, runs: int) -> list[dict]:
    """Top operators of ``iteration()`` (one ``align_levels`` call of one iteration) by self time (torch.profiler),
    counting only those inside the LK layer's ``kornia_lk.iterate`` range."""
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    for _ in range(2):
        iteration()
    synchronize(device)
    with profile(activities=activities, record_shapes=True) as prof:
        for _ in range(runs):
            iteration()
        synchronize(device)
    key = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    totals: dict[tuple[str, str], list[float]] = defaultdict(lambda: [0.0, 0])
    for event in prof.events():
        if event.name != ITERATE and _inside(event, ITERATE):
            total = totals[(event.name, str(event.input_shapes)[:70])]
            total[0] += getattr(event, key)
            total[1] += 1
    overall = sum(total for total, _ in totals.values()) or 1.0
    ranked = sorted(totals.items(), key=lambda item: item[1][0], reverse=True)
    return [
        {
            "op": op,
            "shapes": shapes,
            "ms_per_iteration": total / 1e3 / runs,
            "share": total / overall,
            "calls_per_iteration": count / runs,
        }
        for (op, shapes), (total, count) in ranked[:10]
    ]


def _inside(event: object, label: str) -> bool:
    """Whether a profiler event ran within a range named ``label``."""
    parent = event.cpu_parent
    while parent is not None:
        if parent.name == label:
            return True
        parent = parent.cpu_parent
    return False


def bench_iteration(args: argparse.Namespace, device: torch.device) -> dict:
    """Part 2."""
    bandwidth = copy_bandwidth(device)
    out: dict = {"copy_bandwidth_gbs": bandwidth, "levels": []}
    configs = [(64, 224, 224, True), (3, 480, 640, False)]
    lk = kornia_lk.LucasKanade("homography", pyramid=None, iterations=1, detach=True)
    # The same level run for up to 1 + STEADY_ITERATIONS iterations (tol 0): the difference to one iteration over
    # the further iterations run is one iteration's cost without the level's setup.
    lk_steady = kornia_lk.LucasKanade(
        "homography", pyramid=None, iterations=1 + STEADY_ITERATIONS, tol=0.0, detach=True
    )
    for channels, height, width, main in configs:
        template, reference = make_level(channels, height, width, device)
        prepared = lk.prepare([template])
        identity = lk.warp.identity(1, device=device, dtype=template.features.dtype)

        def iteration(prepared=prepared, reference=reference) -> object:
            return lk.align_levels(prepared, [reference])

        runs = args.iteration_runs if main else max(5, args.iteration_runs // 2)
        prepare_ms, _ = time_call(lambda t=template: lk.prepare([t]), max(3, runs // 4), device)
        cost_ms, _ = time_call(
            lambda p=prepared, r=reference, i=identity: lk.cost_at(p, [r], i), runs, device, warmup=2
        )
        iteration_ms, _ = time_call(iteration, runs, device, warmup=2)
        longer_ms, longer = time_call(
            lambda p=prepared, r=reference: lk_steady.align_levels(p, [r]), max(3, runs // 2), device, warmup=1
        )
        ran = int(longer.iterations.max())  # fewer where the step reaches exactly 0 (converged at tol 0)
        steady_ms = (longer_ms - iteration_ms) / (ran - 1) if ran > 1 else math.nan
        ranges = [profiled_ranges(iteration, device)[1] for _ in range(max(3, runs // 4))]
        iterate_ms = statistics.median(sum(ms for name, ms in found if name == ITERATE) for found in ranges)
        nbytes = 4 * channels * height * width * 4
        bound_ms = nbytes / (bandwidth * 1e9) * 1e3
        by_threads = {}
        if main:
            default_threads = torch.get_num_threads()
            for threads in sorted({1, default_threads}):
                torch.set_num_threads(threads)
                by_threads[threads], _ = time_call(iteration, runs, device, warmup=2)
            torch.set_num_threads(default_threads)
        level = {
            "features": f"{channels}x{height}x{width}",
            "iteration_ms_by_threads": by_threads,
            "prepare_ms": prepare_ms,
            "cost_at_ms": cost_ms,
            "iteration_ms": iteration_ms,
            "iterate_range_ms": iterate_ms,
            "steady_ms": steady_ms,
            "bytes": nbytes,
            "bound_ms": bound_ms,
            "ratio": steady_ms / bound_ms,
            "main": main,
            "profile": profile_iteration(iteration, device, max(5, runs // 2)),
        }
        out["levels"].append(level)
    return out


def print_iteration(result: dict, report: Report) -> None:
    """The tables of part 2."""
    bandwidth = result["copy_bandwidth_gbs"]
    rows = [
        [
            lv["features"],
            lv["iteration_ms"],
            lv["steady_ms"],
            lv["iterate_range_ms"],
            lv["cost_at_ms"],
            lv["prepare_ms"],
            f"{lv['bytes'] / 1e6:.1f} MB",
            bandwidth,
            lv["bound_ms"],
            f"{lv['ratio']:.1f}x",
            (f"<= {ITERATION_TARGET:g} target: " + ("met" if lv["ratio"] <= ITERATION_TARGET else "MISSED"))
            if lv["main"]
            else "(for reference)",
        ]
        for lv in result["levels"]
    ]
    report.table(
        "Part 2: one LK iteration (homography, L2): iter ms = LucasKanade(iterations=1).align_levels(prepared, "
        "[reference]) on a one-level pyramid (the level's solver set up from the prepared template, then one "
        "evaluate + solve + update), median",
        [
            "features",
            "iter ms",
            "steady ms",
            f"{ITERATE} ms",
            "cost_at ms",
            "prepare ms",
            "bytes",
            "copy GB/s",
            "bound ms",
            "ratio",
            "target",
        ],
        rows,
    )
    report.note(
        *(
            f"{lv['features']} with torch.set_num_threads({threads}): iter ms {ms:.1f} "
            f"({ms / lv['bound_ms']:.1f}x the bound)"
            for lv in result["levels"]
            for threads, ms in lv["iteration_ms_by_threads"].items()
        ),
        f"steady ms: one iteration without the level's setup, (t(n) - iter ms) / (n - 1) for a run of n iterations "
        f"(at most {1 + STEADY_ITERATIONS}, tol 0), the figure the target is read on.",
        f"{ITERATE} ms: the iteration alone (the layer's profiler range, median of profiled calls); cost_at ms: "
        "LucasKanade.cost_at(prepared, [reference], identity), the setup and one evaluation; prepare ms: "
        "LucasKanade.prepare([template]), the template side.",
        "bytes = 4 x C x H x W x 4 (template, sampled reference, 2 gradient channels, float32); bound = bytes / "
        "copy bandwidth (dst.copy_(src), 256 MB float32, read + write counted); ratio = steady ms / bound.",
    )
    for lv in result["levels"]:
        report.table(
            f"Part 2 profile, {lv['features']}: top operators inside {ITERATE} by self time",
            ["op", "input shapes", "ms/iter", "share", "calls/iter"],
            [
                [p["op"], p["shapes"], p["ms_per_iteration"], f"{p['share']:.0%}", p["calls_per_iteration"]]
                for p in lv["profile"]
            ],
        )


# ---------------------------------------------------------------------------------------------------------------------
# part 3: torch.compile of the layer
# ---------------------------------------------------------------------------------------------------------------------
#: Part 3's levels ``(channels, side)``: a coarse gray level, a fine gray level, a fine VGG-like level.
COMPILE_LEVELS = ((1, 28), (1, 224), (64, 224))


def bench_compile(device: torch.device, iterations: int = 10, runs: int = 7) -> list[dict]:
    """Part 3: ``torch.compile(lk.align_levels)`` against eager on one-level pyramids: the first call (compilation),
    the second, and the time of a call of ``iterations`` iterations after both, with the largest parameter
    difference from eager."""
    rows = []
    for channels, side in COMPILE_LEVELS:
        torch._dynamo.reset()  # each level compiles from nothing, as in a fresh process
        template, reference = make_level(channels, side, side, device)
        lk = kornia_lk.LucasKanade("homography", pyramid=None, iterations=iterations, detach=True, tol=0.0)
        prepared = lk.prepare([template])
        compiled = torch.compile(lk.align_levels)
        calls = []
        for _ in range(2):
            begin = time.perf_counter()
            result = compiled(prepared, [reference])
            synchronize(device)
            calls.append(time.perf_counter() - begin)
        eager = lk.align_levels(prepared, [reference])
        eager_ms, _ = time_call(lambda p=prepared, r=reference, m=lk: m.align_levels(p, [r]), runs, device, warmup=1)
        compiled_ms, _ = time_call(lambda p=prepared, r=reference, c=compiled: c(p, [r]), runs, device, warmup=1)
        rows.append(
            {
                "features": f"{channels}x{side}x{side}",
                "first_call_s": calls[0],
                "second_call_s": calls[1],
                "eager_ms": eager_ms / int(eager.iterations.sum()),
                "compiled_ms": compiled_ms / int(result.iterations.sum()),
                "iterations": [int(eager.iterations.sum()), int(result.iterations.sum())],
                "max_param_difference": float((result.params - eager.params).abs().max()),
            }
        )
        print(f"  compile {rows[-1]}", file=sys.stderr)
    return rows


def print_compile(rows: list[dict], report: Report) -> None:
    """The table of part 3."""
    report.table(
        "Part 3: torch.compile(LucasKanade.align_levels) against eager, one-level pyramid (homography, L2, tol 0: "
        "every iteration runs); ms per iteration after the two compiling calls, best of 7",
        ["features", "first call s", "second call s", "eager ms/it", "compiled ms/it", "compiled/eager", "max |dp|"],
        [
            [
                r["features"],
                r["first_call_s"],
                r["second_call_s"],
                r["eager_ms"],
                r["compiled_ms"],
                f"{r['compiled_ms'] / r['eager_ms']:.2f}x",
                f"{r['max_param_difference']:.1e}",
            ]
            for r in rows
        ],
    )
    report.note(
        "The layer is compiled with its graph breaks (the host checks between iterations); the iteration between them "
        "compiles whole. Where the second call is slow it compiled again (shapes the first call had taken as "
        "static).",
    )


# ---------------------------------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--sizes", type=parse_sizes, default=parse_sizes("224x224,480x640"), help="HxW,HxW,...")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per method (median), after one warm-up")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="device of the torch methods")
    parser.add_argument("--json", type=Path, default=None, help="write all measured rows to this JSON file")
    parser.add_argument("--markdown", type=Path, default=None, help="write the printed tables to this Markdown file")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    parser.add_argument("--pairs", type=lambda s: s.split(","), default=list(DEFAULT_PAIRS), help="Oxford scenes")
    parser.add_argument("--registrator-repeats", type=int, default=1, help="timed ImageRegistrator runs (median)")
    parser.add_argument("--registrator-iterations", type=int, default=100, help="ImageRegistrator iterations/level")
    parser.add_argument("--registrator-identity", action="store_true", help="also run ImageRegistrator from identity")
    parser.add_argument("--iteration-runs", type=int, default=20, help="timed runs of the part-2 iteration")
    parser.add_argument(
        "--only", choices=("pairs", "iteration", "compile"), default=None, help="run one part only (compile: part 3)"
    )
    parser.add_argument("--compile", action="store_true", help="also run part 3 (torch.compile; minutes)")
    args = parser.parse_args(argv)

    if args.device == "cuda" and not torch.cuda.is_available():
        print("SKIPPED: --device cuda requested but torch.cuda.is_available() is False")
        return 0
    device = torch.device(args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cv2.setNumThreads(torch.get_num_threads())
    started = time.perf_counter()
    meta = {**environment(device), "opencv_threads": cv2.getNumThreads()}
    load = meta["load_average_at_start"]
    report = Report()
    report.heading("kornia_lk alignment benchmark")
    report.note(
        f"torch {meta['torch']}, kornia {meta['kornia']}, opencv {meta['opencv']}, numpy {meta['numpy']}, "
        f"python {meta['python']}",
        f"device {meta['device']}, {meta['cpu_count']} CPU cores, torch threads {meta['torch_threads']}, opencv "
        f"threads {meta['opencv_threads']}, load average at start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
        "(1 / 5 / 15 min)",
    )
    output: dict = {"meta": meta}
    if args.only in (None, "pairs"):
        part1 = bench_pairs(args, device, report)
        if part1 is not None:
            output["pairs"], output["checks"], output["align_time_split"] = part1
            print_pairs(*part1, args, report)
        else:
            output["pairs_skipped"] = f"Oxford data not found under {OXFORD.resolve()}"
    if args.only in (None, "iteration"):
        with torch.no_grad():
            output["iteration"] = bench_iteration(args, device)
        print_iteration(output["iteration"], report)
    if args.only == "compile" or (args.compile and args.only is None):
        with torch.no_grad():
            output["compile"] = bench_compile(device)
        print_compile(output["compile"], report)
    meta["total_seconds"] = time.perf_counter() - started
    meta["load_average_at_end"] = load_average()
    report.line(f"total {meta['total_seconds']:.0f} s; load average at end {meta['load_average_at_end'][0]:.2f}")
    write_outputs(output, report, args.json, args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
