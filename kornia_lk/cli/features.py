"""The feature options of ``align`` and ``mosaic``: ``--pyramid``, ``--weights``, ``--levels``, ``--normalize``."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import torch

from kornia_lk.cli.common import CliError
from kornia_lk.pyramids import PYRAMID_NAMES, VGG16_LEVEL_NAMES, DenseSIFTPyramid, ImagePyramid, VGG16Pyramid

__all__ = ["DEFAULT_LEVELS", "NORMALIZE_CHOICES", "add_feature_options", "make_pyramid"]

#: Levels of the ``rgb``, ``gray`` and ``sift`` pyramids without ``--levels``.
DEFAULT_LEVELS = 5

#: Values of ``--normalize`` (``ImagePyramid(normalize=...)``).
NORMALIZE_CHOICES = ("std",)


def add_feature_options(
    parser: argparse.ArgumentParser, pyramid_help: str, vgg_levels: Sequence[str] | None = None
) -> None:
    """Add ``--pyramid``, ``--weights``, ``--levels`` and ``--normalize`` to ``parser``.

    Args:
        parser: a subcommand's parser.
        pyramid_help: the help of ``--pyramid``.
        vgg_levels: the VGG-16 levels without ``--levels`` (default: all 13), for the help text.
    """
    parser.add_argument("--pyramid", choices=PYRAMID_NAMES, default="rgb", help=pyramid_help)
    parser.add_argument(
        "--weights",
        metavar="WEIGHTS",
        default="hed",
        help="VGG-16 weights for --pyramid vgg16: hed, imagenet, none or a state-dict file",
    )
    vgg_default = "all 13" if vgg_levels is None else ",".join(vgg_levels)
    parser.add_argument(
        "--levels",
        metavar="LEVELS",
        default=None,
        help=f"rgb, gray, sift: the number of pyramid levels (default: {DEFAULT_LEVELS}); vgg16: comma-separated "
        f"level names, e.g. relu3_3,relu4_3,relu5_3 (default: {vgg_default})",
    )
    parser.add_argument(
        "--normalize",
        choices=NORMALIZE_CHOICES,
        default=None,
        help="rgb, gray: 'std' standardises each pyramid level per image and channel (invariance to a global gain "
        "and bias; default: off)",
    )


def _vgg_levels(text: str) -> list[str]:
    names = [item.strip() for item in text.split(",") if item.strip()]
    unknown = [name for name in names if name not in VGG16_LEVEL_NAMES]
    if not names or unknown:
        raise CliError(
            f"--levels {text}: unknown VGG-16 level {', '.join(unknown) or '(none given)'}; expected comma-separated "
            f"names of {', '.join(VGG16_LEVEL_NAMES)}"
        )
    return names


def make_pyramid(args: argparse.Namespace, vgg_levels: Sequence[str] | None = None) -> torch.nn.Module:
    """The pyramid module of ``--pyramid``, ``--levels``, ``--weights`` and ``--normalize``.

    Args:
        args: parsed options holding those of :func:`add_feature_options`.
        vgg_levels: the VGG-16 levels without ``--levels`` (default: all 13).
    """
    if args.pyramid == "vgg16":
        if args.normalize is not None:
            raise CliError("--normalize applies to --pyramid rgb and gray; VGG-16 features are used as they are")
        levels = list(vgg_levels) if vgg_levels is not None else None
        if args.levels is not None:
            levels = _vgg_levels(args.levels)
        weights = None if args.weights == "none" else args.weights
        if weights not in (None, "hed", "imagenet") and not Path(weights).is_file():
            raise CliError(f"--weights {args.weights}: expected hed, imagenet, none or an existing state-dict file")
        return VGG16Pyramid(levels=levels, weights=weights)
    count = DEFAULT_LEVELS
    if args.levels is not None:
        count = int(args.levels) if args.levels.strip().isdigit() else 0
        if count < 1:
            raise CliError(f"--levels {args.levels}: expected a number of levels >= 1 for --pyramid {args.pyramid}")
    if args.pyramid == "sift":
        if args.normalize is not None:
            raise CliError("--normalize applies to --pyramid rgb and gray, not sift")
        return DenseSIFTPyramid(num_levels=count)
    return ImagePyramid(num_levels=count, mode=args.pyramid, normalize=args.normalize)
