"""``kornia-lk select FRAMES... --out selection.json``: score a pyramid's channels on fixed-camera time-lapses and
write the chosen channels.

Each folder among ``FRAMES`` is one sequence (its image files, sorted by name), the loose image files among them
form one more, and each ``--sequence FRAME...`` adds one. The frames of a sequence are taken as seen by a fixed
camera (identity warps): a channel is stable when its features change little from the sequence's first frame to
the others, textured when its structure tensor is well conditioned
(:func:`~kornia_lk.selection.score_channels`). A sequence of one frame scores texturedness only. The chosen
channels (:meth:`~kornia_lk.selection.ChannelSelection.choose`) are written atomically as JSON, the file that
``align``, ``basin`` and ``mosaic`` read with ``--channels FILE``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from kornia_lk.cli.common import (
    STDOUT,
    CliError,
    add_command,
    check_device,
    check_distinct,
    check_writable,
    device_option,
    fraction_up_to_one,
    image_size,
    int_at_least,
    max_size,
    read_image,
    weights_file,
)
from kornia_lk.cli.features import add_feature_options, make_pyramid, rule_text
from kornia_lk.pyramids.resize import fit_size, resize_images
from kornia_lk.selection import CRITERIA, ChannelSelection, score_channels

__all__ = ["DEFAULT_FRACTION", "DEFAULT_MAX_SIZE", "FrameSequence", "add_parser", "find_sequences", "run"]

#: Share of each level's channels kept without ``--fraction`` or ``--count``.
DEFAULT_FRACTION = 0.1

#: Frame size without ``--max-size`` (that of ``kornia-lk basin``).
DEFAULT_MAX_SIZE = "224x224"


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``select`` subcommand on the ``kornia-lk`` subparsers."""
    parser = add_command(
        subparsers,
        "select",
        help="score a pyramid's channels on fixed-camera time-lapses and write the best ones (--channels FILE)",
        description=(
            "Score every channel of every pyramid level on frames of fixed-camera time-lapses (texturedness; "
            "stability from each sequence's first frame to the others, identity warps), keep the best share of "
            "each level and write them as JSON to --out, the file align, basin and mosaic read with --channels."
        ),
    )
    parser.add_argument(
        "frames",
        metavar="FRAMES",
        nargs="*",
        help="image files and folders: each folder is one sequence (its images sorted by name), the image files "
        "given here form one sequence together",
    )
    parser.add_argument(
        "--sequence",
        metavar="FRAME",
        nargs="+",
        action="append",
        default=[],
        help="one more sequence of image files, in order; repeatable (default: none)",
    )
    add_feature_options(parser, "features to score: rgb, gray, vgg16 (VGG-16 ReLU outputs) or sift (default: vgg16)")
    parser.set_defaults(pyramid="vgg16")
    parser.add_argument(
        "--max-size",
        metavar="N|HxW",
        type=max_size(16),
        default=DEFAULT_MAX_SIZE,
        help="resize every frame: HxW to exactly that size, N so that the longer side is at most N (aspect kept, "
        "never up; the frames of one sequence must then come out of one size)",
    )
    share = parser.add_mutually_exclusive_group()
    share.add_argument(
        "--fraction",
        metavar="F",
        type=fraction_up_to_one,
        default=None,
        help=f"share of each level's channels to keep, in (0, 1], at least one (default: {DEFAULT_FRACTION:g})",
    )
    share.add_argument(
        "--count", metavar="N", type=int_at_least(1), default=None, help="or a number of channels per level"
    )
    parser.add_argument(
        "--criterion",
        choices=CRITERIA,
        default="combined",
        help="rank by texturedness, by stability, or by the mean of the two ranks",
    )
    parser.add_argument("--batch-size", metavar="N", type=int_at_least(1), default=4, help="frames per pyramid call")
    parser.add_argument("--device", type=device_option, default="cpu", help="'cpu', 'cuda' or 'cuda:N'")
    parser.add_argument("--out", metavar="FILE", required=True, help="channel selection file to write (JSON)")
    parser.set_defaults(handler=run)


# -- sequences ------------------------------------------------------------------------------------------------------
@dataclass
class FrameSequence:
    """One sequence of frames: where it came from (for messages) and its image files, in order."""

    source: str
    paths: list[str]


def _image_files(folder: Path) -> list[str]:
    """The image files of ``folder`` (by extension, hidden files left out), sorted by name."""
    from PIL import Image

    extensions = set(Image.registered_extensions())
    files = [
        path
        for path in folder.iterdir()
        if path.is_file() and not path.name.startswith(".") and path.suffix.lower() in extensions
    ]
    return [str(path) for path in sorted(files, key=lambda path: path.name)]


def find_sequences(frames: list[str], sequences: list[list[str]]) -> list[FrameSequence]:
    """The sequences of ``FRAMES`` (folders, then the loose files together) and of each ``--sequence``.

    Raises:
        CliError: no frame at all, a path that does not exist, a folder without image files, a folder given to
            ``--sequence``.
    """
    found, loose = [], []
    for text in frames:
        path = Path(text)
        if path.is_dir():
            files = _image_files(path)
            if not files:
                raise CliError(f"FRAMES: folder {text} holds no image files")
            found.append(FrameSequence(f"folder {text}", files))
        elif path.exists():
            loose.append(text)
        else:
            raise CliError(f"FRAMES: image file or folder not found: {text}")
    if loose:
        found.append(FrameSequence("the image files of FRAMES", loose))
    for index, paths in enumerate(sequences, start=1):
        for text in paths:
            if Path(text).is_dir():
                raise CliError(f"--sequence {text}: is a folder; give its image files, or the folder as FRAMES")
        found.append(FrameSequence(f"--sequence {index}", list(paths)))
    if not found:
        raise CliError("FRAMES: give image files or folders of frames, or --sequence FRAME [FRAME ...]")
    return found


def _option(sequence: FrameSequence) -> str:
    """The option a sequence's frames came from, for errors."""
    return sequence.source.split(" ")[0] if sequence.source.startswith("--") else "FRAMES"


def _check_readable(sequences: list[FrameSequence]) -> None:
    """Every frame's header, read before any work (missing files, files that are not images)."""
    for sequence in sequences:
        for path in sequence.paths:
            image_size(path, _option(sequence))


def _load(sequence: FrameSequence, size_option: int | tuple[int, int], device: torch.device) -> Tensor:
    """The frames of one sequence as ``(N, 3, H, W)`` in ``[0, 1]``, each resized under ``--max-size``."""
    frames, first = [], None
    for path in sequence.paths:
        image = read_image(path, _option(sequence))
        image = resize_images(image, fit_size(*image.shape[-2:], size_option)).clamp(0, 1)
        if first is None:
            first = (path, tuple(image.shape[-2:]))
        elif tuple(image.shape[-2:]) != first[1]:
            (h0, w0), (h1, w1) = first[1], image.shape[-2:]
            raise CliError(
                f"{sequence.source}: its frames must have one size after --max-size {size_option}, got {w0}x{h0} "
                f"({first[0]}) and {w1}x{h1} ({path}); give --max-size HxW"
            )
        frames.append(image)
    return torch.cat(frames).to(device)


# -- the subcommand -------------------------------------------------------------------------------------------------
class _Progress:
    """The ``progress(done, total)`` callback of :func:`~kornia_lk.selection.score_channels`: a tqdm bar over the
    batches of frames, opened at the first call (when the total is known)."""

    def __init__(self) -> None:
        self.bar = None

    def __call__(self, done: int, total: int) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="scoring", unit="batch")
        self.bar.n = done
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _check_alive(scores: ChannelSelection, size: int | tuple[int, int]) -> None:
    """Refuse scores with a level whose channels are all dead (nothing to choose there)."""
    dead = [name for name, alive in zip(scores.level_names, scores.alive, strict=True) if not bool(alive.any())]
    if dead:
        raise CliError(
            f"no channel of level {', '.join(dead)} is alive on these frames (all zero or without texture at "
            f"--max-size {size}); give larger frames (--max-size) or --levels without it"
        )


def _summary(selection: ChannelSelection, out: str) -> str:
    width = max(len(name) for name in selection.level_names)
    lines = [f"{'level':<{width}}  kept / alive / channels"]
    for name, total, alive, kept in zip(
        selection.level_names, selection.level_channels, selection.alive, selection.channels, strict=True
    ):
        lines.append(f"{name:<{width}}  {kept.numel():>4} / {int(alive.sum()):>5} / {total:>8}")
    frames = sum(len(names) for names in selection.frames)
    lines.append(
        f"wrote {out}: {selection.pyramid} pyramid, {rule_text(selection.rule)}, {frames} frames in "
        f"{len(selection.frames)} sequence{'' if len(selection.frames) == 1 else 's'}"
    )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """The ``select`` subcommand: score the channels, choose the best, write them to ``--out``.

    Args:
        args: parsed options of the ``select`` subparser.

    Returns:
        Exit status 0.

    Raises:
        CliError, ValueError: user errors, reported by :func:`kornia_lk.cli.main`.
    """
    if args.out == STDOUT:
        raise CliError("--out -: a channel selection is written to a file; give a file name")
    sequences = find_sequences(args.frames, args.sequence)
    inputs = [(_option(sequence), path) for sequence in sequences for path in sequence.paths]
    check_distinct([*inputs, ("--weights", weights_file(args.weights))], [("--out", args.out)])
    check_writable(args.out, "--out")
    device = check_device(args.device)
    _check_readable(sequences)
    pyramid = make_pyramid(args)
    if isinstance(pyramid, torch.nn.Module):
        pyramid = pyramid.eval().to(device)

    frames = []
    for sequence in sequences:
        frames.append(_load(sequence, args.max_size, device))
        if len(sequence.paths) < 2:
            print(f"note: {sequence.source} has one frame ({sequence.paths[0]}): its stability is not scored")
    if args.criterion != "texturedness" and all(len(sequence.paths) < 2 for sequence in sequences):
        print(f"note: no sequence has two frames: --criterion {args.criterion} ranks by texturedness alone")
    progress = _Progress()
    try:
        scores = score_channels(
            pyramid,
            frames,
            frame_names=[sequence.paths for sequence in sequences],
            batch_size=args.batch_size,
            progress=progress,
        )
    finally:
        progress.close()
    _check_alive(scores, args.max_size)
    share = DEFAULT_FRACTION if args.fraction is None and args.count is None else args.fraction
    selection = scores.choose(fraction=share, count=args.count, criterion=args.criterion)
    try:
        selection.save(args.out)
    except OSError as error:
        raise CliError(f"--out {args.out}: cannot write: {error.strerror or error}") from None
    print(_summary(selection, args.out))
    return 0
