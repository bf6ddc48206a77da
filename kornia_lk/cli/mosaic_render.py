"""The panorama stage of ``kornia-lk mosaic``: the tracked frames (or the keyframes) composited onto the sphere at
the size the options ask for, and the output images written."""

from __future__ import annotations

import argparse
import math

import torch
from torch import Tensor

from kornia_lk.cli.common import CliError
from kornia_lk.cli.mosaic_poses import MosaicRun
from kornia_lk.io import save_image
from kornia_lk.mosaic import Panorama, RotationTracker, render_panorama
from kornia_lk.mosaic.canvas import render_frames
from kornia_lk.mosaic.projection import footprint_extent

__all__ = ["MAX_PANORAMA_PIXELS", "panorama_size_for_width", "render_tracked", "save_output"]

#: Largest panorama the command composites: compositing takes about 150 bytes a pixel (rays, sums, weights and the
#: projected frames), so about 5 GB at this size (8192 x 4096 pixels).
MAX_PANORAMA_PIXELS = 1 << 25


def panorama_size_for_width(width: int, rotations: Tensor, K: Tensor, size: tuple[int, int]) -> tuple[int, int]:
    """``(height, width)`` of a panorama ``width`` pixels wide at the aspect of the frames' angular extent; a user
    error when that is more than :data:`MAX_PANORAMA_PIXELS` pixels."""
    lon0, lon1, lat0, lat1 = footprint_extent(rotations, K, size)
    aspect = float(lat1 - lat0) / max(float(lon1 - lon0), 1e-9)
    height = max(2, round(width * aspect))
    if height * width > MAX_PANORAMA_PIXELS:
        widest = math.isqrt(int(MAX_PANORAMA_PIXELS / max(aspect, 1e-9)))
        advice = (
            f"give a --pano-width of at most {widest}"
            if widest >= 16
            else f"the frames' footprint is too narrow for any width (height/width {aspect:.3g})"
        )
        raise CliError(
            f"--pano-width {width}: the panorama would be {width}x{height} pixels, more than the "
            f"{MAX_PANORAMA_PIXELS} this command composites (about 150 bytes a pixel); {advice}"
        )
    return height, width


def render_tracked(
    args: argparse.Namespace, tracker: RotationTracker, K: Tensor, run: MosaicRun, canvas: tuple[int, int] | None
) -> Panorama | None:
    """Composite the tracked frames (or the keyframes) onto the sphere; ``None`` when no frame was tracked."""
    device = args.device
    if args.keyframes_only:
        images = [keyframe.frame for keyframe in tracker.keyframes]
        rotations = [keyframe.rotation for keyframe in tracker.keyframes]
    else:
        chosen = [i for i, record in enumerate(run.records) if record["tracked"]]
        images = [run.images[i] for i in chosen]
        rotations = [torch.tensor(run.records[i]["rotation"], dtype=torch.float64) for i in chosen]
    if not images:
        return None
    if canvas is not None:
        rotation = torch.stack([r.to(device=device, dtype=images[0].dtype) for r in rotations])
        size = None
        if args.pano_width is not None:
            size = panorama_size_for_width(args.pano_width, rotation, K.to(rotation), canvas)
        with torch.no_grad():
            frames, K_frames = [image.to(device) for image in images], K.to(rotation)
            return render_frames(frames, rotation, K_frames, canvas, size, exposure=args.exposure, blend=args.blend)
    stack = torch.cat([image.to(device) for image in images])
    rotation = torch.stack([r.to(device=device, dtype=stack.dtype) for r in rotations])
    size = None
    if args.pano_width is not None:
        size = panorama_size_for_width(args.pano_width, rotation, K.to(stack), tuple(stack.shape[-2:]))
    with torch.no_grad():
        K_stack = K.to(device=device, dtype=stack.dtype)
        return render_panorama(stack, rotation, K_stack, size=size, exposure=args.exposure, blend=args.blend)


def save_output(path: str, image: Tensor, option: str) -> None:
    """Write an output image (atomically), a user error naming ``option`` where that fails."""
    try:
        save_image(path, image)
    except OSError as error:
        raise CliError(f"{option} {path}: cannot write: {error.strerror or error}") from None
