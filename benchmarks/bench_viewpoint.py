"""VGG-16 against the gray pyramid under viewpoint change, with and without pre-warping the reference.

Pairs (320 px on the long side): Oxford graf 1 -> 2..4 and boat 1 -> 2..4 (viewpoint, zoom and rotation; the pairs
the pre-warp was designed on), HPatches v_churchill 1 -> 2..6 (viewpoint), Oxford leuven 1 -> 4..6 (lighting: the
check that lighting robustness is kept) and bikes 1 -> 4..6 (blur) held out. Start: the truth with each corner moved
by up to 4% of the width (seeded); homography warp; corner error after alignment and the wall time of one
``LucasKanade`` call (pyramids included), for ``prewarp=False`` with 50 iterations on every level (the schedule as it
was), the pre-warp (the reference resampled through the start, :mod:`kornia_lk.prewarp`) on all 13 VGG-16 levels,
and the layer's defaults (pre-warp, and the default schedule, which skips VGG-16's relu1_1 for homographies).
Target: VGG-16 within max(1 px, 1.5x gray's better error) of the truth wherever gray is below 2 px. With
``--figure`` each alignment runs one level at a time (the same result, and the error after every level).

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
from kornia_lk.prewarp import prewarped_levels, uses_prewarp
from kornia_lk.pyramids import VGG16Pyramid, make_pyramid
from kornia_lk.stepwise import align_each_level

PAIRS = (
    *[("oxford", "graf", t) for t in (2, 3, 4)],
    *[("oxford", "boat", t) for t in (2, 3, 4)],
    *[("hpatches", "v_churchill", t) for t in (2, 3, 4, 5, 6)],
    *[("oxford", "leuven", t) for t in (4, 5, 6)],
    *[("oxford", "bikes", t) for t in (4, 5, 6)],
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


#: The methods compared: pyramid, ``prewarp`` and ``iterations`` of the layer. "as before" is the schedule without
#: the pre-warp (every level, 50 iterations); "default" is what ``LucasKanade`` does unless told otherwise.
METHODS = {
    "gray as before": ("gray", False, 50),
    "gray default": ("gray", None, None),
    "vgg16 as before": ("vgg16", False, 50),
    "vgg16 pre-warp, 13 levels": ("vgg16", None, 50),
    "vgg16 default": ("vgg16", None, None),
}


def errors_per_level(
    lk: LucasKanade, template: torch.Tensor, reference: torch.Tensor, init: torch.Tensor, truth: torch.Tensor
) -> tuple[list[tuple[int, float]], int]:
    """``(level, corner error)`` after each level of ``lk``'s schedule that runs (coarsest first), pre-warped as
    ``lk`` would: the schedule run one level at a time, each level starting where the coarser one ended; and the
    number of levels."""
    height, width = template.shape[-2:]
    template_levels = lk.levels(template)
    if uses_prewarp(lk.prewarp, lk.warp, init, reference.shape[0]):
        reference_levels = prewarped_levels(lk.levels, reference, init, (height, width))
        start, params = init, None
    else:
        reference_levels, start, params = lk.levels(reference), torch.eye(3)[None], init
    steps = [
        (level, float(corner_error(start @ result.matrix, truth[None], height, width)))
        for level, result in align_each_level(lk, template_levels, reference_levels, params)
    ]
    return steps, len(template_levels)


def plot(rows: list[dict], path: Path) -> None:
    """Corner error after each level, per pair, for gray and VGG-16 without the pre-warp, with it on all 13 levels
    and the default (log scale; levels placed by their depth, gray's spread over VGG-16's 13)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 4
    figure, axes = plt.subplots(
        (len(rows) + columns - 1) // columns, columns, figsize=(13, 2.6 * ((len(rows) + 3) // 4)), squeeze=False
    )
    styles = {
        "gray as before": ("tab:gray", "--"),
        "gray default": ("tab:gray", "-"),
        "vgg16 as before": ("tab:red", "--"),
        "vgg16 pre-warp, 13 levels": ("tab:orange", ":"),
        "vgg16 default": ("tab:blue", "-"),
    }
    for axis, row in zip(axes.flat, rows, strict=False):
        for method, (colour, line) in styles.items():
            steps, count = row["per_level"][method], row["levels"][method]
            positions = [12 * (count - 1 - level) / max(count - 1, 1) for level, _ in steps]
            axis.plot(positions, [error for _, error in steps], line, color=colour, marker=".", label=method)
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
            started = time.perf_counter()
            pyramid(torch.cat([template, reference]))
            row[f"{name} features s"] = time.perf_counter() - started  # both images, one forward call
        for method, (name, prewarp, iterations) in METHODS.items():
            if iterations == 50 and args.iterations != 50:
                iterations = args.iterations
            lk = LucasKanade("homography", pyramid=pyramids[name], iterations=iterations, prewarp=prewarp).eval()
            started = time.perf_counter()
            if args.figure is None:
                result = lk(template, reference, init)
                row[method] = float(corner_error(result.matrix, truth[None], height, width))
            else:  # the same alignment, one level at a time; its last step is the single call's result
                steps, count = errors_per_level(lk, template, reference, init, truth)
                row.setdefault("per_level", {})[method] = steps
                row.setdefault("levels", {})[method] = count
                row[method] = steps[-1][1]
            row[f"{method} s"] = time.perf_counter() - started
        gray = min(row["gray as before"], row["gray default"])
        row["target"] = max(1.0, 1.5 * gray) if gray < 2.0 else float("nan")
        rows.append(row)
    report = Report()
    report.heading("VGG-16 and gray under viewpoint change: the schedule as before, pre-warped, and the default")
    report.note(
        f"{args.long_side} px long side; start: truth, corners moved by up to {100 * args.fraction:g}% of the width "
        f"(seed {args.seed}); homography; 'as before': no pre-warp, {args.iterations} iterations on every level; "
        f"'pre-warp, 13 levels': pre-warped, every level; 'default': LucasKanade's defaults (pre-warp, 50 "
        "iterations per level, relu1_1 skipped); corner error in pixels (time of one call, s); target: max(1 px, "
        "1.5x gray's better error) where gray is below 2 px"
    )
    methods = list(METHODS)
    report.table(
        "corner error after alignment, px (time, s)",
        ["pair", "start", *methods, "target", "met"],
        [
            [
                row["pair"],
                row["start"],
                *[f"{row[m]:.2f} ({row[m + ' s']:.2f})" for m in methods],
                row["target"],
                "-" if row["target"] != row["target"] else ("yes" if row["vgg16 default"] <= row["target"] else "no"),
            ]
            for row in rows
        ],
    )
    report.table(
        "time of one call, s: features of both images, the rest (the solver) and gray's whole call",
        ["pair", "vgg16 features", "vgg16 default, solver", "gray features", "gray default, whole call"],
        [
            [
                row["pair"],
                row["vgg16 features s"],
                row["vgg16 default s"] - row["vgg16 features s"],
                row["gray features s"],
                row["gray default s"],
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
