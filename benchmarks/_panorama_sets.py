"""The photo sets of ``benchmarks/bench_panoramas.py``: which files make a set, how they are loaded and downscaled,
how OpenCV gets them, and how a panorama of frames of one size or of different sizes is rendered.

A set's frames are a list of ``(1, 3, H_i, W_i)`` tensors in ``[0, 1]``. Frames of one size are downscaled as
before (:func:`~kornia_lk.pyramids.fit_size` of their size); frames of different sizes (openstitching ``budapest``:
1142x806, 1140x808 and 1143x806, width x height; ``exposure_error``: 2048x1536 and 1536x2048) are all downscaled by
one factor, the one that brings the longest side of the set to ``max_size`` (the rule of :mod:`kornia_lk.sizes`),
so that every frame keeps the same focal length in pixels (each side rounded to the nearest pixel: under 0.15% at
480 pixels). The tracker then takes them on the canvas of :func:`~kornia_lk.mosaic.canvas_size`, as
``kornia-lk mosaic`` does.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import DATA_ROOT
from torch import Tensor

from kornia_lk.io import load_image, save_image
from kornia_lk.mosaic import Panorama, canvas_size, render_frames, render_panorama
from kornia_lk.mosaic.checks import Extent
from kornia_lk.pyramids import fit_size, resize_images
from kornia_lk.sizes import scaled_size

__all__ = [
    "GROUPS",
    "HELD_OUT",
    "MIXED",
    "SETS",
    "frame_canvas",
    "group",
    "load_set",
    "pairwise_degrees",
    "render",
    "seam_figures",
    "set_size",
    "to_bgr",
]

#: ``name: (folder under panoramas, file pattern)``, in the order of the report.
SETS = {
    "halfdome": ("adobe_lowres/halfdome", "halfdome-*.png"),
    "goldengate": ("adobe_lowres/goldengate", "goldengate-*.png"),
    "weir": ("openstitching", "weir_*.jpg"),
    "river": ("vlfeat", "river*.jpg"),
    "roofs": ("vlfeat", "roofs*.jpg"),
    "budapest": ("openstitching", "budapest*.jpg"),
    "exposure_error": ("openstitching", "exposure_error_*.jpg"),
}

#: The set the search was not tuned on.
HELD_OUT = "goldengate"
#: The sets of frames of different sizes, measured after the tracker's settings were fixed.
MIXED = ("budapest", "exposure_error")
#: The report's tables: ``group: title``, in order.
GROUPS = {
    "tuned": "Sets the search was tuned on",
    "held": f"Held back: {HELD_OUT}",
    "mixed": f"Frames of different sizes, nothing tuned on them: {', '.join(MIXED)}",
}


def group(name: str) -> str:
    """The table of :data:`GROUPS` a set's rows go to."""
    return "held" if name == HELD_OUT else "mixed" if name in MIXED else "tuned"


def load_set(name: str, max_size: int) -> tuple[list[Path], list[Tensor]]:
    """The files of a set and its frames, each ``(1, 3, H_i, W_i)`` in ``[0, 1]``, the longer side at most
    ``max_size`` (one downscaling factor for the whole set)."""
    folder, pattern = SETS[name]
    paths = sorted((DATA_ROOT / "panoramas" / folder).glob(pattern))
    images = [load_image(path) for path in paths]
    sizes = {tuple(image.shape[-2:]) for image in images}
    if len(sizes) == 1:
        size = fit_size(*images[0].shape[-2:], max_size)
        sized = [size] * len(images)
    else:
        scale = min(1.0, max_size / max(max(h, w) for h, w in sizes))
        sized = [scaled_size(tuple(image.shape[-2:]), (scale, scale)) for image in images]
    frames = [
        resize_images(image, size).clamp(0, 1) if size != tuple(image.shape[-2:]) else image
        for image, size in zip(images, sized, strict=True)
    ]
    return paths, frames


def frame_canvas(frames: list[Tensor]) -> tuple[int, int] | None:
    """The tracker's canvas ``(H, W)`` for frames of different sizes, ``None`` when they all have one size."""
    sizes = [(int(frame.shape[-2]), int(frame.shape[-1])) for frame in frames]
    return canvas_size(sizes) if len(set(sizes)) > 1 else None


def set_size(frames: list[Tensor]) -> str:
    """``WxH`` of the frames, or every distinct size in order, ``/``-separated, for frames of different sizes."""
    sizes = list(dict.fromkeys(f"{frame.shape[-1]}x{frame.shape[-2]}" for frame in frames))
    return " / ".join(sizes)


def to_bgr(frames: list[Tensor]) -> list[np.ndarray]:
    """The frames as OpenCV takes them: ``(H, W, 3)`` uint8 BGR."""
    return [
        np.ascontiguousarray((frame[0].permute(1, 2, 0).numpy()[..., ::-1] * 255.0).round().astype(np.uint8))
        for frame in frames
    ]


def render(
    frames: list[Tensor],
    rotations: Tensor,
    K: Tensor,
    canvas: tuple[int, int] | None,
    size: tuple[int, int] | None = None,
    extent: Extent | None = None,
    **options: Any,
) -> Panorama:
    """The panorama of ``frames`` (one list entry per frame) at ``rotations`` ``(N, 3, 3)``: ``render_panorama`` for
    frames of one size (``canvas`` ``None``), :func:`~kornia_lk.mosaic.render_frames` on ``canvas`` otherwise;
    ``options`` are their ``exposure``, ``blend`` and so on."""
    rotations = rotations.to(frames[0])
    with torch.no_grad():
        if canvas is None:
            return render_panorama(torch.cat(frames), rotations, K.to(frames[0]), size, extent, **options)
        return render_frames(frames, rotations, K.to(frames[0]), canvas, size, extent, **options)


def seam_figures(
    frames: list[Tensor], rotations: Tensor, K: Tensor, canvas: tuple[int, int] | None, out: Path, stem: str
) -> dict[str, Any]:
    """Exposure gains and overlaps of tracked ``frames`` (``--seams``): the gains, and for every pair of frames
    overlapping by at least 100 panorama pixels the mean absolute difference of the two (channels averaged) over
    that overlap without and with the gains. Writes ``<stem>_gain_multiband.png`` and, per pair of consecutive
    frames, ``<stem>_overlay_<i>_<j>.png`` (the first frame red, the second cyan, over their overlap only)."""
    base = render(frames, rotations, K, canvas)
    start = time.perf_counter()
    blended = render(frames, rotations, K, canvas, base.size, base.extent, exposure="gain", blend="multiband")
    seconds = time.perf_counter() - start
    save_image(out / f"{stem}_gain_multiband.png", blended.image)
    assert blended.gains is not None
    gains = blended.gains[:, 0]
    alone = [render([f], rotations[k : k + 1], K, canvas, base.size, base.extent) for k, f in enumerate(frames)]
    pairs = []
    for a, first in enumerate(alone):
        for b in range(a + 1, len(alone)):
            both = (first.weight[0] > 0) & (alone[b].weight[0] > 0)
            if int(both.sum()) < 100:
                continue
            one, two = first.image.mean(0), alone[b].image.mean(0)
            plain = float((one - two)[both].abs().mean())
            fixed = float((one * gains[a] - two * gains[b])[both].abs().mean())
            pairs.append({"pair": [a, b], "pixels": int(both.sum()), "none": plain, "gain": fixed})
            if b == a + 1:
                overlay = torch.stack([one, two, two]) * both
                save_image(out / f"{stem}_overlay_{a}_{b}.png", overlay.clamp(0, 1))
    return {"gains": gains.tolist(), "pairs": pairs, "gain_multiband_seconds": seconds}


def pairwise_degrees(ours: dict[int, np.ndarray], theirs: dict[int, np.ndarray]) -> tuple[float, float]:
    """Mean and largest angle (degrees) between the relative rotations of every pair of frames in both."""
    common = sorted(set(ours) & set(theirs))
    angles = []
    for a, i in enumerate(common):
        for j in common[a + 1 :]:
            error = (ours[i].T @ ours[j]).T @ (theirs[i].T @ theirs[j])
            angles.append(np.degrees(np.arccos(np.clip((np.trace(error) - 1.0) / 2.0, -1.0, 1.0))))
    return (float(np.mean(angles)), float(np.max(angles))) if angles else (float("nan"), float("nan"))
