"""The tracked region: a rectangle of the first frame, where it lies in other images, and how much of it they see.

A region of interest ``(x, y, w, h)`` covers the first frame's pixel columns ``x .. x + w - 1`` and rows
``y .. y + h - 1`` (pixel centres at integers, so its outline runs from ``x - 0.5`` to ``x + w - 0.5``). An image
whose pixels relate to the first frame's by a matrix ``M`` (first-frame pixels -> image pixels) sees the region
where ``M^-1 x`` falls inside that outline.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch
from torch import Tensor

from kornia_lk.geometry import apply_matrix
from kornia_lk.pyramids.base import PyramidLevel

__all__ = ["Region", "check_region", "inside_fraction", "mask_levels_outside", "region_points", "region_weights"]

#: A region of interest ``(x, y, w, h)`` in first-frame pixels.
Region = tuple[int, int, int, int]


def check_region(roi: Sequence[int] | None, size: tuple[int, int]) -> Region:
    """``roi`` as ``(x, y, w, h)`` ints inside an image of ``size`` ``(H, W)``, at least 8 pixels a side; ``None``:
    the whole image. Errors name ``roi`` and the rule.

    Example:
        >>> check_region((10, 20, 64, 48), (120, 160)), check_region(None, (120, 160))
        ((10, 20, 64, 48), (0, 0, 160, 120))
        >>> check_region((100, 0, 64, 48), (120, 160))
        Traceback (most recent call last):
        ...
        ValueError: roi (100, 0, 64, 48) must lie inside the 160x120 first frame: x + w <= 160 and y + h <= 120
    """
    height, width = size
    if roi is None:
        return 0, 0, int(width), int(height)
    if (
        isinstance(roi, (str, bytes))
        or not isinstance(roi, Sequence)
        or len(roi) != 4
        or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) for v in roi)
    ):
        raise ValueError(f"roi must be four ints (x, y, w, h) in first-frame pixels, got {roi!r}")
    x, y, w, h = (int(v) for v in roi)
    if x < 0 or y < 0:
        raise ValueError(f"roi {(x, y, w, h)} must start inside the first frame: x >= 0 and y >= 0")
    if w < 8 or h < 8:
        raise ValueError(f"roi {(x, y, w, h)} must be at least 8x8 pixels (w, h >= 8)")
    if x + w > width or y + h > height:
        raise ValueError(
            f"roi {(x, y, w, h)} must lie inside the {width}x{height} first frame: x + w <= {width} and "
            f"y + h <= {height}"
        )
    return x, y, w, h


def region_points(roi: Region, grid: int, like: Tensor) -> Tensor:
    """``(grid * grid, 2)`` points ``(x, y)`` tiling the region from its first to its last pixel centre."""
    x, y, w, h = roi
    steps = torch.linspace(0.0, 1.0, grid, device=like.device, dtype=like.dtype)
    xs, ys = x + steps * (w - 1), y + steps * (h - 1)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)


def inside_fraction(matrix: Tensor, points: Tensor, size: tuple[int, int]) -> Tensor:
    """Fraction of ``points`` that ``matrix`` maps in front (positive homogeneous coordinate) and inside an image of
    ``size`` ``(H, W)`` (between its outer pixel edges).

    Shape:
        - matrix: ``(B, 3, 3)``; points: ``(N, 2)``; output ``(B,)`` (0 for no points).

    Example:
        >>> shift = torch.tensor([[[1.0, 0.0, 8.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> inside_fraction(shift, region_points((0, 0, 16, 16), 4, shift), (16, 16))
        tensor([0.5000])
    """
    if points.shape[0] == 0:
        return torch.zeros(matrix.shape[0], device=matrix.device, dtype=matrix.dtype)
    points = points.to(matrix)
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=-1)
    z = (homogeneous @ matrix.transpose(-1, -2))[..., 2]  # (B, N)
    mapped = apply_matrix(matrix, points.expand(matrix.shape[0], -1, -1))
    height, width = size
    x, y = mapped[..., 0], mapped[..., 1]
    inside = (z > 0) & (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
    return inside.to(matrix.dtype).mean(-1)


def _inside_region(level: PyramidLevel, matrix: Tensor, roi: Region) -> Tensor:
    """``(h, w)`` bool: the level pixels whose centre (input pixels ``stride * u + offset``) maps, by ``matrix^-1``,
    into the region's outline in the first frame."""
    features = level.features
    dtype = torch.float64
    h, w = features.shape[-2:]
    (sx, sy), (ox, oy) = level.stride, level.offset
    xs = torch.arange(w, device=features.device, dtype=dtype) * sx + ox
    ys = torch.arange(h, device=features.device, dtype=dtype) * sy + oy
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    pixels = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)
    back = torch.linalg.inv(matrix.to(device=features.device, dtype=dtype))
    homogeneous = torch.cat([pixels, torch.ones_like(pixels[:, :1])], dim=-1) @ back.T
    z = homogeneous[:, 2]
    z = z * torch.where(z.median() < 0, -1.0, 1.0)  # a matrix and its negative are one warp
    first = apply_matrix(back, pixels)
    x0, y0, rw, rh = roi
    inside = (
        (z > 0)
        & (first[:, 0] >= x0 - 0.5)
        & (first[:, 0] <= x0 + rw - 0.5)
        & (first[:, 1] >= y0 - 0.5)
        & (first[:, 1] <= y0 + rh - 0.5)
    )
    return inside.view(h, w)


def mask_levels_outside(levels: list[PyramidLevel], matrix: Tensor, roi: Region) -> list[PyramidLevel]:
    """Levels of an image whose pixels outside the region are NaN (the LK solver ignores them).

    Args:
        levels: the image's pyramid levels (batch 1), finest first.
        matrix: ``(3, 3)`` first-frame pixels -> the image's pixels.
        roi: the region in the first frame.
    """
    masked = []
    for level in levels:
        inside = _inside_region(level, matrix, roi)
        nan = torch.full_like(level.features, float("nan"))
        masked.append(level.with_features(torch.where(inside, level.features, nan)))
    return masked


def region_weights(level: PyramidLevel, matrix: Tensor, roi: Region) -> Tensor:
    """``(1, 1, h, w)`` float mask, 1 on the level pixels inside the region (the ``mask`` of
    :func:`~kornia_lk.quality.warped_gradient_ncc`)."""
    return _inside_region(level, matrix, roi).to(level.features.dtype)[None, None]
