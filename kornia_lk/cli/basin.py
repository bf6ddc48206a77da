"""``kornia-lk basin FRAMES... --out DIR``: convergence basins of every ordered frame pair, per pyramid and level.

``DIR/basins.json`` is rewritten atomically after every pair and ``DIR/basins.png`` is drawn at the end, written
atomically too; before any work the folder is checked writable and neither file may be one of the frames. An
interruption (Ctrl-C, exit status 130) says what ``basins.json`` then holds, and leaves a complete ``basins.png``
or none.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kornia_lk.cli.common import (
    CliError,
    add_command,
    check_distinct,
    check_output_folder,
    field_of_view,
    int_at_least,
    max_size,
    positive_float,
    read_image,
    weights_file,
)
from kornia_lk.cli.features import (
    add_channels_option,
    add_precision_option,
    check_channels,
    read_channels,
    rule_text,
)
from kornia_lk.pyramids import PYRAMID_NAMES, CroppedPyramid
from kornia_lk.pyramids.resize import fit_size, resize_images
from kornia_lk.selection import ChannelSelection, describe_pyramid
from kornia_lk.warps import Rotation, intrinsics_from_fov

__all__ = ["add_parser", "run"]


def _stall(text: str) -> float | None:
    if text.strip().lower() == "none":
        return None
    return positive_float(text)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``basin`` subcommand on the ``kornia-lk`` subparsers."""
    parser = add_command(
        subparsers,
        "basin",
        help="convergence basins of every ordered frame pair, per pyramid level and coarse to fine",
        description=(
            "Run Lucas-Kanade from every point of a pan/tilt grid of rotations around the identity (a static "
            "camera) for every ordered pair of FRAMES and every pyramid, per level and over the whole schedule; "
            "write DIR/basins.json (rewritten atomically after each pair) and the chart DIR/basins.png."
        ),
    )
    parser.add_argument("frames", metavar="FRAMES", nargs="+", help="image files of one static scene")
    parser.add_argument("--pyramids", default="rgb,sift,vgg16", help="comma-separated pyramids")
    parser.add_argument("--warp", choices=("rotation",), default="rotation", help="warp model")
    parser.add_argument("--fov", metavar="DEG", type=field_of_view, default=60.0, help="horizontal field of view")
    parser.add_argument(
        "--max-size",
        metavar="N|HxW",
        type=max_size(16),
        default="224x224",
        help="resize the frames: HxW to exactly that size, N so that the longer side is at most N (aspect kept, "
        "never up; the frames must then come out of one size)",
    )
    parser.add_argument("--grid", metavar="N", type=int_at_least(1), default=11, help="grid points per axis")
    parser.add_argument(
        "--range", metavar="RAD", dest="extent", type=positive_float, default=0.2, help="grid half-width (rad)"
    )
    parser.add_argument("--iterations", metavar="N", type=int_at_least(1), default=1000, help="iterations per level")
    parser.add_argument("--threshold", metavar="RAD", type=positive_float, default=0.07, help="success threshold (rad)")
    parser.add_argument(
        "--stall",
        metavar="F",
        type=_stall,
        default="0.5",
        help="stop a start that creeps slower than F grid widths per iteration cap ('none': off)",
    )
    parser.add_argument(
        "--crop",
        metavar="N",
        type=int_at_least(0),
        default=0,
        help="vgg16: drop N pixels of zero-padding border from every level of at least 16 pixels",
    )
    parser.add_argument(
        "--pairs",
        choices=("all", "distinct"),
        default="all",
        help="all ordered pairs, a frame with itself included, or only pairs of different frames",
    )
    parser.add_argument(
        "--blur",
        metavar="SIGMA",
        type=positive_float,
        default=None,
        help="instead: each frame against a copy blurred by a Gaussian of SIGMA pixels, both ways (default: off)",
    )
    parser.add_argument(
        "--weights",
        default="hed",
        help="VGG-16 weights: hed, imagenet, none or a state-dict or Lightning checkpoint file (.pt, .pth, "
        ".safetensors, .ckpt)",
    )
    add_precision_option(parser)
    add_channels_option(parser, "; it replaces the pyramid of --pyramids it was scored on")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder")
    parser.set_defaults(handler=run)


def _frames(args: argparse.Namespace) -> dict[str, Tensor]:
    """The frames by file stem, resized to ``--max-size``, all of one size."""
    frames: dict[str, Tensor] = {}
    for path in args.frames:
        image = read_image(path, "FRAMES")
        size = fit_size(*image.shape[-2:], args.max_size)
        frames[Path(path).stem] = resize_images(image, size).clamp(0, 1)
    if len(frames) < len(args.frames):
        raise CliError("FRAMES: two frames share a file name; give distinct files")
    sizes = {tuple(image.shape[-2:]) for image in frames.values()}
    if len(sizes) > 1:
        listed = ", ".join(f"{w}x{h}" for h, w in sorted(sizes))
        raise CliError(
            f"FRAMES: --max-size {args.max_size} gives frames of different sizes ({listed}, width x height); "
            "give --max-size HxW"
        )
    return frames


def _pairs(frames: dict[str, Tensor], args: argparse.Namespace) -> list[tuple[str, str]]:
    """The ordered (template, reference) pairs of a basin study; ``--blur`` adds the blurred copies to ``frames``."""
    from kornia_lk.evaluation import blurred_pairs

    if args.blur is not None:
        return blurred_pairs(frames, args.blur)
    return [(t, r) for t in frames for r in frames if args.pairs == "all" or t != r]


def _select(
    pyramids: dict[str, Any], selection: ChannelSelection, path: str, frame: Tensor, given: str
) -> dict[str, Any]:
    """``pyramids`` with those of the selection's kind restricted to its channels (inside any border crop), each
    run once on ``frame`` so that a level the selection lacks is an error before the study; a
    :class:`~kornia_lk.cli.common.CliError` names ``--channels`` when none of them is of its kind."""
    chosen = {}
    for name, pyramid in pyramids.items():
        if describe_pyramid(pyramid)[0] != selection.pyramid:
            chosen[name] = pyramid
        elif isinstance(pyramid, CroppedPyramid):
            inner = check_channels(pyramid.pyramid, selection, path)
            chosen[name] = CroppedPyramid(inner, pyramid.margin, pyramid.min_size)
        else:
            chosen[name] = check_channels(pyramid, selection, path)
    if all(chosen[name] is pyramids[name] for name in pyramids):
        raise CliError(
            f"--channels {path}: the selection was scored on pyramid {selection.pyramid!r}, which is none of "
            f"--pyramids {given}"
        )
    with torch.no_grad():
        for name in pyramids:
            if chosen[name] is not pyramids[name]:
                try:
                    chosen[name](frame)
                except ValueError as error:
                    raise CliError(f"--channels {path}: --pyramids {name}: {error}") from None
    return chosen


def _save_figures(document: dict[str, Any], out: Path) -> None:
    """The study's figure: per pair, per level, one bar per method (written atomically: whole or not at all)."""
    import matplotlib.pyplot as plt

    from kornia_lk.evaluation import plot_basin_study

    plt.close(plot_basin_study(document, out / "basins.png"))


def _stamp(path: Path) -> tuple[int, int] | None:
    """``(inode, mtime_ns)`` of a file, ``None`` when absent: an atomic rewrite changes the inode."""
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return stat.st_ino, stat.st_mtime_ns


def _held(path: Path, before: tuple[int, int] | None) -> str:
    """What ``path`` (``basins.json``) holds after an interruption, given its :func:`_stamp` before the run."""
    if _stamp(path) == before:
        was = "left as it was" if before is not None else "not created"
        return f"no pair finished, nothing was written ({path} {was})"
    try:
        count = sum(len(methods) for methods in json.loads(path.read_text())["pairs"].values())
    except (OSError, ValueError, KeyError, AttributeError):
        return f"{path} holds the pairs finished so far"
    return f"{path} holds the {count} basin{'' if count == 1 else 's'} finished (one per pair and pyramid)"


def _table(document: dict[str, Any]) -> str:
    lines = []
    for pair, methods in document["pairs"].items():
        for method, record in methods.items():
            areas = " ".join(f"{entry['area']:.2f}" for entry in record["levels"])
            whole = record.get("whole", {}).get("area", float("nan"))
            lines.append(f"{pair:<40} {method:<6} levels (finest first): {areas}   whole: {whole:.2f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """The ``basin`` subcommand: a basin study over every ordered pair of frames.

    Returns:
        Exit status: 0, or 130 when interrupted (Ctrl-C): ``DIR/basins.json`` then holds the pairs finished (the
        message says how many, or that nothing was written), ``DIR/basins.png`` is whole or not written.
    """
    from tqdm import tqdm

    from kornia_lk.evaluation import basin_study, study_pyramids

    if len(args.frames) < (1 if args.blur else 2):
        raise CliError("FRAMES: give at least two image files (or one with --blur)")
    names = [item.strip() for item in args.pyramids.split(",") if item.strip()]
    unknown = [name for name in names if name not in PYRAMID_NAMES]
    if not names or unknown:
        raise CliError(f"--pyramids {args.pyramids}: expected a comma-separated subset of {', '.join(PYRAMID_NAMES)}")
    if args.precision == "bf16" and "vgg16" not in names:
        raise CliError(f"--precision bf16: applies to the vgg16 pyramid only; {', '.join(names)} compute in fp32")
    out = Path(args.out)
    check_output_folder(args.out, "--out")
    inputs = [("FRAMES", path) for path in args.frames] + [("--weights", weights_file(args.weights))]
    inputs += [("--channels", args.channels)]
    check_distinct(inputs, [("--out", str(out / "basins.json")), ("--out", str(out / "basins.png"))])
    selection = read_channels(args.channels)
    weights = None if args.weights == "none" else args.weights
    frames = _frames(args)
    height, width = next(iter(frames.values())).shape[-2:]
    pairs = _pairs(frames, args)
    warp = Rotation(intrinsics_from_fov(args.fov, height, width))
    pyramids = study_pyramids(names, weights, crop=args.crop, precision=args.precision)
    settings = {"fov": args.fov, "blur": args.blur, "crop": args.crop, "precision": args.precision}
    if selection is not None:
        pyramids = _select(pyramids, selection, args.channels, next(iter(frames.values())), args.pyramids)
        settings |= {"channels": args.channels, "channels_rule": rule_text(selection.rule)}
    total = len(pyramids) * len(pairs)
    bar = tqdm(total=total, desc="basins", unit="pair")
    record = out / "basins.json"
    before = _stamp(record)

    started = [0]

    def step(label: str) -> None:  # called before each pair and method: the bar counts those finished
        bar.n = started[0]
        bar.set_postfix_str(label)
        started[0] += 1

    try:
        document = basin_study(
            frames,
            pyramids,
            warp,
            torch.zeros(3),
            out,
            progress=step,
            pairs=pairs,
            settings=settings,
            extent=args.extent,
            n=args.grid,
            iterations=args.iterations,
            threshold=args.threshold,
            stall=args.stall,
        )
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted: {_held(record, before)}", file=sys.stderr)
        return 130
    except OSError as error:
        bar.close()
        raise CliError(f"--out {args.out}: cannot write: {error.strerror or error}") from None
    bar.n = total
    bar.close()
    try:
        _save_figures(document, out)
    except KeyboardInterrupt:
        print(
            f"interrupted while plotting: {record} holds every pair; {out / 'basins.png'} not written", file=sys.stderr
        )
        return 130
    except OSError as error:
        raise CliError(f"--out {args.out}: cannot write basins.png: {error.strerror or error}") from None
    print(_table(document))
    print(f"wrote {record} and {out / 'basins.png'}")
    return 0
