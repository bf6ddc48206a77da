"""What the alignment commands read alike beyond :mod:`~kornia_lk.cli.common`: a region of interest
(``--roi X,Y,W,H``), the intrinsics that only ``--warp rotation`` takes, a sequence of frames of one size, and the
defaults of the settings dataclass their options show in ``--help``."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from torch import Tensor

from kornia_lk.cli.common import CliError, image_size, intrinsics

__all__ = ["add_frames_argument", "config_defaults", "frame_size", "region", "rotation_intrinsics"]


def region(text: str) -> tuple[int, int, int, int]:
    """The option type of ``--roi``: ``X,Y,W,H``, four ints ``>= 0`` (first column, first row, width, height; the
    command checks them against the image once its size is known).

    Example:
        >>> region("40,30,128,96"), region("0, 0, 64, 64")
        ((40, 30, 128, 96), (0, 0, 64, 64))
    """
    parts = text.replace(" ", "").split(",")
    try:
        values = tuple(int(part) for part in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,W,H (4 ints, e.g. 40,30,128,96), got {text!r}") from None
    if len(values) != 4 or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected X,Y,W,H (4 ints >= 0, e.g. 40,30,128,96), got {text!r}")
    return values


def rotation_intrinsics(args: argparse.Namespace, size: tuple[int, int]) -> Tensor | None:
    """``K`` ``(3, 3)`` float64 in the pixels of images of ``size`` ``(H, W)`` from ``--K`` or ``--fov`` for
    ``--warp rotation`` (one of them needed), ``None`` for the other warps (neither allowed)."""
    if args.warp != "rotation":
        if args.fov is not None or args.intrinsics is not None:
            raise CliError(f"--fov and --K only apply to --warp rotation, not --warp {args.warp}")
        return None
    if args.fov is None and args.intrinsics is None:
        raise CliError("--warp rotation needs intrinsics: pass --fov DEG or --K FILE")
    return intrinsics(args, size)


def add_frames_argument(parser: argparse.ArgumentParser) -> None:
    """The positional ``FRAMES``: one or more image files of one sequence (their size: :func:`frame_size`)."""
    parser.add_argument("frames", metavar="FRAMES", nargs="+", help="image files of one sequence, all of one size")


def frame_size(paths: list[str]) -> tuple[int, int]:
    """The common ``(height, width)`` of all frames, every file read (its header) before any work starts."""
    if not paths:
        raise CliError("FRAMES: give at least one image file")
    first = image_size(paths[0], "FRAMES")
    for path in paths[1:]:
        size = image_size(path, "FRAMES")
        if size != first:
            raise CliError(
                f"FRAMES: all frames must have the same size, got {first[1]}x{first[0]} ({paths[0]}) and "
                f"{size[1]}x{size[0]} ({path})"
            )
    return first


def config_defaults(config: type) -> dict[str, Any]:
    """``{field: default}`` of a settings dataclass's fields that have a plain default (what the options show).

    Example:
        >>> from kornia_lk.tracking import TrackingConfig
        >>> config_defaults(TrackingConfig)["iterations"] > 0
        True
    """
    return {f.name: f.default for f in dataclasses.fields(config) if f.default is not dataclasses.MISSING}
