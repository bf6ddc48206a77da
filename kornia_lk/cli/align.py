"""``kornia-lk align TEMPLATE REFERENCE``: align one image pair and print (``--json``: write) the result."""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from kornia_lk import align
from kornia_lk.cli.common import (
    CliError,
    add_command,
    add_intrinsics_options,
    check_device,
    check_distinct,
    check_image_output,
    check_writable,
    device_option,
    finite_or_none,
    int_at_least,
    intrinsics,
    max_size,
    positive_float,
    read_image,
    read_matrix,
    summary_stream,
    synchronize,
    weights_file,
    write_json,
)
from kornia_lk.cli.features import (
    add_channels_option,
    add_feature_options,
    channels_record,
    channels_summary,
    check_channels,
    make_pyramid,
    read_channels,
)
from kornia_lk.io import save_image
from kornia_lk.result import AlignmentResult
from kornia_lk.robust import ROBUST_NAMES
from kornia_lk.solver import Status
from kornia_lk.visualize import checkerboard, warp_to_template
from kornia_lk.warps import WARP_NAMES, Rotation

__all__ = ["add_parser", "run"]


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register the ``align`` subcommand on the ``kornia-lk`` subparsers."""
    parser = add_command(
        subparsers,
        "align",
        help="align a reference image to a template image",
        description=(
            "Align REFERENCE to TEMPLATE with coarse-to-fine inverse-compositional Lucas-Kanade and print the "
            "template -> reference pixel matrix (x_r ~ M x_t)."
        ),
    )
    parser.add_argument("template", metavar="TEMPLATE", help="template image file (RGB, any format Pillow reads)")
    parser.add_argument("reference", metavar="REFERENCE", help="reference image file, same size as the template")
    parser.add_argument("--warp", choices=WARP_NAMES, default="homography", help="warp model")
    add_feature_options(
        parser,
        "features: Gaussian image pyramid (rgb, gray), VGG-16 conv layers (vgg16) or dense SIFT (sift)",
    )
    add_channels_option(parser, "")
    parser.add_argument(
        "--init",
        metavar="FILE",
        help=(
            "initial warp: a 3x3 text matrix mapping template to reference pixels; for --warp rotation a 3x3 "
            "rotation matrix R or an axis-angle 3-vector (radians) instead (default: identity)"
        ),
    )
    add_intrinsics_options(parser, required=False, applies_to="--warp rotation")
    parser.add_argument("--robust", choices=ROBUST_NAMES, default="l2", help="robust loss for IRLS")
    parser.add_argument(
        "--max-size",
        metavar="N|HxW",
        type=max_size(8),
        help="align on downscaled images: N keeps the aspect with the longer side at most N pixels (never up), "
        "HxW resizes to exactly that; the result is in the input images' pixels (default: off)",
    )
    parser.add_argument("--iterations", metavar="N", type=int_at_least(0), default=50, help="iterations per level")
    parser.add_argument(
        "--damping",
        metavar="LAMBDA",
        type=positive_float,
        help="initial Levenberg-Marquardt lambda (default: plain Gauss-Newton)",
    )
    parser.add_argument(
        "--json",
        metavar="FILE",
        help="also write the result as JSON to FILE ('-': to standard output, the summary then going to stderr)",
    )
    parser.add_argument(
        "--warped", metavar="FILE", help="also write the reference warped into the template's frame (an image file)"
    )
    parser.add_argument(
        "--overlay",
        metavar="FILE",
        help="also write a checkerboard of the template and the warped reference (an image file)",
    )
    parser.add_argument("--device", type=device_option, default="cpu", help="'cpu', 'cuda' or 'cuda:N'")
    parser.set_defaults(handler=run)


def _intrinsics(args: argparse.Namespace, height: int, width: int) -> Tensor | None:
    """``K`` ``(3, 3)`` float64 for a rotation from ``--K`` or ``--fov``, else ``None``."""
    if args.warp != "rotation":
        if args.fov is not None or args.intrinsics is not None:
            raise CliError(f"--fov and --K only apply to --warp rotation, not --warp {args.warp}")
        return None
    if args.fov is None and args.intrinsics is None:
        raise CliError("--warp rotation needs intrinsics: pass --fov DEG or --K FILE")
    return intrinsics(args, (height, width))


def _initial_warp(args: argparse.Namespace, K: Tensor | None) -> Tensor | None:
    """``--init`` as ``(1, 3, 3)`` pixel matrices, or ``(1, 3)`` axis-angle for a rotation; ``None`` if absent."""
    if args.init is None:
        return None
    if args.warp != "rotation":
        matrix = read_matrix(args.init, ((3, 3),), "--init")
        # Singular as the Python API judges it: the determinant once the matrix is divided by its largest unitless
        # entry (the linear part and M[2, 2]; translations carry pixels), so a far translation is a warp.
        unitless = torch.cat([matrix[:2, :2].flatten(), matrix[2, 2:]]).abs().max()
        if float(unitless) == 0.0 or abs(float(torch.det(matrix / unitless))) < 1e-12:
            raise CliError(f"--init {args.init}: the matrix is singular (not an invertible warp)")
        if args.warp == "homography" and abs(float(matrix[2, 2])) < 1e-12:
            raise CliError(f"--init {args.init}: a homography needs a non-zero bottom-right entry")
        return matrix[None]
    values = read_matrix(args.init, ((3, 3), (3,)), "--init")
    if values.shape == (3,):
        return values[None]
    orthogonality = float((values.T @ values - torch.eye(3, dtype=values.dtype)).abs().max())
    if orthogonality > 1e-3 or float(torch.det(values)) <= 0:
        raise CliError(
            f"--init {args.init}: for --warp rotation the 3x3 matrix must be a rotation matrix R "
            f"(R^T R = I, det R = +1; off by {orthogonality:.2g}), not a pixel matrix"
        )
    return Rotation(K if K is not None else torch.eye(3, dtype=values.dtype)).from_rotation_matrix(values[None])


def _report(result: AlignmentResult, seconds: float, K: Tensor | None) -> dict[str, Any]:
    """The JSON document of a batch-1 result."""
    report: dict[str, Any] = {
        "matrix": result.matrix[0].double().cpu().tolist(),
        "params": result.params[0].double().cpu().tolist(),
        "converged": bool(result.converged[0]),
        "final_status": Status(int(result.final_status[0])).name,
        "cost": finite_or_none(float(result.cost[0])),
        "iterations": [int(n) for n in result.iterations[0]],
        "status": [Status(int(code)).name for code in result.status[0]],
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
        *([channels_summary(report["channels"])] if "channels" in report else []),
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


def run(args: argparse.Namespace) -> int:
    """The ``align`` subcommand: align, print a summary, optionally write JSON.

    Args:
        args: parsed options of the ``align`` subparser.

    Returns:
        Exit status 0 (non-convergence is reported, not an error).

    Raises:
        CliError, FileNotFoundError, ValueError: user errors, reported by :func:`kornia_lk.cli.main`.
    """
    inputs = [("TEMPLATE", args.template), ("REFERENCE", args.reference), ("--init", args.init)]
    inputs += [("--K", args.intrinsics), ("--weights", weights_file(args.weights)), ("--channels", args.channels)]
    outputs = [("--json", args.json), ("--warped", args.warped), ("--overlay", args.overlay)]
    check_distinct(inputs, outputs)
    check_writable(args.json, "--json")
    for name, path in outputs[1:]:
        if path is not None:
            check_image_output(path, name)
    device = check_device(args.device)
    selection = read_channels(args.channels)
    template = read_image(args.template, "TEMPLATE")
    reference = read_image(args.reference, "REFERENCE")
    if template.shape[-2:] != reference.shape[-2:]:
        (th, tw), (rh, rw) = template.shape[-2:], reference.shape[-2:]
        raise CliError(
            f"template and reference must have the same size, got {tw}x{th} ({args.template}) and "
            f"{rw}x{rh} ({args.reference})"
        )
    height, width = template.shape[-2:]
    K = _intrinsics(args, height, width)
    init = _initial_warp(args, K)

    pyramid = make_pyramid(args)
    if selection is not None:
        check_channels(pyramid, selection, args.channels)  # a mismatch is an error before the alignment
    template, reference = template.to(device), reference.to(device)
    if init is not None:
        init = init.to(device=device, dtype=template.dtype)
    K_device = K.to(device=device, dtype=template.dtype) if K is not None else None

    synchronize(device)
    start = time.perf_counter()
    result = align(
        template,
        reference,
        warp=args.warp,
        pyramid=pyramid,
        init=init,
        K=K_device,
        max_size=args.max_size,
        iterations=args.iterations,
        damping=args.damping,
        robust=args.robust,
        channels=selection,
        detach=True,
    )
    synchronize(device)
    seconds = time.perf_counter() - start

    report = _report(result, seconds, K)
    if selection is not None:
        report["channels"] = channels_record(args.channels, selection)
    print(_summary(args, report, height, width), file=summary_stream(args.json))
    write_json(args.json, report, "--json")
    if args.warped or args.overlay:
        warped = warp_to_template(reference, result.matrix, (height, width))
        if args.warped:
            save_image(args.warped, warped[:1].cpu())
        if args.overlay:
            save_image(args.overlay, checkerboard(template[:1], warped[:1], tile=max(8, min(height, width) // 8)).cpu())
    return 0
