"""Demo: alignment of the bundled image pairs from a perturbed ground truth, on image and CNN feature pyramids.

Homography pairs (graf1 -> graf2, a viewpoint change; leuven1 -> leuven4, a strong lighting change): the
ground-truth homography is perturbed by moving the template's corners, in the reference image, by a fixed distance
in seeded random directions, and each pair is aligned from there on each requested pyramid (``--pyramids``).

Webcam pair (courbevoie, a static camera by overcast day and by night under street lamps): the ground truth is the
identity rotation; the rotation warp ``x' ~ K R K^-1 x`` (``K`` from a 60 degree horizontal field of view) starts
from a seeded rotation of ``--rotation-perturbation`` radians about an axis in the pan/tilt plane and is aligned on
each of ``--rotation-pyramids``. Intensity pyramids are pulled away by the lighting change; VGG-16 features
(``hed`` weights, all 13 convolution outputs as levels, at most 30 iterations each; the homographies skip the finest,
``relu1_1``, as the layer's default schedule does) are not.

The coarse-to-fine schedule is run one level at a time (:func:`kornia_lk.stepwise.align_each_level` over the
precomputed pyramids, carrying the warp from the level before), which gives the same result as one call and the
error after every level. Writes ``report.json`` (errors against the ground truth, after each level too, the
result's quality (:mod:`kornia_lk.quality`: low where a "converged" alignment is wrong), convergence, iterations
and status per level, times) and ``demo.png`` (the images, the reference warped back into
the template frame as a checkerboard with the template, before and after the alignment, and the error after each
level), and prints a table.

Run: ``python examples/demo_align.py --out out/demo [--pyramids rgb,gray,rgb-normalised,vgg16]
[--rotation-pyramids rgb,sift,vgg16]``.

This example is longer than 400 lines because it is meant to be read and copied whole: the pairs, the alignment on
each pyramid, the report and its figure are in one file.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import kornia
import matplotlib
import matplotlib.ticker
import torch
from torch import Tensor
from tqdm import tqdm

import kornia_lk
from kornia_lk.geometry import apply_matrix, corner_error, image_corners
from kornia_lk.io import load_image, load_matrix, write_atomic
from kornia_lk.pyramids import DenseSIFTPyramid, ImagePyramid, PyramidLevel, ResizedPyramid, VGG16Pyramid
from kornia_lk.quality import with_quality
from kornia_lk.stepwise import align_each_level
from kornia_lk.visualize import checkerboard, warp_to_template
from kornia_lk.warps import Rotation, intrinsics_from_fov

matplotlib.use("Agg")
import matplotlib.pyplot as plt

__all__ = [
    "PAIRS",
    "PYRAMIDS",
    "WEBCAM",
    "Pair",
    "WebcamPair",
    "main",
    "perturbed",
    "perturbed_rotation",
    "run_demo",
    "run_levels",
]

DATA = Path(__file__).resolve().parents[1] / "data"


class Pair(NamedTuple):
    """A bundled image pair with its ground-truth homography (template pixels -> reference pixels)."""

    name: str
    template: str
    reference: str
    homography: str
    change: str


PAIRS = (
    Pair("graf", "graf1.jpg", "graf2.jpg", "graf_H1to2.txt", "viewpoint"),
    Pair("leuven", "leuven1.jpg", "leuven4.jpg", "leuven_H1to4.txt", "lighting"),
)


class WebcamPair(NamedTuple):
    """A bundled pair of frames from a static camera (ground truth: the identity rotation)."""

    name: str
    template: str
    reference: str
    fov: float
    change: str


WEBCAM = WebcamPair(
    "courbevoie",
    "webcam_courbevoie_20140405_112704.jpg",
    "webcam_courbevoie_20140604_025707.jpg",
    60.0,
    "lighting: day -> night",
)

#: Pyramid name -> a function building the pyramid module from the VGG options (``levels``, ``weights``).
PYRAMIDS: dict[str, Callable[..., Any]] = {
    "rgb": lambda **_: ImagePyramid(mode="rgb"),
    "gray": lambda **_: ImagePyramid(mode="gray"),
    "rgb-normalised": lambda **_: ImagePyramid(mode="rgb", normalize="std"),
    "sift": lambda **_: DenseSIFTPyramid(),
    "vgg16": lambda levels=None, weights="hed", normalize="std", **_: VGG16Pyramid(
        levels=levels, weights=weights, normalize=normalize
    ),
}

#: Most iterations on any level of each pyramid (a cap on the layer's default schedule of 50 per level).
ITERATIONS = {"vgg16": 30, "sift": 30}


def perturbed(homography: Tensor, height: int, width: int, distance: float, generator: torch.Generator) -> Tensor:
    """The homography whose image corners land ``distance`` pixels away from those of ``homography``.

    Shape:
        - homography: ``(3, 3)`` template -> reference pixel matrix.
        - Output: ``(1, 3, 3)``.

    Args:
        homography: ground-truth pixel matrix.
        height: template height.
        width: template width.
        distance: how far each corner moves in the reference image, in pixels.
        generator: seeded generator for the (uniformly random) directions.

    Returns:
        The perturbed pixel matrix; its mean corner error against ``homography`` is ``distance``.
    """
    corners = image_corners(height, width, dtype=homography.dtype)
    angles = torch.rand(4, generator=generator, dtype=homography.dtype) * (2 * torch.pi)
    offsets = distance * torch.stack([angles.cos(), angles.sin()], dim=-1)
    target = apply_matrix(homography, corners) + offsets
    return kornia.geometry.get_perspective_transform(corners[None], target[None])


def perturbed_rotation(angle: float, generator: torch.Generator) -> Tensor:
    """Axis-angle ``(1, 3)`` of a rotation by ``angle`` radians about a seeded random axis in the pan/tilt plane."""
    theta = float(torch.rand(1, generator=generator, dtype=torch.float64)) * 2 * torch.pi
    return torch.tensor([[angle * torch.cos(torch.tensor(theta)), angle * torch.sin(torch.tensor(theta)), 0.0]])


def _levels(pyramid: Any, image: Tensor, max_size: int | tuple[int, int] | None) -> list[PyramidLevel]:
    """The pyramid of ``image`` resized to ``max_size`` first (:class:`~kornia_lk.pyramids.ResizedPyramid`: an int
    bounds the longer side, ``(h, w)`` is exact), values clamped to [0, 1] after the resize, with each level's
    geometry expressed in the pixels of ``image``."""
    return ResizedPyramid(lambda resized: pyramid(resized.clamp(0, 1)), max_size)(image)


def run_levels(
    lk: kornia_lk.LucasKanade,
    template_levels: list[PyramidLevel],
    reference_levels: list[PyramidLevel],
    init: Tensor,
    error: Callable[[Tensor], float],
) -> dict[str, Any]:
    """The coarse-to-fine schedule run one level at a time, coarsest first, carrying the warp across levels
    (:func:`kornia_lk.stepwise.align_each_level`: the warp after the finest level is the one a single call over all
    levels returns). ``error`` scores the result after each level.

    Returns:
        ``result`` (the last level's :class:`~kornia_lk.AlignmentResult`), ``levels`` (names of the levels that
        ran, coarse to fine) and their ``error_per_level``, ``iterations`` and ``status`` (every level, finest first,
        as in the result of one call; ``SKIPPED`` where the schedule runs none) and ``seconds`` (alignment only).
    """
    count = len(template_levels)
    iterations, status = [0] * count, ["SKIPPED"] * count
    start = time.perf_counter()
    steps = align_each_level(lk, template_levels, reference_levels, init)
    seconds = time.perf_counter() - start
    for index, result in steps:
        iterations[index] = int(result.iterations[0, index])
        status[index] = kornia_lk.Status(int(result.final_status[0])).name
    return {
        "result": steps[-1][1],
        "levels": [template_levels[index].name or f"level{index}" for index, _ in steps],
        "iterations": iterations,
        "status": status,
        "error_per_level": [error(result) for _, result in steps],
        "seconds": seconds,
    }


def _to_numpy(image: Tensor):
    return image[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy()


def _outline(axis, matrix: Tensor, height: int, width: int, **style) -> None:
    corners = apply_matrix(matrix.double().reshape(3, 3), image_corners(height, width, dtype=torch.float64))
    closed = torch.cat([corners, corners[:1]]).numpy()
    axis.plot(closed[:, 0], closed[:, 1], **style)


def _figure(records: list[dict[str, Any]], path: Path) -> None:
    methods = max(len(record["results"]) for record in records)
    columns = 4 + methods
    fig, axes = plt.subplots(
        len(records),
        columns,
        figsize=(2.6 * columns + 1.6, 2.7 * len(records) + 0.6),
        squeeze=False,
        gridspec_kw={"width_ratios": [1] * (columns - 1) + [1.6]},
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, record in zip(axes, records, strict=True):
        template, reference, truth = record["template"], record["reference"], record["truth"]
        height, width = template.shape[-2:]
        unit = record["unit"]
        name = record["pair"].name
        row[0].imshow(_to_numpy(template))
        row[0].set_title(f"{name}: template", fontsize=9)
        row[1].imshow(_to_numpy(reference))
        _outline(row[1], truth, height, width, color="lime", linewidth=1.2, label="ground truth")
        _outline(row[1], record["init"], height, width, color="red", linewidth=1.4, linestyle="--", label="start")
        row[1].set_xlim(-0.5, width - 0.5)
        row[1].set_ylim(height - 0.5, -0.5)
        row[1].legend(loc="lower right", fontsize=6, framealpha=0.7)
        row[1].set_title(f"reference ({record['pair'].change})", fontsize=9)
        panels = [("start", record["init"], _format_error(record["initial_error"], unit))]
        for method, result in record["results"].items():
            note = "" if result["converged"] else ", not conv."
            panels.append((method, result["matrix"], _format_error(result["final_error"], unit) + note))
        for axis, (label, matrix, text) in zip(row[2:], panels, strict=False):
            axis.imshow(_to_numpy(checkerboard(template, warp_to_template(reference, matrix))))
            axis.set_title(f"{label}: {text}", fontsize=9)
        for axis in row[2 + len(panels) : -1]:
            axis.axis("off")
        for axis in row[:-1]:
            axis.set_xticks([])
            axis.set_yticks([])
        plot = row[-1]
        for colour, (method, result) in zip(colours, record["results"].items(), strict=False):
            errors = [record["initial_error"], *result["error_per_level"]]
            plot.plot(range(len(errors)), errors, marker="o", markersize=3, color=colour, label=method)
        plot.set_yscale("log")
        plot.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        plot.set_xlabel("levels done (coarse to fine)", fontsize=8)
        plot.set_ylabel(f"error ({unit})", fontsize=8)
        plot.tick_params(labelsize=7)
        plot.grid(True, which="major", alpha=0.3)
        plot.legend(fontsize=6, framealpha=0.7)
        plot.set_title(f"{name}: error after each level", fontsize=9)
    fig.suptitle(
        "Alignment from a perturbed ground truth: checkerboards of the template and the reference warped back "
        "(homographies: mean corner error; webcam rotation: angle to the identity)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _format_error(value: float, unit: str) -> str:
    return f"{value:.2f} px" if unit == "px" else f"{value:.4f} rad"


def _warm_up(pyramid: Any, device: torch.device) -> None:
    """One small alignment, so that one-time start-up costs do not count in the first timing."""
    image = torch.rand(1, 3, 48, 64, generator=torch.Generator().manual_seed(0)).to(device)
    kornia_lk.align(image, image, warp="homography", pyramid=pyramid, iterations=2, detach=True)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _homography_record(pair: Pair, distance: float, generator: torch.Generator) -> dict[str, Any]:
    template = load_image(DATA / pair.template)
    reference = load_image(DATA / pair.reference)
    truth = load_matrix(DATA / pair.homography)
    height, width = template.shape[-2:]
    init = perturbed(truth, height, width, distance, generator)
    return {
        "pair": pair,
        "warp": "homography",
        "unit": "px",
        "template": template,
        "reference": reference,
        "truth": truth,
        "init": init,
        "init_params": init,
        "initial_error": float(corner_error(init, truth, height, width)[0]),
        "error": lambda result: float(corner_error(result.matrix.double().cpu(), truth, height, width)[0]),
        "model": lambda: "homography",
        "results": {},
    }


def _webcam_record(pair: WebcamPair, angle: float, generator: torch.Generator) -> dict[str, Any]:
    template = load_image(DATA / pair.template)
    reference = load_image(DATA / pair.reference)
    height, width = template.shape[-2:]
    K = intrinsics_from_fov(pair.fov, height, width, dtype=torch.float64)
    warp = Rotation(K)
    init = perturbed_rotation(angle, generator).double()
    identity = torch.zeros(1, 3, dtype=torch.float64)
    return {
        "pair": pair,
        "warp": "rotation",
        "unit": "rad",
        "K": K,
        "template": template,
        "reference": reference,
        "truth": torch.eye(3, dtype=torch.float64)[None],
        "init": warp.matrix(init),
        "init_params": init,
        "initial_error": float(warp.error(init, identity)[0]),
        "error": lambda result: float(warp.error(result.params.double().cpu(), identity)[0]),
        "model": lambda: Rotation(K.float()),
        "results": {},
    }


def run_demo(
    out: Path,
    pyramids: list[str],
    distance: float = 8.0,
    seed: int = 0,
    max_size: int | tuple[int, int] | None = None,
    device: torch.device | None = None,
    rotation_pyramids: list[str] | None = None,
    rotation_angle: float = 0.1,
    vgg_levels: list[str] | None = None,
    vgg_weights: str | None = "hed",
    vgg_normalize: str | None = None,
) -> dict[str, Any]:
    """Align every bundled pair with every pyramid; write ``report.json`` and ``demo.png`` into ``out``.

    Args:
        out: output folder (created).
        pyramids: keys of :data:`PYRAMIDS` for the homography pairs.
        distance: corner perturbation of the starting homography, in reference pixels.
        seed: seed of the perturbations (corner directions, rotation axis).
        max_size: resize the images before building the pyramids: an int bounds the longer side (aspect kept, never
            up), an ``(h, w)`` pair is the exact size, ``None`` keeps them as they are.
        device: where to align (default CPU).
        rotation_pyramids: keys of :data:`PYRAMIDS` for the webcam pair (rotation warp); empty or ``None``: skip it.
        rotation_angle: angle of the starting rotation of the webcam pair, in radians.
        vgg_levels: the levels of the ``"vgg16"`` pyramid (names or 0-based indices; ``None``: all 13).
        vgg_weights: the ``weights`` of the ``"vgg16"`` pyramid (``None``: random, for quick tests only).
        vgg_normalize: the ``normalize`` of the ``"vgg16"`` pyramid (``"std"`` or ``None`` for raw activations).

    Returns:
        The report (what ``report.json`` holds).
    """
    device = device or torch.device("cpu")
    rotation_pyramids = list(rotation_pyramids or [])
    out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator().manual_seed(seed)
    records = [_homography_record(pair, distance, generator) for pair in PAIRS]
    methods = {record["pair"].name: pyramids for record in records}
    if rotation_pyramids:
        # A generator of its own, so that the starting rotation does not depend on which other pairs run.
        records.append(_webcam_record(WEBCAM, rotation_angle, torch.Generator().manual_seed(seed)))
        methods[WEBCAM.name] = rotation_pyramids
    modules = {}
    for name in dict.fromkeys([*pyramids, *rotation_pyramids]):
        built = PYRAMIDS[name](levels=vgg_levels, weights=vgg_weights, normalize=vgg_normalize)
        modules[name] = built.to(device).eval()
        _warm_up(modules[name], device)

    jobs = [(record, name) for record in records for name in methods[record["pair"].name]]
    for record, name in tqdm(jobs, desc="aligning", unit="run"):
        template, reference = record["template"].to(device), record["reference"].to(device)
        lk = kornia_lk.LucasKanade(record["model"](), pyramid=None, detach=True)
        init = record["init_params"].to(device=device, dtype=template.dtype)
        with torch.no_grad():
            _synchronize(device)
            start = time.perf_counter()
            template_levels = _levels(modules[name], template, max_size)
            reference_levels = _levels(modules[name], reference, max_size)
            _synchronize(device)
            feature_seconds = time.perf_counter() - start
            # The layer's default schedule (homographies skip VGG-16's relu1_1), capped per pyramid.
            lk.iterations = tuple(min(n, ITERATIONS.get(name, n)) for n in lk.schedule(template_levels))
            run = run_levels(lk, template_levels, reference_levels, init, record["error"])
        result = with_quality(run["result"], template, reference)  # beside converged: is the warp right?
        record["results"][name] = {
            "initial_error": record["initial_error"],
            "final_error": run["error_per_level"][-1],
            "error_unit": record["unit"],
            "converged": bool(result.converged[0]),
            "quality": float(result.quality[0]),
            "max_iterations_per_level": list(lk.iterations),
            "levels": run["levels"],
            "error_per_level": run["error_per_level"],
            "iterations": run["iterations"],
            "status": run["status"],
            "seconds": feature_seconds + run["seconds"],
            "feature_seconds": feature_seconds,
            "align_seconds": run["seconds"],
            "matrix": result.matrix.double().cpu(),
        }

    report = {
        "settings": {
            "pyramids": pyramids,
            "rotation_pyramids": rotation_pyramids,
            "perturbation_px": distance,
            "rotation_perturbation_rad": rotation_angle,
            "seed": seed,
            "max_size": list(max_size) if isinstance(max_size, tuple) else max_size,
            "vgg16": {"levels": vgg_levels or "all", "weights": vgg_weights, "normalize": vgg_normalize},
            "device": str(device),
            "torch_threads": torch.get_num_threads(),
            "notes": (
                "iterations, status: per level, finest first; levels, error_per_level: coarse to fine (the error "
                "after each level of the schedule)"
            ),
        },
        "pairs": {record["pair"].name: _pair_report(record) for record in records},
    }
    write_atomic(out / "report.json", json.dumps(report, indent=2) + "\n")
    _figure(records, out / "demo.png")
    return report


def _pair_report(record: dict[str, Any]) -> dict[str, Any]:
    pair = record["pair"]
    entry = {
        "template": pair.template,
        "reference": pair.reference,
        "warp": record["warp"],
        "change": pair.change,
        "size": [int(s) for s in record["template"].shape[-2:]],
        "initial_error": record["initial_error"],
        "error_unit": record["unit"],
    }
    if record["warp"] == "homography":
        entry["ground_truth"] = pair.homography
    else:
        entry |= {
            "ground_truth": "identity (static camera)",
            "fov_degrees": pair.fov,
            "K": record["K"].tolist(),
            "init_axis_angle": record["init_params"][0].tolist(),
        }
    entry["pyramids"] = {
        name: {key: value for key, value in result.items() if key != "matrix"}
        | {"matrix": result["matrix"][0].tolist()}
        for name, result in record["results"].items()
    }
    return entry


def _table(report: dict[str, Any]) -> str:
    header = (
        f"{'pair':<11} {'pyramid':<14} {'start':>9} {'final':>9} {'unit':>4} {'converged':>9} {'quality':>7} "
        f"{'seconds':>8}  "
        "iterations (finest first)"
    )
    lines = [header, "-" * len(header)]
    for pair, entry in report["pairs"].items():
        for name, result in entry["pyramids"].items():
            digits = 2 if result["error_unit"] == "px" else 4
            lines.append(
                f"{pair:<11} {name:<14} {result['initial_error']:9.{digits}f} {result['final_error']:9.{digits}f} "
                f"{result['error_unit']:>4} {'yes' if result['converged'] else 'no':>9} {result['quality']:7.2f} "
                f"{result['seconds']:8.2f}  " + " ".join(map(str, result["iterations"]))
            )
    return "\n".join(lines)


def _pyramid_list(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in PYRAMIDS]
    if unknown:
        raise argparse.ArgumentTypeError(f"choose from {', '.join(PYRAMIDS)} (comma-separated), got {text!r}")
    return names


def _max_size(text: str) -> int | tuple[int, int]:
    """``--max-size``: ``N`` (the longer side at most N pixels) or ``HxW`` (exactly that size), sides >= 8."""
    try:
        sides = tuple(int(side) for side in text.lower().split("x"))
    except ValueError:
        sides = ()
    if len(sides) not in (1, 2) or min(sides) < 8:
        raise argparse.ArgumentTypeError(f"expected N or HxW with sides >= 8 pixels, got {text!r}")
    return sides[0] if len(sides) == 1 else sides


def _vgg_levels(text: str) -> list[str | int] | None:
    if text == "all":
        return None
    return [int(item) if item.strip().isdigit() else item.strip() for item in text.split(",") if item.strip()]


def main(argv: list[str] | None = None) -> int:
    """Command line of the demo; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.add_argument(
        "--pyramids",
        type=_pyramid_list,
        default=["rgb", "gray", "rgb-normalised", "vgg16"],
        help="comma-separated pyramids for the homography pairs (default: rgb,gray,rgb-normalised,vgg16)",
    )
    parser.add_argument(
        "--rotation-pyramids",
        type=_pyramid_list,
        default=["rgb", "sift", "vgg16"],
        help="comma-separated pyramids for the webcam pair, rotation warp; empty skips it (default: rgb,sift,vgg16)",
    )
    parser.add_argument("--perturbation", type=float, default=8.0, help="starting corner error in px (default: 8)")
    parser.add_argument(
        "--rotation-perturbation", type=float, default=0.1, help="starting rotation of the webcam pair (default: 0.1)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbations (default: 0)")
    parser.add_argument(
        "--max-size",
        type=_max_size,
        default=None,
        help="resize the images first: N bounds the longer side (aspect kept, never up), HxW is the exact size "
        "(default: full size)",
    )
    parser.add_argument(
        "--vgg-levels",
        type=_vgg_levels,
        default=None,
        help="comma-separated VGG-16 levels, names or 0-based indices, or 'all' (default: all 13)",
    )
    parser.add_argument(
        "--vgg-weights",
        default="hed",
        help="VGG-16 weights: hed, imagenet, a state-dict file, or none (random; for quick tests) (default: hed)",
    )
    parser.add_argument(
        "--vgg-normalize",
        choices=("std", "none"),
        default="none",
        help="VGG-16 feature normalisation: per-channel std or none (raw activations; with std the viewpoint pair "
        "graf fails from 8 px) (default: none)",
    )
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's; 1 is steadier on a CPU shared with other jobs)",
    )
    args = parser.parse_args(argv)
    if not args.pyramids and not args.rotation_pyramids:
        parser.error("give at least one pyramid in --pyramids or --rotation-pyramids")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available")
    if args.threads is not None:
        if args.threads < 1:
            parser.error(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    weights = None if args.vgg_weights == "none" else args.vgg_weights
    report = run_demo(
        args.out,
        args.pyramids,
        args.perturbation,
        args.seed,
        args.max_size,
        device,
        rotation_pyramids=args.rotation_pyramids,
        rotation_angle=args.rotation_perturbation,
        vgg_levels=args.vgg_levels,
        vgg_weights=weights,
        vgg_normalize=None if args.vgg_normalize == "none" else args.vgg_normalize,
    )
    print(_table(report))
    print(f"wrote {(args.out / 'report.json').resolve()} and demo.png")
    print(f"output folder: {args.out.resolve()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
