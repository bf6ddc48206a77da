"""VGG-16 against the gray pyramid under viewpoint change, with and without pre-warping the reference.

Pairs (320 px on the long side): Oxford graf 1 -> 2..4 and boat 1 -> 2..4 (viewpoint, zoom and rotation; the pairs
the pre-warp was designed on), HPatches v_churchill 1 -> 2..6 (viewpoint) and Oxford leuven 1 -> 4..6 (lighting:
the check that lighting robustness is kept) held out. Start: the truth with each corner moved by up to 4% of the
width (seeded); homography warp, 50 iterations per level; corner error after alignment and the wall time of one
``LucasKanade`` call (pyramids included), for ``prewarp=False`` (the schedule as it was) and the default (the
reference resampled through the start, :mod:`kornia_lk.prewarp`). Target: VGG-16 within max(1 px, 1.5x gray's
better error) of the truth wherever gray is below 2 px.

Run::

    python benchmarks/bench_viewpoint.py --json out/bench_viewpoint.json --markdown out/bench_viewpoint.md \\
        --figure docs/img/viewpoint_levels.png
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import kornia
import torch
from _common import DATA_ROOT, Report, environment, load_resized, shared_data_absent, write_outputs
from tqdm import tqdm

from kornia_lk import LucasKanade
from kornia_lk.geometry import apply_matrix, corner_error
from kornia_lk.io import image_size, load_matrix
from kornia_lk.prewarp import mask_levels, resample_reference
from kornia_lk.pyramids import VGG16Pyramid, make_pyramid

PAIRS = (
    *[("oxford", "graf", t) for t in (2, 3, 4)],
    *[("oxford", "boat", t) for t in (2, 3, 4)],
    *[("hpatches", "v_churchill", t) for t in (2, 3, 4, 5, 6)],
    *[("oxford", "leuven", t) for t in (4, 5, 6)],
)


def load_pair(kind: str, scene: str, target: int, long_side: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Image 1 and image ``target`` resized to ``long_side`` and the truth rescaled (corners to corners)."""
    folder = DATA_ROOT / kind / scene
    if kind == "oxford":
        suffix = next(folder.glob("img1.*")).suffix
        first, other, truth_file = folder / f"img1{suffix}", folder / f"img{target}{suffix}", folder / f"H1to{target}p"
    else:
        first, other, truth_file = folder / "1.ppm", folder / f"{target}.ppm", folder / f"H_1_{target}"
    full_height, full_width = image_size(first)
    scale = long_side / max(full_height, full_width)
    size = (round(full_height * scale), round(full_width * scale))
    ratio = torch.diag(torch.tensor([size[1] / full_width, size[0] / full_height, 1.0], dtype=torch.float64))
    truth = (ratio @ load_matrix(truth_file).double() @ torch.linalg.inv(ratio)).float()
    return load_resized(first, size), load_resized(other, size), truth


def perturbed(truth: torch.Tensor, height: int, width: int, fraction: float, seed: int) -> torch.Tensor:
    """``truth`` with each corner's image moved by up to ``fraction * width`` pixels."""
    generator = torch.Generator().manual_seed(seed)
    corners = torch.tensor([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])[None]
    moved = apply_matrix(truth[None], corners) + (torch.rand(1, 4, 2, generator=generator) * 2 - 1) * fraction * width
    return kornia.geometry.get_perspective_transform(corners, moved)


def errors_per_level(
    pyramid: object,
    template: torch.Tensor,
    reference: torch.Tensor,
    init: torch.Tensor,
    truth: torch.Tensor,
    iterations: int,
    prewarp: bool,
) -> list[float]:
    """Corner error after each level of the coarse-to-fine schedule (coarsest first), with or without the
    pre-warp: the schedule run one level at a time, each level starting where the coarser one ended."""
    height, width = template.shape[-2:]
    lk = LucasKanade("homography", pyramid=pyramid, iterations=iterations, prewarp=False).eval()
    template_levels = lk.levels(template)
    if prewarp:
        moved, valid = resample_reference(reference, init, (height, width))
        reference_levels, start, params = mask_levels(lk.levels(moved), valid), init, None
    else:
        reference_levels, start, params = lk.levels(reference), torch.eye(3)[None], init
    count, errors = len(template_levels), []
    for level in reversed(range(count)):
        schedule = [iterations if index == level else 0 for index in range(count)]
        step = LucasKanade("homography", pyramid=None, iterations=schedule, detach=True)
        result = step.align_levels(template_levels, reference_levels, params)
        params = result.params
        errors.append(float(corner_error(start @ result.matrix, truth[None], height, width)))
    return errors


def plot(rows: list[dict], path: Path) -> None:
    """One panel per pair: the error after each level, coarse to fine, gray and VGG-16, before and with the
    pre-warp (log scale; gray's levels spread over VGG-16's 13)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 4
    figure, axes = plt.subplots(
        (len(rows) + columns - 1) // columns, columns, figsize=(13, 2.6 * ((len(rows) + 3) // 4)), squeeze=False
    )
    styles = {
        "gray as before": ("tab:gray", "--"),
        "gray pre-warp": ("tab:gray", "-"),
        "vgg16 as before": ("tab:red", "--"),
        "vgg16 pre-warp": ("tab:blue", "-"),
    }
    for axis, row in zip(axes.flat, rows, strict=False):
        for method, (colour, line) in styles.items():
            errors = row["per_level"][method]
            positions = [12 * index / max(len(errors) - 1, 1) for index in range(len(errors))]
            axis.plot(positions, errors, line, color=colour, marker=".", label=method)
        axis.set_yscale("log")
        axis.set_title(row["pair"], fontsize=9)
        axis.set_xticks([0, 12], ["coarsest", "finest"])
        axis.axhline(1.0, color="black", linewidth=0.5)
    for axis in list(axes.flat)[len(rows) :]:
        axis.axis("off")
    axes[0, 0].set_ylabel("corner error, px")
    axes[0, 0].legend(fontsize=7)
    figure.tight_layout()
    temporary = path.with_name(path.name + ".tmp.png")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(temporary, dpi=100)
    plt.close(figure)
    temporary.replace(path)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--long-side", type=int, default=320)
    parser.add_argument("--fraction", type=float, default=0.04, help="corner perturbation, fraction of the width")
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--figure", type=Path, help="error after each level, per pair (PNG)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--markdown", type=Path)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if shared_data_absent():
        return 0
    torch.set_grad_enabled(False)
    pyramids = {"gray": make_pyramid("gray"), "vgg16": VGG16Pyramid().eval()}
    rows = []
    for kind, scene, target in tqdm(PAIRS, desc="pairs", file=sys.stderr):
        template, reference, truth = load_pair(kind, scene, target, args.long_side)
        height, width = template.shape[-2:]
        init = perturbed(truth, height, width, args.fraction, args.seed)
        row = {"pair": f"{scene} 1->{target}", "start": float(corner_error(init, truth[None], height, width))}
        for name, pyramid in pyramids.items():
            for prewarp in (False, None):
                lk = LucasKanade("homography", pyramid=pyramid, iterations=args.iterations, prewarp=prewarp)
                started = time.perf_counter()
                result = lk.eval()(template, reference, init)
                seconds = time.perf_counter() - started
                key = f"{name} {'pre-warp' if prewarp is None else 'as before'}"
                row[key] = float(corner_error(result.matrix, truth[None], height, width))
                row[f"{key} s"] = seconds
                if args.figure is not None:
                    per_level = row.setdefault("per_level", {})
                    per_level[key] = errors_per_level(
                        pyramid, template, reference, init, truth, args.iterations, prewarp is None
                    )
        gray = min(row["gray as before"], row["gray pre-warp"])
        row["target"] = max(1.0, 1.5 * gray) if gray < 2.0 else float("nan")
        rows.append(row)
    report = Report()
    report.heading("VGG-16 and gray under viewpoint change, before and with the pre-warp")
    report.note(
        f"{args.long_side} px long side; start: truth, corners moved by up to {100 * args.fraction:g}% of the width "
        f"(seed {args.seed}); homography, {args.iterations} iterations per level; corner error in pixels; "
        "target: max(1 px, 1.5x gray's better error) where gray is below 2 px"
    )
    methods = ["gray as before", "gray pre-warp", "vgg16 as before", "vgg16 pre-warp"]
    report.table(
        "corner error after alignment, px (time, s)",
        ["pair", "start", *methods, "target", "met"],
        [
            [
                row["pair"],
                row["start"],
                *[f"{row[m]:.2f} ({row[m + ' s']:.2f})" for m in methods],
                row["target"],
                "-" if row["target"] != row["target"] else ("yes" if row["vgg16 pre-warp"] <= row["target"] else "no"),
            ]
            for row in rows
        ],
    )
    write_outputs({"environment": environment(), "rows": rows}, report, args.json, args.markdown)
    if args.figure is not None:
        plot(rows, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
