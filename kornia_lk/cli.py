"""Command line interface: ``kornia-lk align TEMPLATE REFERENCE [options]``.

Every subcommand is one function ``run_<name>(args) -> int`` registered by one ``_add_<name>_parser`` function, so
that new subcommands slot in beside ``align``. User errors (missing or unreadable files, bad option values, images
of different sizes, an unavailable device) print a single line ``kornia-lk: error: ...`` to stderr and exit with
status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import torch
from torch import Tensor

from kornia_lk import __version__
from kornia_lk.align import align
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import PYRAMID_NAMES, DenseSIFTPyramid, ImagePyramid, VGG16Pyramid
from kornia_lk.result import AlignmentResult
from kornia_lk.robust import ROBUST_NAMES
from kornia_lk.solver import Status
from kornia_lk.warps import WARP_NAMES, Rotation, intrinsics_from_fov

__all__ = ["CliError", "build_parser", "main", "run_align"]

PROG = "kornia-lk"

#: Exit status of every user error (the one argparse uses).
EXIT_USAGE = 2


class CliError(Exception):
    """A user error: reported as one ``kornia-lk: error: ...`` line and exit status 2."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors raise :class:`CliError` (one line, no usage block) instead of exiting."""

    def error(self, message: str) -> NoReturn:
        raise CliError(f"{message} (see '{self.prog} --help')")


# -- option types ---------------------------------------------------------------------------------------------------
def _int_at_least(minimum: int) -> Callable[[str], int]:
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


def _positive_float(text: str) -> float:
    value = _number(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _field_of_view(text: str) -> float:
    value = _number(text, "a number of degrees")
    if not 0.0 < value < 180.0:
        raise argparse.ArgumentTypeError(f"horizontal field of view must be in (0, 180) degrees, got {text}")
    return value


def _stall(text: str) -> float | None:
    if text.strip().lower() == "none":
        return None
    return _positive_float(text)


def _device(text: str) -> torch.device:
    try:
        device = torch.device(text)
    except RuntimeError:
        raise argparse.ArgumentTypeError(f"expected 'cpu', 'cuda' or 'cuda:N', got {text!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise argparse.ArgumentTypeError(f"expected 'cpu', 'cuda' or 'cuda:N', got {text!r}")
    return device


# -- parser ---------------------------------------------------------------------------------------------------------
def _add_align_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "align",
        help="align a reference image to a template image",
        description=(
            "Align REFERENCE to TEMPLATE with coarse-to-fine inverse-compositional Lucas-Kanade and print the "
            "template -> reference pixel matrix (x_r ~ M x_t)."
        ),
    )
    parser.add_argument("template", metavar="TEMPLATE", help="template image file (RGB, any format Pillow reads)")
    parser.add_argument("reference", metavar="REFERENCE", help="reference image file, same size as the template")
    parser.add_argument("--warp", choices=WARP_NAMES, default="homography", help="warp model (default: %(default)s)")
    parser.add_argument(
        "--pyramid",
        choices=PYRAMID_NAMES,
        default="rgb",
        help="features: Gaussian image pyramid (rgb, gray), VGG-16 conv layers (vgg16) or dense SIFT (sift)"
        " (default: %(default)s)",
    )
    parser.add_argument(
        "--weights",
        metavar="WEIGHTS",
        default="hed",
        help="VGG-16 weights for --pyramid vgg16: hed, imagenet, none or a state-dict file (default: %(default)s)",
    )
    parser.add_argument(
        "--init",
        metavar="FILE",
        help=(
            "initial warp: a 3x3 text matrix mapping template to reference pixels; for --warp rotation a 3x3 "
            "rotation matrix R or an axis-angle 3-vector (radians) instead (default: identity)"
        ),
    )
    intrinsics = parser.add_mutually_exclusive_group()
    intrinsics.add_argument(
        "--fov",
        metavar="DEG",
        type=_field_of_view,
        help="horizontal field of view in degrees, principal point at the image centre (--warp rotation)",
    )
    intrinsics.add_argument(
        "--K", metavar="FILE", dest="intrinsics", help="3x3 intrinsics in the input images' pixels (--warp rotation)"
    )
    parser.add_argument(
        "--robust", choices=ROBUST_NAMES, default="l2", help="robust loss for IRLS (default: %(default)s)"
    )
    parser.add_argument(
        "--max-size",
        metavar="N",
        type=_int_at_least(8),
        help="downscale both images so that the longer side is at most N pixels for the alignment (default: off)",
    )
    parser.add_argument(
        "--iterations", metavar="N", type=_int_at_least(0), default=50, help="iterations per level (default: 50)"
    )
    parser.add_argument(
        "--levels",
        metavar="LEVELS",
        default=None,
        help="rgb, gray, sift: the number of pyramid levels (default: 5); vgg16: comma-separated layer names or "
        "1-based indices, e.g. relu3_3,relu4_3,relu5_3 (default: all 13)",
    )
    parser.add_argument(
        "--normalize",
        action="store_true",
        help="standardise each pyramid level per image and channel (invariance to global gain and bias)",
    )
    parser.add_argument(
        "--damping",
        metavar="LAMBDA",
        type=_positive_float,
        help="initial Levenberg-Marquardt lambda (default: plain Gauss-Newton)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the result as JSON to FILE")
    parser.add_argument(
        "--device", type=_device, default=torch.device("cpu"), help="'cpu', 'cuda' or 'cuda:N' (default: cpu)"
    )
    parser.set_defaults(handler=run_align)


def build_parser() -> argparse.ArgumentParser:
    """The ``kornia-lk`` argument parser with one subparser per subcommand."""
    parser = _Parser(prog=PROG, description="Robust dense image alignment (inverse-compositional Lucas-Kanade).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_align_parser(subparsers)
    _add_basin_parser(subparsers)
    from kornia_lk.mosaic.command import add_mosaic_parser  # imports kornia_lk.cli helpers: not at module level

    add_mosaic_parser(subparsers)
    return parser


def _add_basin_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "basin",
        help="convergence basins of every ordered frame pair, per pyramid level and coarse to fine",
        description=(
            "Run Lucas-Kanade from every point of a pan/tilt grid of rotations around the identity (a static "
            "camera) for every ordered pair of FRAMES and every pyramid, per level and over the whole schedule; "
            "write DIR/basins.json (rewritten atomically after each pair) and the chart DIR/basins.png."
        ),
    )
    parser.add_argument("frames", metavar="FRAMES", nargs="+", help="image files of one static scene")
    parser.add_argument("--pyramids", default="rgb,sift,vgg16", help="comma-separated pyramids (default: %(default)s)")
    parser.add_argument("--warp", choices=("rotation",), default="rotation", help="warp model (default: rotation)")
    parser.add_argument("--fov", metavar="DEG", type=_field_of_view, default=60.0, help="field of view (default: 60)")
    parser.add_argument("--size", metavar="N", type=_int_at_least(16), default=224, help="frames resized to NxN")
    parser.add_argument("--grid", metavar="N", type=_int_at_least(1), default=11, help="grid points per axis")
    parser.add_argument("--range", metavar="RAD", type=_positive_float, default=0.2, help="grid half-width (rad)")
    parser.add_argument("--iterations", metavar="N", type=_int_at_least(1), default=1000, help="per level")
    parser.add_argument("--threshold", metavar="RAD", type=_positive_float, default=0.07, help="success threshold")
    parser.add_argument(
        "--stall",
        metavar="F",
        type=_stall,
        default=0.5,
        help="stop a start that creeps slower than F grid widths per iteration cap ('none': off; default 0.5)",
    )
    parser.add_argument(
        "--crop",
        metavar="N",
        type=_int_at_least(0),
        default=0,
        help="vgg16: drop N pixels of zero-padding border from every level of at least 16 pixels (default 0)",
    )
    parser.add_argument(
        "--pairs",
        choices=("all", "distinct"),
        default="all",
        help="all ordered pairs, a frame with itself included (default), or only pairs of different frames",
    )
    parser.add_argument(
        "--blur",
        metavar="SIGMA",
        type=_positive_float,
        default=None,
        help="instead: each frame against a copy blurred by a Gaussian of SIGMA pixels, both ways",
    )
    parser.add_argument("--weights", default="hed", help="VGG-16 weights: hed, imagenet, none or a file")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder")
    parser.set_defaults(handler=run_basin)


# -- helpers --------------------------------------------------------------------------------------------------------
def _load_matrix(path: str, shapes: tuple[tuple[int, ...], ...], what: str) -> Tensor:
    """A text matrix, errors prefixed by ``what``; numpy's warning on an empty file is silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return load_matrix(path, shapes=shapes)
        except (FileNotFoundError, ValueError) as error:
            raise CliError(f"{what}: {error}") from None


def _load_image(path: str, what: str) -> Tensor:
    try:
        return load_image(path)
    except (FileNotFoundError, ValueError) as error:
        raise CliError(f"{what}: {error}") from None


def _check_device(device: torch.device) -> torch.device:
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CliError(f"--device {device}: CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise CliError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) available")
    return device


def _check_writable(path: str | None, option: str) -> None:
    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise CliError(f"{option} {path}: is a directory")
    if not target.parent.is_dir():
        raise CliError(f"{option} {path}: directory {target.parent} does not exist")


def _intrinsics(args: argparse.Namespace, height: int, width: int) -> Tensor | None:
    """``K`` ``(3, 3)`` float64 for a rotation from ``--K`` or ``--fov``, else ``None``."""
    if args.warp != "rotation":
        if args.fov is not None or args.intrinsics is not None:
            raise CliError(f"--fov and --K only apply to --warp rotation, not --warp {args.warp}")
        return None
    if args.intrinsics is not None:
        K = _load_matrix(args.intrinsics, ((3, 3),), "--K")
        if not torch.allclose(K[2], K.new_tensor([0.0, 0.0, 1.0]), atol=1e-9):
            raise CliError(f"--K {args.intrinsics}: the last row of an intrinsics matrix must be 0 0 1")
        if abs(float(torch.det(K))) < 1e-12:
            raise CliError(f"--K {args.intrinsics}: the intrinsics matrix is singular")
        return K
    if args.fov is not None:
        return intrinsics_from_fov(args.fov, height, width, dtype=torch.float64)
    raise CliError("--warp rotation needs intrinsics: pass --fov DEG or --K FILE")


def _initial_warp(args: argparse.Namespace, K: Tensor | None) -> Tensor | None:
    """``--init`` as ``(1, 3, 3)`` pixel matrices, or ``(1, 3)`` axis-angle for a rotation; ``None`` if absent."""
    if args.init is None:
        return None
    if args.warp != "rotation":
        matrix = _load_matrix(args.init, ((3, 3),), "--init")
        determinant, size = abs(float(torch.det(matrix))), float(matrix.abs().max())
        if determinant == 0.0 or determinant < 1e-12 * size**3:
            raise CliError(f"--init {args.init}: the matrix is singular")
        if args.warp == "homography" and abs(float(matrix[2, 2])) < 1e-12:
            raise CliError(f"--init {args.init}: a homography needs a non-zero bottom-right entry")
        return matrix[None]
    values = _load_matrix(args.init, ((3, 3), (3,)), "--init")
    if values.shape == (3,):
        return values[None]
    orthogonality = float((values.T @ values - torch.eye(3, dtype=values.dtype)).abs().max())
    if orthogonality > 1e-3 or float(torch.det(values)) <= 0:
        raise CliError(
            f"--init {args.init}: for --warp rotation the 3x3 matrix must be a rotation matrix R "
            f"(R^T R = I, det R = +1; off by {orthogonality:.2g}), not a pixel matrix"
        )
    return Rotation(K if K is not None else torch.eye(3, dtype=values.dtype)).from_rotation_matrix(values[None])


def _status_names(codes: Tensor) -> list[str]:
    return [Status(int(code)).name for code in codes]


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _report(result: AlignmentResult, seconds: float, K: Tensor | None) -> dict[str, Any]:
    """The JSON document of a batch-1 result."""
    report: dict[str, Any] = {
        "matrix": result.matrix[0].double().cpu().tolist(),
        "params": result.params[0].double().cpu().tolist(),
        "converged": bool(result.converged[0]),
        "cost": _finite_or_none(float(result.cost[0])),
        "iterations": [int(n) for n in result.iterations[0]],
        "status": _status_names(result.status[0]),
        "overlap": float(result.overlap[0]),
        "seconds": seconds,
    }
    if isinstance(result.warp, Rotation):
        report["rotation"] = result.warp.rotation_matrix(result.params)[0].double().cpu().tolist()
        report["axis_angle"] = report["params"]
        report["K"] = K.double().cpu().tolist() if K is not None else None
    return report


def _format_matrix(matrix: Sequence[Sequence[float]], indent: str = "  ") -> str:
    return "\n".join(indent + " ".join(f"{value:13.6e}" for value in row) for row in matrix)


def _summary(args: argparse.Namespace, report: dict[str, Any], height: int, width: int) -> str:
    cost = "n/a" if report["cost"] is None else f"{report['cost']:.6g}"
    lines = [
        f"{args.warp} alignment of {args.reference} to {args.template} ({width}x{height} px, {args.pyramid} pyramid)",
        f"converged: {'yes' if report['converged'] else 'no'}   cost: {cost}   time: {report['seconds']:.3f} s",
        f"iterations per level (finest first): {' '.join(map(str, report['iterations']))}",
        f"status per level (finest first): {' '.join(name.lower() for name in report['status'])}",
        "matrix (template -> reference pixels):",
        _format_matrix(report["matrix"]),
    ]
    if "axis_angle" in report:
        lines.append("axis-angle (rad): " + " ".join(f"{value:.6g}" for value in report["axis_angle"]))
        lines.append("rotation R:")
        lines.append(_format_matrix(report["rotation"]))
    return "\n".join(lines)


def _pyramid(args: argparse.Namespace) -> torch.nn.Module:
    """The pyramid module of ``--pyramid``, ``--levels``, ``--weights`` and ``--normalize``."""
    if args.pyramid == "vgg16":
        if args.normalize:
            raise CliError("--normalize applies to --pyramid rgb and gray; VGG-16 features are used as they are")
        levels = None
        if args.levels is not None:
            levels = [int(item) if item.strip().isdigit() else item.strip() for item in args.levels.split(",")]
        weights = None if args.weights == "none" else args.weights
        if weights not in (None, "hed", "imagenet") and not Path(weights).is_file():
            raise CliError(f"--weights {args.weights}: expected hed, imagenet, none or an existing state-dict file")
        return VGG16Pyramid(levels=levels, weights=weights)
    count = 5
    if args.levels is not None:
        count = int(args.levels) if args.levels.strip().isdigit() else 0
        if count < 1:
            raise CliError(f"--levels {args.levels}: expected a number of levels >= 1 for --pyramid {args.pyramid}")
    if args.pyramid == "sift":
        if args.normalize:
            raise CliError("--normalize applies to --pyramid rgb and gray, not sift")
        return DenseSIFTPyramid(num_levels=count)
    return ImagePyramid(num_levels=count, mode=args.pyramid, normalize=args.normalize)


# -- subcommands ----------------------------------------------------------------------------------------------------
def run_align(args: argparse.Namespace) -> int:
    """The ``align`` subcommand: align, print a summary, optionally write JSON.

    Args:
        args: parsed options of the ``align`` subparser.

    Returns:
        Exit status 0.

    Raises:
        CliError, FileNotFoundError, ValueError: user errors, reported by :func:`main`.
    """
    device = _check_device(args.device)
    _check_writable(args.json, "--json")
    template = _load_image(args.template, "TEMPLATE")
    reference = _load_image(args.reference, "REFERENCE")
    if template.shape[-2:] != reference.shape[-2:]:
        (th, tw), (rh, rw) = template.shape[-2:], reference.shape[-2:]
        raise CliError(
            f"template and reference must have the same size, got {tw}x{th} ({args.template}) and "
            f"{rw}x{rh} ({args.reference})"
        )
    height, width = template.shape[-2:]
    K = _intrinsics(args, height, width)
    init = _initial_warp(args, K)

    pyramid = _pyramid(args)
    template, reference = template.to(device), reference.to(device)
    if init is not None:
        init = init.to(device=device, dtype=template.dtype)
    intrinsics = K.to(device=device, dtype=template.dtype) if K is not None else None

    def synchronize() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    synchronize()
    start = time.perf_counter()
    result = align(
        template,
        reference,
        warp=args.warp,
        pyramid=pyramid,
        init=init,
        K=intrinsics,
        max_size=args.max_size,
        iterations=args.iterations,
        damping=args.damping,
        robust=args.robust,
        detach=True,
    )
    synchronize()
    seconds = time.perf_counter() - start

    report = _report(result, seconds, K)
    print(_summary(args, report, height, width))
    if args.json is not None:
        try:
            Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        except OSError as error:
            raise CliError(f"--json {args.json}: cannot write: {error.strerror or error}") from None
    return 0


def run_basin(args: argparse.Namespace) -> int:
    """The ``basin`` subcommand: a basin study over every ordered pair of frames; returns exit status 0."""
    import torch.nn.functional as F
    from tqdm import tqdm

    from kornia_lk.evaluation.study import basin_study, study_pyramids

    if len(args.frames) < (1 if args.blur else 2):
        raise CliError("FRAMES: give at least two image files (or one with --blur)")
    names = [item.strip() for item in args.pyramids.split(",") if item.strip()]
    unknown = [name for name in names if name not in PYRAMID_NAMES]
    if not names or unknown:
        raise CliError(f"--pyramids {args.pyramids}: expected a comma-separated subset of {', '.join(PYRAMID_NAMES)}")
    weights = None if args.weights == "none" else args.weights
    size = (args.size, args.size)
    frames = {}
    for path in args.frames:
        image = _load_image(path, "FRAMES")
        frames[Path(path).stem] = F.interpolate(image, size=size, mode="bilinear", antialias=True).clamp(0, 1)
    if len(frames) < len(args.frames):
        raise CliError("FRAMES: two frames share a file name; give distinct files")
    pairs = _basin_pairs(frames, args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {args.out}: exists and is not a directory")
    warp = Rotation(intrinsics_from_fov(args.fov, *size))
    pyramids = study_pyramids(names, weights, crop=args.crop)
    total = len(pyramids) * len(pairs)
    bar = tqdm(total=total, desc="basins", unit="pair")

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
            settings={"size": args.size, "fov": args.fov, "blur": args.blur, "crop": args.crop},
            range=args.range,
            n=args.grid,
            iterations=args.iterations,
            threshold=args.threshold,
            stall=args.stall,
        )
    except KeyboardInterrupt:
        bar.close()
        print(f"interrupted: {out / 'basins.json'} holds the pairs finished so far", file=sys.stderr)
        return 130
    bar.n = total
    bar.close()
    _save_basin_figures(document, out)
    print(_basin_table(document))
    print(f"wrote {out / 'basins.json'}")
    return 0


def _basin_pairs(frames: dict[str, Tensor], args: argparse.Namespace) -> list[tuple[str, str]]:
    """The ordered (template, reference) pairs of a basin study; ``--blur`` adds the blurred copies to ``frames``."""
    from kornia_lk.evaluation.study import blurred_pairs

    if args.blur is not None:
        return blurred_pairs(frames, args.blur)
    return [(t, r) for t in frames for r in frames if args.pairs == "all" or t != r]


def _save_basin_figures(document: dict[str, Any], out: Path) -> None:
    """The study's figure: per pair, per level, one bar per method."""
    from kornia_lk.evaluation.study_report import plot_basin_study

    figure = plot_basin_study(document, out / "basins.png")
    import matplotlib.pyplot as plt

    plt.close(figure)


def _basin_table(document: dict[str, Any]) -> str:
    lines = []
    for pair, methods in document["pairs"].items():
        for method, record in methods.items():
            areas = " ".join(f"{entry['area']:.2f}" for entry in record["levels"])
            whole = record.get("whole", {}).get("area", float("nan"))
            lines.append(f"{pair:<40} {method:<6} levels (finest first): {areas}   whole: {whole:.2f}")
    return "\n".join(lines)


# -- entry point ----------------------------------------------------------------------------------------------------
def _error(message: str) -> int:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)
    return EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    """Run the command line.

    Args:
        argv: arguments without the program name (default: ``sys.argv[1:]``).

    Returns:
        Exit status: 0 on success, 2 on a user error (reported as one line on stderr).
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except CliError as error:
        return _error(str(error))
    except SystemExit as done:  # --help, --version
        return done.code if isinstance(done.code, int) else 0
    try:
        return args.handler(args)
    except (CliError, FileNotFoundError, ValueError) as error:
        return _error(str(error))


if __name__ == "__main__":
    sys.exit(main())
