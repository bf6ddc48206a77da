"""Benchmark: ``kornia_lk.align`` against OpenCV ECC and kornia's ``ImageRegistrator``, and the cost of one
Lucas-Kanade iteration against the memory-bandwidth bound.

Usage::

    .venv/bin/python benchmarks/bench_align.py [--sizes 224x224,480x640] [--repeats N] [--device cpu|cuda]
                                               [--json FILE] [--markdown FILE] [--threads T]
                                               [--pairs graf,boat,leuven,bikes] [--only pairs|iteration]
                                               [--registrator-identity]

Part 1 aligns real Oxford pairs (image 1 -> image 2, ground truth ``H1to2p``) resized to each size (``HxW``); every
method starts from the same initial homography (the ground truth with its corners moved by a fixed, seeded random
offset) and is scored by wall time (median over repeats, after a warm-up) and mean corner error in pixels. Part 1b
splits one ``align`` call into the per-level precompute and iterations of the solver.

Part 2 times one inverse-compositional iteration on a 64-channel 224x224 level, compares it with the time needed
just to stream the data it must read (template, sampled reference and two gradient channels per feature channel) at
the measured copy bandwidth, and lists its most expensive operators (torch.profiler).

``--json`` writes every measured row, ``--markdown`` the printed tables and notes as Markdown (for a results page).
"""

from __future__ import annotations

import argparse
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
from ecc import ECC_EPS, ECC_GAUSS, ECC_ITERATIONS, ECC_MIN_SIDE, ecc_align, ecc_levels, gray_numpy, resize_frame
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import HomographyWarper, ImageRegistrator
from kornia.geometry.transform.image_registrator import Homography as RegistratorHomography
from torch import Tensor

import kornia_lk
from kornia_lk.geometry import apply_matrix, corner_error, pixel_from_normalized
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import ImagePyramid
from kornia_lk.solver import LevelSolver, SolverOptions
from kornia_lk.warps import make_warp

DATA_ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
OXFORD = DATA_ROOT / "oxford"
DEFAULT_PAIRS = ("graf", "boat", "leuven", "bikes")
#: Each corner coordinate of the initial homography is moved by up to this fraction of the image width.
PERTURBATION = 0.04
#: Tuned kornia_lk settings: a looser step tolerance and no iterations on the coarsest level.
FAST_TOL = 0.03
FAST_LABEL = f"kornia_lk tuned (tol={FAST_TOL})"
NORMALISED_LABEL = "kornia_lk rgb-normalised"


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


class Report:
    """Prints the benchmark's text and keeps the same text as Markdown (for ``--markdown``)."""

    def __init__(self) -> None:
        self.markdown: list[str] = []

    def heading(self, text: str) -> None:
        """A title line (a Markdown heading)."""
        print(text)
        self.markdown += [f"# {text}", ""]

    def line(self, text: str) -> None:
        """A plain line after a blank one (a Markdown paragraph)."""
        print(f"\n{text}")
        self.markdown += [text, ""]

    def note(self, *lines: str) -> None:
        """Indented remarks, one per line; a line break inside one continues it, indented (a Markdown bullet)."""
        for line in lines:
            first, *rest = line.split("\n")
            print("\n".join([f"  {first}", *(f"    {more}" for more in rest)]))
            self.markdown.append("- " + " ".join([first, *rest]))
        self.markdown.append("")

    def table(self, title: str, headers: list[str], rows: list[list[object]]) -> None:
        """A table under a title line; numbers right-aligned."""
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
        numeric = [bool(cells) and all(_numeric(row[i]) for row in cells if row[i]) for i in range(len(headers))]
        self.markdown += [
            f"## {title}",
            "",
            _markdown_row(headers),
            _markdown_row(["---:" if right else "---" for right in numeric]),
            *(_markdown_row(row) for row in cells),
            "",
        ]

    def write_markdown(self, path: Path) -> None:
        """Write everything reported so far as one Markdown file."""
        path.write_text("\n".join(self.markdown).rstrip() + "\n")


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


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


def lk_align(template: Tensor, reference: Tensor, init: np.ndarray, options: dict) -> tuple[np.ndarray, str]:
    """``kornia_lk.align(template, reference, warp="homography", init=init, **options)``, ``pyramid="rgb"`` unless
    ``options`` has one."""
    init_t = torch.from_numpy(init).to(template)[None]
    result = kornia_lk.align(template, reference, warp="homography", init=init_t, **{"pyramid": "rgb", **options})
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
    normalised = {"pyramid": ImagePyramid(normalize=True)}  # standardised per level and channel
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
        "kornia_lk rgb-normalised: same as default with pyramid=ImagePyramid(normalize=True): every level "
        "standardised per channel,\ninvariant to a global gain and bias of each channel (leuven's exposure change).",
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
    level_warp = warp.in_frame(pixel_from_normalized(height, width, template))

    def build() -> LevelSolver:
        return LevelSolver(level_warp, template, reference, SolverOptions())

    return build(), warp.identity(1, device=device, dtype=template.dtype), build


def copy_bandwidth(device: torch.device, megabytes: int = 256, repeats: int = 7) -> float:
    """GB/s of ``dst.copy_(src)`` on float32 tensors of ``megabytes``, counting read + write bytes."""
    src = torch.ones(megabytes * 2**20 // 4, device=device)
    dst = torch.zeros_like(src)
    ms, _ = time_call(lambda: dst.copy_(src), repeats, device, warmup=2)
    return 2 * src.numel() * 4 / (ms * 1e-3) / 1e9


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
            "profile": profile_iteration(solver, params, device, max(5, runs // 2)),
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
    report.table(
        "Part 2: one LK iteration (homography, L2), time = LevelSolver.run(params, 1) after precompute "
        "(evaluate + solve + update + bookkeeping), median",
        ["features", "iter ms", "evaluate ms", "precompute ms", "bytes", "copy GB/s", "bound ms", "ratio", "target"],
        rows,
    )
    report.note(
        *(
            f"{lv['features']} with torch.set_num_threads({threads}): {ms:.1f} ms per iteration "
            f"({ms / lv['bound_ms']:.1f}x the bound)"
            for lv in result["levels"]
            for threads, ms in lv["iteration_ms_by_threads"].items()
        ),
        "bytes = 4 x C x H x W x 4 (template, sampled reference, 2 gradient channels, float32); bound = bytes / "
        "copy bandwidth (dst.copy_(src), 256 MB float32, read + write counted).",
    )
    for lv in result["levels"]:
        report.table(
            f"Part 2 profile, {lv['features']}: top operators of run(params, 1) by self time",
            ["op", "input shapes", "ms/iter", "share", "calls/iter"],
            [
                [p["op"], p["shapes"], p["ms_per_iteration"], f"{p['share']:.0%}", p["calls_per_iteration"]]
                for p in lv["profile"]
            ],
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
    parser.add_argument("--markdown", type=Path, default=None, help="write the printed tables to this Markdown file")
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
    meta["total_seconds"] = time.perf_counter() - started
    meta["load_average_at_end"] = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    report.line(f"total {meta['total_seconds']:.0f} s; load average at end {meta['load_average_at_end'][0]:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(output, indent=2, default=str))
        print(f"wrote {args.json}")
    if args.markdown is not None:
        report.write_markdown(args.markdown)
        print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
