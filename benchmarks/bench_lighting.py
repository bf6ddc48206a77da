"""Benchmark: robustness of Lucas-Kanade to lighting change with RGB, dense SIFT and VGG-16 feature pyramids.

Usage::

    .venv/bin/python benchmarks/bench_lighting.py [--starts N] [--pairs extreme,mid] [--methods m1,m2,...]
                                                  [--leuven-starts N] [--only webcam|leuven]
                                                  [--json FILE] [--markdown FILE] [--threads T] [--seed S]

Part 1 (webcam): for each static-camera scene (``webcam/{chamonix,courbevoie,mexico}``), frame pairs of clearly
different lighting are chosen by mean brightness (``extreme``: the brightest vs the darkest frame; ``mid``: the
frames ranked 4th and 9th of 12 by brightness). Both frames are resized to 224x224 (antialiased) and aligned with the
rotation warp, ``K`` from a 60 degree horizontal field of view. The ground truth is the identity; LK starts from
rotations of magnitude 0.05 ... 0.25 rad about seeded random axes (in the x-y plane, i.e. pan/tilt, plus a small
roll), all starts of a pair and method in one batch. A start succeeds if the final rotation is within 0.02 rad of
the identity. One pair is also run with template and reference swapped.

Part 2 (leuven): ``oxford/leuven`` image 1 against images 4, 5 and 6 (decreasing light), resized to 320 px width,
homography warp, started from the ground truth with its four corners moved by seeded random offsets of up to 16 px.
A start succeeds if the final mean corner error is below 2 px.

``--json`` writes every row, ``--markdown`` the printed tables and notes as Markdown (for a results page). Ctrl-C
stops early and still prints and writes what was measured.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from _common import DATA_ROOT, Report, environment, format_fine, write_outputs
from kornia.geometry.transform import get_perspective_transform
from torch import Tensor, nn
from tqdm import tqdm

from kornia_lk import LucasKanade
from kornia_lk.geometry import apply_matrix, corner_error, image_corners, input_from_level
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import (
    PRECISIONS,
    VGG16_LEVEL_NAMES,
    DenseSIFTPyramid,
    ImagePyramid,
    VGG16Pyramid,
    fit_size,
    resize_geometry,
    resize_images,
)
from kornia_lk.warps import Homography, Rotation, intrinsics_from_fov

SCENES = ("chamonix", "courbevoie", "mexico")
MAGNITUDES = (0.05, 0.10, 0.15, 0.20, 0.25)
FOV_DEGREES = 60.0
SIZE = 224
ROT_SUCCESS = 0.02  # rad
ROLL_STD = 0.2  # roll component of the (then normalised) axis: mostly pan/tilt
LEUVEN_TARGETS = (4, 5, 6)
#: leuven images are resized to this longer side (their width).
LEUVEN_SIZE = 320
CORNER_NOISE = 16.0  # px, per corner coordinate, uniform in [-16, 16]
CORNER_SUCCESS = 2.0  # px
VGG_SUBSET = ("relu3_3", "relu4_3", "relu5_3")
#: Scenes whose bf16 results settled the bf16 feature path; mexico and leuven were held out until it was final.
TUNED_SCENES = ("chamonix", "courbevoie")


@dataclass
class Method:
    key: str
    label: str
    build: Callable[..., nn.Module]  # (precision) -> pyramid module; the image and SIFT pyramids take none
    iterations: int

    @property
    def cnn(self) -> bool:
        """Whether the pyramid is a CNN's, which runs at every precision of ``--precisions``."""
        return self.key.startswith("vgg")

    def make(self, precision: str) -> nn.Module:
        return self.build(precision) if self.cnn else self.build()


def webcam_methods(iterations: int) -> dict[str, Method]:
    methods = [
        Method("rgb8", "RGB, 5 levels, min_size=8", lambda: ImagePyramid(5, "rgb", min_size=8), iterations),
        Method("rgb20", "RGB, 5 levels, min_size=20 (4 used)", lambda: ImagePyramid(5, "rgb"), iterations),
        Method("sift", "dense SIFT, 5 levels", lambda: DenseSIFTPyramid(), iterations),
        Method(
            "vgg345",
            "VGG-16 hed relu3_3,4_3,5_3, raw",
            lambda precision: VGG16Pyramid(levels=VGG_SUBSET, normalize=None, precision=precision),
            iterations,
        ),
        Method(
            "vgg345std",
            "VGG-16 hed relu3_3,4_3,5_3, std",
            lambda precision: VGG16Pyramid(levels=VGG_SUBSET, normalize="std", precision=precision),
            iterations,
        ),
        Method(
            "vgg345std50",
            "VGG-16 hed relu3_3,4_3,5_3, std, 50 it",
            lambda precision: VGG16Pyramid(levels=VGG_SUBSET, normalize="std", precision=precision),
            50,
        ),
        Method(
            "vggall",
            "VGG-16 hed all 13, raw",
            lambda precision: VGG16Pyramid(normalize=None, precision=precision),
            iterations,
        ),
        Method(
            "vggallstd",
            "VGG-16 hed all 13, std",
            lambda precision: VGG16Pyramid(normalize="std", precision=precision),
            iterations,
        ),
        Method(
            "vgg12",
            "VGG-16 hed all but relu1_1, raw",
            lambda precision: VGG16Pyramid(levels=VGG16_LEVEL_NAMES[1:], normalize=None, precision=precision),
            iterations,
        ),
    ]
    return {m.key: m for m in methods}


def leuven_methods(iterations: int) -> dict[str, Method]:
    methods = [
        Method("rgb", "RGB, 5 levels", lambda: ImagePyramid(5, "rgb"), iterations),
        Method(
            "rgbnorm", "RGB, 5 levels, normalize='std'", lambda: ImagePyramid(5, "rgb", normalize="std"), iterations
        ),
        Method("sift", "dense SIFT, 5 levels", lambda: DenseSIFTPyramid(), iterations),
        Method(
            "vgg345std",
            "VGG-16 hed relu3_3,4_3,5_3, std",
            lambda precision: VGG16Pyramid(levels=VGG_SUBSET, normalize="std", precision=precision),
            iterations,
        ),
        Method(
            "vggallstd",
            "VGG-16 hed all 13, std",
            lambda precision: VGG16Pyramid(normalize="std", precision=precision),
            iterations,
        ),
    ]
    return {m.key: m for m in methods}


# -- data --------------------------------------------------------------------------------------------------------------
def choose_pairs(scene: Path, which: list[str]) -> list[tuple[str, str, str, float, float]]:
    """(kind, template file, reference file, template brightness, reference brightness)."""
    files = sorted(scene.glob("*.png"))
    brightness = sorted(((float(load_image(f).mean()), f.name) for f in files), reverse=True)
    pairs = []
    for kind in which:
        if kind == "extreme":
            (b1, f1), (b2, f2) = brightness[0], brightness[-1]
        elif kind == "mid":
            (b1, f1), (b2, f2) = brightness[3], brightness[8]
        else:
            raise ValueError(f"unknown pair kind {kind!r}")
        pairs.append((kind, f1, f2, b1, b2))
    return pairs


def rotation_starts(per_magnitude: int, seed: int) -> tuple[Tensor, Tensor]:
    generator = torch.Generator().manual_seed(seed)
    count = per_magnitude * len(MAGNITUDES)
    magnitudes = torch.tensor(MAGNITUDES).repeat_interleave(per_magnitude)
    theta = torch.rand(count, generator=generator) * 2 * math.pi
    axes = torch.stack([theta.cos(), theta.sin(), ROLL_STD * torch.randn(count, generator=generator)], dim=1)
    axes = axes / axes.norm(dim=1, keepdim=True)
    return axes * magnitudes[:, None], magnitudes


# -- runs --------------------------------------------------------------------------------------------------------------
def run_batch(lk: LucasKanade, template: Tensor, reference: Tensor, init: Tensor) -> tuple[Tensor, float, Tensor]:
    start = time.perf_counter()
    with torch.no_grad():
        tpl_levels = lk.levels(template)
        batch = init.shape[0]
        ref_levels = [lv.with_features(lv.features.expand(batch, -1, -1, -1)) for lv in lk.levels(reference)]
        result = lk.align_levels(tpl_levels, ref_levels, init=init)
    return result.params, time.perf_counter() - start, result.iterations


def webcam(args: argparse.Namespace, report: Report, rows: list[dict], bar: tqdm) -> None:
    methods = webcam_methods(args.iterations)
    K = intrinsics_from_fov(FOV_DEGREES, SIZE, SIZE)
    init, magnitudes = rotation_starts(args.starts, args.seed)
    warp = Rotation(K)
    jobs = []
    for scene in SCENES:
        for kind, f1, f2, b1, b2 in choose_pairs(DATA_ROOT / "webcam" / scene, args.pairs):
            report.note(f"{scene} {kind}: template `{f1}` (mean {b1:.3f}), reference `{f2}` (mean {b2:.3f})")
            jobs.append((scene, kind, f1, f2, False))
    if args.swap:
        scene, kind, f1, f2, _ = next(j for j in jobs if j[0] == args.swap)
        jobs.append((scene, kind, f2, f1, True))
    cache: dict[str, object] = {}
    for scene, kind, f1, f2, swapped in jobs:
        folder = DATA_ROOT / "webcam" / scene
        template = resize_images(load_image(folder / f1), (SIZE, SIZE))
        reference = resize_images(load_image(folder / f2), (SIZE, SIZE))
        keys = args.swap_methods if swapped else args.methods
        for key, precision in runs(methods, keys, args.precisions):
            method = methods[key]
            if (key, precision) not in cache:
                cache[key, precision] = method.make(precision).eval()
            lk = LucasKanade(warp, cache[key, precision], iterations=method.iterations, detach=True)
            bar.set_postfix_str(f"{scene} {kind}{' swapped' if swapped else ''} {key} {precision}")
            params, seconds, iterations = run_batch(lk, template, reference, init)
            error = warp.error(params, torch.zeros_like(params))
            for index in range(init.shape[0]):
                rows.append(
                    {
                        "part": "webcam",
                        "scene": scene,
                        "pair": kind + (" swapped" if swapped else ""),
                        "template": f1,
                        "reference": f2,
                        "method": key,
                        "precision": precision,
                        "label": method.label,
                        "start": index,
                        "magnitude": float(magnitudes[index]),
                        "init": init[index].tolist(),
                        "params": params[index].tolist(),
                        "error": float(error[index]),
                        "success": bool(error[index] < ROT_SUCCESS),
                        "iterations": iterations[index].tolist(),
                        "batch_seconds": seconds,
                    }
                )
            bar.update(1)


def runs(methods: dict[str, Method], keys: list[str], precisions: list[str]) -> list[tuple[str, str]]:
    """``(method key, precision)`` of every batch: the CNN methods at each of ``precisions``, the others at fp32."""
    return [(key, precision) for key in keys for precision in (precisions if methods[key].cnn else ["fp32"])]


def leuven_pair(target: int) -> tuple[Tensor, Tensor, Tensor]:
    folder = DATA_ROOT / "oxford" / "leuven"
    image1, image_n = load_image(folder / "img1.ppm"), load_image(folder / f"img{target}.ppm")
    size = fit_size(*image1.shape[-2:], LEUVEN_SIZE)
    like = torch.zeros((), dtype=torch.float64)
    original_from_resized = input_from_level(*resize_geometry(tuple(image1.shape[-2:]), size), like)
    truth = torch.linalg.inv(original_from_resized) @ load_matrix(folder / f"H1to{target}p") @ original_from_resized
    return resize_images(image1, size), resize_images(image_n, size), truth / truth[2, 2]


def homography_starts(truth: Tensor, height: int, width: int, count: int, seed: int) -> Tensor:
    generator = torch.Generator().manual_seed(seed)
    corners = image_corners(height, width, dtype=torch.float64)
    moved = apply_matrix(truth[None], corners[None])[0]
    noise = (torch.rand(count, 4, 2, generator=generator, dtype=torch.float64) * 2 - 1) * CORNER_NOISE
    source = corners[None].expand(count, -1, -1)
    return get_perspective_transform(source.float(), (moved[None] + noise).float()).double()


def leuven(args: argparse.Namespace, report: Report, rows: list[dict], bar: tqdm) -> None:
    methods = leuven_methods(args.iterations)
    for target in LEUVEN_TARGETS:
        template, reference, truth = leuven_pair(target)
        height, width = template.shape[-2:]
        init = homography_starts(truth, height, width, args.leuven_starts, args.seed + target)
        initial_error = corner_error(init, truth[None].expand_as(init), height, width)
        for key, precision in runs(methods, args.leuven_methods, args.precisions):
            method = methods[key]
            lk = LucasKanade(Homography(), method.make(precision).eval(), iterations=method.iterations, detach=True)
            bar.set_postfix_str(f"leuven 1->{target} {key} {precision}")
            params, seconds, iterations = run_batch(lk, template, reference, init.float())
            matrices = lk.warp.matrix(params).double()
            error = corner_error(matrices, truth[None].expand_as(matrices), height, width)
            for index in range(init.shape[0]):
                rows.append(
                    {
                        "part": "leuven",
                        "scene": "leuven",
                        "pair": f"1->{target}",
                        "method": key,
                        "precision": precision,
                        "label": method.label,
                        "start": index,
                        "initial_error": float(initial_error[index]),
                        "matrix": matrices[index].tolist(),
                        "error": float(error[index]),
                        "success": bool(error[index] < CORNER_SUCCESS),
                        "iterations": iterations[index].tolist(),
                        "batch_seconds": seconds,
                        "size": [int(height), int(width)],
                    }
                )
            bar.update(1)


# -- tables ------------------------------------------------------------------------------------------------------------
def _rate(rows: list[dict]) -> str:
    return f"{sum(r['success'] for r in rows)}/{len(rows)}" if rows else "-"


def _mean_ok(rows: list[dict]) -> float:
    ok = [r["error"] for r in rows if r["success"]]
    return sum(ok) / len(ok) if ok else float("nan")


def _seconds(rows: list[dict]) -> float:
    seen = {(r["scene"], r["pair"]): r["batch_seconds"] for r in rows}
    return sum(seen.values())


def _variants(rows: list[dict], labels: dict[str, Method]) -> list[tuple[str, str]]:
    """The ``(method, precision)`` present in ``rows``, in the methods' order, fp32 first."""
    present = {(r["method"], r["precision"]) for r in rows}
    return [(k, p) for k in labels for p in ("fp32", "bf16") if (k, p) in present]


def _label(labels: dict[str, Method], key: str, precision: str) -> str:
    return labels[key].label + (", bf16" if precision == "bf16" else "")


def _column(key: str, precision: str) -> str:
    return key + (" bf16" if precision == "bf16" else "")


def print_tables(rows: list[dict], args: argparse.Namespace, report: Report) -> None:
    web = [r for r in rows if r["part"] == "webcam"]
    if web:
        labels = webcam_methods(args.iterations)
        headers = ["method", *[f"{m:.2f} rad" for m in MAGNITUDES], "overall", "mean err ok (rad)", "time s"]
        direct = [r for r in web if not r["pair"].endswith("swapped")]
        table = []
        for key, precision in _variants(direct, labels):
            mine = [r for r in direct if r["method"] == key and r["precision"] == precision]
            by_mag = [_rate([r for r in mine if abs(r["magnitude"] - m) < 1e-6]) for m in MAGNITUDES]
            table.append([_label(labels, key, precision), *by_mag, _rate(mine), _mean_ok(mine), _seconds(mine)])
        report.table(
            f"Webcam, all scenes and pairs: successes (final error < {ROT_SUCCESS} rad) per start magnitude",
            headers,
            table,
        )
        pairs = sorted({(r["scene"], r["pair"]) for r in web}, key=lambda p: (SCENES.index(p[0]), p[1]))
        per_pair = []
        variants = _variants(web, labels)
        for scene, pair in pairs:
            cells = []
            for key, precision in variants:
                mine = [
                    r
                    for r in web
                    if (r["method"], r["precision"], r["scene"], r["pair"]) == (key, precision, scene, pair)
                ]
                cells.append(_rate(mine))
            per_pair.append([f"{scene} {pair}", *cells])
        report.table("Webcam, per pair: successes", ["pair", *[_column(*v) for v in variants]], per_pair)
    leu = [r for r in rows if r["part"] == "leuven"]
    if leu:
        labels = leuven_methods(args.iterations)
        variants = _variants(leu, labels)
        pairs = sorted({r["pair"] for r in leu})
        table = []
        for key, precision in variants:
            mine = [r for r in leu if r["method"] == key and r["precision"] == precision]
            cells = [_rate([r for r in mine if r["pair"] == p]) for p in pairs]
            median = sorted(r["error"] for r in mine)[len(mine) // 2]
            label = _label(labels, key, precision)
            table.append([label, *cells, _rate(mine), _mean_ok(mine), median, _seconds(mine)])
        initial = [r["initial_error"] for r in leu if (r["method"], r["precision"]) == variants[0]]
        report.table(
            f"Leuven (320 px wide): successes (final mean corner error < {CORNER_SUCCESS} px); initial corner error "
            f"{min(initial):.1f}-{max(initial):.1f} px",
            ["method", *pairs, "overall", "mean err ok (px)", "median err (px)", "time s"],
            table,
        )
    precision_table(rows, report)


def precision_table(rows: list[dict], report: Report) -> None:
    """bf16 against fp32, start by start, for every CNN method run at both precisions.

    Per pair: successes at each precision, the mean error of the successful starts at each, and the largest
    distance between the bf16 and the fp32 estimate of one start among the starts both got right (rotation angle
    between the two estimates, or mean distance of the image corners mapped by the two homographies).
    """
    fp32 = {(r["part"], r["scene"], r["pair"], r["method"], r["start"]): r for r in rows if r["precision"] == "fp32"}
    paired = [(fp32[key], r) for r in rows if r["precision"] == "bf16" and (key := _start_key(r)) in fp32]
    if not paired:
        return
    table = []
    groups = sorted({_start_key(a)[:4] for a, _ in paired}, key=lambda g: (g[0] != "webcam", g))
    for group in groups:
        mine = [(a, b) for a, b in paired if _start_key(a)[:4] == group]
        both = [(a, b) for a, b in mine if a["success"] and b["success"]]
        part, scene, pair, method = group
        unit = "rad" if part == "webcam" else "px"
        distance = max((_estimate_distance(a, b) for a, b in both), default=float("nan"))
        median = statistics.median(_estimate_distance(a, b) for a, b in mine)
        mean_fp32 = _mean_ok([a for a, _ in mine])
        mean_bf16 = _mean_ok([b for _, b in mine])
        table.append(
            [
                (f"{scene} {pair}" if part == "webcam" else f"leuven {pair}")
                + ("" if scene in TUNED_SCENES else " (held out)"),
                method,
                _rate([a for a, _ in mine]),
                _rate([b for _, b in mine]),
                mean_fp32,
                mean_bf16,
                _small(abs(mean_bf16 - mean_fp32)),
                _small(distance),
                _small(median),
                unit,
            ]
        )
    report.table(
        "bf16 against fp32, start by start: successes, mean error of the successful starts, and the largest distance "
        "between the two estimates of one start (starts both got right), and its median over all starts",
        [
            "pair",
            "method",
            "fp32 ok",
            "bf16 ok",
            "fp32 mean err",
            "bf16 mean err",
            "|difference|",
            "max distance (both ok)",
            "median distance (all)",
            "unit",
        ],
        table,
    )


def _small(value: float) -> str:
    """Two significant digits (differences and distances span several decades), ``-`` for NaN."""
    return "-" if math.isnan(value) else f"{value:.2g}"


def _start_key(row: dict) -> tuple:
    return row["part"], row["scene"], row["pair"], row["method"], row["start"]


def _estimate_distance(a: dict, b: dict) -> float:
    """Rotation angle (rad) between two webcam estimates, or mean corner distance (px) of two leuven homographies."""
    if a["part"] == "webcam":
        warp = Rotation(intrinsics_from_fov(FOV_DEGREES, SIZE, SIZE))
        return float(warp.error(torch.tensor([b["params"]]), torch.tensor([a["params"]]))[0])
    height, width = a["size"]
    return float(corner_error(torch.tensor([b["matrix"]]), torch.tensor([a["matrix"]]), height, width)[0])


# -- main --------------------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--starts", type=int, default=2, help="webcam starts per magnitude (5 magnitudes)")
    parser.add_argument("--pairs", default="extreme", help="webcam pairs per scene: extreme, mid (comma-separated)")
    parser.add_argument(
        "--methods", default="rgb8,rgb20,sift,vgg345,vgg345std,vggallstd", help=f"webcam: {','.join(webcam_methods(0))}"
    )
    parser.add_argument("--swap", default="mexico", help="scene whose first pair is also run swapped ('' for none)")
    parser.add_argument("--swap-methods", default="rgb8,sift,vgg345std", help="methods for the swapped pair")
    parser.add_argument("--leuven-starts", type=int, default=6, help="leuven starts per pair")
    parser.add_argument("--leuven-methods", default="rgb,rgbnorm,sift,vgg345std", help=",".join(leuven_methods(0)))
    parser.add_argument("--iterations", type=int, default=30, help="maximum iterations per level")
    parser.add_argument(
        "--precisions", default="fp32,bf16", help="feature precisions of the VGG-16 methods (comma-separated)"
    )
    parser.add_argument("--only", choices=("webcam", "leuven"), default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None)
    args = parser.parse_args(argv)
    args.pairs = [p for p in args.pairs.split(",") if p]
    args.methods = [m for m in args.methods.split(",") if m]
    args.swap_methods = [m for m in args.swap_methods.split(",") if m]
    args.leuven_methods = [m for m in args.leuven_methods.split(",") if m]
    args.precisions = [p for p in args.precisions.split(",") if p]
    if not args.precisions or any(p not in PRECISIONS for p in args.precisions):
        parser.error(f"--precisions: expected a comma-separated subset of {','.join(PRECISIONS)}")
    for name, given, known in (
        ("--methods", args.methods, webcam_methods(0)),
        ("--swap-methods", args.swap_methods, webcam_methods(0)),
        ("--leuven-methods", args.leuven_methods, leuven_methods(0)),
    ):
        unknown = [m for m in given if m not in known]
        if unknown:
            parser.error(f"{name}: unknown {unknown}; choose from {','.join(known)}")
    if args.swap and args.swap not in SCENES:
        parser.error(f"--swap must be one of {SCENES} or ''")

    if not (DATA_ROOT / "webcam").is_dir() or not (DATA_ROOT / "oxford" / "leuven").is_dir():
        print(f"skipped: the data folder {DATA_ROOT.resolve()} (webcam/, oxford/leuven/) is absent")
        return 0
    torch.set_num_threads(args.threads)
    meta = environment()
    report = Report(write=tqdm.write, cell=format_fine)
    report.note(
        f"torch {meta['torch']}, kornia {meta['kornia']}, python {meta['python']}, cpu, torch threads "
        f"{args.threads}, load average at start {' / '.join(f'{x:.2f}' for x in meta['load_average_at_start'])}",
        f"webcam: {SIZE}x{SIZE}, rotation warp, K from a {FOV_DEGREES:g} degree horizontal field of view, "
        f"{args.starts} starts per magnitude {MAGNITUDES} rad (seed {args.seed}), success < {ROT_SUCCESS} rad, "
        f"up to {args.iterations} iterations per level",
        f"leuven: {LEUVEN_SIZE} px wide, homography, {args.leuven_starts} starts per pair (corners of the ground "
        f"truth moved by up to {CORNER_NOISE:g} px), success < {CORNER_SUCCESS} px",
    )
    rows: list[dict] = []
    total = 0
    if args.only in (None, "webcam"):
        webcam_runs = len(runs(webcam_methods(0), args.methods, args.precisions))
        swap_runs = len(runs(webcam_methods(0), args.swap_methods, args.precisions)) if args.swap else 0
        total += len(SCENES) * len(args.pairs) * webcam_runs + swap_runs
    if args.only in (None, "leuven"):
        total += len(LEUVEN_TARGETS) * len(runs(leuven_methods(0), args.leuven_methods, args.precisions))
    start = time.perf_counter()
    interrupted = False
    with tqdm(total=total, desc="batches", file=sys.stderr) as bar:
        try:
            if args.only in (None, "webcam"):
                webcam(args, report, rows, bar)
            if args.only in (None, "leuven"):
                leuven(args, report, rows, bar)
        except KeyboardInterrupt:
            interrupted = True
    elapsed = time.perf_counter() - start
    print_tables(rows, args, report)
    report.line(f"Total time {elapsed:.0f} s{' (interrupted: partial results)' if interrupted else ''}.")
    for path in (args.json, args.markdown):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
    document = {"args": vars(args), "meta": meta, "seconds": elapsed, "interrupted": interrupted, "rows": rows}
    write_outputs(document, report, args.json, args.markdown)
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
