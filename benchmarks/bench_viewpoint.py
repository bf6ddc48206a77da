"""VGG-16 against the gray pyramid under viewpoint change, with and without pre-warping the reference.

Pairs (320 px on the long side): Oxford graf 1 -> 2..4 and boat 1 -> 2..4 (viewpoint, zoom and rotation; the pairs
the pre-warp was designed on), HPatches v_churchill 1 -> 2..6 (viewpoint) and Oxford leuven 1 -> 4..6 (lighting:
the check that lighting robustness is kept) held out. Start: the truth with each corner moved by up to 4% of the
width (seeded); homography warp, 50 iterations per level; corner error after alignment and the wall time of one
``LucasKanade`` call (pyramids included), for ``prewarp=False`` (the schedule as it was) and the default (the
reference resampled through the start, :mod:`kornia_lk.prewarp`). Target: VGG-16 within max(1 px, 1.5x gray's
better error) of the truth wherever gray is below 2 px.

Run::

    python benchmarks/bench_viewpoint.py --json out/bench_viewpoint.json --markdown out/bench_viewpoint.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import kornia
import torch
from _common import DATA_ROOT, Report, environment, load_resized, write_outputs
from tqdm import tqdm

from kornia_lk import LucasKanade
from kornia_lk.geometry import apply_matrix, corner_error
from kornia_lk.io import image_size, load_matrix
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


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--long-side", type=int, default=320)
    parser.add_argument("--fraction", type=float, default=0.04, help="corner perturbation, fraction of the width")
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--markdown", type=Path)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not DATA_ROOT.is_dir():
        print(f"skipped: the shared data folder {DATA_ROOT} is absent", file=sys.stderr)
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
