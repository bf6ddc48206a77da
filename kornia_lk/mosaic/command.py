"""The ``kornia-lk mosaic`` subcommand: track the rotation of a camera turning in place and unroll a panorama.

``kornia-lk mosaic FRAMES... --fov DEG --out pano.png [--poses poses.json]`` reads the frames in order, tracks each
one with :class:`~kornia_lk.mosaic.RotationTracker` against its keyframe map, renders the tracked frames onto an
equirectangular panorama with :func:`~kornia_lk.mosaic.render_panorama` and writes it as an image; ``--poses``
writes the per-frame rotations as JSON (atomically).

The command-line helpers of :mod:`kornia_lk.cli` (one-line user errors, option types, image loading) are imported
inside the functions, because :mod:`kornia_lk.cli` imports this module to register the subcommand.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.mosaic.tracker import TRACKER_VGG16_LEVELS

__all__ = ["add_mosaic_parser", "frame_size", "run_mosaic", "scale_intrinsics"]

#: Pyramid levels the tracker aligns on when ``--pyramid vgg16`` is given without ``--levels``.
DEFAULT_VGG_LEVELS = ",".join(TRACKER_VGG16_LEVELS)


# -- parser ---------------------------------------------------------------------------------------------------------
def add_mosaic_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``mosaic`` subcommand on the ``kornia-lk`` subparsers.

    Args:
        subparsers: the object returned by ``parser.add_subparsers()``.
    """
    from kornia_lk import cli
    from kornia_lk.pyramids import PYRAMID_NAMES

    defaults = _tracker_defaults()

    parser = subparsers.add_parser(
        "mosaic",
        help="track a camera turning in place over FRAMES and write a spherical panorama",
        description=(
            "Track the rotation of each of FRAMES (in order; a camera turning about its centre) against a keyframe "
            "map with inverse-compositional Lucas-Kanade, render the tracked frames onto an equirectangular "
            "panorama and write it to --out; --poses writes each frame's world-from-camera rotation as JSON."
        ),
    )
    parser.add_argument("frames", metavar="FRAMES", nargs="+", help="image files of one sequence, all of one size")
    intrinsics = parser.add_mutually_exclusive_group(required=True)
    intrinsics.add_argument(
        "--fov",
        metavar="DEG",
        type=cli._field_of_view,
        help="horizontal field of view in degrees, square pixels, principal point at the image centre",
    )
    intrinsics.add_argument(
        "--K", metavar="FILE", dest="intrinsics", help="3x3 intrinsics in the pixels of the input frames"
    )
    _add_feature_options(parser, PYRAMID_NAMES)
    parser.add_argument(
        "--size",
        metavar="N",
        type=cli._int_at_least(16),
        default=None,
        help="downscale the frames (antialiased) so that the longer side is at most N pixels, for tracking and "
        "for the panorama (default: as they are)",
    )
    parser.add_argument(
        "--iterations",
        metavar="N",
        type=cli._int_at_least(1),
        default=None,
        help=f"LK iterations per pyramid level (default: {defaults['iterations']})",
    )
    parser.add_argument(
        "--keyframe-overlap",
        metavar="F",
        type=_fraction,
        default=None,
        help="a tracked frame whose view overlaps every keyframe by less than F becomes a keyframe (default: "
        f"{defaults['keyframe_overlap']:g}; sparse photo sets with large steps need more, e.g. 0.9)",
    )
    parser.add_argument(
        "--pano-width",
        metavar="N",
        type=cli._int_at_least(16),
        default=None,
        help="panorama width in pixels; the height follows at the same angular resolution (default: about the "
        "frames' resolution)",
    )
    parser.add_argument(
        "--keyframes-only",
        action="store_true",
        help="composite the keyframes only, not every tracked frame (less ghosting, less coverage)",
    )
    parser.add_argument("--out", metavar="FILE", required=True, help="panorama image file (.png, .jpg, ...)")
    parser.add_argument("--poses", metavar="FILE", help="also write the per-frame rotations as JSON to FILE")
    parser.add_argument(
        "--device", type=cli._device, default=torch.device("cpu"), help="'cpu', 'cuda' or 'cuda:N' (default: cpu)"
    )
    parser.set_defaults(handler=run_mosaic)


def _add_feature_options(parser: argparse.ArgumentParser, names: tuple[str, ...]) -> None:
    """``--pyramid``, ``--weights``, ``--levels`` and ``--normalize``, as for ``align`` but with the tracker's
    VGG-16 levels by default."""
    pyramid_help = "features to track: rgb or gray (Gaussian pyramids), vgg16 (VGG-16 ReLU outputs), sift (dense SIFT)"
    parser.add_argument("--pyramid", choices=names, default="rgb", help=f"{pyramid_help} (default: %(default)s)")
    parser.add_argument(
        "--weights",
        metavar="WEIGHTS",
        default="hed",
        help="vgg16 only: hed, imagenet, none or a state-dict file (default: %(default)s)",
    )
    parser.add_argument(
        "--levels",
        metavar="LEVELS",
        help="rgb, gray, sift: how many levels (default: 5); vgg16: layer names or 1-based indices, comma-separated "
        f"(default: {DEFAULT_VGG_LEVELS})",
    )
    parser.add_argument(
        "--normalize", action="store_true", help="rgb, gray: standardise every level per image and channel"
    )


def _tracker_defaults() -> dict[str, Any]:
    """The defaults of :class:`~kornia_lk.mosaic.RotationTracker`'s keyword arguments."""
    import inspect

    from kornia_lk.mosaic import RotationTracker

    parameters = inspect.signature(RotationTracker).parameters.values()
    return {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {text}")
    return value


# -- geometry of the inputs -----------------------------------------------------------------------------------------
def frame_size(height: int, width: int, max_side: int | None) -> tuple[int, int]:
    """The ``(height, width)`` of frames downscaled so that the longer side is at most ``max_side`` (never up).

    Example:
        >>> frame_size(750, 1333, 480)
        (270, 480)
        >>> frame_size(150, 225, None)
        (150, 225)
    """
    if max_side is None or max(height, width) <= max_side:
        return height, width
    scale = max_side / max(height, width)
    return max(2, round(height * scale)), max(2, round(width * scale))


def scale_intrinsics(K: Tensor, size_from: tuple[int, int], size_to: tuple[int, int]) -> Tensor:
    """Intrinsics of images resized from ``size_from`` to ``size_to`` (``(height, width)``, pixel centres at integers).

    A pixel ``x`` of the original lands at ``x' = s x + (s - 1) / 2`` with ``s = width_to / width_from`` (and the same
    with the heights for ``y``), so ``K' = A K`` with ``A`` that affine map.

    Shape:
        - K: ``(3, 3)``.
        - Output: ``(3, 3)``, same dtype.

    Example:
        >>> K = torch.tensor([[100.0, 0.0, 99.5], [0.0, 100.0, 49.5], [0.0, 0.0, 1.0]])
        >>> scale_intrinsics(K, (100, 200), (50, 100))
        tensor([[50.0000,  0.0000, 49.5000],
                [ 0.0000, 50.0000, 24.5000],
                [ 0.0000,  0.0000,  1.0000]])
    """
    sy, sx = size_to[0] / size_from[0], size_to[1] / size_from[1]
    affine = K.new_tensor([[sx, 0.0, (sx - 1.0) / 2.0], [0.0, sy, (sy - 1.0) / 2.0], [0.0, 0.0, 1.0]])
    return affine @ K


def _image_size(path: str) -> tuple[int, int]:
    """``(height, width)`` of an image file from its header, as a one-line user error when it is not an image."""
    from PIL import Image, UnidentifiedImageError

    from kornia_lk.cli import CliError

    if not Path(path).is_file():
        raise CliError(f"FRAMES: image file not found: {path}")
    try:
        with Image.open(path) as image:
            width, height = image.size
    except (UnidentifiedImageError, OSError) as error:
        raise CliError(f"FRAMES: cannot read image {path}: {error}") from None
    return height, width


def _check_frames(paths: list[str]) -> tuple[int, int]:
    """The common ``(height, width)`` of all frames; every file is checked before any work starts."""
    from kornia_lk.cli import CliError

    if not paths:
        raise CliError("FRAMES: give at least one image file")
    first = _image_size(paths[0])
    for path in paths[1:]:
        size = _image_size(path)
        if size != first:
            raise CliError(
                f"FRAMES: all frames must have the same size, got {first[1]}x{first[0]} ({paths[0]}) and "
                f"{size[1]}x{size[0]} ({path})"
            )
    return first


def _intrinsics(args: argparse.Namespace, size_in: tuple[int, int], size: tuple[int, int]) -> Tensor:
    """``K`` ``(3, 3)`` float64 in the pixels of the (resized) frames, from ``--K`` or ``--fov``."""
    from kornia_lk.cli import CliError, _load_matrix
    from kornia_lk.warps import intrinsics_from_fov

    if args.intrinsics is None:
        return intrinsics_from_fov(args.fov, *size, dtype=torch.float64)
    K = _load_matrix(args.intrinsics, ((3, 3),), "--K")
    if not torch.allclose(K[2], K.new_tensor([0.0, 0.0, 1.0]), atol=1e-9):
        raise CliError(f"--K {args.intrinsics}: the last row of an intrinsics matrix must be 0 0 1")
    if abs(float(torch.det(K))) < 1e-12 or float(K[0, 0]) <= 0 or float(K[1, 1]) <= 0:
        raise CliError(f"--K {args.intrinsics}: expected positive focal lengths on the diagonal of a 3x3 matrix")
    return scale_intrinsics(K, size_in, size)


def _check_output(path: str) -> str:
    """The Pillow format of the panorama file ``path`` (from its extension), after checking it can be written."""
    from PIL import Image

    from kornia_lk.cli import CliError, _check_writable

    _check_writable(path, "--out")
    formats = Image.registered_extensions()
    suffix = Path(path).suffix.lower()
    if suffix not in formats:
        raise CliError(f"--out {path}: unknown image extension {suffix or '(none)'!r}; use .png or .jpg")
    return formats[suffix]


def _tracker_pyramid(args: argparse.Namespace) -> torch.nn.Module:
    """The pyramid module of ``--pyramid``, ``--levels``, ``--weights`` and ``--normalize`` (VGG-16: three levels)."""
    from kornia_lk.cli import _pyramid

    if args.pyramid == "vgg16" and args.levels is None:
        args = argparse.Namespace(**{**vars(args), "levels": DEFAULT_VGG_LEVELS})
    return _pyramid(args)


# -- tracking -------------------------------------------------------------------------------------------------------
@dataclass
class _Run:
    """What the tracking loop produced so far."""

    records: list[dict[str, Any]] = field(default_factory=list)
    images: list[Tensor] = field(default_factory=list)
    seconds: float = 0.0


def _load_frame(path: str, size: tuple[int, int], device: torch.device) -> Tensor:
    from kornia_lk.cli import _load_image

    image = _load_image(path, "FRAMES").to(device)
    if tuple(image.shape[-2:]) != size:
        image = F.interpolate(image, size=size, mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
    return image


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _record(path: str, tracked: Any) -> dict[str, Any]:
    """The JSON entry of one :class:`~kornia_lk.mosaic.TrackedFrame`."""
    from kornia_lk.solver import Status

    return {
        "file": path,
        "index": int(tracked.index),
        "rotation": tracked.rotation.double().cpu().tolist(),
        "keyframe": bool(tracked.keyframe),
        "tracked": bool(tracked.tracked),
        "cost": _finite_or_none(float(tracked.cost)),
        "keyframe_index": int(tracked.keyframe_index),
        "overlap": _finite_or_none(float(tracked.overlap)),
        "quality": _finite_or_none(float(tracked.quality)),
        "status": Status(int(tracked.status)).name if int(tracked.status) >= 0 else None,
        "attempts": int(tracked.attempts),
        "strong": bool(tracked.strong),
    }


def _track(args: argparse.Namespace, tracker: Any, size: tuple[int, int], device: torch.device, run: _Run) -> None:
    """Track every frame in order, appending to ``run`` as it goes (so an interruption keeps what was done)."""
    from tqdm import tqdm

    def synchronize() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    bar = tqdm(args.frames, desc="tracking", unit="frame")
    try:
        for path in bar:
            frame = _load_frame(path, size, device)
            synchronize()
            start = time.perf_counter()
            with torch.no_grad():
                tracked = tracker.track(frame)
            synchronize()
            run.seconds += time.perf_counter() - start
            run.records.append(_record(path, tracked))
            run.images.append(frame.cpu())
            lost = sum(not record["tracked"] for record in run.records)
            bar.set_postfix(keyframes=len(tracker.keyframes), lost=lost, refresh=False)
    finally:
        bar.close()


def _document(args: argparse.Namespace, K: Tensor, size_in: tuple[int, int], size: tuple[int, int], run: _Run) -> dict:
    """The ``--poses`` JSON document."""
    return {
        "convention": (
            "rotation: 3x3 world-from-camera (a ray r in the camera maps to R r in the world; world = the first "
            "tracked frame); "
            "K: intrinsics in the pixels of the tracked frames (size, height x width), pixel centres at integers"
        ),
        "K": K.double().cpu().tolist(),
        "fov": args.fov,
        "input_size": list(size_in),
        "size": list(size),
        "pyramid": args.pyramid,
        "frames_total": len(args.frames),
        "frames": run.records,
        "keyframes": [record["index"] for record in run.records if record["keyframe"]],
        "tracking_seconds": run.seconds,
    }


def _write_poses(path: str | None, document: dict) -> None:
    from kornia_lk.cli import CliError
    from kornia_lk.evaluation.study import write_json_atomic

    if path is None:
        return
    try:
        write_json_atomic(path, document)
        _default_permissions(path)
    except OSError as error:
        raise CliError(f"--poses {path}: cannot write: {error.strerror or error}") from None


def _default_permissions(path: str | Path) -> None:
    """Give a file written through :func:`tempfile.mkstemp` (mode 0600) the mode of a plain ``open``."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


# -- panorama -------------------------------------------------------------------------------------------------------
def _panorama(args: argparse.Namespace, tracker: Any, K: Tensor, run: _Run, device: torch.device) -> Any:
    """Composite the tracked frames (or the keyframes) onto the sphere; ``None`` when no frame was tracked."""
    from kornia_lk.mosaic import render_panorama

    if args.keyframes_only:
        images = [keyframe.image for keyframe in tracker.keyframes]
        rotations = [keyframe.rotation for keyframe in tracker.keyframes]
    else:
        chosen = [i for i, record in enumerate(run.records) if record["tracked"]]
        images = [run.images[i] for i in chosen]
        rotations = [torch.tensor(run.records[i]["rotation"], dtype=torch.float64) for i in chosen]
    if not images:
        return None
    stack = torch.cat([image.to(device) for image in images])
    rotation = torch.stack([r.to(device=device, dtype=stack.dtype) for r in rotations])
    size = None
    if args.pano_width is not None:
        size = _panorama_size(args.pano_width, rotation, K.to(stack), tuple(stack.shape[-2:]))
    with torch.no_grad():
        return render_panorama(stack, rotation, K.to(device=device, dtype=stack.dtype), size=size)


def _panorama_size(width: int, rotations: Tensor, K: Tensor, size: tuple[int, int]) -> tuple[int, int]:
    """``(height, width)`` of a panorama ``width`` pixels wide at the aspect of the frames' angular extent."""
    from kornia_lk.mosaic.projection import footprint_extent

    lon0, lon1, lat0, lat1 = footprint_extent(rotations, K, size)
    height = max(2, round(width * (lat1 - lat0) / max(lon1 - lon0, 1e-9)))
    return height, width


def _save_image(path: str, image: Tensor, image_format: str) -> None:
    """Write ``(3, H, W)`` in [0, 1] through a temporary file and a rename (never a half-written image)."""
    import numpy as np
    from PIL import Image

    from kornia_lk.cli import CliError

    array = (image.detach().clamp(0, 1).permute(1, 2, 0).cpu().double().numpy() * 255.0).round().astype(np.uint8)
    target = Path(path)
    handle, temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(handle)
    try:
        Image.fromarray(array).save(temporary, format=image_format)
        _default_permissions(temporary)
        os.replace(temporary, target)
    except OSError as error:
        Path(temporary).unlink(missing_ok=True)
        raise CliError(f"--out {path}: cannot write: {error.strerror or error}") from None
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _summary(document: dict, run: _Run, panorama: Any, out: str) -> str:
    frames = document["frames"]
    tracked = sum(record["tracked"] for record in frames)
    fps = len(frames) / run.seconds if run.seconds > 0 else math.nan
    lines = [
        f"frames: {len(frames)}   tracked: {tracked}   lost: {len(frames) - tracked}   "
        f"keyframes: {len(document['keyframes'])}   ({document['size'][1]}x{document['size'][0]} px, "
        f"{document['pyramid']} pyramid)",
        f"tracking: {run.seconds:.2f} s, {fps:.2f} frames/s (features included, loading excluded)",
    ]
    if panorama is None:
        lines.append(f"panorama: none written to {out} (no frame was tracked)")
    else:
        height, width = panorama.image.shape[-2:]
        lines.append(f"panorama: {width}x{height} px -> {out}")
    return "\n".join(lines)


# -- the subcommand -------------------------------------------------------------------------------------------------
def _make_tracker(args: argparse.Namespace, K: Tensor, device: torch.device) -> Any:
    """The :class:`~kornia_lk.mosaic.RotationTracker` of the options; its own defaults where none is given."""
    from kornia_lk.cli import CliError
    from kornia_lk.mosaic import RotationTracker

    options: dict[str, Any] = {}
    if args.iterations is not None:
        options["iterations"] = args.iterations
    if args.keyframe_overlap is not None:
        options["keyframe_overlap"] = args.keyframe_overlap
    try:
        return RotationTracker(pyramid=_tracker_pyramid(args), K=K.float(), device=device, **options)
    except ValueError as error:
        raise CliError(str(error)) from None


def _composite(args: argparse.Namespace, tracker: Any, K: Tensor, run: _Run, device: torch.device) -> Any:
    """Render and write the panorama (``None`` when no frame was tracked)."""
    panorama = _panorama(args, tracker, K, run, device)
    if panorama is not None:
        _save_image(args.out, panorama.image, _check_output(args.out))
    return panorama


def run_mosaic(args: argparse.Namespace) -> int:
    """The ``mosaic`` subcommand: track every frame, write the panorama and (``--poses``) the rotations.

    Args:
        args: parsed options of the ``mosaic`` subparser.

    Returns:
        Exit status: 0, or 130 when interrupted (Ctrl-C), after writing the poses tracked so far to ``--poses``.

    Raises:
        CliError, FileNotFoundError, ValueError: user errors, reported by :func:`kornia_lk.cli.main`.
    """
    from kornia_lk.cli import _check_device, _check_writable

    device = _check_device(args.device)
    _check_output(args.out)
    _check_writable(args.poses, "--poses")
    size_in = _check_frames(args.frames)
    size = frame_size(*size_in, args.size)
    K = _intrinsics(args, size_in, size)
    tracker = _make_tracker(args, K, device)

    run = _Run()
    kept = f"{args.poses} holds the frames tracked" if args.poses else "no poses written"
    try:
        _track(args, tracker, size, device, run)
    except KeyboardInterrupt:
        _write_poses(args.poses, _document(args, K, size_in, size, run))
        print(
            f"interrupted after {len(run.records)} of {len(args.frames)} frames: {kept}; no panorama written",
            file=sys.stderr,
        )
        return 130
    document = _document(args, K, size_in, size, run)
    _write_poses(args.poses, document)
    try:
        panorama = _composite(args, tracker, K, run, device)
    except KeyboardInterrupt:
        print(f"interrupted while compositing: {kept}; no panorama written", file=sys.stderr)
        return 130
    if panorama is not None:
        extent = [float(value) for value in panorama.extent]
        document["panorama"] = {"file": args.out, "size": list(panorama.size), "extent": extent}
        _write_poses(args.poses, document)
    print(_summary(document, run, panorama, args.out))
    if args.poses is not None:
        print(f"poses: {args.poses}")
    return 0
