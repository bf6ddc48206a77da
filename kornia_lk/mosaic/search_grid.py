"""The global search's grid of rotations: pan and tilt (and roll) offsets out to a given overlap with the view at
their centre, ordered by angle (:class:`~kornia_lk.mosaic.search.RotationSearch` scores them)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from kornia_lk.mosaic.projection import pan_tilt_rotation

__all__ = ["search_offsets"]


def search_offsets(
    K: Tensor,
    size: tuple[int, int],
    spacing: float,
    min_overlap: float = 0.3,
    roll: float = 0.0,
    inner_overlap: float | None = None,
) -> Tensor:
    """Camera-frame offsets of a search grid: pan and tilt every ``spacing`` radians out to ``(1 - min_overlap)``
    of the field of view either side, and roll in ``[-roll, roll]`` at the step that moves the image corners by
    ``spacing * f``; the identity first, then by increasing angle. With ``inner_overlap``, only the ring beyond the
    grid of that overlap: the offsets whose pan or tilt reaches past ``(1 - inner_overlap)`` of the field of view.

    A pose around a centre ``C`` (world-from-camera) is ``C @ offset``: pans turn the camera right, tilts raise it
    (:func:`~kornia_lk.mosaic.pan_tilt_rotation`).

    Args:
        K: ``(3, 3)`` intrinsics in pixels.
        size: ``(H, W)`` of the frames.
        spacing: grid step in radians, ``> 0``.
        min_overlap: overlap of the farthest offsets with the centre's view, in ``[0, 1)``.
        roll: largest roll in radians, ``>= 0`` (0: no roll).
        inner_overlap: leave out the grid reaching this overlap, in ``(min_overlap, 1)``; ``None``: keep it.

    Returns:
        ``(G, 3, 3)`` rotations in ``K``'s dtype (``G`` may be 0 with ``inner_overlap``).

    Example:
        >>> K = torch.tensor([[100.0, 0.0, 49.5], [0.0, 100.0, 49.5], [0.0, 0.0, 1.0]])
        >>> offsets = search_offsets(K, (100, 100), spacing=0.1)  # 53 degrees wide: 13 pans x 13 tilts
        >>> offsets.shape, bool(torch.equal(offsets[0], torch.eye(3)))
        (torch.Size([169, 3, 3]), True)
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 radians, got {spacing}")
    if not 0.0 <= min_overlap < 1.0:
        raise ValueError(f"min_overlap must be in [0, 1), got {min_overlap}")
    if not roll >= 0:
        raise ValueError(f"roll must be >= 0 radians, got {roll}")
    if inner_overlap is not None and not min_overlap < inner_overlap < 1.0:
        raise ValueError(f"inner_overlap must be in (min_overlap={min_overlap}, 1) or None, got {inner_overlap}")
    height, width = size
    fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    fov_x = math.atan((width - 1 - cx + 0.5) / fx) + math.atan((cx + 0.5) / fx)
    fov_y = math.atan((height - 1 - cy + 0.5) / fy) + math.atan((cy + 0.5) / fy)

    def steps(reach: float, step: float) -> Tensor:
        count = math.floor(reach / step + 1e-9)
        return step * torch.arange(-count, count + 1, dtype=torch.float64)

    pans = steps((1.0 - min_overlap) * fov_x, spacing)
    tilts = steps((1.0 - min_overlap) * fov_y, spacing)
    half_diagonal = 0.5 * math.hypot(width, height)
    rolls = steps(roll, spacing * (fx + fy) / 2.0 / half_diagonal) if roll > 0 else torch.zeros(1, dtype=torch.float64)
    pan, tilt, rol = (grid.reshape(-1) for grid in torch.meshgrid(pans, tilts, rolls, indexing="ij"))
    if inner_overlap is not None:  # the ring: beyond the inner grid's last pan or tilt
        inner_pan, inner_tilt = (steps((1.0 - inner_overlap) * fov, spacing)[-1] for fov in (fov_x, fov_y))
        ring = (pan.abs() > inner_pan + 1e-9) | (tilt.abs() > inner_tilt + 1e-9)
        pan, tilt, rol = pan[ring], tilt[ring], rol[ring]
    offsets = pan_tilt_rotation(pan, tilt, rol).reshape(-1, 3, 3)
    cos = ((offsets.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    order = torch.argsort(torch.acos(cos).round(decimals=9), stable=True)
    return offsets[order].to(K.dtype)
