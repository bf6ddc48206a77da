"""The frames of ``kornia-lk mosaic``: their sizes (one size, or different sizes centred on a common canvas,
:mod:`kornia_lk.mosaic.canvas`), the intrinsics of the tracked frames, and ``--fov auto`` (the field of view
estimated on the first ``--fov-frames`` frames, :func:`kornia_lk.mosaic.focal.estimate_fov`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from kornia_lk.cli.common import CliError, field_of_view, image_size, int_at_least, intrinsics
from kornia_lk.mosaic.canvas import canvas_size
from kornia_lk.mosaic.focal import FOV_CANDIDATES, FOV_MAX_FRAMES, FovEstimate, estimate_fov
from kornia_lk.pyramids.resize import fit_size

__all__ = ["AUTO", "MosaicFrames", "add_fov_options", "estimate_frames_fov", "fov_search_record", "mosaic_frames"]

#: The ``--fov`` value that asks for the field of view to be estimated.
AUTO = "auto"


def _fov_or_auto(text: str) -> float | str:
    return AUTO if text.strip().lower() == AUTO else field_of_view(text)


def _candidates(text: str) -> tuple[float, ...]:
    try:
        values = tuple(field_of_view(item) for item in text.split(",") if item.strip())
    except argparse.ArgumentTypeError as error:
        raise argparse.ArgumentTypeError(f"expected comma-separated degrees in (0, 180): {error}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated degrees in (0, 180), got {text!r}")
    return values


def add_fov_options(parser: argparse.ArgumentParser) -> None:
    """``--fov DEG|auto`` (the ``--fov`` of :func:`~kornia_lk.cli.common.add_intrinsics_options`, already on
    ``parser``, taking ``auto`` too), ``--fov-frames N`` and ``--fov-candidates LIST``."""
    fov = next(action for action in parser._actions if action.dest == "fov")
    fov.type, fov.metavar = _fov_or_auto, "DEG|auto"
    fov.help = (
        "horizontal field of view in degrees (of the widest frame), square pixels, principal point at the image "
        "centre; 'auto': estimated by tracking the first --fov-frames frames at each of --fov-candidates"
    )
    parser.add_argument(
        "--fov-frames",
        metavar="N",
        type=int_at_least(2),
        default=FOV_MAX_FRAMES,
        help="--fov auto: frames tracked per candidate field of view (the first N; bounds the cost)",
    )
    parser.add_argument(
        "--fov-candidates",
        metavar="DEG,...",
        type=_candidates,
        default=FOV_CANDIDATES,
        help="--fov auto: fields of view tried first, then 5 and 2.5 degrees either side of the best "
        f"(default: {','.join(f'{fov:g}' for fov in FOV_CANDIDATES)})",
    )


class MosaicFrames:
    """The sizes of the frames and of what is tracked.

    Attributes:
        sizes: ``(H, W)`` of every file, as read.
        size_in: the input size: the one size of the files, or the canvas ``(max H, max W)``.
        size: the tracked size (``size_in`` after ``--max-size``; with different sizes, the canvas).
        canvas: ``None`` for frames of one size, else the canvas ``(H, W)`` they are centred on.
    """

    def __init__(self, sizes: list[tuple[int, int]], max_size: Any) -> None:
        self.sizes = sizes
        self.canvas = None if len(set(sizes)) == 1 else canvas_size(sizes)
        if self.canvas is not None and max_size is not None:
            raise CliError(
                "--max-size: frames of different sizes are tracked as they are (one focal length in pixels for all); "
                "downscale the files by one factor beforehand"
            )
        self.size_in = sizes[0] if self.canvas is None else self.canvas
        self.size = fit_size(*self.size_in, max_size)

    @property
    def load_size(self) -> tuple[int, int] | None:
        """The size every frame is resized to when read, ``None`` to read each as it is."""
        return None if self.canvas is not None else self.size

    def intrinsics(self, args: argparse.Namespace) -> Tensor:
        """``K`` float64 of the tracked frames; with a canvas, the canvas' ``K``: the focal lengths of ``--K`` (or
        of ``--fov`` across the canvas' width, the widest frame's) with the principal point at its centre."""
        K = intrinsics(args, self.size_in, self.size)
        if self.canvas is not None:
            K = K.clone()
            K[0, 2], K[1, 2] = (self.canvas[1] - 1) / 2.0, (self.canvas[0] - 1) / 2.0
        return K

    def record(self) -> list[list[int]] | None:
        """The ``frame_sizes`` of the poses document: ``[H, W]`` per file with different sizes, else ``None``."""
        return None if self.canvas is None else [list(size) for size in self.sizes]


def mosaic_frames(paths: list[str], max_size: Any) -> MosaicFrames:
    """Every file's size, read from its header before any work starts."""
    if not paths:
        raise CliError("FRAMES: give at least one image file")
    return MosaicFrames([image_size(path, "FRAMES") for path in paths], max_size)


def estimate_frames_fov(
    args: argparse.Namespace,
    frames: MosaicFrames,
    load: Callable[[str], Tensor],
    tracker_options: dict[str, Any],
) -> FovEstimate | None:
    """``--fov auto``: the first ``--fov-frames`` frames read with ``load`` and tracked at every candidate (a
    progress bar over the candidates, then a line with the estimate, on standard error); ``tracker_options`` are
    ``estimate_fov``'s (pyramid, config, channels, device). ``None`` when interrupted (Ctrl-C): nothing is written
    then."""
    paths = args.frames[: args.fov_frames]
    if len(paths) < 2:
        raise CliError("--fov auto: needs at least two frames to compare fields of view")
    try:
        images = [load(path) for path in paths]
        print(f"estimating the field of view on the first {len(images)} frames", file=sys.stderr)
        with torch.no_grad():
            estimate = estimate_fov(images, candidates=args.fov_candidates, canvas=frames.canvas, **tracker_options)
    except KeyboardInterrupt:
        print("interrupted while estimating the field of view: nothing written", file=sys.stderr)
        return None
    except ValueError as error:
        raise CliError(f"--fov auto: {error}") from None
    best, seconds = estimate.best, sum(trial.seconds for trial in estimate.trials)
    print(
        f"field of view: {estimate.fov:g} degrees ({best.tracked}/{estimate.frames} frames tracked, mean quality "
        f"{best.quality:.3f}; {len(estimate.trials)} fields of view tried in {seconds:.1f} s)",
        file=sys.stderr,
    )
    return estimate


def fov_search_record(estimate: FovEstimate | None) -> dict[str, Any] | None:
    """The ``fov_search`` of the poses document: the estimate, the frames used and every trial (best first)."""
    if estimate is None:
        return None
    trials = [
        {"fov": t.fov, "score": t.score, "tracked": t.tracked, "mean_quality": t.quality, "seconds": t.seconds}
        for t in estimate.trials
    ]
    return {"fov": estimate.fov, "frames": estimate.frames, "trials": trials}
