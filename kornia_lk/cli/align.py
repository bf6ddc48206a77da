"""``kornia-lk align TEMPLATE REFERENCE``: align one image pair and print (``--json``: write) the result."""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from kornia_lk import __version__, align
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
    DEFAULT_WEIGHTS,
    add_channels_option,
    add_feature_options,
    channels_record,
    channels_summary,
    check_channels,
    make_pyramid,
    read_channels,
)
from kornia_lk.cli.inputs import region, rotation_intrinsics
from kornia_lk.io import save_image
from kornia_lk.pyramids import VGG16_LEVEL_NAMES
from kornia_lk.result import AlignmentResult
from kornia_lk.robust import ROBUST_NAMES
from kornia_lk.roi import check_roi, used_region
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
    parser.add_argument(
        "reference",
        metavar="REFERENCE",
        help="reference image file, any size (the template, or its --roi, is found inside it)",
    )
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
    parser.add_argument(
        "--roi",
        metavar="X,Y,W,H",
        type=region,
        help="align only this region of the template (first column, first row, width, height in template pixels); "
        "the matrix still maps full template pixels to reference pixels (default: the whole template)",
    )
    parser.add_argument(
        "--mask",
        metavar="FILE",
        help="template mask: an image of the template's size, nonzero = use the pixel, zero = ignore it (moving "
        "objects, overlays); use a lossless format such as PNG (default: every pixel)",
    )
    parser.add_argument("--robust", choices=ROBUST_NAMES, default="l2", help="robust loss for IRLS")
    parser.add_argument(
        "--max-size",
        metavar="N|HxW",
        type=max_size(8),
        help="align on downscaled images: N keeps the aspect with the longer side at most N pixels (never up), "
        "HxW resizes to exactly that; the result is in the input images' pixels (default: off)",
    )
    parser.add_argument(
        "--iterations",
        metavar="N",
        type=int_at_least(0),
        default=None,
        help="iterations per level (default: 50 per level; homography and affine warps skip VGG-16's relu1_1)",
    )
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


def _mask(args: argparse.Namespace, height: int, width: int) -> Tensor | None:
    """``--mask`` as a ``(1, 1, H, W)`` bool tensor (nonzero in any channel = use), checked against the template's
    size and, with ``--roi``, for a pixel to use inside the region."""
    if args.mask is None:
        return None
    image = read_image(args.mask, "--mask")
    if tuple(image.shape[-2:]) != (height, width):
        raise CliError(
            f"--mask {args.mask}: the mask is {image.shape[-1]}x{image.shape[-2]} px but the template "
            f"{args.template} is {width}x{height} px: a mask must have the template's size"
        )
    mask = image.amax(dim=1, keepdim=True) > 0
    used = used_region(image, mask.to(image.dtype), args.roi)
    if not bool(used.any()):
        where = f" inside --roi {','.join(map(str, args.roi))}" if args.roi is not None else ""
        raise CliError(f"--mask {args.mask}: no pixel to align{where} (the mask is zero everywhere)")
    return mask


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
    quality = getattr(result, "quality", None)
    if quality is not None:
        report["quality"] = finite_or_none(float(quality[0]))
    if isinstance(result.warp, Rotation):
        report["rotation"] = result.warp.rotation_matrix(result.params)[0].double().cpu().tolist()
        report["axis_angle"] = report["params"]
        report["K"] = K.double().cpu().tolist() if K is not None else None
    return report


def _json_value(value: Any) -> Any:
    """An option's value as JSON: devices and paths as text, tuples as lists."""
    if isinstance(value, (tuple, list)):
        return [_json_value(item) for item in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def _provenance(
    args: argparse.Namespace, sizes: dict[str, tuple[int, int]], mask: Tensor | None, pyramid: torch.nn.Module
) -> dict[str, Any]:
    """What was run: the library version, the inputs and their sizes, the warp, the pyramid (its levels, weights,
    normalisation and precision as built) and every option as parsed."""
    options = {key: _json_value(value) for key, value in sorted(vars(args).items()) if key not in ("handler",)}
    vgg = args.pyramid == "vgg16"
    if vgg:
        levels: Any = [VGG16_LEVEL_NAMES[index] for index in pyramid.levels]
    else:  # a torchvision backbone names its levels; the image pyramids count them
        levels = getattr(pyramid, "names", None) or getattr(pyramid, "num_levels", None)
    return {
        "version": __version__,
        "inputs": {
            "template": args.template,
            "reference": args.reference,
            "init": args.init,
            "mask": args.mask,
            "K": args.intrinsics,
            "channels": args.channels,
        },
        "sizes": {name: {"height": height, "width": width} for name, (height, width) in sizes.items()},
        "roi": list(args.roi) if args.roi is not None else None,
        "mask_fraction": float(mask.float().mean()) if mask is not None else None,
        "warp": args.warp,
        "pyramid": {
            "name": args.pyramid,
            "levels": levels,
            "weights": (args.weights or DEFAULT_WEIGHTS) if vgg else getattr(pyramid, "weights_name", None),
            "normalize": args.normalize,
            "precision": getattr(pyramid, "precision", None),
        },
        "options": options,
    }


def _format_matrix(matrix: Sequence[Sequence[float]], indent: str = "  ") -> str:
    return "\n".join(indent + " ".join(f"{value:13.6e}" for value in row) for row in matrix)


def _summary(args: argparse.Namespace, report: dict[str, Any]) -> str:
    sizes = report["sizes"]
    template, reference = sizes["template"], sizes["reference"]
    size = f"{template['width']}x{template['height']} px"
    if template != reference:
        size = f"template {size}, reference {reference['width']}x{reference['height']} px"
    region = f" (region {','.join(map(str, report['roi']))} of the template)" if report["roi"] is not None else ""
    mask = f", mask {args.mask}" if args.mask is not None else ""
    cost = "n/a" if report["cost"] is None else f"{report['cost']:.6g}"
    quality = "" if report.get("quality") is None else f"   quality: {report['quality']:.3f}"
    converged = "yes" if report["converged"] else "no"
    lines = [
        f"{args.warp} alignment of {args.reference} to {args.template}{region} ({size}, {args.pyramid} pyramid{mask})",
        *([channels_summary(report["channels"])] if "channels" in report else []),
        f"converged: {converged}   cost: {cost}{quality}   time: {report['seconds']:.3f} s",
        f"final status: {report['final_status']}",
        f"iterations per level (finest first): {' '.join(map(str, report['iterations']))}",
        f"status per level (finest first): {' '.join(report['status'])}",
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

    Every input is read and checked (files, sizes, ``--roi``, ``--mask``, ``--init``, intrinsics, channels) and
    every output checked writable before the pyramid is built and the alignment runs.

    Args:
        args: parsed options of the ``align`` subparser.

    Returns:
        Exit status 0 (non-convergence is reported, not an error).

    Raises:
        CliError, FileNotFoundError, ValueError: user errors, reported by :func:`kornia_lk.cli.main`.
    """
    inputs = [("TEMPLATE", args.template), ("REFERENCE", args.reference), ("--init", args.init)]
    inputs += [("--K", args.intrinsics), ("--weights", weights_file(args.weights)), ("--channels", args.channels)]
    inputs += [("--mask", args.mask)]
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
    height, width = template.shape[-2:]
    if args.roi is not None:
        try:
            check_roi(args.roi, (height, width), name="--roi")
        except ValueError as error:
            raise CliError(f"{error} ({args.template})") from None
    mask = _mask(args, height, width)
    K = rotation_intrinsics(args, (height, width))
    init = _initial_warp(args, K)
    sizes = {"template": (height, width), "reference": tuple(reference.shape[-2:])}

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
        mask=None if mask is None else mask.to(device),
        roi=args.roi,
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
    report |= _provenance(args, sizes, mask, pyramid)
    print(_summary(args, report), file=summary_stream(args.json))
    write_json(args.json, report, "--json")
    if args.warped or args.overlay:
        warped = warp_to_template(reference, result.matrix, (height, width))
        if args.warped:
            save_image(args.warped, warped[:1].cpu())
        if args.overlay:
            save_image(args.overlay, checkerboard(template[:1], warped[:1], tile=max(8, min(height, width) // 8)).cpu())
    return 0
