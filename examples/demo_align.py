"""Demo: homography alignment of the bundled image pairs from a perturbed ground truth.

For each pair (graf1 -> graf2, a viewpoint change; leuven1 -> leuven4, a strong lighting change) the ground-truth
homography is perturbed by moving the template's corners, in the reference image, by a fixed distance in seeded
random directions; the pair is then aligned from there with :func:`kornia_lk.align` on each requested pyramid.
Writes ``report.json`` (corner errors against the ground truth, convergence, iterations, times) and ``demo.png``
(template, reference, and the reference warped back into the template frame as a checkerboard with the template,
before and after the alignment), and prints a table.

Run: ``python examples/demo_align.py --out out/demo [--pyramids rgb,gray,rgb-normalised]``.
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
import torch
from torch import Tensor
from tqdm import tqdm

import kornia_lk
from kornia_lk.geometry import apply_matrix, corner_error, image_corners
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import ImagePyramid

matplotlib.use("Agg")
import matplotlib.pyplot as plt

__all__ = ["PAIRS", "PYRAMIDS", "Pair", "checkerboard", "main", "perturbed", "run_demo", "warp_back"]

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

#: Pyramid name -> what :func:`kornia_lk.align` receives as ``pyramid`` (a name or a module, built on demand).
PYRAMIDS: dict[str, Callable[[], Any]] = {
    "rgb": lambda: "rgb",
    "gray": lambda: "gray",
    "rgb-normalised": lambda: ImagePyramid(mode="rgb", normalize=True),
}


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


def warp_back(reference: Tensor, matrix: Tensor) -> Tensor:
    """The reference resampled in the template frame: ``out(x) = reference(M x)``.

    Shape:
        - reference: ``(1, C, H, W)``.
        - matrix: ``(1, 3, 3)`` template -> reference pixel matrix.
        - Output: ``(1, C, H, W)``, zero where ``M x`` falls outside the reference.

    Args:
        reference: the reference image.
        matrix: the template -> reference pixel matrix.

    Returns:
        The warped reference.
    """
    # warp_perspective maps source pixel y to destination pixel N y; N = M^-1 gives out(x) = reference(M x).
    inverse = torch.linalg.inv(matrix.to(reference))
    return kornia.geometry.warp_perspective(reference, inverse, tuple(reference.shape[-2:]), align_corners=True)


def checkerboard(first: Tensor, second: Tensor, tile: int = 32) -> Tensor:
    """Alternating square tiles of two ``(1, C, H, W)`` images (``first`` in the top-left tile)."""
    height, width = first.shape[-2:]
    rows = torch.arange(height, device=first.device)[:, None] // tile
    cols = torch.arange(width, device=first.device)[None, :] // tile
    mask = ((rows + cols) % 2 == 0).to(first.dtype)
    return first * mask + second * (1 - mask)


def _to_numpy(image: Tensor):
    return image[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy()


def _outline(axis, matrix: Tensor, height: int, width: int, **style) -> None:
    corners = apply_matrix(matrix.double().reshape(3, 3), image_corners(height, width, dtype=torch.float64))
    closed = torch.cat([corners, corners[:1]]).numpy()
    axis.plot(closed[:, 0], closed[:, 1], **style)


def _figure(records: list[dict[str, Any]], pyramids: list[str], path: Path) -> None:
    columns = 3 + len(pyramids)
    fig, axes = plt.subplots(len(records), columns, figsize=(2.9 * columns, 2.6 * len(records) + 0.5), squeeze=False)
    for row, record in zip(axes, records, strict=True):
        template, reference, truth = record["template"], record["reference"], record["truth"]
        height, width = template.shape[-2:]
        name = record["pair"].name
        row[0].imshow(_to_numpy(template))
        row[0].set_title(f"{name}: template", fontsize=9)
        row[1].imshow(_to_numpy(reference))
        _outline(row[1], truth, height, width, color="lime", linewidth=1.2, label="ground truth")
        _outline(row[1], record["init"], height, width, color="red", linewidth=1.4, linestyle="--", label="start")
        row[1].set_xlim(-0.5, width - 0.5)
        row[1].set_ylim(height - 0.5, -0.5)
        row[1].legend(loc="lower right", fontsize=6, framealpha=0.7)
        row[1].set_title(f"reference ({record['pair'].change} change)", fontsize=9)
        panels = [("start", record["init"], f"{record['initial_error']:.2f} px")]
        for name in pyramids:
            result = record["results"][name]
            note = "" if result["converged"] else ", not converged"
            panels.append((name, result["matrix"], f"{result['final_error_px']:.2f} px{note}"))
        for axis, (label, matrix, text) in zip(row[2:], panels, strict=True):
            axis.imshow(_to_numpy(checkerboard(template, warp_back(reference, matrix))))
            axis.set_title(f"{label}: {text}", fontsize=9)
        for axis in row:
            axis.set_xticks([])
            axis.set_yticks([])
    fig.suptitle(
        "Homography alignment from a perturbed ground truth: checkerboards of the template and the reference "
        "warped back (mean corner error vs ground truth)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _warm_up(pyramid: Any, device: torch.device) -> None:
    """One small alignment, so that one-time start-up costs do not count in the first timing."""
    image = torch.rand(1, 3, 48, 64, generator=torch.Generator().manual_seed(0)).to(device)
    kornia_lk.align(image, image, warp="homography", pyramid=pyramid, iterations=2, detach=True)


def run_demo(
    out: Path,
    pyramids: list[str],
    distance: float = 8.0,
    seed: int = 0,
    max_size: int | None = None,
    device: torch.device | None = None,
) -> dict[str, Any]:
    """Align every bundled pair with every pyramid; write ``report.json`` and ``demo.png`` into ``out``.

    Args:
        out: output folder (created).
        pyramids: keys of :data:`PYRAMIDS`.
        distance: corner perturbation of the starting homography, in reference pixels.
        seed: seed of the perturbation directions.
        max_size: optional ``max_size`` for :func:`kornia_lk.align`.
        device: where to align (default CPU).

    Returns:
        The report (what ``report.json`` holds).
    """
    device = device or torch.device("cpu")
    out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator().manual_seed(seed)
    records = []
    for pair in PAIRS:
        template = load_image(DATA / pair.template)
        reference = load_image(DATA / pair.reference)
        truth = load_matrix(DATA / pair.homography)
        height, width = template.shape[-2:]
        init = perturbed(truth, height, width, distance, generator)
        records.append(
            {
                "pair": pair,
                "template": template,
                "reference": reference,
                "truth": truth,
                "init": init,
                "initial_error": float(corner_error(init, truth, height, width)[0]),
                "results": {},
            }
        )
    for name in pyramids:
        _warm_up(PYRAMIDS[name](), device)

    jobs = [(record, name) for record in records for name in pyramids]
    for record, name in tqdm(jobs, desc="aligning", unit="run"):
        template, reference = record["template"].to(device), record["reference"].to(device)
        height, width = template.shape[-2:]
        init = record["init"].to(device=device, dtype=template.dtype)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        result = kornia_lk.align(
            template, reference, warp="homography", pyramid=PYRAMIDS[name](), init=init, max_size=max_size, detach=True
        )
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        seconds = time.perf_counter() - start
        matrix = result.matrix.double().cpu()
        record["results"][name] = {
            "initial_error_px": record["initial_error"],
            "final_error_px": float(corner_error(matrix, record["truth"], height, width)[0]),
            "converged": bool(result.converged[0]),
            "iterations": [int(n) for n in result.iterations[0]],
            "status": [kornia_lk.Status(int(code)).name for code in result.status[0]],
            "seconds": seconds,
            "matrix": matrix,
        }

    report = {
        "settings": {
            "warp": "homography",
            "pyramids": pyramids,
            "perturbation_px": distance,
            "seed": seed,
            "max_size": max_size,
            "device": str(device),
            "torch_threads": torch.get_num_threads(),
        },
        "pairs": {
            record["pair"].name: {
                "template": record["pair"].template,
                "reference": record["pair"].reference,
                "ground_truth": record["pair"].homography,
                "change": record["pair"].change,
                "size": [int(s) for s in record["template"].shape[-2:]],
                "initial_error_px": record["initial_error"],
                "pyramids": {
                    name: {key: value for key, value in entry.items() if key != "matrix"}
                    | {"matrix": entry["matrix"][0].tolist()}
                    for name, entry in record["results"].items()
                },
            }
            for record in records
        },
    }
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    _figure(records, pyramids, out / "demo.png")
    return report


def _table(report: dict[str, Any]) -> str:
    header = f"{'pair':<8} {'pyramid':<14} {'start px':>9} {'final px':>9} {'converged':>9} {'seconds':>8}  iterations"
    lines = [header, "-" * len(header)]
    for pair, entry in report["pairs"].items():
        for name, result in entry["pyramids"].items():
            lines.append(
                f"{pair:<8} {name:<14} {result['initial_error_px']:9.2f} {result['final_error_px']:9.2f} "
                f"{'yes' if result['converged'] else 'no':>9} {result['seconds']:8.2f}  "
                + " ".join(map(str, result["iterations"]))
            )
    return "\n".join(lines)


def _pyramid_list(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in PYRAMIDS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"choose from {', '.join(PYRAMIDS)} (comma-separated), got {text!r}")
    return names


def main(argv: list[str] | None = None) -> int:
    """Command line of the demo; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    parser.add_argument(
        "--pyramids",
        type=_pyramid_list,
        default=["rgb", "gray", "rgb-normalised"],
        help="comma-separated pyramids (default: rgb,gray,rgb-normalised)",
    )
    parser.add_argument("--perturbation", type=float, default=8.0, help="starting corner error in px (default: 8)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbation (default: 0)")
    parser.add_argument("--max-size", type=int, default=None, help="align at most this long side (default: full)")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available")
    report = run_demo(args.out, args.pyramids, args.perturbation, args.seed, args.max_size, device)
    print(_table(report))
    print(f"wrote {(args.out / 'report.json').resolve()} and demo.png")
    print(f"output folder: {args.out.resolve()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
