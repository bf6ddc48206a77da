"""Benchmark: feature extraction per pyramid level, and Lucas-Kanade alignment per level on precomputed pyramids.

Usage::

    .venv/bin/python benchmarks/bench_features.py [--sizes 224x224,480x640] [--repeats N] [--device cpu|cuda]
                                                  [--threads T] [--iterations 30] [--json FILE] [--markdown FILE]
                                                  [--only features|align|precision|accuracy]
                                                  [--accuracy-scenes graf,boat,leuven,bikes] [--accuracy-starts 8]

Time with ``--threads 1`` on a shared machine: with two threads and another job on the second core, torch's
threads wait on each other and a forward pass takes 2-3 times longer than with one.

Part 1 times feature extraction of one image (the bundled webcam frame resized to each ``HxW``; median of
``--repeats`` runs after a warm-up) per level: for ``VGG16Pyramid`` (``hed`` weights, all 13 levels) each level's
step (the max-pool before a block's first convolution, the convolution, the ReLU) and the cumulative time to reach
it, i.e. the cost of a pyramid that stops at that level; for ``DenseSIFTPyramid`` the Gaussian image pyramid and
the descriptor of each level; for ``ImagePyramid`` (RGB) each 2x reduction. The whole forward pass of each module
(VGG-16 with its default feature normalisation) is timed as well. VGG-16 runs at fp32 here (part 3 compares
precisions).

Part 2 aligns the bundled webcam pair (courbevoie, day -> night; ground truth the identity rotation) at 224x224 with
the rotation warp (``K`` from a 60 degree horizontal field of view) from the demo's starting rotation (0.1 rad,
seed 0) with :meth:`kornia_lk.LucasKanade.align_levels` on precomputed pyramids: the full 13-level VGG-16 schedule
(raw activations, as in the demo; dense SIFT and RGB for comparison), one level at a time, coarsest first,
``--iterations`` per level at most (as in the demo). It reports the time and iterations of each level, the error
after it, and the time of one ``align_levels`` call over all levels. VGG-16 runs at its default precision.

Part 3 (precision) times VGG-16's forward pass (``hed``, all 13 levels, one image) at each size in four layouts, in
interleaved rounds (each layout timed on its second call in a row; median of ``--repeats`` rounds): fp32 NCHW
(``precision="fp32"``), fp32 channels_last, bf16 channels_last (``precision="bf16"``), each with its levels handed
over as contiguous float32 NCHW maps as the solver gets them, and bf16 with the levels left as the network computes
them (channels_last bfloat16: what the copy to NCHW costs). It reports the speed-up over fp32 NCHW and the relative
error ``||bf16 - fp32|| / ||fp32||`` of each level.

Part 4 (accuracy) aligns Oxford pairs (image 1 -> 2 of graf and boat, 1 -> 2 and 1 -> 4 of leuven and bikes; 320 px
longer side; ground truth ``H1toNp``) with the homography warp from ``--accuracy-starts`` starts (the ground truth
with each corner coordinate moved by up to 8 px), with VGG-16 features at fp32 and at bf16: the command line's
13 raw levels and the mosaic tracker's relu2_2-relu5_3. It reports successes (< 2 px mean corner error), mean errors,
and the distance between the bf16 and the fp32 estimate of each start, against the default's rule (bf16 within
0.1 px of fp32). graf and boat settled the bf16 path; leuven and bikes were held out until it was final.

Parts 1-3 use only the bundled images in ``data/``, so they run on a fresh clone; part 4 reads
``../shared/data/oxford`` and is skipped without it.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import statistics
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from _common import (
    BUNDLED,
    DATA_ROOT,
    Report,
    environment,
    load_resized,
    parse_sizes,
    synchronize,
    time_call,
    write_outputs,
)
from kornia.geometry.transform import get_perspective_transform, pyrdown

import kornia_lk
from kornia_lk.geometry import apply_matrix, corner_error, image_corners, input_from_level
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import (
    VGG16_LEVEL_NAMES,
    DenseSIFTPyramid,
    ImagePyramid,
    VGG16Pyramid,
    fit_size,
    resize_geometry,
    resize_images,
)
from kornia_lk.pyramids.precision import bf16_unsupported_reason, to_contiguous
from kornia_lk.warps import Homography, Rotation, intrinsics_from_fov

TEMPLATE = BUNDLED / "webcam_courbevoie_20140405_112704.jpg"
REFERENCE = BUNDLED / "webcam_courbevoie_20140604_025707.jpg"
FOV = 60.0
ANGLE = 0.1
SEED = 0
#: VGG-16 feature normalisation of the alignment part, as in the demo (raw activations).
VGG_NORMALIZE = None
#: Oxford scenes of the precision-accuracy part; the first two were used to settle the bf16 path, the last two
#: were held out until its results were final.
OXFORD_SCENES = ("graf", "boat", "leuven", "bikes")
TUNED_SCENES = ("graf", "boat")
#: Target images of each Oxford scene (image 1 -> N, ground truth ``H1toNp``). graf and boat 1 -> 3 (stronger
#: viewpoint change, zoom and rotation) are out of reach from these starts at either precision.
OXFORD_TARGETS = {"graf": (2,), "boat": (2,), "leuven": (2, 4), "bikes": (2, 4)}
#: Oxford images are resized to this longer side.
OXFORD_SIZE = 320
#: Each corner coordinate of a start moves by a uniform offset in [-CORNER_NOISE, CORNER_NOISE] px.
CORNER_NOISE = 8.0
#: A start succeeds if its mean corner error is below this (px).
CORNER_SUCCESS = 2.0
#: The accuracy rule of the default precision: bf16 within this of fp32 (mean corner error, px).
TOLERANCE_PX = 0.1
#: VGG-16 configurations of the accuracy part: the command line's default (all 13 levels, raw) and the mosaic
#: tracker's levels (raw). The lighting benchmark covers relu3_3-relu5_3 with std normalisation.
ACCURACY_PYRAMIDS = {
    "vgg16 all 13, raw": {"normalize": None},
    "vgg16 relu2_2,3_3,4_3,5_3, raw": {"levels": ["relu2_2", "relu3_3", "relu4_3", "relu5_3"], "normalize": None},
}


def median_ms(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Median wall time in ms of ``fn()`` over ``repeats`` calls after one warm-up call."""
    return time_call(fn, repeats, device)[0]


def step_times(steps: list[Callable[[object], object]], x: object, repeats: int, device: torch.device) -> list[float]:
    """Median time in ms of each of a chain of steps (each applied to the previous one's output)."""
    runs = []
    for run in range(max(repeats, 1) + 1):
        value, times = x, []
        for step in steps:
            synchronize(device)
            start = time.perf_counter()
            value = step(value)
            synchronize(device)
            times.append((time.perf_counter() - start) * 1e3)
        if run > 0:  # the first pass is the warm-up
            runs.append(times)
    return [statistics.median(column) for column in zip(*runs, strict=True)]


def image(size: tuple[int, int], device: torch.device) -> torch.Tensor:
    """The template frame resized to ``size`` ``(h, w)``, on ``device``."""
    return load_resized(TEMPLATE, size).to(device)


def vgg_rows(size, repeats, device) -> tuple[list[dict], float]:
    pyramid = VGG16Pyramid(weights="hed", precision="fp32").to(device).eval()
    steps = [lambda x: pyramid.preprocess(x)]
    names = ["preprocess"]
    for index, (name, conv) in enumerate(pyramid.convs.items()):
        pool = index > 0 and name.endswith("_1")

        def step(x, conv=conv, pool=pool):
            if pool:
                x = F.max_pool2d(x, kernel_size=2, stride=2)
            return F.relu(conv(x))

        steps.append(step)
        names.append(VGG16_LEVEL_NAMES[index])
    x = image(size, device)
    with torch.no_grad():
        times = step_times(steps, x, repeats, device)
        total = median_ms(lambda: pyramid(x), repeats, device)
    rows, cumulative = [], 0.0
    shape = tuple(x.shape[-2:])
    for index, (name, ms) in enumerate(zip(names, times, strict=True)):
        cumulative += ms
        if index == 0:
            continue
        block = int(name[4])
        shape = (size[0] // 2 ** (block - 1), size[1] // 2 ** (block - 1))
        rows.append({"level": name, "shape": list(shape), "ms": ms, "cumulative_ms": cumulative})
    rows[0]["ms"] += times[0]  # the preprocessing counts with the first level
    return rows, total


def sift_rows(size, repeats, device) -> tuple[list[dict], float]:
    pyramid = DenseSIFTPyramid().to(device).eval()
    x = image(size, device)
    with torch.no_grad():
        images = pyramid.images(x)
        image_ms = median_ms(lambda: pyramid.images(x), repeats, device)
        rows, cumulative = [], image_ms
        for level in images:
            ms = median_ms(lambda level=level: pyramid.descriptor(level.features), repeats, device)
            cumulative += ms
            shape = list(pyramid.descriptor(level.features).shape[-2:])
            name = f"dsift{level.name.removeprefix('level')}"
            rows.append({"level": name, "shape": shape, "ms": ms, "cumulative_ms": cumulative})
        rows[0]["ms"] += image_ms  # the gray Gaussian pyramid counts with the first level
        total = median_ms(lambda: pyramid(x), repeats, device)
    return rows, total


def image_rows(size, repeats, device) -> tuple[list[dict], float]:
    pyramid = ImagePyramid(mode="rgb")
    x = image(size, device)
    with torch.no_grad():
        levels = pyramid(x)
        steps = [lambda v: v] + [pyrdown] * (len(levels) - 1)
        times = step_times(steps, x, repeats, device)
        total = median_ms(lambda: pyramid(x), repeats, device)
    rows, cumulative = [], 0.0
    for level, ms in zip(levels, times, strict=True):
        cumulative += ms
        rows.append(
            {"level": level.name, "shape": list(level.features.shape[-2:]), "ms": ms, "cumulative_ms": cumulative}
        )
    return rows, total


def vgg_forward(pyramid: VGG16Pyramid, images: torch.Tensor, bf16: bool, channels_last: bool, contiguous: bool):
    """VGG-16's levels computed as :class:`VGG16Pyramid` computes them, in any of the layouts compared here: the
    convolutions under bf16 autocast or not, on channels_last or NCHW activations, the levels handed over as
    contiguous NCHW float32 (what the solver gets) or left as they come out of the network."""
    x = pyramid.preprocess(images)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    outputs = []
    with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=bf16):
        for index, (name, conv) in enumerate(pyramid.convs.items()):
            if index > 0 and name.endswith("_1"):
                x = F.max_pool2d(x, kernel_size=2, stride=2)
            x = F.relu(conv(x), inplace=bf16)
            outputs.append(x)
    return [to_contiguous(out, torch.float32) for out in outputs] if contiguous else outputs


#: The layouts of the precision part: fp32 NCHW and bf16 channels_last are the library's pyramids.
LAYOUTS = (
    "fp32 NCHW (precision='fp32')",
    "fp32 channels_last",
    "bf16 channels_last (precision='bf16')",
    "bf16 channels_last, levels left as computed",
)


def precision_rows(size, repeats, device) -> dict:
    """VGG-16 (hed, all 13 levels) forward time per layout and the relative error of each bf16 level against fp32.

    Each of ``repeats`` rounds runs every layout twice in a row and times the second call (the first one sets up
    oneDNN's kernels and the allocator for that layout), so the layouts are interleaved against load drift and each
    is timed in its steady state; the median over the rounds is reported."""
    pyramid = VGG16Pyramid(weights="hed", precision="fp32").to(device).eval()
    low = VGG16Pyramid(weights="hed", precision="bf16").to(device).eval()
    x = image(size, device)
    calls = dict(
        zip(
            LAYOUTS,
            (
                lambda: pyramid(x),
                lambda: vgg_forward(pyramid, x, False, True, True),
                lambda: low(x),
                lambda: vgg_forward(pyramid, x, True, True, False),
            ),
            strict=True,
        )
    )
    times = {label: [] for label in LAYOUTS}
    with torch.no_grad():
        for _ in range(max(repeats, 1)):
            for label, call in calls.items():
                call()
                synchronize(device)
                start = time.perf_counter()
                call()
                synchronize(device)
                times[label].append((time.perf_counter() - start) * 1e3)
        reference = [level.features for level in pyramid(x)]
        bf16 = [level.features for level in low(x)]
        # the layout left as computed is the library's bf16 computation, value for value
        assert all(torch.equal(a, b) for a, b in zip(vgg_forward(pyramid, x, True, True, True), bf16, strict=True))
    errors = [float((b - a).norm() / a.norm().clamp_min(1e-30)) for a, b in zip(reference, bf16, strict=True)]
    ms = {label: statistics.median(values) for label, values in times.items()}
    return {
        "size": list(size),
        "ms": ms,
        "all_ms": times,
        "speedup": {label: ms[LAYOUTS[0]] / value for label, value in ms.items()},
        "relative_error": dict(zip(VGG16_LEVEL_NAMES, errors, strict=True)),
    }


def oxford_pair(scene: str, target: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Image 1 and image ``target`` of an Oxford scene resized to :data:`OXFORD_SIZE`, and the ground truth
    ``H1toNp`` in the resized pixels (float64)."""
    folder = DATA_ROOT / "oxford" / scene
    first, other = (next(folder.glob(f"img{index}.p?m")) for index in (1, target))
    image1, image_n = load_image(first), load_image(other)
    size = fit_size(*image1.shape[-2:], OXFORD_SIZE)
    like = torch.zeros((), dtype=torch.float64)
    original_from_resized = input_from_level(*resize_geometry(tuple(image1.shape[-2:]), size), like)
    truth = torch.linalg.inv(original_from_resized) @ load_matrix(folder / f"H1to{target}p").double()
    truth = truth @ original_from_resized
    return resize_images(image1, size).clamp(0, 1), resize_images(image_n, size).clamp(0, 1), truth / truth[2, 2]


def homography_starts(truth: torch.Tensor, height: int, width: int, count: int, seed: int) -> torch.Tensor:
    """``count`` starts ``(count, 3, 3)``: the ground truth with each corner coordinate moved by up to
    :data:`CORNER_NOISE` px (seeded)."""
    generator = torch.Generator().manual_seed(seed)
    corners = image_corners(height, width, dtype=torch.float64)
    moved = apply_matrix(truth[None], corners[None])[0]
    noise = (torch.rand(count, 4, 2, generator=generator, dtype=torch.float64) * 2 - 1) * CORNER_NOISE
    source = corners[None].expand(count, -1, -1)
    return get_perspective_transform(source.float(), (moved[None] + noise).float())


def accuracy_rows(scenes, targets, starts, iterations, device) -> list[dict]:
    """Homography alignment of Oxford pairs (``targets``: scene -> target images, or one tuple for every scene)
    with VGG-16 features at fp32 and at bf16, start by start."""
    rows = []
    pyramids = {
        (name, precision): VGG16Pyramid(weights="hed", precision=precision, **options).to(device).eval()
        for name, options in ACCURACY_PYRAMIDS.items()
        for precision in ("fp32", "bf16")
    }
    for scene in scenes:
        for target in targets.get(scene, ()) if isinstance(targets, dict) else targets:
            template, reference, truth = oxford_pair(scene, target)
            height, width = template.shape[-2:]
            seed = zlib.crc32(f"{scene}{target}".encode())
            init = homography_starts(truth, height, width, starts, seed).to(device)
            template, reference = template.to(device), reference.to(device)
            for (name, precision), pyramid in pyramids.items():
                lk = kornia_lk.LucasKanade(Homography(), pyramid, iterations=iterations, detach=True)
                start = time.perf_counter()
                with torch.no_grad():
                    tpl = lk.levels(template)
                    ref = [lv.with_features(lv.features.expand(starts, -1, -1, -1)) for lv in lk.levels(reference)]
                    result = lk.align_levels(tpl, ref, init=init)
                seconds = time.perf_counter() - start
                print(f"  accuracy: {scene} 1->{target} {name} {precision}: {seconds:.1f} s", file=sys.stderr)
                matrices = lk.warp.matrix(result.params).double().cpu()
                error = corner_error(matrices, truth[None].expand_as(matrices), height, width)
                for index in range(starts):
                    rows.append(
                        {
                            "scene": scene,
                            "pair": f"1->{target}",
                            "held_out": scene not in TUNED_SCENES,
                            "pyramid": name,
                            "precision": precision,
                            "start": index,
                            "matrix": matrices[index].tolist(),
                            "error": float(error[index]),
                            "success": bool(error[index] < CORNER_SUCCESS),
                            "iterations": int(result.iterations[index].sum()),
                            "batch_seconds": seconds,
                            "size": [int(height), int(width)],
                        }
                    )
    return rows


def accuracy_table(rows: list[dict]) -> list[list[object]]:
    """Per pair and pyramid: successes and mean corner error of the successful starts at each precision, their
    difference, and the largest and median distance between the two estimates of one start (mean distance of the
    image corners mapped by the two homographies; the largest among the starts both got right)."""
    table = []
    groups = list(dict.fromkeys((r["scene"], r["pair"], r["pyramid"]) for r in rows))
    for scene, pair, pyramid in groups:
        mine = [r for r in rows if (r["scene"], r["pair"], r["pyramid"]) == (scene, pair, pyramid)]
        fp32 = {r["start"]: r for r in mine if r["precision"] == "fp32"}
        bf16 = {r["start"]: r for r in mine if r["precision"] == "bf16"}
        both = [(fp32[i], bf16[i]) for i in fp32 if fp32[i]["success"] and bf16[i]["success"]]
        means = [_mean_ok(list(group.values())) for group in (fp32, bf16)]
        table.append(
            [
                f"{scene} {pair}" + (" (held out)" if mine[0]["held_out"] else ""),
                pyramid,
                _rate(list(fp32.values())),
                _rate(list(bf16.values())),
                means[0],
                means[1],
                abs(means[1] - means[0]),
                max((_distance(a, b) for a, b in both), default=float("nan")),
                statistics.median(_distance(fp32[i], bf16[i]) for i in fp32),
                statistics.mean(r["iterations"] for r in fp32.values()),
                statistics.mean(r["iterations"] for r in bf16.values()),
            ]
        )
    return table


def _distance(a: dict, b: dict) -> float:
    """Mean distance (px) of the image corners mapped by the homographies of two rows."""
    height, width = a["size"]
    return float(corner_error(torch.tensor([b["matrix"]]), torch.tensor([a["matrix"]]), height, width)[0])


def _rate(rows: list[dict]) -> str:
    return f"{sum(r['success'] for r in rows)}/{len(rows)}"


def _mean_ok(rows: list[dict]) -> float:
    ok = [r["error"] for r in rows if r["success"]]
    return sum(ok) / len(ok) if ok else float("nan")


def load_demo():
    """The demo script as a module (for its starting rotation)."""
    path = Path(__file__).resolve().parents[1] / "examples" / "demo_align.py"
    spec = importlib.util.spec_from_file_location("demo_align", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def pyramid_module(name: str) -> torch.nn.Module:
    return {
        "vgg16": lambda: VGG16Pyramid(weights="hed", normalize=VGG_NORMALIZE),
        "sift": DenseSIFTPyramid,
        "rgb": lambda: ImagePyramid(),
    }[name]()


def align_rows(name: str, iterations: int, repeats: int, device: torch.device) -> dict:
    """Per-level alignment of the webcam pair on precomputed levels of the ``name`` pyramid."""
    demo = load_demo()
    template, reference = load_image(TEMPLATE).to(device), load_image(REFERENCE).to(device)
    height, width = template.shape[-2:]
    warp = Rotation(intrinsics_from_fov(FOV, height, width, device=device))
    init = demo.perturbed_rotation(ANGLE, torch.Generator().manual_seed(SEED)).to(device)
    identity = torch.zeros(1, 3, device=device)
    pyramid = pyramid_module(name).to(device).eval()
    with torch.no_grad():
        tpl, ref = pyramid(template), pyramid(reference)
    lk = kornia_lk.LucasKanade(warp, pyramid=None, iterations=iterations, detach=True)
    order = list(reversed(range(len(tpl))))
    steps = [lambda params, i=i: lk.align_levels([tpl[i]], [ref[i]], params).params for i in order]
    times = step_times(steps, init, repeats, device)
    rows, params = [], init
    for i, ms in zip(order, times, strict=True):
        result = lk.align_levels([tpl[i]], [ref[i]], params)
        params = result.params
        rows.append(
            {
                "level": tpl[i].name,
                "shape": list(tpl[i].features.shape[-2:]),
                "channels": int(tpl[i].features.shape[1]),
                "ms": ms,
                "iterations": int(result.iterations[0, 0]),
                "status": kornia_lk.Status(int(result.final_status[0])).name,
                "error_after_rad": float(warp.error(params, identity)[0]),
            }
        )
    whole = median_ms(lambda: lk.align_levels(tpl, ref, init), repeats, device)
    final = lk.align_levels(tpl, ref, init)
    return {
        "pyramid": name,
        "iterations_per_level": iterations,
        "levels": rows,
        "sum_of_levels_ms": sum(row["ms"] for row in rows),
        "align_levels_ms": whole,
        "total_iterations": int(final.iterations.sum()),
        "initial_error_rad": float(warp.error(init, identity)[0]),
        "final_error_rad": float(warp.error(final.params, identity)[0]),
        "converged": bool(final.converged[0]),
    }


def precision_report(args: argparse.Namespace, device: torch.device, output: dict, report: Report) -> None:
    """Part 3: VGG-16 forward time per layout and the relative error of the bf16 levels, per size."""
    entries = [precision_rows(size, args.repeats, device) for size in args.sizes]
    output["precision"] = entries
    sizes = ["x".join(map(str, entry["size"])) for entry in entries]
    report.table(
        f"VGG-16 (hed, all 13 levels) forward on one image, median of {args.repeats} interleaved rounds (each layout "
        "timed on its second call in a row): ms, and the speed-up over fp32 NCHW",
        ["layout", *[f"{size} ms" for size in sizes], *[f"{size} speed-up" for size in sizes]],
        [
            [
                label,
                *[entry["ms"][label] for entry in entries],
                *[f"{entry['speedup'][label]:.2f}x" for entry in entries],
            ]
            for label in LAYOUTS
        ],
    )
    report.table(
        "Relative error of the bf16 levels, ||bf16 - fp32|| / ||fp32|| over the whole level",
        ["level", *sizes],
        [[name, *[f"{entry['relative_error'][name]:.2%}" for entry in entries]] for name in VGG16_LEVEL_NAMES],
    )


def accuracy_report(args: argparse.Namespace, device: torch.device, output: dict, report: Report) -> None:
    """Part 4: Oxford homography alignment with VGG-16 features at fp32 and bf16, and the default's rule."""
    rows = accuracy_rows(args.accuracy_scenes, args.accuracy_targets, args.accuracy_starts, args.iterations, device)
    output["accuracy"] = rows
    table = accuracy_table(rows)
    report.table(
        f"Oxford pairs ({OXFORD_SIZE} px longer side, homography, {args.accuracy_starts} starts per pair with the "
        f"corners of the ground truth moved by up to {CORNER_NOISE:g} px, <= {args.iterations} iterations per "
        f"level): successes (mean corner error < {CORNER_SUCCESS:g} px), mean corner error of the successful "
        "starts (px), the distance between the bf16 and the fp32 estimate of one start (px), and the iterations of a "
        "start (all levels)",
        [
            "pair",
            "pyramid",
            "fp32 ok",
            "bf16 ok",
            "fp32 mean err",
            "bf16 mean err",
            "|difference|",
            "max distance (both ok)",
            "median distance (all)",
            "fp32 iterations",
            "bf16 iterations",
        ],
        table,
    )
    for held_out, name in ((False, f"tuned on ({', '.join(TUNED_SCENES)})"), (True, "held out")):
        mine = [row for row, source in zip(table, _groups(rows), strict=True) if source["held_out"] == held_out]
        if not mine:
            continue
        worst_difference = max((row[6] for row in mine if not math.isnan(row[6])), default=float("nan"))
        worst_distance = max((row[7] for row in mine if not math.isnan(row[7])), default=float("nan"))
        same_successes = all(row[2] == row[3] for row in mine)
        within = same_successes and worst_difference <= TOLERANCE_PX and worst_distance <= TOLERANCE_PX
        report.note(
            f"{name}: largest |difference| of the mean errors {worst_difference:.3g} px, largest distance between "
            f"estimates {worst_distance:.3g} px, {'the same' if same_successes else 'different'} successes: "
            f"{'within' if within else 'NOT within'} {TOLERANCE_PX:g} px of fp32"
        )


def _groups(rows: list[dict]) -> list[dict]:
    """The first row of each (scene, pair, pyramid) group, in the order of :func:`accuracy_table`."""
    first = {}
    for row in rows:
        first.setdefault((row["scene"], row["pair"], row["pyramid"]), row)
    return list(first.values())


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=parse_sizes, default=parse_sizes("224x224,480x640"), help="HxW,HxW,...")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs (median), after one warm-up (default: 3)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="torch device (default: cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    parser.add_argument("--iterations", type=int, default=30, help="maximum iterations per level (default: 30)")
    parser.add_argument(
        "--align-pyramids",
        type=lambda text: [name for name in text.split(",") if name],
        default=["vgg16", "sift", "rgb"],
        help="pyramids of part 2 (default: vgg16,sift,rgb)",
    )
    parser.add_argument(
        "--only", choices=("features", "align", "precision", "accuracy"), default=None, help="run one part only"
    )
    parser.add_argument(
        "--accuracy-scenes",
        type=lambda text: [name for name in text.split(",") if name],
        default=list(OXFORD_SCENES),
        help=f"Oxford scenes of the accuracy part (default: {','.join(OXFORD_SCENES)})",
    )
    parser.add_argument(
        "--accuracy-targets",
        type=lambda text: [int(name) for name in text.split(",") if name],
        default=OXFORD_TARGETS,
        help="target images N of every scene, image 1 -> N (default: 2 for graf and boat, 2,4 for leuven and bikes)",
    )
    parser.add_argument("--accuracy-starts", type=int, default=8, help="starts per pair of the accuracy part")
    parser.add_argument("--json", type=Path, default=None, help="write all measured rows to this JSON file")
    parser.add_argument("--markdown", type=Path, default=None, help="write the printed tables to this Markdown file")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("SKIPPED: --device cuda requested but torch.cuda.is_available() is False")
        return 0
    for path in (TEMPLATE, REFERENCE):
        if not path.exists():
            print(f"SKIPPED: bundled image {path} is missing")
            return 0
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    meta = {**environment(device), "repeats": args.repeats}
    output = {"meta": meta, "features": [], "align": [], "precision": [], "accuracy": []}
    report = Report()
    report.heading("kornia_lk feature extraction and per-level alignment benchmark")
    report.note(
        f"torch {meta['torch']}, {meta['device']}, {meta['torch_threads']} threads, load average "
        + " / ".join(f"{load:.2f}" for load in meta["load_average_at_start"])
    )
    if args.only in (None, "features"):
        for size in args.sizes:
            for name, function in (("vgg16 (hed)", vgg_rows), ("dense sift", sift_rows), ("image rgb", image_rows)):
                rows, total = function(size, args.repeats, device)
                output["features"].append({"pyramid": name, "size": list(size), "levels": rows, "forward_ms": total})
                report.table(
                    f"feature extraction, {name}, {size[0]}x{size[1]}: whole forward {total:.1f} ms",
                    ["level", "HxW", "ms", "cumulative ms"],
                    [[r["level"], "x".join(map(str, r["shape"])), r["ms"], r["cumulative_ms"]] for r in rows],
                )
    if args.only in (None, "align"):
        for name in args.align_pyramids:
            entry = align_rows(name, args.iterations, args.repeats, device)
            output["align"].append(entry)
            report.table(
                f"alignment, {name}, webcam pair 224x224, rotation warp (fov {FOV:g}), "
                f"<= {args.iterations} iterations per level, coarse to fine: "
                f"align_levels {entry['align_levels_ms']:.0f} ms, error "
                f"{entry['initial_error_rad']:.3f} -> {entry['final_error_rad']:.2e} rad",
                ["level", "HxW", "channels", "ms", "iterations", "ms/iteration", "status", "error after (rad)"],
                [
                    [
                        r["level"],
                        "x".join(map(str, r["shape"])),
                        r["channels"],
                        r["ms"],
                        r["iterations"],
                        r["ms"] / max(r["iterations"], 1),
                        r["status"],
                        r["error_after_rad"],
                    ]
                    for r in entry["levels"]
                ],
            )
    unsupported = bf16_unsupported_reason(device)
    if args.only in (None, "precision", "accuracy") and unsupported is not None:
        report.line(f"Precision and accuracy parts skipped: {unsupported}.")
    elif args.only in (None, "precision"):
        precision_report(args, device, output, report)
    if args.only in (None, "accuracy") and unsupported is None:
        missing = [scene for scene in args.accuracy_scenes if not (DATA_ROOT / "oxford" / scene).is_dir()]
        if missing:
            report.line(f"Accuracy part skipped: Oxford scenes {missing} not found under {DATA_ROOT.resolve()}.")
        else:
            accuracy_report(args, device, output, report)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
    write_outputs(output, report, args.json, args.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
