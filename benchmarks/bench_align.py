"""Benchmark: ``kornia_lk.align`` against OpenCV ECC and kornia's ``ImageRegistrator``, and the cost of one
Lucas-Kanade iteration against the memory-bandwidth bound.

Usage::

    .venv/bin/python benchmarks/bench_align.py [--sizes 224x224,480x640] [--repeats N] [--device cpu|cuda]
                                               [--json FILE] [--threads T] [--pairs graf,boat,leuven,bikes]
                                               [--only pairs|iteration] [--registrator-identity]

Part 1 aligns real Oxford pairs (image 1 -> image 2, ground truth ``H1to2p``) resized to each size (``HxW``); every
method starts from the same initial homography (the ground truth with its corners moved by a fixed, seeded random
offset) and is scored by wall time (median over repeats, after a warm-up) and mean corner error in pixels. Part 1b
splits one ``align`` call into the per-level precompute and iterations of the solver.

Part 2 times one inverse-compositional iteration on a 64-channel 224x224 level, compares it with the time needed
just to stream the data it must read (template, sampled reference and two gradient channels per feature channel) at
the measured copy bandwidth, breaks the iteration (and the level's precomputation) down into its stages, profiles it,
and measures drop-in alternatives for the most expensive stages (checked to give the same numbers).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import statistics
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import kornia
import numpy as np
import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d, spatial_gradient
from kornia.geometry.transform import HomographyWarper, ImageRegistrator
from kornia.geometry.transform.image_registrator import Homography as RegistratorHomography
from torch import Tensor

import kornia_lk
from kornia_lk.geometry import apply_matrix, corner_error, normalization_frame
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import ImagePyramid
from kornia_lk.solver import LevelSolver, SolverOptions
from kornia_lk.warps import make_warp

DATA_ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
OXFORD = DATA_ROOT / "oxford"
DEFAULT_PAIRS = ("graf", "boat", "leuven", "bikes")
#: Each corner coordinate of the initial homography is moved by up to this fraction of the image width.
PERTURBATION = 0.04
#: OpenCV ECC settings (per pyramid level).
ECC_ITERATIONS, ECC_EPS, ECC_GAUSS, ECC_MIN_SIDE = 50, 1e-5, 5, 32
#: Tuned kornia_lk settings: a looser step tolerance, no iterations on the coarsest level, and a stop check after
#: every iteration (the default checks every 4th, running up to 3 unneeded iterations per level).
FAST_TOL = 0.03
FAST_LABEL = f"kornia_lk tuned (tol={FAST_TOL})"


# ---------------------------------------------------------------------------------------------------------------------
# small utilities
# ---------------------------------------------------------------------------------------------------------------------
def synchronize(device: torch.device) -> None:
    """Wait for queued device work (a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> tuple[float, object]:
    """Median wall time in ms of ``fn()`` over ``repeats`` calls after ``warmup`` calls; also the last result."""
    result = None
    for _ in range(warmup):
        result = fn()
    synchronize(device)
    times = []
    for _ in range(max(repeats, 1)):
        start = time.perf_counter()
        result = fn()
        synchronize(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times), result


def print_table(title: str, headers: list[str], rows: list[list[object]]) -> None:
    """Print a plain-text table with a title line."""
    cells = [[_cell(value) for value in row] for row in rows]
    widths = [max(len(h), *(len(row[i]) for row in cells)) if cells else len(h) for i, h in enumerate(headers)]
    print(f"\n{title}")
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
    print(line)
    print("-" * len(line))
    for row in cells:
        print(
            "  ".join(
                value.rjust(w) if _numeric(value) else value.ljust(w) for value, w in zip(row, widths, strict=True)
            )
        )


def _cell(value: object) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if abs(value) >= 100:
            return f"{value:.0f}"
        if abs(value) >= 10:
            return f"{value:.1f}"
        return f"{value:.3g}" if abs(value) < 0.01 and value != 0 else f"{value:.2f}"
    return str(value)


def _numeric(text: str) -> bool:
    try:
        float(text.rstrip("x%"))
    except ValueError:
        return False
    return True


def homography_from_corners(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 homography (float64) mapping four points ``src`` onto ``dst`` (each ``(4, 2)``)."""
    rows, rhs = [], []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        rhs += [u, v]
    h = np.linalg.solve(np.asarray(rows, dtype=np.float64), np.asarray(rhs, dtype=np.float64))
    return np.append(h, 1.0).reshape(3, 3)


def resize_frame(width_from: int, height_from: int, width_to: int, height_to: int) -> np.ndarray:
    """Matrix mapping pixels of a ``(height_to, width_to)`` resized image to pixels of the original (centres)."""
    sx, sy = width_from / width_to, height_from / height_to
    return np.array([[sx, 0.0, (sx - 1) / 2], [0.0, sy, (sy - 1) / 2], [0.0, 0.0, 1.0]])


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
def gray_numpy(image: Tensor) -> np.ndarray:
    """``(1, 3, H, W)`` RGB tensor in [0, 1] -> ``(H, W)`` float32 luminance (ITU-R 601, as OpenCV)."""
    rgb = image[0].detach().cpu().double().numpy()
    return np.ascontiguousarray((0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]).astype(np.float32))


def ecc_levels(height: int, width: int) -> int:
    """Number of ECC pyramid levels: halve while the smaller side stays >= ``ECC_MIN_SIDE``."""
    levels, side = 1, min(height, width)
    while side // 2 >= ECC_MIN_SIDE:
        side //= 2
        levels += 1
    return levels


def ecc_align(template: np.ndarray, image: np.ndarray, init: np.ndarray, levels: int) -> np.ndarray:
    """Coarse-to-fine ``cv2.findTransformECC`` (``MOTION_HOMOGRAPHY``) on ``cv2.pyrDown`` pyramids.

    ``findTransformECC(template, input, W)`` finds ``W`` with ``input(W x) ~ template(x)``: it maps template pixels
    to input pixels, the convention of the Oxford ``H1to2p`` with template = image 1 and input = image 2.
    Raises ``cv2.error`` when ECC does not converge.
    """
    tpl, img = [template], [image]
    for _ in range(levels - 1):
        tpl.append(cv2.pyrDown(tpl[-1]))
        img.append(cv2.pyrDown(img[-1]))
    steps = [resize_frame(a.shape[1], a.shape[0], b.shape[1], b.shape[0]) for a, b in itertools.pairwise(tpl)]
    warp = init.astype(np.float64)
    for step in steps:  # into the coarsest level's pixels
        warp = np.linalg.inv(step) @ warp @ step
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, ECC_ITERATIONS, ECC_EPS)
    for level in reversed(range(levels)):
        w32 = (warp / warp[2, 2]).astype(np.float32)
        _, w32 = cv2.findTransformECC(tpl[level], img[level], w32, cv2.MOTION_HOMOGRAPHY, criteria, None, ECC_GAUSS)
        warp = w32.astype(np.float64)
        if level > 0:
            step = steps[level - 1]
            warp = step @ warp @ np.linalg.inv(step)
    return warp / warp[2, 2]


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


def lk_align(template: Tensor, reference: Tensor, init: np.ndarray, options: dict) -> tuple[np.ndarray, str]:
    """``kornia_lk.align(template, reference, warp="homography", pyramid="rgb", init=init, **options)``."""
    init_t = torch.from_numpy(init).to(template)[None]
    result = kornia_lk.align(template, reference, warp="homography", pyramid="rgb", init=init_t, **options)
    its = ",".join(str(int(n)) for n in result.iterations[0].tolist())
    note = f"{'conv' if bool(result.converged[0]) else 'NOT conv'}; it/level={its}"
    return result.matrix[0].detach().double().cpu().numpy(), note


def fast_options(template: Tensor) -> dict:
    """The tuned ``kornia_lk`` options: ``tol=FAST_TOL``, the coarsest pyramid level skipped, ``check_every=1``."""
    levels = len(ImagePyramid(mode="rgb")(template))
    return {"tol": FAST_TOL, "iterations": [50] * (levels - 1) + [0] if levels > 1 else 50, "check_every": 1}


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
    resized = [
        F.interpolate(im, size=size, mode="bilinear", align_corners=False, antialias=True).clamp(0.0, 1.0)
        for im in images
    ]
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


def bench_pairs(args: argparse.Namespace, device: torch.device) -> tuple[list[dict], list[dict], list[dict]] | None:
    """Part 1; ``None`` (after printing why) when the Oxford data are not there."""
    missing = [p for p in args.pairs if not (OXFORD / p / "H1to2p").is_file()]
    if missing:
        print(
            f"\nSKIPPED part 1 (real pairs): Oxford data not found for {missing} under {OXFORD.resolve()} "
            "(expected <pair>/img1.p?m, img2.p?m and H1to2p)."
        )
        return None
    rows: list[dict] = []
    split: list[dict] = []
    pairs_by_size = {size: [load_pair(name, size, device) for name in args.pairs] for size in args.sizes}
    for size, pairs in pairs_by_size.items():
        height, width = size
        levels = ecc_levels(height, width)
        for index, pair in enumerate(pairs):
            warm = 1 if index == 0 else 0  # one warm-up per method and size, on the first pair
            methods: list[tuple[str, Callable[[], tuple[np.ndarray, str]], int, int]] = [
                ("kornia_lk default", lambda p=pair: lk_align(p.template, p.reference, p.init, {}), args.repeats, warm),
                (
                    FAST_LABEL,
                    lambda p=pair: lk_align(p.template, p.reference, p.init, fast_options(p.template)),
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


def align_time_split(pair: Pair, options: dict, device: torch.device) -> list[dict]:
    """Where one ``kornia_lk.align`` call spends its time: per level, the ``LevelSolver`` precompute and iterations
    (timed by wrapping the class that ``kornia_lk.lk`` uses for the duration of one call), and the rest."""
    import kornia_lk.lk as lk_module

    original = lk_module.LevelSolver
    records: list[dict] = []

    class TimedSolver(original):
        def __init__(self, *args, **kwargs) -> None:
            synchronize(device)
            start = time.perf_counter()
            super().__init__(*args, **kwargs)
            synchronize(device)
            records.append(
                {"level": f"{self.height}x{self.width}", "precompute_ms": (time.perf_counter() - start) * 1e3}
            )

        def run(self, params: Tensor, iterations: int):
            synchronize(device)
            start = time.perf_counter()
            outcome = super().run(params, iterations)
            synchronize(device)
            records[-1]["iterate_ms"] = (time.perf_counter() - start) * 1e3
            records[-1]["iterations"] = int(outcome.iterations.max())
            return outcome

    lk_align(pair.template, pair.reference, pair.init, options)  # warm-up, unwrapped
    lk_module.LevelSolver = TimedSolver
    try:
        total, _ = time_call(lambda: lk_align(pair.template, pair.reference, pair.init, options), 1, device, warmup=0)
    finally:
        lk_module.LevelSolver = original
    for record in records:
        record["ms_per_iteration"] = record["iterate_ms"] / max(record["iterations"], 1)
    inside = sum(r["precompute_ms"] + r["iterate_ms"] for r in records)
    records.append(
        {"level": "rest (pyramids, checks, frames)", "precompute_ms": math.nan, "iterate_ms": total - inside}
    )
    records.append({"level": "total align()", "precompute_ms": math.nan, "iterate_ms": total})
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


def print_pairs(rows: list[dict], checks: list[dict], split: list[dict], args: argparse.Namespace) -> None:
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
    print_table(
        "Part 1: real pairs, all methods from the same H0 (targets for kornia_lk: err <= ECC, t/t_ECC <= 1.0x, "
        f"t_IR/t >= 30x); time: median of {args.repeats} runs (one warm-up run per method and size, on the first "
        f"pair; ImageRegistrator: {args.registrator_repeats} run(s), no warm-up)",
        headers,
        table,
    )
    print(
        "  kornia_lk default: align(t, r, warp='homography', pyramid='rgb', init=H0) (tol=1e-3 level px, "
        "50 it/level, 5-level RGB pyramid).\n"
        f"  kornia_lk tuned:   same with tol={FAST_TOL}, iterations=[50, 50, 50, 50, 0] (finest first: the "
        "coarsest level, 14x14 or 30x40 here, is skipped) and check_every=1 (stop right after convergence).\n"
        f"  OpenCV ECC: cv2.findTransformECC(gray1, gray2, W, MOTION_HOMOGRAPHY, COUNT|EPS {ECC_ITERATIONS} it / "
        f"eps {ECC_EPS:g}, gaussFiltSize {ECC_GAUSS}) per level of a cv2.pyrDown pyramid (coarsest side >= "
        f"{ECC_MIN_SIDE}), CPU.\n"
        f"  ImageRegistrator: kornia defaults (Adam lr 1e-3, L1 loss, 5 levels, <= {args.registrator_iterations} "
        "it/level, tolerance 1e-4) on RGB, warm-started at H0 through a model whose reset_model() loads H0\n"
        "    (register() always calls reset_model(), so a plain ImageRegistrator starts from the identity).\n"
        f"  H0: ground truth with each corner coordinate moved by a seeded offset in +-{PERTURBATION:.0%} of the width."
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
    print_table(
        "Part 1 summary (geometric means over pairs)", ["method", "size", "t/t_ECC", "t_IR/t", "err<=ECC"], summary
    )
    print_table(
        "Convention checks (corner error in px; started from the ground truth or from a near init on a synthetic "
        "warp: small = conventions right)",
        ["check", "size", "err px"],
        [
            [c["check"] if "synthetic" in c["check"] else f"{c['check']} ({c['pair']})", c["size"], c["err"]]
            for c in checks
        ],
    )
    print_table(
        "Part 1b: where one kornia_lk.align call spends its time (one call, first pair; LevelSolver wrapped)",
        ["pair", "size", "settings", "level", "precompute ms", "iterations", "iterate ms", "ms/iteration"],
        [
            [
                r["pair"],
                r["size"],
                r["settings"],
                r["level"],
                r["precompute_ms"],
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


def make_level(channels: int, height: int, width: int, device: torch.device) -> tuple[LevelSolver, Tensor, Callable]:
    """A level solver (homography, normalised frame) on smooth features; the reference is the template moved by a
    small homography. Returns the solver, start parameters (identity) and a solver factory."""
    template = smooth_features(channels, height, width, device)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    truth = homography_from_corners(corners, corners + np.array([[1, -1], [-1, 2], [2, 1], [-1, -1]]) * 2 / width)
    points = torch.stack(torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij"))
    points = points.flip(0).permute(1, 2, 0).reshape(-1, 2).double()
    grid = apply_matrix(torch.from_numpy(np.linalg.inv(truth)), points).float().view(1, height, width, 2)
    reference = F.grid_sample(template, grid.to(device), mode="bilinear", padding_mode="border", align_corners=True)
    warp = make_warp("homography", None).to(device=device, dtype=template.dtype)
    level_warp = warp.in_frame(normalization_frame(height, width, template))

    def build() -> LevelSolver:
        return LevelSolver(level_warp, template, reference, SolverOptions())

    return build(), warp.identity(1, device=device, dtype=template.dtype), build


def copy_bandwidth(device: torch.device, megabytes: int = 256, repeats: int = 7) -> float:
    """GB/s of ``dst.copy_(src)`` on float32 tensors of ``megabytes``, counting read + write bytes."""
    src = torch.ones(megabytes * 2**20 // 4, device=device)
    dst = torch.zeros_like(src)
    ms, _ = time_call(lambda: dst.copy_(src), repeats, device, warmup=2)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


class Laps:
    """Accumulates named stage times (ms) over several runs; medians per stage."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.times: dict[str, list[float]] = {}
        self._last = 0.0

    def start(self) -> None:
        synchronize(self.device)
        self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        synchronize(self.device)
        now = time.perf_counter()
        self.times.setdefault(name, []).append((now - self._last) * 1e3)
        self._last = now

    def medians(self) -> dict[str, float]:
        return {name: statistics.median(values) for name, values in self.times.items()}


def evaluate_in_stages(solver: LevelSolver, params: Tensor, laps: Laps) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The operations of ``LevelSolver.evaluate`` (batch 1, all samples), timed stage by stage."""
    b, num_params = params.shape
    n = solver.points.shape[0]
    laps.start()
    grid = apply_matrix(solver.warp.matrix(params), solver.points)
    finite_grid = torch.isfinite(grid).all(dim=-1)
    grid = torch.where(finite_grid[..., None], grid, torch.full_like(grid, -4.0))
    laps.lap("warp the pixel grid")
    sampled = F.grid_sample(
        solver.reference,
        grid.view(b, solver.height, solver.width, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    laps.lap("grid_sample (C channels)")
    residual = sampled - solver.template
    laps.lap("residual e = sampled - template")
    squared = (residual * residual).sum(1).flatten(1)
    laps.lap("squared norm sum_c e^2")
    vector_px = torch.einsum("bchw,bckhw->bkhw", residual, solver.gradient).flatten(2)
    laps.lap("q = sum_c g e (einsum)")
    mask = solver._border_weight(grid) * finite_grid.to(grid.dtype) * solver.template_valid
    finite = torch.isfinite(squared) & torch.isfinite(vector_px).all(dim=1)
    mask = torch.where(finite, mask, torch.zeros_like(mask))
    squared = torch.where(finite, squared, torch.zeros_like(squared))
    vector_px = torch.where(finite[:, None], vector_px, torch.zeros_like(vector_px))
    laps.lap("border mask, finiteness checks")
    rho, weight = solver.options.robust(squared, mask)
    total = mask.sum(1)
    cost = (mask * rho).sum(1) / total.clamp_min(1e-12)
    omega = mask * weight
    laps.lap("robust weights, cost")
    hessian = (omega @ solver.per_pixel_hessian[0]).view(b, num_params, num_params)
    laps.lap("Hessian: omega @ per-pixel (N, P*P)")
    weighted = (omega.unsqueeze(1) * vector_px).transpose(1, 2).reshape(b, 2 * n)
    vector = weighted @ solver.jacobian.reshape(-1, 2 * n, num_params)[0]
    laps.lap("vector: (omega q) @ J (2N, P)")
    return cost, hessian, vector, total / n


def precompute_in_stages(solver: LevelSolver, laps: Laps) -> None:
    """The operations of ``LevelSolver.__init__``, timed stage by stage."""
    template = solver.template
    height, width = solver.height, solver.width
    laps.start()
    finite = torch.isfinite(template).all(dim=1)
    template = torch.nan_to_num(template, nan=0.0, posinf=0.0, neginf=0.0)
    _ = finite.reshape(finite.shape[0], -1).to(template.dtype)
    laps.lap("finiteness, nan_to_num")
    gradient = spatial_gradient(template, mode=solver.options.gradient)
    scale = torch.tensor(solver.half, device=template.device, dtype=template.dtype).view(1, 1, 2, 1, 1)
    gradient = gradient * scale
    laps.lap("template gradient (sobel) * scale")
    ys = torch.linspace(-1.0, 1.0, height, device=template.device, dtype=template.dtype)
    xs = torch.linspace(-1.0, 1.0, width, device=template.device, dtype=template.dtype)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    points = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)
    jacobian = solver.warp.jacobian(points)
    laps.lap("points, warp Jacobian (N, 2, P)")
    g = gradient.flatten(3)
    txx = (g[:, :, 0] * g[:, :, 0]).sum(1)
    txy = (g[:, :, 0] * g[:, :, 1]).sum(1)
    tyy = (g[:, :, 1] * g[:, :, 1]).sum(1)
    laps.lap("structure tensor sum_c g g^T")
    dx, dy = jacobian[:, :, 0, :], jacobian[:, :, 1, :]
    outer_xx = dx.unsqueeze(-1) * dx.unsqueeze(-2)
    outer_xy = dx.unsqueeze(-1) * dy.unsqueeze(-2)
    outer_xy = outer_xy + outer_xy.transpose(-1, -2)
    outer_yy = dy.unsqueeze(-1) * dy.unsqueeze(-2)
    per_pixel = outer_xx * txx[..., None, None] + outer_xy * txy[..., None, None] + outer_yy * tyy[..., None, None]
    _ = per_pixel.flatten(2)
    laps.lap("per-pixel Hessian (N, P, P)")


# -- candidate replacements -------------------------------------------------------------------------------------------
#: Homography Jacobian in normalised coordinates as monomials: (coefficient, (power of x, power of y)) per parameter.
_DU = [(1, (1, 0)), (1, (0, 1)), (1, (0, 0)), (0, (0, 0)), (0, (0, 0)), (0, (0, 0)), (-1, (2, 0)), (-1, (1, 1))]
_DV = [(0, (0, 0)), (0, (0, 0)), (0, (0, 0)), (1, (1, 0)), (1, (0, 1)), (1, (0, 0)), (-1, (1, 1)), (-1, (0, 2))]


#: Candidate stages that run once per level, not per iteration.
OUTSIDE_LOOP = ("template gradient", "precompute")
#: The fused candidate covers the residual, its squared norm and q; the single-stage rows for those are left out of
#: the estimate.
FUSED_STAGE = "e, sum_c e^2 and q together"
COVERED = ("residual", "q = sum_c g e")


def homography_moment_tables() -> tuple[Tensor, Tensor]:
    """Linear maps from image moments to the Hessian (from 3 x 5 x 5 moments of w*txx, w*txy, w*tyy) and to the
    gradient vector (from 2 x 3 x 3 moments of w*qx, w*qy) of the homography, in float64."""
    rows = (_DU, _DV)
    hess = torch.zeros(3, 5, 5, 64, dtype=torch.float64)
    vec = torch.zeros(2, 3, 3, 8, dtype=torch.float64)
    for k in range(2):
        for p in range(8):
            cp, (ip, jp) = rows[k][p]
            if cp:
                vec[k, ip, jp, p] += cp
            for m_row in range(2):
                moment = 0 if k == m_row == 0 else (2 if k == m_row == 1 else 1)
                for q in range(8):
                    cq, (iq, jq) = rows[m_row][q]
                    if cp and cq:
                        hess[moment, ip + iq, jp + jq, p * 8 + q] += cp * cq
    return hess.reshape(75, 64), vec.reshape(18, 8)


def separable_moments(images: Tensor, xs: Tensor, ys: Tensor, degree: int) -> Tensor:
    """``sum_{x,y} I_k(x, y) x^i y^j`` for ``i, j <= degree``: ``(K, H, W) -> (K, degree+1, degree+1)`` (two GEMMs)."""
    powers_x = torch.stack([xs**i for i in range(degree + 1)], 1)
    powers_y = torch.stack([ys**j for j in range(degree + 1)], 1)
    return torch.einsum("hj,khi->kij", powers_y, images @ powers_x)


def bench_candidates(solver: LevelSolver, params: Tensor, device: torch.device, runs: int) -> list[dict]:
    """Drop-in alternatives for the heaviest stages, timed against the current code and checked for equality."""
    rows = []
    height, width = solver.height, solver.width
    n = height * width
    xs = torch.linspace(-1.0, 1.0, width, device=device, dtype=torch.float64)
    ys = torch.linspace(-1.0, 1.0, height, device=device, dtype=torch.float64)
    hess_table, vec_table = (t.to(device) for t in homography_moment_tables())
    grid = apply_matrix(solver.warp.matrix(params), solver.points).view(1, height, width, 2)
    sampled = F.grid_sample(solver.reference, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    residual = sampled - solver.template
    gradient = solver.gradient
    mask = solver._border_weight(grid.view(1, n, 2)) * solver.template_valid
    omega = mask  # L2: IRLS weight 1
    g = gradient.flatten(3)[0]
    structure = torch.stack([(g[:, 0] * g[:, 0]).sum(0), (g[:, 0] * g[:, 1]).sum(0), (g[:, 1] * g[:, 1]).sum(0)])
    structure = structure.view(3, height, width)
    q = torch.einsum("bchw,bckhw->bkhw", residual, gradient)

    def q_einsum() -> Tensor:
        return torch.einsum("bchw,bckhw->bkhw", residual, gradient)

    def q_loop() -> Tensor:
        out = residual.new_zeros(1, 2, height, width)
        for c in range(residual.shape[1]):
            out.addcmul_(gradient[:, c], residual[:, c : c + 1])
        return out

    def residual_new() -> Tensor:
        return sampled - solver.template

    scratch = torch.empty_like(sampled)

    def residual_inplace() -> Tensor:
        return torch.sub(sampled, solver.template, out=scratch)

    def fused_current() -> Tensor:
        res = sampled - solver.template
        sq = (res * res).sum(1)
        return torch.cat([sq.flatten(), torch.einsum("bchw,bckhw->bkhw", res, gradient).flatten()])

    def fused_loop() -> Tensor:
        sq = sampled.new_zeros(1, height, width)
        q_ = sampled.new_zeros(1, 2, height, width)
        res = torch.empty_like(sq)
        for c in range(sampled.shape[1]):  # one cache-resident pass per channel
            torch.sub(sampled[:, c], solver.template[:, c], out=res)
            sq.addcmul_(res, res)
            q_.addcmul_(gradient[:, c], res.unsqueeze(1))
        return torch.cat([sq.flatten(), q_.flatten()])

    def hessian_current() -> Tensor:
        return (omega @ solver.per_pixel_hessian[0]).view(8, 8)

    def hessian_moments() -> Tensor:
        weighted = (omega.view(1, height, width) * structure).double()
        return (separable_moments(weighted, xs, ys, 4).reshape(1, 75) @ hess_table).view(8, 8).to(omega.dtype)

    qn = q.flatten(2)

    def vector_current() -> Tensor:
        weighted = (omega.unsqueeze(1) * qn).transpose(1, 2).reshape(1, 2 * n)
        return weighted @ solver.jacobian.reshape(-1, 2 * n, 8)[0]

    def vector_moments() -> Tensor:
        weighted = (omega.unsqueeze(1) * qn).view(2, height, width).double()
        return (separable_moments(weighted, xs, ys, 2).reshape(1, 18) @ vec_table).to(omega.dtype)

    matrix = solver.warp.matrix(params)
    homogeneous = torch.cat([solver.points, torch.ones_like(solver.points[:, :1])], 1).T.contiguous()  # (3, N)
    half = torch.tensor(solver.half, device=device, dtype=params.dtype).view(1, 2, 1)
    last = torch.tensor([width - 1.0, height - 1.0], device=device, dtype=params.dtype).view(1, 2, 1)
    border = solver.options.border

    def grid_mask_current() -> Tensor:
        grid_ = apply_matrix(matrix, solver.points)
        finite_grid = torch.isfinite(grid_).all(dim=-1)
        grid_ = torch.where(finite_grid[..., None], grid_, torch.full_like(grid_, -4.0))
        mask_ = solver._border_weight(grid_) * finite_grid.to(grid_.dtype) * solver.template_valid
        return torch.cat([grid_.flatten(), mask_.flatten()])

    def grid_mask_rows() -> Tensor:
        mapped = matrix @ homogeneous  # (b, 3, N): contiguous rows
        den = mapped[:, 2:]
        den = torch.where(den.abs() < 1e-12, torch.full_like(den, 1e-12).copysign(den), den)
        uv = mapped[:, :2] / den
        finite_grid = torch.isfinite(uv).all(dim=1)
        uv = torch.nan_to_num(uv, nan=-4.0, posinf=-4.0, neginf=-4.0)
        pixels = (uv + 1.0) * half
        ramp = (torch.minimum(pixels, last - pixels) / border).clamp_(0.0, 1.0)
        mask_ = ramp[:, 0] * ramp[:, 1] * finite_grid.to(uv.dtype) * solver.template_valid
        return torch.cat([uv.transpose(1, 2).flatten(), mask_.flatten()])

    grid_view = grid.view(1, height, width, 2)
    channels = solver.reference.shape[1]
    reference_cl = solver.reference.contiguous(memory_format=torch.channels_last)
    reference_cb = solver.reference.reshape(channels, 1, height, width)

    def sample_current() -> Tensor:
        return F.grid_sample(solver.reference, grid_view, mode="bilinear", padding_mode="zeros", align_corners=True)

    def sample_channels_last() -> Tensor:
        return F.grid_sample(reference_cl, grid_view, mode="bilinear", padding_mode="zeros", align_corners=True)

    def sample_channels_as_batch() -> Tensor:
        out = F.grid_sample(
            reference_cb,
            grid_view.expand(channels, -1, -1, -1),
            mode="bilinear",
            padding_mode="zeros",
            align_corners=True,
        )
        return out.view(1, channels, height, width)

    def sobel_kornia() -> Tensor:
        return spatial_gradient(solver.template, mode="sobel")

    def sobel_sliced() -> Tensor:
        padded = F.pad(solver.template, (1, 1, 1, 1), mode="replicate")
        dx = padded[..., 2:] - padded[..., :-2]
        dy = padded[..., 2:, :] - padded[..., :-2, :]
        gx = (dx[..., :-2, :] + 2 * dx[..., 1:-1, :] + dx[..., 2:, :]) * 0.125
        gy = (dy[..., :-2] + 2 * dy[..., 1:-1] + dy[..., 2:]) * 0.125
        return torch.stack([gx, gy], dim=2)

    def precompute_current() -> LevelSolver:
        return LevelSolver(solver.warp, solver.template, solver.reference, solver.options)

    def precompute_without_per_pixel() -> Tensor:
        tpl = torch.nan_to_num(solver.template, nan=0.0, posinf=0.0, neginf=0.0)
        grad = spatial_gradient(tpl, mode=solver.options.gradient)
        grad = grad * torch.tensor(solver.half, device=device, dtype=tpl.dtype).view(1, 1, 2, 1, 1)
        flat = grad.flatten(3)
        return torch.stack([(flat[:, :, 0] * flat[:, :, 0]).sum(1), (flat[:, :, 0] * flat[:, :, 1]).sum(1)])

    cases = [
        ("warp grid + border mask", "apply_matrix (N, 2) layout", grid_mask_current, "(b, 3, N) rows", grid_mask_rows),
        ("grid_sample", "(1, C, H, W) reference", sample_current, "channels_last reference", sample_channels_last),
        ("grid_sample", "(1, C, H, W) reference", sample_current, "(C, 1, H, W): C as batch", sample_channels_as_batch),
        ("q = sum_c g e", "einsum bchw,bckhw->bkhw", q_einsum, "addcmul_ loop over channels", q_loop),
        ("residual", "sampled - template (new)", residual_new, "torch.sub(..., out=buffer)", residual_inplace),
        (FUSED_STAGE, "3 ops over (C, H, W) volumes", fused_current, "one loop over channels", fused_loop),
        (
            "Hessian",
            "omega @ per-pixel (N, 64)",
            hessian_current,
            "separable moments of omega*T",
            hessian_moments,
        ),
        ("gradient vector", "(omega q) @ J (2N, 8)", vector_current, "separable moments of omega*q", vector_moments),
        ("template gradient", "kornia spatial_gradient", sobel_kornia, "sliced separable Sobel", sobel_sliced),
        (
            "precompute",
            "LevelSolver(...)",
            precompute_current,
            "gradient + structure only",
            precompute_without_per_pixel,
        ),
    ]
    for stage, old_name, old, new_name, new in cases:
        count = runs if stage not in OUTSIDE_LOOP else max(3, runs // 4)
        old_ms, old_out = time_call(old, count, device)
        new_ms, new_out = time_call(new, count, device)
        if isinstance(old_out, Tensor):
            diff = float((old_out - new_out).abs().max() / old_out.abs().max().clamp_min(1e-30))
        else:
            diff = math.nan  # precompute: different outputs (the per-pixel Hessian is no longer built)
        rows.append(
            {
                "stage": stage,
                "current": old_name,
                "current_ms": old_ms,
                "candidate": new_name,
                "candidate_ms": new_ms,
                "speedup": old_ms / new_ms if new_ms > 0 else math.nan,
                "max_rel_diff": diff,
            }
        )
    return rows


def profile_iteration(solver: LevelSolver, params: Tensor, device: torch.device, runs: int) -> list[dict]:
    """Top operators of ``solver.run(params, 1)`` by self time (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    for _ in range(2):
        solver.run(params, 1)
    synchronize(device)
    with profile(activities=activities, record_shapes=True) as prof:
        for _ in range(runs):
            solver.run(params, 1)
        synchronize(device)
    key = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    events = sorted(prof.key_averages(group_by_input_shape=True), key=lambda e: getattr(e, key), reverse=True)
    total = sum(getattr(e, key) for e in events) or 1.0
    return [
        {
            "op": e.key,
            "shapes": str(e.input_shapes)[:70],
            "ms_per_iteration": getattr(e, key) / 1e3 / runs,
            "share": getattr(e, key) / total,
            "calls_per_iteration": e.count / runs,
        }
        for e in events[:10]
    ]


def bench_iteration(args: argparse.Namespace, device: torch.device) -> dict:
    """Part 2."""
    bandwidth = copy_bandwidth(device)
    out: dict = {"copy_bandwidth_gbs": bandwidth, "levels": []}
    configs = [(64, 224, 224, True), (3, 480, 640, False)]
    for channels, height, width, main in configs:
        solver, params, build = make_level(channels, height, width, device)
        runs = args.iteration_runs if main else max(5, args.iteration_runs // 2)
        precompute_ms, _ = time_call(build, max(3, runs // 4), device)
        evaluate_ms, _ = time_call(lambda s=solver, p=params: s.evaluate(p, None), runs, device, warmup=2)
        iteration_ms, _ = time_call(lambda s=solver, p=params: s.run(p, 1), runs, device, warmup=2)
        nbytes = 4 * channels * height * width * 4
        bound_ms = nbytes / (bandwidth * 1e9) * 1e3
        by_threads = {}
        if main:
            default_threads = torch.get_num_threads()
            for threads in sorted({1, default_threads}):
                torch.set_num_threads(threads)
                by_threads[threads], _ = time_call(lambda s=solver, p=params: s.run(p, 1), runs, device, warmup=2)
            torch.set_num_threads(default_threads)
        level = {
            "features": f"{channels}x{height}x{width}",
            "iteration_ms_by_threads": by_threads,
            "precompute_ms": precompute_ms,
            "evaluate_ms": evaluate_ms,
            "iteration_ms": iteration_ms,
            "bytes": nbytes,
            "bound_ms": bound_ms,
            "ratio": iteration_ms / bound_ms,
            "main": main,
        }
        try:
            laps = Laps(device)
            reference_out = solver.evaluate(params, None)
            for _ in range(runs):
                outputs = evaluate_in_stages(solver, params, laps)
                laps.start()
                delta, _ = solver._solve(outputs[1], outputs[2], None)
                laps.lap("solve: Jacobi-scaled eigvalsh + Cholesky")
                solver.warp.compose_inverse(params, delta)
                solver._step_size(delta)
                laps.lap("update: compose inverse, step size")
            check = max(float((a - b).abs().max()) for a, b in zip(reference_out, outputs, strict=True))
            stages = laps.medians()
            pre = Laps(device)
            for _ in range(max(3, runs // 4)):
                precompute_in_stages(solver, pre)
            level.update(stages=stages, stage_check_max_abs_diff=check, precompute_stages=pre.medians())
            level["candidates"] = bench_candidates(solver, params, device, runs)
            level["profile"] = profile_iteration(solver, params, device, max(5, runs // 2))
        except (AttributeError, TypeError, RuntimeError) as error:  # the solver's internals changed
            level["breakdown_error"] = f"{type(error).__name__}: {error}"
        out["levels"].append(level)
    return out


def print_iteration(result: dict) -> None:
    """The tables of part 2."""
    bandwidth = result["copy_bandwidth_gbs"]
    rows = [
        [
            lv["features"],
            lv["iteration_ms"],
            lv["evaluate_ms"],
            lv["precompute_ms"],
            f"{lv['bytes'] / 1e6:.1f} MB",
            bandwidth,
            lv["bound_ms"],
            f"{lv['ratio']:.1f}x",
            ("<= 4 target: " + ("met" if lv["ratio"] <= 4 else "MISSED")) if lv["main"] else "(for reference)",
        ]
        for lv in result["levels"]
    ]
    print_table(
        "Part 2: one LK iteration (homography, L2), time = LevelSolver.run(params, 1) after precompute "
        "(evaluate + solve + update + bookkeeping), median",
        ["features", "iter ms", "evaluate ms", "precompute ms", "bytes", "copy GB/s", "bound ms", "ratio", "target"],
        rows,
    )
    for lv in result["levels"]:
        for threads, ms in lv["iteration_ms_by_threads"].items():
            print(
                f"  {lv['features']} with torch.set_num_threads({threads}): {ms:.1f} ms per iteration "
                f"({ms / lv['bound_ms']:.1f}x the bound)"
            )
    print(
        "  bytes = 4 x C x H x W x 4 (template, sampled reference, 2 gradient channels, float32); bound = bytes / "
        "copy bandwidth (dst.copy_(src), 256 MB float32, read + write counted)."
    )
    for lv in result["levels"]:
        if "breakdown_error" in lv:
            print(f"\n  breakdown of {lv['features']} unavailable: {lv['breakdown_error']}")
            continue
        stages = lv["stages"]
        total = sum(stages.values())
        print_table(
            f"Part 2 breakdown of one iteration, {lv['features']} (stage medians; sum {total:.1f} ms vs "
            f"run(params, 1) {lv['iteration_ms']:.1f} ms; stages reproduce evaluate() to "
            f"{lv['stage_check_max_abs_diff']:.1e})",
            ["stage", "ms", "share"],
            [[name, ms, f"{ms / total:.0%}"] for name, ms in stages.items()],
        )
        pre = lv["precompute_stages"]
        pre_total = sum(pre.values())
        print_table(
            f"Part 2 breakdown of the level precompute (LevelSolver.__init__), {lv['features']} "
            f"(sum {pre_total:.1f} ms vs LevelSolver(...) {lv['precompute_ms']:.1f} ms)",
            ["stage", "ms", "share"],
            [[name, ms, f"{ms / pre_total:.0%}"] for name, ms in pre.items()],
        )
        print_table(
            f"Part 2 profile, {lv['features']}: top operators of run(params, 1) by self time",
            ["op", "input shapes", "ms/iter", "share", "calls/iter"],
            [
                [p["op"], p["shapes"], p["ms_per_iteration"], f"{p['share']:.0%}", p["calls_per_iteration"]]
                for p in lv["profile"]
            ],
        )
        print_table(
            f"Part 2 candidate replacements, {lv['features']} (same inputs; max_rel_diff vs current output)",
            ["stage", "current", "ms", "candidate", "ms", "speedup", "max_rel_diff"],
            [
                [
                    c["stage"],
                    c["current"],
                    c["current_ms"],
                    c["candidate"],
                    c["candidate_ms"],
                    f"{c['speedup']:.1f}x",
                    c["max_rel_diff"],
                ]
                for c in lv["candidates"]
            ],
        )
        best: dict[str, dict] = {}
        for c in lv["candidates"]:  # the fastest candidate per in-loop stage
            if c["stage"] not in OUTSIDE_LOOP + COVERED and (
                c["stage"] not in best or c["speedup"] > best[c["stage"]]["speedup"]
            ):
                best[c["stage"]] = c
        inside = [c for c in best.values() if c["speedup"] > 1]
        saved = sum(c["current_ms"] - c["candidate_ms"] for c in inside)
        estimate = lv["iteration_ms"] - saved
        print(
            f"  estimated iteration with the fastest candidate for each of {len(inside)} in-loop stages "
            f"({', '.join(c['stage'] for c in inside)}): {lv['iteration_ms']:.1f} - {saved:.1f} = "
            f"{estimate:.1f} ms ({estimate / lv['bound_ms']:.1f}x the bound)"
        )


# ---------------------------------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------------------------------
def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"224x224,480x640"`` -> ``[(224, 224), (480, 640)]`` (height x width)."""
    sizes = []
    for item in text.split(","):
        height, width = (int(v) for v in item.lower().split("x"))
        sizes.append((height, width))
    return sizes


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--sizes", type=parse_sizes, default=parse_sizes("224x224,480x640"), help="HxW,HxW,...")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per method (median), after one warm-up")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="device of the torch methods")
    parser.add_argument("--json", type=Path, default=None, help="write all measured rows to this JSON file")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    parser.add_argument("--pairs", type=lambda s: s.split(","), default=list(DEFAULT_PAIRS), help="Oxford scenes")
    parser.add_argument("--registrator-repeats", type=int, default=1, help="timed ImageRegistrator runs (median)")
    parser.add_argument("--registrator-iterations", type=int, default=100, help="ImageRegistrator iterations/level")
    parser.add_argument("--registrator-identity", action="store_true", help="also run ImageRegistrator from identity")
    parser.add_argument("--iteration-runs", type=int, default=20, help="timed runs of the part-2 iteration")
    parser.add_argument("--only", choices=("pairs", "iteration"), default=None, help="run one part only")
    args = parser.parse_args(argv)

    if args.device == "cuda" and not torch.cuda.is_available():
        print("SKIPPED: --device cuda requested but torch.cuda.is_available() is False")
        return 0
    device = torch.device(args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    cv2.setNumThreads(torch.get_num_threads())
    started = time.perf_counter()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    meta = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "device": args.device + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "opencv_threads": cv2.getNumThreads(),
        "load_average_at_start": load,
    }
    print("kornia_lk alignment benchmark")
    print(
        f"  torch {meta['torch']}, kornia {meta['kornia']}, opencv {meta['opencv']}, numpy {meta['numpy']}, "
        f"python {meta['python']}\n  device {meta['device']}, {meta['cpu_count']} CPU cores, torch threads "
        f"{meta['torch_threads']}, opencv threads {meta['opencv_threads']}, load average at start "
        f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)"
    )
    output: dict = {"meta": meta}
    if args.only in (None, "pairs"):
        part1 = bench_pairs(args, device)
        if part1 is not None:
            output["pairs"], output["checks"], output["align_time_split"] = part1
            print_pairs(*part1, args)
        else:
            output["pairs_skipped"] = f"Oxford data not found under {OXFORD.resolve()}"
    if args.only in (None, "iteration"):
        with torch.no_grad():
            output["iteration"] = bench_iteration(args, device)
        print_iteration(output["iteration"])
    meta["total_seconds"] = time.perf_counter() - started
    meta["load_average_at_end"] = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    print(f"\ntotal {meta['total_seconds']:.0f} s; load average at end {meta['load_average_at_end'][0]:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(output, indent=2, default=str))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
