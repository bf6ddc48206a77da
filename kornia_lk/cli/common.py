"""What every ``kornia-lk`` subcommand shares: one-line user errors, option types, inputs and outputs.

A user error (a missing or unreadable file, a bad option value, an unavailable device, an output that cannot be
written) is a :class:`CliError`; :func:`kornia_lk.cli.main` prints it as one line ``kornia-lk: error: ...`` on
stderr and exits with :data:`EXIT_USAGE`. The parser's own errors raise it too (:class:`Parser`), so a bad option
value reads the same as a bad file.

Outputs are checked before any work: :func:`check_distinct` refuses an output that is one of the inputs (paths
compared with symbolic links, ``./`` and relative parts resolved, hard links by :func:`os.path.samefile`) or another
output of the same run, and :func:`check_writable` creates and removes a file where each output will be written.
A JSON output given as :data:`STDOUT` (``-``) is written to standard output (:func:`write_json`), the command's
summary then going to standard error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from itertools import combinations
from pathlib import Path
from typing import Any, NoReturn

import torch
from torch import Tensor

from kornia_lk import io as kio
from kornia_lk.io import load_image, load_matrix, write_json_atomic
from kornia_lk.warps import check_intrinsics, intrinsics_from_fov, scale_intrinsics

__all__ = [
    "EXIT_USAGE",
    "PROG",
    "STDOUT",
    "CliError",
    "HelpFormatter",
    "Parser",
    "add_command",
    "add_intrinsics_options",
    "check_device",
    "check_distinct",
    "check_image_output",
    "check_output_folder",
    "check_writable",
    "device_option",
    "field_of_view",
    "finite_or_none",
    "fraction",
    "fraction_up_to_one",
    "image_size",
    "int_at_least",
    "intrinsics",
    "max_size",
    "number_in",
    "positive_float",
    "read_image",
    "read_matrix",
    "summary_stream",
    "synchronize",
    "weights_file",
    "write_json",
]

PROG = "kornia-lk"

#: Exit status of every user error (the one argparse uses).
EXIT_USAGE = 2

#: The file name of standard output for a JSON output (``--json -``).
STDOUT = "-"


class CliError(Exception):
    """A user error: reported as one ``kornia-lk: error: ...`` line and exit status :data:`EXIT_USAGE`."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors raise :class:`CliError` (one line, no usage block) instead of exiting."""

    def error(self, message: str) -> NoReturn:
        raise CliError(f"{message} (see '{self.prog} --help')")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` shows every option's default: ``(default: ...)`` is added unless the text states it already or
    the default is ``None`` / ``False`` (those options say in words what their absence means)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "(default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


def add_command(subparsers: argparse._SubParsersAction, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """A subcommand's parser (a :class:`Parser`, defaults in its ``--help``)."""
    return subparsers.add_parser(name, formatter_class=HelpFormatter, **kwargs)


# -- option types ---------------------------------------------------------------------------------------------------
def int_at_least(minimum: int) -> Callable[[str], int]:
    """The option type of an integer ``>= minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _number(text: str, what: str = "a number") -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def positive_float(text: str) -> float:
    """The option type of a finite number ``> 0``."""
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def number_in(low: float, high: float, *, open_low: bool = False, open_high: bool = False) -> Callable[[str], float]:
    """The option type of a number in ``[low, high]``, an end excluded where ``open_low`` / ``open_high`` says so:
    ``number_in(0, 1, open_low=True)`` takes the numbers in ``(0, 1]``."""

    def parse(text: str) -> float:
        interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
        value = _number(text, f"a number in {interval}")
        if not ((low < value if open_low else low <= value) and (value < high if open_high else value <= high)):
            raise argparse.ArgumentTypeError(f"must be in {interval}, got {text}")
        return value

    return parse


def fraction(text: str) -> float:
    """The option type of a number in ``(0, 1)``."""
    return number_in(0, 1, open_low=True, open_high=True)(text)


def fraction_up_to_one(text: str) -> float:
    """The option type of a share in ``(0, 1]`` (e.g. of a level's channels)."""
    return number_in(0, 1, open_low=True)(text)


def field_of_view(text: str) -> float:
    """The option type of a horizontal field of view in degrees, in ``(0, 180)``."""
    value = _number(text, "a number of degrees")
    if not 0.0 < value < 180.0:
        raise argparse.ArgumentTypeError(f"horizontal field of view must be in (0, 180) degrees, got {text}")
    return value


def device_option(text: str) -> torch.device:
    """The option type of ``--device``: ``cpu``, ``cuda`` or ``cuda:N`` (availability: :func:`check_device`)."""
    try:
        device = torch.device(text)
    except RuntimeError:
        raise argparse.ArgumentTypeError(f"expected 'cpu', 'cuda' or 'cuda:N', got {text!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise argparse.ArgumentTypeError(f"expected 'cpu', 'cuda' or 'cuda:N', got {text!r}")
    return device


def max_size(minimum: int) -> Callable[[str], int | tuple[int, int]]:
    """The option type of ``--max-size``: ``N`` (an int: the longer side at most ``N``, aspect kept, never up) or
    ``HxW`` (a ``(height, width)`` pair: exactly that size), every side ``>= minimum``; the value is the
    ``max_size`` of :func:`kornia_lk.pyramids.resize.fit_size`.

    Example:
        >>> max_size(8)("480"), max_size(8)("224x224")
        (480, (224, 224))
    """

    def parse(text: str) -> int | tuple[int, int]:
        parts = text.strip().lower().split("x")
        try:
            values = [int(part) for part in parts]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected N or HxW (e.g. 480 or 224x224), got {text!r}") from None
        if len(values) not in (1, 2):
            raise argparse.ArgumentTypeError(f"expected N or HxW (e.g. 480 or 224x224), got {text!r}")
        if min(values) < minimum:
            raise argparse.ArgumentTypeError(f"every side must be >= {minimum} pixels, got {text}")
        return values[0] if len(values) == 1 else (values[0], values[1])

    return parse


# -- inputs ---------------------------------------------------------------------------------------------------------
def read_matrix(path: str, shapes: tuple[tuple[int, ...], ...], what: str) -> Tensor:
    """A text matrix (float64), errors prefixed by ``what``; numpy's warning on an empty file is silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return load_matrix(path, shapes=shapes)
        except (FileNotFoundError, ValueError) as error:
            raise CliError(f"{what}: {error}") from None


def read_image(path: str, what: str) -> Tensor:
    """An image file as ``(1, 3, H, W)`` in ``[0, 1]``, errors prefixed by ``what``."""
    try:
        return load_image(path)
    except (FileNotFoundError, ValueError) as error:
        raise CliError(f"{what}: {error}") from None


def image_size(path: str, what: str) -> tuple[int, int]:
    """``(height, width)`` of an image file from its header (no decoding), errors prefixed by ``what``."""
    try:
        return kio.image_size(path)
    except (FileNotFoundError, ValueError) as error:
        raise CliError(f"{what}: {error}") from None


def add_intrinsics_options(parser: argparse.ArgumentParser, required: bool, applies_to: str) -> None:
    """The mutually exclusive ``--fov DEG`` and ``--K FILE`` options read by :func:`intrinsics`.

    Args:
        parser: the subcommand's parser.
        required: whether one of them must be given.
        applies_to: what the intrinsics are for, added to the help text (e.g. ``"--warp rotation"``), or ``""``.
    """
    note = f" ({applies_to})" if applies_to else ""
    group = parser.add_mutually_exclusive_group(required=required)
    group.add_argument(
        "--fov",
        metavar="DEG",
        type=field_of_view,
        help=f"horizontal field of view in degrees, square pixels, principal point at the image centre{note}",
    )
    group.add_argument(
        "--K", metavar="FILE", dest="intrinsics", help=f"3x3 intrinsics in the pixels of the input images{note}"
    )


def intrinsics(args: argparse.Namespace, size_in: tuple[int, int], size: tuple[int, int] | None = None) -> Tensor:
    """``K`` ``(3, 3)`` float64 in the pixels of images of ``size`` (default ``size_in``) from ``--K`` or ``--fov``.

    ``--K FILE`` (``args.intrinsics``) holds a 3x3 matrix in the pixels of the input images (``size_in``) that
    passes :func:`~kornia_lk.warps.check_intrinsics` (the rules of ``Rotation(K)``: finite, positive focal lengths
    ``K[0, 0]``, ``K[1, 1]``, last row ``0 0 1``, invertible); it is scaled to ``size``.
    ``--fov DEG`` (``args.fov``) gives square pixels and the principal point at the centre of ``size``.
    """
    size = size_in if size is None else size
    if args.intrinsics is not None:
        K = read_matrix(args.intrinsics, ((3, 3),), "--K")
        try:
            check_intrinsics(K, "the intrinsics matrix")
        except ValueError as error:
            raise CliError(f"--K {args.intrinsics}: {error}") from None
        return K if tuple(size) == tuple(size_in) else scale_intrinsics(K, size_in, size)
    if args.fov is not None:
        return intrinsics_from_fov(args.fov, *size, dtype=torch.float64)
    raise CliError("intrinsics needed: pass --fov DEG or --K FILE")


def check_device(device: torch.device) -> torch.device:
    """``device``, after checking that this machine has it."""
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CliError(f"--device {device}: CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise CliError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) available")
    return device


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (for timings)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# -- outputs --------------------------------------------------------------------------------------------------------
def _same_file(a: str, b: str) -> bool:
    """Whether two paths name one file: equal once symbolic links, ``.`` and ``..`` are resolved against the current
    folder, or the same file on disk (hard links, case-insensitive file systems) where both exist."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def check_distinct(inputs: Sequence[tuple[str, str | None]], outputs: Sequence[tuple[str, str | None]]) -> None:
    """Refuse, before any work, an output that is one of the inputs or another output of the same run.

    Args:
        inputs: ``(option, path)`` of every file the command reads (``None`` paths are skipped).
        outputs: ``(option, path)`` of every file it writes (``None`` and :data:`STDOUT` are skipped).

    Raises:
        CliError: naming the output's option, its path and the input or output it coincides with.
    """
    written = [(option, path) for option, path in outputs if path is not None and path != STDOUT]
    for option, path in written:
        for source, read in inputs:
            if read is not None and _same_file(path, read):
                same = "" if read == path else f" ({read})"
                raise CliError(
                    f"{option} {path}: is the input {source}{same}; refusing to overwrite an input, give another file"
                )
    for (first, one), (second, other) in combinations(written, 2):
        if _same_file(one, other):
            raise CliError(f"{second} {other}: is the same file as {first} {one}; give each output its own file")


def weights_file(weights: str | None) -> str | None:
    """The file a ``--weights`` value reads (a state-dict or Lightning checkpoint file), ``None`` for the named
    weights (``hed``, ``imagenet``, ``none``)."""
    return None if weights is None or weights in ("hed", "imagenet", "none") else weights


def check_writable(path: str | None, option: str) -> None:
    """Refuse, before any long work, an output ``path`` that cannot be written: a folder, a missing folder, a folder
    where no file can be created (:func:`kornia_lk.io.check_writable`); ``None`` and :data:`STDOUT` pass."""
    if path is None or path == STDOUT:
        return
    try:
        kio.check_writable(path)
    except IsADirectoryError:
        raise CliError(f"{option} {path}: is a directory") from None
    except FileNotFoundError:
        raise CliError(f"{option} {path}: directory {Path(path).parent} does not exist") from None
    except OSError as error:
        raise CliError(f"{option} {path}: cannot write: {error}") from None


def check_output_folder(path: str, option: str) -> None:
    """Refuse, before any long work, an output folder that is a file, lies under a file, or cannot be written in
    (it or, when it does not exist yet, the folder it will be created in)."""
    if path == STDOUT:
        raise CliError(f"{option} {path}: expected a folder (the command writes several files), not standard output")
    folder = Path(path)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        where = "is" if existing == folder else f"lies under {existing}, which is"
        raise CliError(f"{option} {path}: {where} a file, not a directory")
    try:
        kio.check_writable(existing / ".kornia-lk-probe")
    except OSError as error:
        raise CliError(f"{option} {path}: cannot write: {error}") from None


def check_image_output(path: str, option: str) -> None:
    """:func:`check_writable`, and an image extension Pillow knows."""
    from PIL import Image

    if path == STDOUT:
        raise CliError(f"{option} {path}: an image cannot go to standard output; give an image file (.png, .jpg)")
    check_writable(path, option)
    suffix = Path(path).suffix.lower()
    if suffix not in Image.registered_extensions():
        raise CliError(f"{option} {path}: unknown image extension {suffix or '(none)'!r}; use .png or .jpg")


def summary_stream(*outputs: str | None) -> Any:
    """Where a command prints its summary: standard error when one of its JSON ``outputs`` is :data:`STDOUT`,
    else standard output."""
    return sys.stderr if STDOUT in outputs else sys.stdout


def write_json(path: str | None, document: Any, option: str) -> None:
    """Write ``document`` as JSON to ``path`` atomically, or to standard output for :data:`STDOUT` (nothing when
    ``path`` is ``None``)."""
    if path is None:
        return
    if path == STDOUT:
        sys.stdout.write(json.dumps(document, indent=1) + "\n")
        sys.stdout.flush()
        return
    try:
        write_json_atomic(path, document)
    except OSError as error:
        raise CliError(f"{option} {path}: cannot write: {error.strerror or error}") from None


def finite_or_none(value: float) -> float | None:
    """``value``, or ``None`` (JSON ``null``) when it is not finite."""
    return value if math.isfinite(value) else None
