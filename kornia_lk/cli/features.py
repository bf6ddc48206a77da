"""The feature options of ``align`` and ``mosaic``: ``--pyramid``, ``--weights``, ``--levels``, ``--normalize``,
``--precision``; and ``--channels FILE`` (a channel selection of ``kornia-lk select``) of ``align``, ``basin`` and
``mosaic``.

Options that do not apply to the chosen pyramid are refused, not ignored: ``--weights`` and ``--precision bf16``
belong to the CNN pyramids (``vgg16`` and the torchvision backbones, ``resnet18`` ...), ``--normalize`` to ``rgb``
and ``gray``. ``--precision fp32`` is accepted
everywhere (the image and SIFT pyramids compute in float32 anyway).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import torch

from kornia_lk.cli.common import CliError
from kornia_lk.pyramids import (
    BACKBONE_NAMES,
    CNN_PYRAMID_NAMES,
    DEFAULT_PRECISION,
    PRECISIONS,
    PYRAMID_NAMES,
    VGG16_LEVEL_NAMES,
    DenseSIFTPyramid,
    ImagePyramid,
    VGG16Pyramid,
    backbone_name,
    torchvision_pyramid,
)
from kornia_lk.selection import ChannelSelection, SelectedPyramid

__all__ = [
    "DEFAULT_LEVELS",
    "DEFAULT_WEIGHTS",
    "NORMALIZE_CHOICES",
    "add_channels_option",
    "add_feature_options",
    "add_precision_option",
    "channels_record",
    "channels_summary",
    "check_channels",
    "check_cnn_options",
    "make_pyramid",
    "read_channels",
    "rule_text",
]

#: Levels of the ``rgb``, ``gray`` and ``sift`` pyramids without ``--levels``.
DEFAULT_LEVELS = 5

#: Values of ``--normalize`` (``ImagePyramid(normalize=...)``).
NORMALIZE_CHOICES = ("std",)

#: VGG-16 weights without ``--weights``.
DEFAULT_WEIGHTS = "hed"

#: Values of ``--pyramid``: the named pyramids and the torchvision backbones.
PYRAMID_CHOICES = (*PYRAMID_NAMES, *(name for name in BACKBONE_NAMES if name not in PYRAMID_NAMES), "torchvision:vgg16")


def add_feature_options(
    parser: argparse.ArgumentParser, pyramid_help: str, vgg_levels: Sequence[str] | None = None
) -> None:
    """Add ``--pyramid``, ``--weights``, ``--levels``, ``--normalize`` and ``--precision`` to ``parser``.

    Args:
        parser: a subcommand's parser.
        pyramid_help: the help of ``--pyramid``.
        vgg_levels: the VGG-16 levels without ``--levels`` (default: all 13), for the help text.
    """
    parser.add_argument(
        "--pyramid",
        choices=PYRAMID_CHOICES,
        metavar="PYRAMID",
        default="rgb",
        help=f"{pyramid_help}; or a torchvision backbone ({', '.join(BACKBONE_NAMES)}; torchvision's VGG-16 as "
        "torchvision:vgg16)",
    )
    parser.add_argument(
        "--weights",
        metavar="WEIGHTS",
        default=None,
        help=f"VGG-16 weights for --pyramid vgg16: hed, imagenet, none or a state-dict or Lightning checkpoint file "
        f"(.pt, .pth, .safetensors, .ckpt; default: {DEFAULT_WEIGHTS}); a torchvision backbone's: DEFAULT "
        "(default), a name of its weights enum (IMAGENET1K_V1), none or a state-dict file",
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
    add_precision_option(parser)


def add_precision_option(parser: argparse.ArgumentParser) -> None:
    """Add ``--precision {fp32,bf16}`` (the CNN pyramids' feature precision) to ``parser``; default ``None``, the
    library's :data:`~kornia_lk.pyramids.DEFAULT_PRECISION` (bf16 where the device has native bfloat16, silently
    fp32 elsewhere), so that an explicit ``bf16`` can be told apart (it is refused for the other pyramids, and warns
    where it falls back)."""
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=None,
        help="vgg16: feature precision; bf16 runs the convolutions in bfloat16, several times faster on CPUs with "
        "AMX or AVX512-BF16 and on Ampere or later GPUs, with alignments well within 0.1 px of fp32 (default: "
        f"{DEFAULT_PRECISION} where the device has native bfloat16, else fp32)",
    )


def check_cnn_options(args: argparse.Namespace, pyramids: Sequence[str]) -> None:
    """Refuse ``--weights`` and ``--precision bf16`` where none of ``pyramids`` is a CNN pyramid.

    Args:
        args: parsed options; ``weights`` and ``precision`` are read where present (``None``: not given).
        pyramids: the pyramid names the command will build.
    """
    if any(name in CNN_PYRAMID_NAMES or backbone_name(name) is not None for name in pyramids):
        return
    given = ", ".join(pyramids)
    if getattr(args, "weights", None) is not None:
        raise CliError(
            f"--weights {args.weights}: applies to --pyramid vgg16 and the torchvision backbones, not {given}"
        )
    if getattr(args, "precision", None) == "bf16":
        raise CliError(
            f"--precision bf16: applies to --pyramid vgg16 and the torchvision backbones; {given} computes in fp32"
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
    """The pyramid module of ``--pyramid``, ``--levels``, ``--weights``, ``--normalize`` and ``--precision``, in
    eval mode (the commands align, they do not train).

    Args:
        args: parsed options holding those of :func:`add_feature_options`.
        vgg_levels: the VGG-16 levels without ``--levels`` (default: all 13).
    """
    return _make_pyramid(args, vgg_levels).eval()


def _make_pyramid(args: argparse.Namespace, vgg_levels: Sequence[str] | None) -> torch.nn.Module:
    check_cnn_options(args, [args.pyramid])
    backbone = backbone_name(args.pyramid)
    if backbone is not None:
        if args.normalize is not None:
            raise CliError(
                f"--normalize applies to --pyramid rgb and gray; {args.pyramid} features are used as they are"
            )
        nodes = None if args.levels is None else [item.strip() for item in args.levels.split(",") if item.strip()]
        weights = {None: "DEFAULT", "none": None}.get(args.weights, args.weights)
        try:
            return torchvision_pyramid(backbone, weights, nodes, precision=getattr(args, "precision", None))
        except ValueError as error:
            option = "--levels" if "return_nodes" in str(error) else "--weights"
            raise CliError(f"{option} {args.levels if option == '--levels' else args.weights}: {error}") from None
    if args.pyramid == "vgg16":
        if args.normalize is not None:
            raise CliError("--normalize applies to --pyramid rgb and gray; VGG-16 features are used as they are")
        levels = list(vgg_levels) if vgg_levels is not None else None
        if args.levels is not None:
            levels = _vgg_levels(args.levels)
        given = DEFAULT_WEIGHTS if args.weights is None else args.weights
        weights = None if given == "none" else given
        if weights not in (None, "hed", "imagenet") and not Path(weights).is_file():
            raise CliError(
                f"--weights {given}: expected hed, imagenet, none or an existing state-dict or Lightning checkpoint "
                "file (.pt, .pth, .safetensors, .ckpt)"
            )
        return VGG16Pyramid(levels=levels, weights=weights, precision=getattr(args, "precision", None))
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


# -- --channels -----------------------------------------------------------------------------------------------------
def add_channels_option(parser: argparse.ArgumentParser, applies_to: str) -> None:
    """Add ``--channels FILE`` (default ``None``: every channel) to ``parser``; ``applies_to`` ends its help."""
    parser.add_argument(
        "--channels",
        metavar="FILE",
        default=None,
        help="align on the channels of a channel selection file written by 'kornia-lk select' only, scored on the "
        f"same pyramid and weights{applies_to} (default: every channel)",
    )


def read_channels(path: str | None) -> ChannelSelection | None:
    """The selection of ``--channels FILE`` (``None`` without it); a missing file, one that is not a selection or
    holds no chosen channels is a :class:`~kornia_lk.cli.common.CliError` naming it."""
    if path is None:
        return None
    try:
        selection = ChannelSelection.load(path)
    except ValueError as error:
        raise CliError(f"--channels {path}: {error}") from None
    if selection.channels is None:
        raise CliError(
            f"--channels {path}: the file holds channel scores but no chosen channels; write one with "
            "'kornia-lk select ... --out FILE'"
        )
    return selection


def check_channels(pyramid: torch.nn.Module, selection: ChannelSelection, path: str) -> SelectedPyramid:
    """``pyramid`` restricted to ``selection`` (:class:`~kornia_lk.selection.SelectedPyramid`), after checking
    that the selection was scored on its kind and weights and, for VGG-16, covers its levels; a mismatch is a
    :class:`~kornia_lk.cli.common.CliError` naming ``--channels``, both pyramids and both weights."""
    try:
        return SelectedPyramid(pyramid, selection)
    except ValueError as error:
        raise CliError(f"--channels {path}: {error}") from None


def channels_record(path: str | None, selection: ChannelSelection | None) -> dict | None:
    """What a command's JSON report records of ``--channels``: the file, its pyramid and rule, the channels kept per
    level; ``None`` without a selection."""
    if selection is None:
        return None
    return {
        "file": path,
        "pyramid": selection.pyramid,
        "weights": selection.weights,
        "rule": selection.rule,
        "kept": {
            name: int(chosen.numel()) for name, chosen in zip(selection.level_names, selection.channels, strict=True)
        },
    }


def rule_text(rule: dict) -> str:
    """A selection's rule in words, e.g. ``combined, fraction 0.1 per level``."""
    if "fraction" in rule:
        share = f"fraction {rule['fraction']:g} per level"
    elif "count" in rule:
        share = f"{rule['count']} per level"
    else:
        share = ", ".join(f"{key} {value}" for key, value in rule.items() if key != "criterion") or "as given"
    return f"{rule['criterion']}, {share}" if "criterion" in rule else share


def channels_summary(record: dict) -> str:
    """The summary line of a :func:`channels_record`."""
    kept = " ".join(str(count) for count in record["kept"].values())
    return f"channels: {rule_text(record['rule'])} from {record['file']} (kept per level, finest first: {kept})"
