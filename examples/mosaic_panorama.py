"""Example: spherical panoramas of real image sequences with :class:`kornia_lk.mosaic.RotationTracker`.

The sequences come from ``../shared/data/panoramas`` and have no calibration, so the horizontal field of view is
searched with :func:`kornia_lk.mosaic.focal.estimate_fov`: the sequence is tracked once per candidate field of view
(``--fovs``, then ``--refine`` degrees either side of the best), and the candidate with the highest sum of the
qualities of its tracked frames wins (the
tracker's normalised cross-correlation of image gradients after the warp, which drops when the rotation warp
``K R K^-1`` does not fit the images, as it does with a wrong ``K``; the first frame counts 1). A field of view is an
angle, so it does not depend on the image scale: the Adobe sequences (gray, downscaled 0.25x, see their
``NOTE_SCALE.txt``) need no correction, and the weir photographs are downscaled to ``--max-size`` pixels first.

The winning run's keyframe rotations are refined jointly over every pair of overlapping keyframes
(:func:`kornia_lk.mosaic.consistency.refine_map`). Every tracked frame of the winning run is projected onto an
equirectangular panorama and feather-blended
(:func:`kornia_lk.mosaic.render_panorama`). Writes ``OUT/<name>.png`` (``<name>_vgg16.png`` with ``--pyramid vgg16``),
its coverage map ``OUT/<name>_coverage.png`` (frames per pixel, :func:`kornia_lk.mosaic.coverage_image`) and
``OUT/<name>_poses.json`` (the field-of-view search, ``K``, and per frame the file, world-from-camera rotation,
keyframe and tracked flags, how it was found (``tracked``, ``searched``, ``relocalised``, ``lost``), cost and
quality), and prints a table.

Run: ``python examples/mosaic_panorama.py [--sequences halfdome,goldengate,weir] [--pyramid rgb|vgg16]
[--fovs 30,40,50,60,70,80] [--refine 5] [--fov DEG] [--max-size 480] [--keyframe-overlap 0.9] [--out out/mosaic]
[--threads N]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor
from tqdm import tqdm

from kornia_lk.io import load_image, save_image, write_json_atomic
from kornia_lk.mosaic import TrackerConfig, coverage_image, coverage_record, render_panorama
from kornia_lk.mosaic.consistency import refine_map
from kornia_lk.mosaic.focal import FovTrial, estimate_fov, track_at_fov
from kornia_lk.mosaic.tracker import TRACKER_VGG16_LEVELS
from kornia_lk.pyramids import VGG16Pyramid
from kornia_lk.pyramids.resize import fit_size, resize_images

__all__ = ["SEQUENCES", "FovTrial", "Sequence", "load_frames", "main", "search_fov", "track"]

PANORAMAS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "panoramas"


class Sequence(NamedTuple):
    """An image sequence under ``../shared/data/panoramas``: folder, file pattern (sorted order), whether its
    frames are large (downscaled to ``--max-size``) and what it is."""

    folder: str
    pattern: str
    large: bool
    note: str


SEQUENCES = {
    "halfdome": Sequence("adobe_lowres/halfdome", "halfdome-*.png", False, "14 gray frames 256x171 (0.25x)"),
    "goldengate": Sequence("adobe_lowres/goldengate", "goldengate-*.png", False, "6 gray frames 150x225 (0.25x)"),
    "weir": Sequence("openstitching", "weir_*.jpg", True, "3 colour photographs 1333x750, hand-held"),
}


def load_frames(sequence: Sequence, max_size: int | None) -> tuple[list[Path], Tensor]:
    """The sequence's files and frames ``(N, 3, H, W)`` (gray read as RGB), downscaled so that the longer side is
    at most ``max_size`` pixels (:func:`~kornia_lk.pyramids.resize.fit_size`)."""
    paths = sorted((PANORAMAS / sequence.folder).glob(sequence.pattern))
    frames = torch.cat([load_image(path) for path in paths])
    size = fit_size(*frames.shape[-2:], max_size)
    if size != tuple(frames.shape[-2:]):
        frames = resize_images(frames, size).clamp(0, 1)
    return paths, frames


def _pyramid(name: str) -> str | torch.nn.Module:
    if name == "vgg16":
        return VGG16Pyramid(levels=list(TRACKER_VGG16_LEVELS), weights="hed")
    return name


def track(frames: Tensor, fov: float, args: argparse.Namespace, label: str) -> FovTrial:
    """Track ``frames`` with a fresh tracker at horizontal field of view ``fov`` degrees."""
    config = TrackerConfig(keyframe_overlap=args.keyframe_overlap)
    trial = track_at_fov(list(frames[:, None]), fov, _pyramid(args.pyramid), config)
    keyframes = len(trial.tracker.keyframes)
    tqdm.write(f"  {label}: fov {fov:5.1f}  tracked {trial.tracked}/{len(trial.frames)}  keyframes {keyframes}")
    return trial


def search_fov(frames: Tensor, args: argparse.Namespace, label: str) -> list[FovTrial]:
    """Track at every candidate of ``--fovs``, then ``--refine`` degrees either side of the best
    (:func:`~kornia_lk.mosaic.focal.estimate_fov` over every frame), or at ``--fov`` only; the best trial first."""
    if args.fov is not None:
        return [track(frames, args.fov, args, label)]
    config = TrackerConfig(keyframe_overlap=args.keyframe_overlap)
    refine = (args.refine,) if args.refine > 0 else ()
    estimate = estimate_fov(
        list(frames[:, None]),
        _pyramid(args.pyramid),
        args.fovs,
        refine=refine,
        config=config,
        max_frames=None,
        search=True,
    )
    for trial in estimate.trials:
        tqdm.write(
            f"  {label}: fov {trial.fov:5.1f}  tracked {trial.tracked}/{len(trial.frames)}  score {trial.score:.2f}"
        )
    return estimate.trials


def _poses(paths: list[Path], trials: list[FovTrial], pyramid: str) -> dict[str, Any]:
    best = trials[0]
    return {
        "convention": "rotation: 3x3 world-from-camera (camera rays to world rays), world = the first frame",
        "pyramid": pyramid,
        "fov": best.fov,
        "K": best.tracker.K.double().cpu().tolist(),
        "fov_search": [
            {"fov": t.fov, "tracked": t.tracked, "mean_quality": t.quality, "seconds": t.seconds} for t in trials
        ],
        "frames": [
            {
                "file": path.name,
                "rotation": frame.rotation.double().cpu().tolist(),
                "keyframe": frame.keyframe,
                "tracked": frame.tracked,
                "found": frame.found,
                "cost": frame.cost if math.isfinite(frame.cost) else None,
                "quality": frame.quality,
            }
            for path, frame in zip(paths, best.frames, strict=True)
        ],
    }


def build(name: str, args: argparse.Namespace) -> dict[str, Any]:
    """Search the field of view of one sequence, render its panorama and write the files; returns a table row."""
    sequence = SEQUENCES[name]
    paths, frames = load_frames(sequence, args.max_size if sequence.large else None)
    trials = search_fov(frames, args, name)
    best = trials[0]
    refine_map(best.tracker)  # every overlapping keyframe pair aligned, the keyframe rotations refined jointly
    best.frames = list(best.tracker.history)
    chosen = [i for i, frame in enumerate(best.frames) if frame.tracked]
    rotations = torch.stack([best.frames[i].rotation for i in chosen])
    with torch.no_grad():
        panorama = render_panorama(frames[chosen], rotations.to(frames), best.tracker.K.to(frames))
    suffix = "" if args.pyramid == "rgb" else f"_{args.pyramid}"
    image_path, poses_path = args.out / f"{name}{suffix}.png", args.out / f"{name}{suffix}_poses.json"
    save_image(image_path, panorama.image)
    save_image(args.out / f"{name}{suffix}_coverage.png", coverage_image(panorama.coverage))
    write_json_atomic(poses_path, _poses(paths, trials, args.pyramid))
    return {
        "sequence": name,
        "frames": len(best.frames),
        "size": f"{frames.shape[-1]}x{frames.shape[-2]}",
        "fov": best.fov,
        "tracked": best.tracked,
        "keyframes": len(best.tracker.keyframes),
        "quality": best.quality,
        "panorama": f"{panorama.size[1]}x{panorama.size[0]}",
        "covered": coverage_record(panorama.coverage)["covered"],
        "seconds": sum(trial.seconds for trial in trials),
        "file": image_path,
    }


def _table(rows: list[dict[str, Any]]) -> str:
    header = f"{'sequence':<11} {'frames':>6} {'size':>8} {'fov':>5} {'tracked':>7} {'keyfr.':>6} {'quality':>7}  "
    header += f"{'panorama':>9} {'covered':>7} {'search s':>8}  file"
    lines = [header, "-" * len(header)]
    for r in rows:
        lines.append(
            f"{r['sequence']:<11} {r['frames']:>6} {r['size']:>8} {r['fov']:>5.1f} {r['tracked']:>7} "
            f"{r['keyframes']:>6} {r['quality']:>7.3f}  {r['panorama']:>9} {r['covered']:>7.0%} {r['seconds']:>8.1f}  "
            f"{r['file']}"
        )
    return "\n".join(lines)


def _floats(text: str) -> list[float]:
    try:
        values = [float(item) for item in text.split(",") if item.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated degrees, got {text!r}") from None
    if not values or any(not 0 < v < 180 for v in values):
        raise argparse.ArgumentTypeError(f"fields of view must be in (0, 180) degrees, got {text!r}")
    return values


def _sequences(text: str) -> list[str]:
    names = [item.strip() for item in text.split(",") if item.strip()]
    if not names or any(name not in SEQUENCES for name in names):
        raise argparse.ArgumentTypeError(f"choose from {', '.join(SEQUENCES)} (comma-separated), got {text!r}")
    return names


def main(argv: list[str] | None = None) -> int:
    """Command line of the example; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequences", type=_sequences, default=list(SEQUENCES), help="comma-separated sequences")
    parser.add_argument("--pyramid", choices=("rgb", "vgg16"), default="rgb", help="features (default: rgb)")
    parser.add_argument("--fovs", type=_floats, default=_floats("30,40,50,60,70,80"), help="candidate fovs")
    parser.add_argument("--refine", type=float, default=5.0, help="also try the best fov +- this (default: 5)")
    parser.add_argument("--fov", type=float, default=None, help="use this fov, no search")
    parser.add_argument("--max-size", type=int, default=480, help="longest side of the weir photographs (default: 480)")
    parser.add_argument(
        "--keyframe-overlap",
        type=float,
        default=0.9,
        help="TrackerConfig keyframe_overlap (default: 0.9, every photograph of a sparse set becomes a keyframe)",
    )
    parser.add_argument("--out", type=Path, default=Path("out/mosaic"), help="output folder (default: out/mosaic)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.fov is not None and not 0 < args.fov < 180:
        parser.error(f"--fov must be in (0, 180) degrees, got {args.fov}")
    if not PANORAMAS.is_dir():
        print(f"error: {PANORAMAS.resolve()} not found: this example needs the shared data folder", file=sys.stderr)
        return 1
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    try:
        for name in args.sequences:
            rows.append(build(name, args))
    except KeyboardInterrupt:
        written = ", ".join(str(row["file"]) for row in rows) or "none"
        print(f"interrupted: panoramas written so far: {written}", file=sys.stderr)
        return 130
    print(_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
