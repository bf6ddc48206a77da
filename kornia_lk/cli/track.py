"""``kornia-lk track FRAMES... --json track.json``: track a plane (or the whole frame) through a sequence.

The frames are read in order and tracked with :class:`~kornia_lk.tracking.PlanarTracker`; ``--json`` writes, per
frame, the matrix from first-frame pixels to the frame's, whether the alignment converged, its quality and the
frame's status (tracked, keyframe, lost, relocalised); ``--out-frames DIR`` writes every frame stabilised, i.e.
warped into the first frame's geometry (:func:`~kornia_lk.visualize.warp_to_template`, black outside the frame;
a lost frame through the last tracked matrix), ``--video FILE`` the same as a video (OpenCV). Every check runs
before the first frame is tracked: the frames exist, are images and have one size, no output is an input, the
JSON and the video can be written and ``--out-frames`` is a new or empty folder. Files are written atomically;
Ctrl-C writes the JSON (and the video) of the frames done and exits with 130.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from torch import Tensor

from kornia_lk.cli.common import (
    STDOUT,
    CliError,
    add_command,
    add_intrinsics_options,
    check_device,
    check_distinct,
    check_output_folder,
    check_writable,
    device_option,
    finite_or_none,
    fraction_up_to_one,
    int_at_least,
    max_size,
    number_in,
    read_image,
    summary_stream,
    synchronize,
    weights_file,
    write_json,
)
from kornia_lk.cli.features import add_feature_options, make_pyramid
from kornia_lk.cli.inputs import add_frames_argument, config_defaults, frame_size, region, rotation_intrinsics
from kornia_lk.io import file_mode, save_image
from kornia_lk.mosaic.features import TRACKER_VGG16_LEVELS
from kornia_lk.tracking import TRACKING_WARPS, FrameTrack, PlanarTracker, TrackingConfig, check_region
from kornia_lk.visualize import warp_to_template

__all__ = ["VIDEO_CODECS", "add_parser", "run"]

#: ``--video`` extensions and the OpenCV codec each is written with.
VIDEO_CODECS = {".mp4": "mp4v", ".avi": "MJPG"}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``track`` subcommand on the ``kornia-lk`` subparsers."""
    defaults = config_defaults(TrackingConfig)
    parser = add_command(
        subparsers,
        "track",
        help="track a plane through FRAMES and write per-frame matrices and stabilised frames",
        description=(
            "Track each of FRAMES (in order) against keyframes with inverse-compositional Lucas-Kanade; --json "
            "writes per frame the matrix mapping first-frame pixels to its pixels, converged, quality and status; "
            "--out-frames DIR or --video FILE writes the frames stabilised into the first frame's geometry."
        ),
    )
    add_frames_argument(parser)
    parser.add_argument("--warp", choices=TRACKING_WARPS, default="homography", help="warp model")
    parser.add_argument(
        "--roi",
        metavar="X,Y,W,H",
        type=region,
        help="track only this region of the first frame (first column, first row, width, height in its pixels, at "
        "least 8x8); the matrices still map the whole first frame (default: the whole frame)",
    )
    add_feature_options(
        parser,
        "features to track: rgb or gray (Gaussian pyramids), vgg16 (VGG-16 ReLU outputs), sift (dense SIFT)",
        vgg_levels=TRACKER_VGG16_LEVELS,
    )
    add_intrinsics_options(parser, required=False, applies_to="--warp rotation")
    parser.add_argument(
        "--max-size",
        metavar="N|HxW",
        type=max_size(16),
        help="align on downscaled frames: N keeps the aspect with the longer side at most N pixels (never up), HxW "
        "resizes to exactly that; matrices and stabilised frames stay in the frames' own pixels (default: off)",
    )
    parser.add_argument(
        "--iterations",
        metavar="N",
        type=int_at_least(1),
        default=defaults["iterations"],
        help="LK iterations per pyramid level",
    )
    parser.add_argument(
        "--min-quality",
        metavar="Q",
        type=number_in(-1, 1),
        default=defaults["min_quality"],
        help="smallest quality (gradient NCC against the keyframe, in [-1, 1]) of a tracked frame; below it after "
        "recovery the frame is lost",
    )
    parser.add_argument(
        "--keyframe-overlap",
        metavar="F",
        type=fraction_up_to_one,
        default=defaults["keyframe_overlap"],
        help="a frame that sees less than F of its keyframe's region becomes a keyframe",
    )
    parser.add_argument(
        "--json",
        metavar="FILE",
        help="write the per-frame results as JSON to FILE ('-': to standard output, the summary then going to stderr)",
    )
    outputs = parser.add_mutually_exclusive_group()
    outputs.add_argument(
        "--out-frames",
        metavar="DIR",
        help="write the stabilised frames as DIR/frame_NNNNNN.png (DIR must be new or empty)",
    )
    outputs.add_argument(
        "--video",
        metavar="FILE",
        help=f"write the stabilised frames as a video ({', '.join(VIDEO_CODECS)}; needs OpenCV)",
    )
    parser.add_argument("--fps", metavar="N", type=int_at_least(1), default=25, help="frame rate of --video")
    parser.add_argument("--device", type=device_option, default="cpu", help="'cpu', 'cuda' or 'cuda:N'")
    parser.set_defaults(handler=run)


# -- checks ---------------------------------------------------------------------------------------------------------
def _frame_path(folder: str, index: int) -> str:
    return str(Path(folder) / f"frame_{index:06d}.png")


def _check_outputs(args: argparse.Namespace) -> None:
    inputs = [("FRAMES", path) for path in args.frames]
    inputs += [("--K", args.intrinsics), ("--weights", weights_file(args.weights))]
    outputs = [("--json", args.json), ("--video", args.video)]
    if args.out_frames is not None:
        check_output_folder(args.out_frames, "--out-frames")
        folder = Path(args.out_frames)
        if folder.is_dir() and any(folder.iterdir()):
            raise CliError(f"--out-frames {args.out_frames}: the folder is not empty; give a new or empty folder")
        outputs += [("--out-frames", _frame_path(args.out_frames, i)) for i in range(len(args.frames))]
    check_distinct(inputs, outputs)
    check_writable(args.json, "--json")
    if args.video is not None:
        if args.video == STDOUT:
            raise CliError("--video -: a video cannot go to standard output; give a file (.mp4, .avi)")
        suffix = Path(args.video).suffix.lower()
        if suffix not in VIDEO_CODECS:
            raise CliError(f"--video {args.video}: unknown video extension {suffix or '(none)'!r}; use .mp4 or .avi")
        check_writable(args.video, "--video")
        try:
            import cv2  # noqa: F401
        except ImportError:
            raise CliError(
                f"--video {args.video}: writing a video needs OpenCV (pip install opencv-python-headless); or "
                "write the frames with --out-frames DIR"
            ) from None


# -- outputs --------------------------------------------------------------------------------------------------------
class _Video:
    """A video written to a temporary file beside ``path`` and renamed over it when closed."""

    def __init__(self, path: str, fps: int, size: tuple[int, int]) -> None:
        import cv2

        target = Path(os.path.realpath(path))
        handle, self.temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=target.suffix)
        os.close(handle)
        self.target = target
        codec = cv2.VideoWriter_fourcc(*VIDEO_CODECS[target.suffix.lower()])
        self.writer = cv2.VideoWriter(self.temporary, codec, float(fps), (size[1], size[0]))
        if not self.writer.isOpened():
            Path(self.temporary).unlink(missing_ok=True)
            raise CliError(f"--video {path}: OpenCV cannot write {target.suffix} videos here")
        self.frames = 0

    def write(self, image: Tensor) -> None:
        array = (image[0].clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255.0).round().astype("uint8")
        self.writer.write(array[..., ::-1].copy())  # OpenCV takes BGR
        self.frames += 1

    def close(self) -> None:
        self.writer.release()
        if self.frames:
            os.chmod(self.temporary, file_mode())  # as a plain open() would create it
            os.replace(self.temporary, self.target)
        else:
            Path(self.temporary).unlink(missing_ok=True)


def _record(path: str, tracked: FrameTrack, stabilised: str | None) -> dict[str, Any]:
    return {
        "file": path,
        "index": int(tracked.index),
        "matrix": tracked.matrix.double().cpu().tolist(),
        "status": tracked.status,
        "converged": bool(tracked.converged),
        "quality": finite_or_none(float(tracked.quality)),
        "keyframe": bool(tracked.keyframe),
        "keyframe_index": int(tracked.keyframe_index),
        "overlap": finite_or_none(float(tracked.overlap)),
        "attempts": int(tracked.attempts),
        "anchored": bool(tracked.anchored),
        "stabilised": stabilised,
    }


def _document(args: argparse.Namespace, size: tuple[int, int], tracker: PlanarTracker, records: list, seconds: float):
    return {
        "convention": (
            "matrix: 3x3, maps pixels of the first tracked frame (the template) to pixels of the frame, x_t ~ M x_0, "
            "pixel centres at integers, in the frames' own pixels"
        ),
        "warp": args.warp,
        "pyramid": args.pyramid,
        "roi": list(tracker.roi) if tracker.roi is not None else None,
        "size": list(size),
        "max_size": args.max_size,
        "frames_total": len(args.frames),
        "frames": records,
        "keyframes": [record["index"] for record in records if record["keyframe"]],
        "lost": [record["index"] for record in records if record["status"] == "lost"],
        "interrupted": len(records) < len(args.frames),
        "tracking_seconds": seconds,
    }


# -- the subcommand -------------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    """The ``track`` subcommand: track every frame, write the JSON and the stabilised frames.

    Returns:
        Exit status: 0, or 130 when interrupted (Ctrl-C), after writing what was done.

    Raises:
        CliError, ValueError: user errors, reported by :func:`kornia_lk.cli.main`.
    """
    from tqdm import tqdm

    if args.json is None and args.out_frames is None and args.video is None:
        raise CliError("nothing to write: give --json FILE, --out-frames DIR and/or --video FILE")
    size = frame_size(args.frames)
    try:
        roi = None if args.roi is None else check_region(args.roi, size)
    except ValueError as error:
        raise CliError(f"--roi {','.join(map(str, args.roi))}: {error}") from None
    K = rotation_intrinsics(args, size)
    _check_outputs(args)
    check_device(args.device)
    config = TrackingConfig(
        iterations=args.iterations,
        max_size=args.max_size,
        min_quality=args.min_quality,
        keyframe_quality=max(args.min_quality, config_defaults(TrackingConfig)["keyframe_quality"]),
        keyframe_overlap=args.keyframe_overlap,
    )
    pyramid = make_pyramid(args, vgg_levels=TRACKER_VGG16_LEVELS)
    K = None if K is None else K.float()
    tracker = PlanarTracker(args.warp, pyramid, config, roi=roi, K=K, device=args.device)
    summary = summary_stream(args.json)
    if args.out_frames is not None:
        Path(args.out_frames).mkdir(parents=True, exist_ok=True)
    video = _Video(args.video, args.fps, size) if args.video is not None else None
    records: list[dict[str, Any]] = []
    seconds = 0.0
    bar = tqdm(args.frames, desc="tracking", unit="frame")
    try:
        for path in bar:
            frame = read_image(path, "FRAMES").to(args.device)
            synchronize(args.device)
            start = time.perf_counter()
            tracked = tracker.track(frame)
            synchronize(args.device)
            seconds += time.perf_counter() - start
            stabilised = None
            if args.out_frames is not None or video is not None:
                image = warp_to_template(frame, tracked.matrix.to(frame), size)
                if video is not None:
                    video.write(image)
                else:
                    stabilised = _frame_path(args.out_frames, tracked.index)
                    save_image(stabilised, image)
            records.append(_record(path, tracked, stabilised))
            lost = sum(record["status"] == "lost" for record in records)
            bar.set_postfix(keyframes=len(tracker.keyframes), lost=lost, refresh=False)
    except KeyboardInterrupt:
        bar.close()
        if video is not None:
            video.close()
        write_json(args.json, _document(args, size, tracker, records, seconds), "--json")
        kept = f"{args.json} holds them" if args.json not in (None, STDOUT) else "no JSON file written"
        print(f"interrupted after {len(records)} of {len(args.frames)} frames: {kept}", file=sys.stderr)
        return 130
    bar.close()
    if video is not None:
        video.close()
    document = _document(args, size, tracker, records, seconds)
    write_json(args.json, document, "--json")
    print(_summary(args, document, seconds), file=summary)
    return 0


def _summary(args: argparse.Namespace, document: dict, seconds: float) -> str:
    frames = document["frames"]
    lost = len(document["lost"])
    per_frame = 1000.0 * seconds / max(len(frames), 1)
    height, width = document["size"]
    lines = [
        f"frames: {len(frames)}   tracked: {len(frames) - lost}   lost: {lost}   keyframes: "
        f"{len(document['keyframes'])}   ({width}x{height} px, {args.warp} warp, {args.pyramid} pyramid)",
        f"tracking: {seconds:.2f} s, {per_frame:.0f} ms per frame (features included, loading excluded)",
    ]
    if args.json is not None and args.json != STDOUT:
        lines.append(f"json: {args.json}")
    if args.out_frames is not None:
        lines.append(f"stabilised frames: {args.out_frames}/frame_NNNNNN.png")
    if args.video is not None:
        lines.append(f"video: {args.video}")
    return "\n".join(lines)
