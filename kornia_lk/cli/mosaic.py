"""``kornia-lk mosaic FRAMES... --fov DEG --out pano.png``: track a camera turning in place, unroll a panorama.

The frames are read in order and tracked with :class:`~kornia_lk.mosaic.RotationTracker` against its keyframe map;
the tracked frames are rendered onto an equirectangular panorama with :func:`~kornia_lk.mosaic.render_panorama`
and written as an image; ``--poses`` writes the per-frame rotations as JSON (``-``: to standard output). Both are
written atomically, after checks that run before any frame is tracked: no output is one of the inputs or the other
output, and both can be written. Panoramas are bounded: ``--pano-width`` at most :data:`MAX_PANORAMA_WIDTH`, and at
most :data:`MAX_PANORAMA_PIXELS` pixels in all.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from typing import Any

import torch
from torch import Tensor

from kornia_lk.cli.common import (
    STDOUT,
    CliError,
    add_command,
    add_intrinsics_options,
    check_device,
    check_distinct,
    check_image_output,
    check_writable,
    device_option,
    fraction,
    int_at_least,
    max_size,
    read_image,
    summary_stream,
    synchronize,
    weights_file,
    write_json,
)
from kornia_lk.cli.features import (
    add_channels_option,
    add_feature_options,
    channels_record,
    make_pyramid,
    read_channels,
)
from kornia_lk.cli.inputs import add_frames_argument, config_defaults
from kornia_lk.cli.mosaic_frames import (
    AUTO,
    add_fov_options,
    estimate_frames_fov,
    fov_search_record,
    mosaic_frames,
)
from kornia_lk.cli.mosaic_poses import MosaicRun, document, frame_record, kept, refine, summary
from kornia_lk.cli.mosaic_render import MAX_PANORAMA_PIXELS, render_tracked, save_output
from kornia_lk.mosaic import RotationTracker, TrackerConfig
from kornia_lk.mosaic.blending import BLEND_MODES
from kornia_lk.mosaic.coverage import coverage_image, coverage_record
from kornia_lk.mosaic.exposure import EXPOSURE_MODES
from kornia_lk.mosaic.tracker import TRACKER_VGG16_LEVELS
from kornia_lk.pyramids.resize import resize_images

__all__ = ["MAX_PANORAMA_PIXELS", "MAX_PANORAMA_WIDTH", "add_parser", "run"]

#: Largest ``--pano-width`` (every image format's side limit is above it; JPEG's is 65535).
MAX_PANORAMA_WIDTH = 32768


def _pano_width(text: str) -> int:
    value = int_at_least(16)(text)
    if value > MAX_PANORAMA_WIDTH:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_PANORAMA_WIDTH} pixels, got {value}")
    return value


def _roll(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of degrees, got {text!r}") from None
    if not 0.0 <= value < 90.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 90) degrees, got {text}")
    return value


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``mosaic`` subcommand on the ``kornia-lk`` subparsers."""
    defaults = config_defaults(TrackerConfig)
    parser = add_command(
        subparsers,
        "mosaic",
        help="track a camera turning in place over FRAMES and write a spherical panorama",
        description=(
            "Track the rotation of each of FRAMES (in order; a camera turning about its centre) against a keyframe "
            "map with inverse-compositional Lucas-Kanade, render the tracked frames onto an equirectangular "
            "panorama and write it to --out; --poses writes each frame's world-from-camera rotation as JSON."
        ),
    )
    add_frames_argument(parser)
    frames = next(action for action in parser._actions if action.dest == "frames")
    frames.help = "image files of one sequence, in order (of different sizes: centred on one canvas)"
    add_intrinsics_options(parser, required=True, applies_to="")
    add_fov_options(parser)
    add_feature_options(
        parser,
        "features to track: rgb or gray (Gaussian pyramids), vgg16 (VGG-16 ReLU outputs), sift (dense SIFT)",
        vgg_levels=TRACKER_VGG16_LEVELS,
    )
    add_channels_option(parser, "; it must cover the tracked levels")
    parser.add_argument(
        "--max-size",
        metavar="N|HxW",
        type=max_size(16),
        default=None,
        help="downscale the frames (antialiased) for tracking and for the panorama: N so that the longer side is at "
        "most N pixels (aspect kept, never up), HxW to exactly that size (default: as they are)",
    )
    parser.add_argument(
        "--iterations",
        metavar="N",
        type=int_at_least(1),
        default=None,
        help=f"LK iterations per pyramid level (default: {defaults['iterations']})",
    )
    parser.add_argument(
        "--keyframe-overlap",
        metavar="F",
        type=fraction,
        default=None,
        help="a tracked frame whose view overlaps every keyframe by less than F becomes a keyframe (default: "
        f"{defaults['keyframe_overlap']:g}; sparse photo sets with large steps need more, e.g. 0.9)",
    )
    parser.add_argument(
        "--no-search",
        dest="search",
        action="store_false",
        help="report a frame lost when the prediction and the recovery fail, without the global search over "
        "rotations around the last pose and every keyframe (default: search)",
    )
    parser.add_argument(
        "--no-wide-search",
        dest="wide_search",
        action="store_false",
        help="where the global search finds nothing, report the frame lost without the second search of the "
        f"rotations overlapping a keyframe by down to {defaults['search_wide_overlap']:g} (default: search them, "
        "for photographs overlapping their neighbour by less than a third)",
    )
    parser.add_argument(
        "--search-starts",
        metavar="N",
        type=int_at_least(1),
        default=None,
        help="full alignments the global search runs at most for one frame, from its N best grid rotations (default: "
        f"{defaults['search_starts']})",
    )
    parser.add_argument(
        "--search-roll",
        metavar="DEG",
        type=_roll,
        default=None,
        help=f"largest roll the global search tries, degrees in [0, 90) (default: {defaults['search_roll']:g}: pan and "
        "tilt only)",
    )
    parser.add_argument(
        "--wide-search-roll",
        metavar="DEG",
        type=_roll,
        default=None,
        help="largest roll the second, wider search tries, degrees in [0, 90) (default: "
        f"{defaults['search_wide_roll']:g}: photographs held at another angle)",
    )
    parser.add_argument(
        "--no-refine",
        dest="refine",
        action="store_false",
        help="keep the poses as tracked, without aligning every pair of overlapping keyframes and refining the "
        "keyframe rotations jointly after tracking (default: refine; closes the seam of a loop or a second row)",
    )
    parser.add_argument(
        "--pano-width",
        metavar="N",
        type=_pano_width,
        default=None,
        help=f"panorama width in pixels, 16 to {MAX_PANORAMA_WIDTH}; the height follows at the same angular "
        f"resolution, the panorama at most {MAX_PANORAMA_PIXELS} pixels (default: about the frames' resolution)",
    )
    parser.add_argument(
        "--keyframes-only",
        action="store_true",
        help="composite the keyframes only, not every tracked frame (less ghosting, less coverage)",
    )
    parser.add_argument(
        "--exposure",
        choices=EXPOSURE_MODES,
        default="gain",
        help="exposure compensation before blending: gain multiplies each frame by one gain fitted by least squares "
        "to its overlaps with the others (docs/mosaic.md, Seams); none keeps the frames as they are",
    )
    parser.add_argument(
        "--blend",
        choices=BLEND_MODES,
        default="feather",
        help="feather: weighted mean by distance to each frame's border; multiband: Laplacian pyramid blending "
        "along the seams of the frames' centres (sharper where the poses are exact, a step where they are not)",
    )
    parser.add_argument("--out", metavar="FILE", required=True, help="panorama image file (.png, .jpg, ...)")
    parser.add_argument(
        "--coverage",
        metavar="FILE",
        help="also write the panorama's coverage map, the frames over each pixel (black: none; the colour map "
        "from one frame to the most of any pixel), as an image file; the fractions covered go to --poses",
    )
    parser.add_argument(
        "--poses",
        metavar="FILE",
        help="also write the per-frame rotations as JSON to FILE ('-': to standard output, the summary then going to "
        "stderr)",
    )
    parser.add_argument("--device", type=device_option, default="cpu", help="'cpu', 'cuda' or 'cuda:N'")
    parser.set_defaults(handler=run)


# -- inputs ---------------------------------------------------------------------------------------------------------
def _load_frame(path: str, size: tuple[int, int] | None, device: torch.device) -> Tensor:
    image = read_image(path, "FRAMES").to(device)
    if size is not None and tuple(image.shape[-2:]) != size:
        image = resize_images(image, size).clamp(0, 1)
    return image


def _make_tracker(
    args: argparse.Namespace, K: Tensor, device: torch.device, canvas: tuple[int, int] | None = None
) -> RotationTracker:
    """The tracker of the options: a :class:`~kornia_lk.mosaic.TrackerConfig` with its defaults where none is
    given, aligning on the channels of ``--channels`` where given (frames of different sizes on ``canvas``)."""
    options = _tracker_options(args, device)
    try:
        return RotationTracker(K.float(), canvas=canvas, **options)
    except ValueError as error:
        selected = options["channels"] is not None and "channel selection" in str(error)
        where = f"--channels {args.channels}: " if selected else ""
        raise CliError(f"{where}{error}") from None


def _tracker_options(args: argparse.Namespace, device: torch.device) -> dict[str, Any]:
    """The tracker's pyramid, config, channels and device from the options (what ``--fov auto`` shares)."""
    options: dict[str, Any] = {}
    if args.iterations is not None:
        options["iterations"] = args.iterations
    if args.keyframe_overlap is not None:
        options["keyframe_overlap"] = args.keyframe_overlap
    options["search"] = args.search
    if not args.wide_search:
        options["search_wide_overlap"] = None
    options["refine"] = args.refine
    if args.search_starts is not None:
        options["search_starts"] = args.search_starts
    if args.search_roll is not None:
        options["search_roll"] = args.search_roll
    if args.wide_search_roll is not None:
        options["search_wide_roll"] = args.wide_search_roll
    pyramid = make_pyramid(args, vgg_levels=TRACKER_VGG16_LEVELS)
    selection = read_channels(args.channels)
    return {"pyramid": pyramid, "config": TrackerConfig(**options), "device": device, "channels": selection}


# -- tracking -------------------------------------------------------------------------------------------------------
def _track(args: argparse.Namespace, tracker: RotationTracker, size: tuple[int, int] | None, run: MosaicRun) -> None:
    """Track every frame in order, appending to ``run`` as it goes (so an interruption keeps what was done)."""
    from tqdm import tqdm

    device = args.device
    bar = tqdm(args.frames, desc="tracking", unit="frame")
    try:
        for path in bar:
            frame = _load_frame(path, size, device)
            synchronize(device)
            start = time.perf_counter()
            with torch.no_grad():
                tracked = tracker.track(frame)
            synchronize(device)
            run.seconds += time.perf_counter() - start
            run.records.append(frame_record(path, tracked))
            run.images.append(frame.cpu())
            lost = sum(not record["tracked"] for record in run.records)
            bar.set_postfix(keyframes=len(tracker.keyframes), lost=lost, refresh=False)
    finally:
        bar.close()


# -- the subcommand -------------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    """The ``mosaic`` subcommand: track every frame, write the panorama and (``--poses``) the rotations.

    Args:
        args: parsed options of the ``mosaic`` subparser.

    Returns:
        Exit status: 0, or 130 when interrupted (Ctrl-C), after writing the poses tracked so far to ``--poses``.

    Raises:
        CliError, FileNotFoundError, ValueError: user errors, reported by :func:`kornia_lk.cli.main`.
    """
    inputs = [("FRAMES", path) for path in args.frames]
    inputs += [("--K", args.intrinsics), ("--weights", weights_file(args.weights)), ("--channels", args.channels)]
    check_distinct(inputs, [("--out", args.out), ("--poses", args.poses), ("--coverage", args.coverage)])
    check_image_output(args.out, "--out")
    if args.coverage is not None:
        check_image_output(args.coverage, "--coverage")
    check_writable(args.poses, "--poses")
    check_device(args.device)
    frames = mosaic_frames(args.frames, args.max_size)
    size_in, size = frames.size_in, frames.size
    estimate = None
    if args.fov == AUTO:
        load = functools.partial(_load_frame, size=frames.load_size, device=args.device)
        estimate = estimate_frames_fov(args, frames, load, _tracker_options(args, args.device))
        if estimate is None:
            return 130
        args.fov = estimate.fov
    K = frames.intrinsics(args)
    tracker = _make_tracker(args, K, args.device, frames.canvas)
    stream = summary_stream(args.poses)

    run_ = MosaicRun(channels=channels_record(args.channels, tracker.channels), frame_sizes=frames.record())
    run_.fov_search = fov_search_record(estimate)
    try:
        _track(args, tracker, frames.load_size, run_)
        refine(tracker, run_)
    except KeyboardInterrupt:
        write_json(args.poses, document(args, K, size_in, size, run_, tracker.config), "--poses")
        print(
            f"interrupted after {len(run_.records)} of {len(args.frames)} frames: {kept(args, run_)}; no panorama "
            "written",
            file=sys.stderr,
        )
        return 130
    poses = document(args, K, size_in, size, run_, tracker.config)
    if args.poses != STDOUT:  # kept whatever happens to the panorama; standard output gets the final document once
        write_json(args.poses, poses, "--poses")
    try:
        panorama = render_tracked(args, tracker, K, run_, frames.canvas)
        if panorama is not None:
            save_output(args.out, panorama.image, "--out")
            if args.coverage is not None:
                save_output(args.coverage, coverage_image(panorama.coverage), "--coverage")
    except KeyboardInterrupt:
        if args.poses == STDOUT:
            write_json(args.poses, poses, "--poses")
        print(f"interrupted while compositing: {kept(args, run_)}; no panorama written", file=sys.stderr)
        return 130
    except CliError:
        if args.poses == STDOUT:
            write_json(args.poses, poses, "--poses")
        raise
    if panorama is not None:
        extent = [float(value) for value in panorama.extent]
        poses["panorama"] = {"file": args.out, "size": list(panorama.size), "extent": extent}
        gains = None if panorama.gains is None else [float(g) for g in panorama.gains[:, 0]]
        poses["panorama"].update(exposure="none" if gains is None else "gain", gains=gains, blend=panorama.blend)
        poses["panorama"]["coverage"] = {"file": args.coverage, **coverage_record(panorama.coverage)}
        write_json(args.poses, poses, "--poses")
    elif args.poses == STDOUT:
        write_json(args.poses, poses, "--poses")
    print(summary(poses, run_, panorama, args.out), file=stream)
    if args.poses is not None and args.poses != STDOUT:
        print(f"poses: {args.poses}", file=stream)
    return 0
