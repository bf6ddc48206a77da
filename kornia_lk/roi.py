"""A region of interest of the template: its crop, and the crop's offset composed into the matrices.

A region ``roi = (x, y, w, h)`` (integers, template pixels: first column, first row, width, height) is aligned
inside the whole reference with ``align(..., roi=roi)`` or ``LucasKanade(...)(template, reference, roi=roi)``: the
crop's pyramid is computed and its levels are placed in the full template's pixels (:func:`region_levels`), so the
result's matrix maps **full template pixels** to reference pixels, for every warp. ``init`` and the ``mask`` are
given on the full template too.

:func:`crop_region` is the building block for doing it by hand: the crop and ``full_from_crop``, the translation
``x_full = O x_crop``. A matrix estimated on the crop, ``M_crop`` (crop pixels -> reference), is ``M_full O``, so
``M_full = M_crop O^-1`` and a starting warp for the crop is ``init_full O``. That composition keeps translations,
affine warps and homographies in their model; a rotation ``K R K^-1`` does not stay one with a single ``K`` (the
crop's intrinsics are ``O^-1 K``, the reference's ``K``), which is why ``roi=`` works in the full template's pixels
instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from numbers import Integral

import torch
from torch import Tensor

from kornia_lk.pyramids.base import PyramidLevel

__all__ = ["check_roi", "crop_region", "region_levels", "used_region"]

Region = tuple[int, int, int, int]


def check_roi(roi: object, size: tuple[int, int], name: str = "roi") -> Region | None:
    """``None``, or a region ``(x, y, w, h)`` of ints with ``w, h >= 2`` inside an image of ``size = (H, W)``;
    a ``ValueError`` naming ``name`` otherwise.

    Example:
        >>> check_roi((8, 4, 32, 24), (48, 64))
        (8, 4, 32, 24)
        >>> check_roi((40, 4, 32, 24), (48, 64))
        Traceback (most recent call last):
        ...
        ValueError: roi (40, 4, 32, 24) = (x, y, w, h) must lie inside the 64x48 template: x + w = 72 > 64
    """
    if roi is None:
        return None
    if (
        isinstance(roi, (str, bytes))
        or not isinstance(roi, Sequence)
        or len(roi) != 4
        or not all(isinstance(v, Integral) and not isinstance(v, bool) for v in roi)
    ):
        raise ValueError(f"{name} must be (x, y, w, h): 4 ints in template pixels, got {roi!r}")
    x, y, w, h = (int(v) for v in roi)
    height, width = size
    where = f"{name} {(x, y, w, h)} = (x, y, w, h) must lie inside the {width}x{height} template"
    if w < 2 or h < 2:
        raise ValueError(f"{name} {(x, y, w, h)} = (x, y, w, h) must be at least 2x2 pixels")
    if x < 0 or y < 0:
        raise ValueError(f"{where}: x and y must be >= 0")
    if x + w > width:
        raise ValueError(f"{where}: x + w = {x + w} > {width}")
    if y + h > height:
        raise ValueError(f"{where}: y + h = {y + h} > {height}")
    return x, y, w, h


def crop_region(image: Tensor, roi: Sequence[int]) -> tuple[Tensor, Tensor]:
    """The region ``roi = (x, y, w, h)`` of images and the map from its pixels to theirs.

    Args:
        image: ``(B, C, H, W)`` images (any dtype).
        roi: ``(x, y, w, h)`` ints: first column, first row, width and height (at least 2 each), inside the image.

    Returns:
        ``crop`` ``(B, C, h, w)`` (a view of ``image``) and ``full_from_crop`` ``(3, 3)`` (``image``'s device, its
        dtype if floating, else float32): ``x_full = full_from_crop @ x_crop``, a translation by ``(x, y)``.

    Example:
        >>> image = torch.arange(48.0).view(1, 1, 6, 8)
        >>> crop, full_from_crop = crop_region(image, (2, 1, 3, 2))
        >>> crop[0, 0].tolist(), full_from_crop[:2, 2].tolist()
        ([[10.0, 11.0, 12.0], [18.0, 19.0, 20.0]], [2.0, 1.0])
    """
    if not isinstance(image, Tensor) or image.ndim != 4:
        shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
        raise ValueError(f"image must be a (B, C, H, W) tensor, got {shape}")
    x, y, w, h = check_roi(roi, tuple(image.shape[-2:]))
    dtype = image.dtype if image.is_floating_point() else torch.float32
    full_from_crop = torch.eye(3, device=image.device, dtype=dtype)
    full_from_crop[0, 2], full_from_crop[1, 2] = float(x), float(y)
    return image[..., y : y + h, x : x + w], full_from_crop


def region_levels(levels: Sequence[PyramidLevel], roi: Sequence[int]) -> list[PyramidLevel]:
    """Levels of a crop's pyramid placed in the full image's pixels: each offset moves by the crop's ``(x, y)``.

    Alignment of such template levels gives matrices from full template pixels to reference pixels (and takes
    ``init`` and a mask in them).

    Example:
        >>> level = PyramidLevel(torch.zeros(1, 1, 8, 8), stride=2.0, offset=0.5)
        >>> region_levels([level], (10, 4, 16, 16))[0].offset
        (10.5, 4.5)
    """
    x, y = int(roi[0]), int(roi[1])
    return [
        PyramidLevel(level.features, level.stride, (level.offset[0] + x, level.offset[1] + y), level.name)
        for level in levels
    ]


def used_region(template: Tensor, mask: Tensor | None, roi: Sequence[int] | None) -> Tensor | None:
    """The weights ``(B|1, 1, H, W)`` of the template pixels an alignment uses: the ``mask`` (float weights) times
    1 inside ``roi`` and 0 outside it; ``None`` where neither is given.

    Example:
        >>> used_region(torch.zeros(1, 3, 4, 6), None, (1, 1, 2, 2))[0, 0].sum().item()
        4.0
    """
    if roi is None:
        return mask
    x, y, w, h = (int(v) for v in roi)
    dtype = template.dtype if template.is_floating_point() else torch.float32
    inside = torch.zeros(1, 1, *template.shape[-2:], device=template.device, dtype=dtype)
    inside[..., y : y + h, x : x + w] = 1.0
    return inside if mask is None else mask * inside
