"""Stabilise real sequences: track every frame with :class:`kornia_lk.tracking.PlanarTracker` and warp it into the
first frame's geometry.

Two sequences of ``../shared/data`` (the script exits with a message when that folder is absent):

- ``v_churchill`` (HPatches): six photographs of a building front from viewpoints moving away from the first, a
  planar scene under a strong viewpoint change, with ground-truth homographies ``H_1_k`` from image 1 to image k;
  homography warp, gray pyramid on copies at most 320 px, every frame a keyframe (``keyframe_overlap=1``: the
  steps are large, so the newest view is the best template for the next).
- ``courbevoie`` (TILDE webcam): twelve frames of a fixed outdoor webcam over eight months, day and night, with a
  little camera shake (ground truth: the identity, up to about 2 px of jitter); translation warp on a gray pyramid
  standardised per level (``ImagePyramid(normalize="std")``, invariant to the exposure and lighting's global gain).

For each it writes ``OUT/<name>/frame_NNNNNN.png`` (the stabilised frames, black where the frame does not reach),
``OUT/<name>/track.json`` (per frame: file, matrix first frame -> frame, status, converged, quality, error against
the ground truth in pixels of the frame) and ``OUT/<name>/sheet.png`` (top row the frames, bottom row the stabilised
frames, scaled down), and prints a table with the time per frame.

Run: ``python examples/stabilise_sequence.py [--sequence v_churchill|courbevoie|all] [--out out/stabilise]
[--threads 1] [--keyframe-overlap F]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.geometry import corner_error
from kornia_lk.io import load_image, load_matrix, save_image, write_json_atomic
from kornia_lk.pyramids import ImagePyramid
from kornia_lk.tracking import PlanarTracker, Track
from kornia_lk.visualize import warp_to_template

__all__ = ["SEQUENCES", "Sequence", "main", "stabilise"]

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


class Sequence(NamedTuple):
    """A real sequence of ``../shared/data`` and how it is tracked."""

    folder: str
    pattern: str
    truth: Callable[[Path, int], Tensor]  #: ``(folder, k)`` -> the first -> k-th frame matrix (k 0-based)
    warp: str
    pyramid: Callable[[], Any]
    settings: dict[str, Any]


def _hpatches_truth(folder: Path, k: int) -> Tensor:
    return torch.eye(3, dtype=torch.float64) if k == 0 else load_matrix(folder / f"H_1_{k + 1}")


SEQUENCES = {
    "v_churchill": Sequence(
        "hpatches/v_churchill",
        "[1-6].ppm",
        _hpatches_truth,
        "homography",
        lambda: "gray",
        {"max_size": 320, "keyframe_overlap": 1.0},
    ),
    "courbevoie": Sequence(
        "webcam/courbevoie",
        "*.png",
        lambda folder, k: torch.eye(3, dtype=torch.float64),
        "translation",
        lambda: ImagePyramid(mode="gray", normalize="std"),
        {"max_size": 320},
    ),
}


def stabilise(name: str, out: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """Track sequence ``name``, write its stabilised frames, report and contact sheet; return the report."""
    sequence = SEQUENCES[name]
    folder = SHARED / sequence.folder
    files = sorted(folder.glob(sequence.pattern))
    frames = [load_image(path) for path in files]
    height, width = frames[0].shape[-2:]
    settings = {**sequence.settings, **overrides}
    tracker = PlanarTracker(sequence.warp, pyramid=sequence.pyramid(), **settings)
    start = time.perf_counter()
    track: Track = tracker.track_sequence(frames, progress=False)
    seconds = time.perf_counter() - start
    truth = torch.stack([sequence.truth(folder, k) for k in range(len(track))])
    errors = corner_error(track.matrices.double().cpu(), truth, height, width)
    target = out / name
    target.mkdir(parents=True, exist_ok=True)
    stable = []
    for frame, tracked in zip(frames, track.frames, strict=False):
        image = warp_to_template(frame, tracked.matrix.to(frame), (height, width))
        save_image(target / f"frame_{tracked.index:06d}.png", image)
        stable.append(image)
    save_image(target / "sheet.png", _sheet(frames[: len(stable)], stable))
    report = {
        "sequence": name,
        "folder": str(folder),
        "warp": sequence.warp,
        "settings": settings,
        "size": [height, width],
        "seconds_per_frame": seconds / max(len(track), 1),
        "frames": [
            {
                "file": str(path),
                "matrix": tracked.matrix.double().cpu().tolist(),
                "status": tracked.status,
                "converged": tracked.converged,
                "quality": tracked.quality,
                "keyframe_index": tracked.keyframe_index,
                "attempts": tracked.attempts,
                "error_px": float(error),
            }
            for path, tracked, error in zip(files, track.frames, errors, strict=False)
        ],
    }
    write_json_atomic(target / "track.json", report)
    return report


def _sheet(frames: list[Tensor], stable: list[Tensor], height: int = 160) -> Tensor:
    """Frames on top, stabilised frames below, each scaled to ``height`` pixels, 4 px gaps."""

    def row(images: list[Tensor]) -> Tensor:
        scaled = []
        for image in images:
            width = round(image.shape[-1] * height / image.shape[-2])
            scaled += [F.interpolate(image, size=(height, width), mode="bilinear", antialias=True)]
            scaled += [torch.ones(1, 3, height, 4)]
        return torch.cat(scaled[:-1], dim=-1)

    return torch.cat([row(frames), torch.ones(1, 3, 4, row(frames).shape[-1]), row(stable)], dim=-2).clamp(0, 1)


def _table(report: dict[str, Any]) -> str:
    lines = [
        f"{report['sequence']}: {report['warp']} warp, {report['size'][1]}x{report['size'][0]} px, "
        f"{report['seconds_per_frame']:.2f} s per frame, settings {report['settings']}",
        "  frame  status        quality  converged  keyframe  attempts  error (px)",
    ]
    for index, frame in enumerate(report["frames"]):
        lines.append(
            f"  {index:5d}  {frame['status']:12s}  {frame['quality']:7.3f}  {frame['converged']!s:9s}  "
            f"{frame['keyframe_index']:8d}  {frame['attempts']:8d}  {frame['error_px']:10.2f}"
        )
    lost = sum(frame["status"] == "lost" for frame in report["frames"])
    lines.append(f"  tracked {len(report['frames']) - lost} of {len(report['frames'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", choices=[*SEQUENCES, "all"], default="all")
    parser.add_argument("--out", type=Path, default=Path("out/stabilise"))
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    parser.add_argument("--keyframe-overlap", type=float, default=None, help="override the preset's setting")
    args = parser.parse_args(argv)
    if not SHARED.is_dir():
        print(f"skipped: {SHARED} not found (the shared data folder beside the checkout is absent)")
        return 0
    torch.set_num_threads(args.threads)
    overrides = {} if args.keyframe_overlap is None else {"keyframe_overlap": args.keyframe_overlap}
    names = list(SEQUENCES) if args.sequence == "all" else [args.sequence]
    for name in names:
        report = stabilise(name, args.out, overrides)
        print(_table(report))
        print(f"  wrote {args.out / name}/frame_NNNNNN.png, track.json, sheet.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
