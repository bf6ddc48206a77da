"""Benchmark: feature extraction per pyramid level, and Lucas-Kanade alignment per level on precomputed pyramids.

Usage::

    .venv/bin/python benchmarks/bench_features.py [--sizes 224x224,480x640] [--repeats N] [--device cpu|cuda]
                                                  [--threads T] [--iterations 30] [--json FILE] [--markdown FILE]

Part 1 times feature extraction of one image (the bundled webcam frame resized to each ``HxW``; median of
``--repeats`` runs after a warm-up) per level: for ``VGG16Pyramid`` (``hed`` weights, all 13 levels) each level's
step (the max-pool before a block's first convolution, the convolution, the ReLU) and the cumulative time to reach
it, i.e. the cost of a pyramid that stops at that level; for ``DenseSIFTPyramid`` the Gaussian image pyramid and
the descriptor of each level; for ``ImagePyramid`` (RGB) each 2x reduction. The whole forward pass of each module
(VGG-16 with its default feature normalisation) is timed as well.

Part 2 aligns the bundled webcam pair (courbevoie, day -> night; ground truth the identity rotation) at 224x224 with
the rotation warp (``K`` from a 60 degree horizontal field of view) from the demo's starting rotation (0.1 rad,
seed 0) with :meth:`kornia_lk.LucasKanade.align_levels` on precomputed pyramids: the full 13-level VGG-16 schedule
(raw activations, as in the demo; dense SIFT and RGB for comparison), one level at a time, coarsest first,
``--iterations`` per level at most (as in the demo). It reports the time and iterations of each level, the error
after it, and the time of one ``align_levels`` call over all levels.

Only the bundled images in ``data/`` are used, so it runs on a fresh clone.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from _common import BUNDLED, Report, environment, load_resized, parse_sizes, synchronize, time_call, write_outputs
from kornia.geometry.transform import pyrdown

import kornia_lk
from kornia_lk.io import load_image
from kornia_lk.pyramids import VGG16_LEVEL_NAMES, DenseSIFTPyramid, ImagePyramid, VGG16Pyramid
from kornia_lk.warps import Rotation, intrinsics_from_fov

TEMPLATE = BUNDLED / "webcam_courbevoie_20140405_112704.jpg"
REFERENCE = BUNDLED / "webcam_courbevoie_20140604_025707.jpg"
FOV = 60.0
ANGLE = 0.1
SEED = 0
#: VGG-16 feature normalisation of the alignment part, as in the demo (raw activations).
VGG_NORMALIZE = None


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
    pyramid = VGG16Pyramid(weights="hed").to(device).eval()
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
    parser.add_argument("--only", choices=("features", "align"), default=None, help="run one part only")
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
    output = {"meta": meta, "features": [], "align": []}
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
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
    write_outputs(output, report, args.json, args.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
