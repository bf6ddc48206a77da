"""Pre-warping: resample the reference through the starting warp, align what is left, compose.

CNN features are not equivariant to rotation, scale or shear: the features of a view that a homography distorts
are not the distorted features of the other view, so Lucas-Kanade on them pulls toward a wrong warp, most on the
coarse levels. Resampling the reference image into the template's frame through the starting warp ``M0`` first
(``R'(x) = R(M0 x)``) leaves only the small correction ``M'`` to the features, where they hardly change; the
result is ``M0 M'``. Pixels of ``R'`` that fall outside the reference continue its border for the pyramid, and the
level pixels centred on them are ignored by the solver (NaN features).

The reference may have any size: ``R'`` has the template's (or its region's) size and pixels, so what is left to
align is a pair of one size. For a region ``roi`` the LK layer passes ``M0 O`` (``O`` the region's offset,
:func:`~kornia_lk.roi.crop_region`), so ``R'`` covers the region and ``M'`` stays in the full template's pixels.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.checks import all_finite
from kornia_lk.geometry import map_pixel_grid
from kornia_lk.pyramids.base import PyramidLevel
from kornia_lk.result import AlignmentResult
from kornia_lk.warps import Translation, Warp

__all__ = ["compose_result", "mask_levels", "prewarped_levels", "resample_reference", "uses_prewarp"]


def uses_prewarp(prewarp: bool | None, warp: Warp, init: Tensor | None, reference_batch: int) -> bool:
    """Whether an alignment of images pre-warps: ``prewarp`` if given; automatically (``None``) when there is an
    ``init``, one reference per start (many starts against one reference keep sharing its pyramid) and a warp
    other than a translation (to which the features are equivariant already)."""
    if init is None or prewarp is False:
        return False
    if prewarp:
        return True
    starts = init.shape[0] if init.ndim in (2, 3) else 1
    return not isinstance(warp, Translation) and not (reference_batch == 1 and starts > 1)


def resample_reference(reference: Tensor, matrix: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """The reference seen through ``matrix``: ``R'(x) = R(matrix x)`` on an image of ``size``, and where it is seen.

    Bilinear, pixel centres at integers. Outside the reference (or next to its NaN pixels) ``R'`` continues the
    nearest border pixel, so that a CNN sees no artificial edge there; ``valid`` says which pixels are real.

    Shape:
        - reference: ``(B|1, C, H, W)``, any size; matrix: ``(B, 3, 3)`` template -> reference pixels.
        - Output: ``(B, C, h, w)`` images and ``(B, 1, h, w)`` bool validity, ``size = (h, w)`` (the template's).

    Example:
        >>> reference = torch.arange(12.0).view(1, 1, 3, 4)
        >>> shift = torch.tensor([[[1.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> image, valid = resample_reference(reference, shift, (3, 4))
        >>> image[0, 0].round(decimals=3).tolist(), valid[0, 0, 0].tolist()
        ([[1.0, 2.0, 3.0, 3.0], [5.0, 6.0, 7.0, 7.0], [9.0, 10.0, 11.0, 11.0]], [True, True, True, False])
    """
    batch = matrix.shape[0]
    source = reference.expand(batch, -1, -1, -1) if reference.shape[0] == 1 else reference
    height, width = size
    rows, cols = source.shape[-2:]
    # Template pixels -> reference pixels.
    x, y, ahead = map_pixel_grid(matrix.to(device=source.device, dtype=source.dtype), height, width, min_depth=1e-12)
    # Every bilinear neighbour lies inside the image, up to a rounding of the map (1e-4 pixels).
    inside = ahead & (x > -1e-4) & (x < cols - 1 + 1e-4) & (y > -1e-4) & (y < rows - 1 + 1e-4)
    grid = torch.stack([x * (2.0 / max(cols - 1, 1)) - 1.0, y * (2.0 / max(rows - 1, 1)) - 1.0], dim=-1)
    grid = torch.nan_to_num_(grid, nan=0.0, posinf=2.0, neginf=-2.0).view(batch, height, width, 2)
    complete = all_finite(reference)
    if not complete:  # the validity is sampled with the values: a pixel next to a NaN is not seen
        finite = torch.isfinite(source).all(dim=1, keepdim=True)
        source = torch.cat([torch.where(finite, source, torch.zeros_like(source)), finite.to(source.dtype)], dim=1)
    values = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
    valid = inside.view(batch, 1, height, width)
    if not complete:
        values, support = values[:, :-1], values[:, -1:]
        valid = valid & (support > 1.0 - 1e-4)
    return values, valid


def mask_levels(levels: list[PyramidLevel], valid: Tensor) -> list[PyramidLevel]:
    """Levels whose features are NaN (ignored by the solver) at level pixels whose centre lies on an invalid input
    pixel (``valid`` sampled at the nearest input pixel of ``x = stride * u + offset``).

    Shape:
        - valid: ``(B, 1, H, W)`` bool, input pixels.
    """
    height, width = valid.shape[-2:]
    masked = []
    for level in levels:
        rows, cols = level.features.shape[-2:]
        xs = torch.arange(cols, device=valid.device) * level.stride[0] + level.offset[0]
        ys = torch.arange(rows, device=valid.device) * level.stride[1] + level.offset[1]
        xs = xs.round().long().clamp(0, width - 1)
        ys = ys.round().long().clamp(0, height - 1)
        inside = valid[:, :, ys][..., xs]  # (B, 1, rows, cols)
        nan = torch.full_like(level.features, float("nan"))
        masked.append(level.with_features(torch.where(inside, level.features, nan)))
    return masked


def prewarped_levels(
    levels_of: Callable[[Tensor], list[PyramidLevel]], reference: Tensor, matrix: Tensor, size: tuple[int, int]
) -> list[PyramidLevel]:
    """The levels of the reference seen through ``matrix`` (:func:`resample_reference`), computed by ``levels_of``
    (e.g. :meth:`kornia_lk.LucasKanade.levels`), NaN where the resampled pixels lie outside it (:func:`mask_levels`).

    Shape:
        - reference: ``(B|1, C, H, W)``; matrix: ``(B, 3, 3)`` template -> reference pixels; ``size = (h, w)``.
    """
    moved, valid = resample_reference(reference, matrix, size)
    return mask_levels(levels_of(moved), valid)


def compose_result(result: AlignmentResult, start: Tensor) -> AlignmentResult:
    """``result`` (from the pre-warped reference) as a warp of the original reference: ``start @ result.matrix``
    (in the result's warp model: homographies, affine warps and rotations ``K R K^-1`` are closed under it).

    Shape:
        - start: ``(B, 3, 3)`` the pre-warp (template -> reference pixels).
    """
    params = result.warp.from_matrix(start.to(result.matrix) @ result.matrix)
    return dataclasses.replace(result, matrix=result.warp.matrix(params), params=params)
