"""A template mask carried to every pyramid level: which level pixels the solver uses, and with what weight.

A mask is given on the template's pixels, ``(B|1, 1, H, W)``, 1 = use the pixel, 0 = ignore it (a moving object,
an overlay, the outside of a region), values in between weighting a pixel. A level pixel ``u`` sits at template
pixel ``c = stride * u + offset`` and its features depend on the pixels around ``c`` (the blur or convolutions
that made the level, the template gradient of the finest level); its *window* is the box of template pixels within
one stride of ``c``, ``|x - c_x| <= stride_x`` and ``|y - c_y| <= stride_y`` (3x3 pixels at stride 1, 4x4 at stride
2), clipped to the image. The level pixel's weight is

- 0 if any pixel of its window has mask 0 (an ignored region grows by one stride on every level), else
- the mean of the mask over the window.

A bool mask therefore gives 1 where the whole window is used and 0 elsewhere. The solver multiplies these weights
into its per-pixel weights, beside the validity of finite features (non-finite template pixels stay ignored as
before) and the IRLS weights. The deep levels of a CNN see far beyond one stride (VGG-16's ``relu5_3`` about 200
pixels): features near an ignored region still depend a little on it, which a robust loss (``robust="huber"``)
absorbs; removing every feature whose receptive field touches it would remove most of a deep level.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from kornia_lk.pyramids.base import PyramidLevel

__all__ = ["MaskWindows", "level_weights"]


class MaskWindows:
    """Box sums of a mask, computed once (summed-area tables), for the windows of any level's pixels.

    Args:
        mask: ``(B, 1, H, W)`` float weights in ``[0, 1]`` (checked by :func:`~kornia_lk.checks.check_mask`).
    """

    def __init__(self, mask: Tensor) -> None:
        self.height, self.width = mask.shape[-2:]
        self.dtype = mask.dtype
        # float64 keeps the differences of large sums exact enough; MPS has no float64.
        wide = torch.float32 if mask.device.type == "mps" else torch.float64
        self.sums = _integral(mask[:, 0].to(wide))  # (B, H + 1, W + 1)
        self.zeros = _integral((mask[:, 0] <= 0).to(torch.int32))  # counts of ignored pixels, exact

    def weights(self, level: PyramidLevel) -> Tensor:
        """``(B, 1, h, w)`` weights of ``level``'s pixels (its features ``(., ., h, w)``), in the mask's dtype."""
        rows, cols = level.features.shape[-2:]
        device = self.sums.device
        x0, x1 = _windows(cols, level.stride[0], level.offset[0], self.width, device)
        y0, y1 = _windows(rows, level.stride[1], level.offset[1], self.height, device)
        total = _box(self.sums, y0, y1, x0, x1)
        ignored = _box(self.zeros, y0, y1, x0, x1)
        area = ((y1 - y0)[:, None] * (x1 - x0)[None, :]).to(total.dtype)
        mean = (total / area).clamp(0.0, 1.0)
        return torch.where(ignored > 0, torch.zeros_like(mean), mean).to(self.dtype).unsqueeze(1)


def level_weights(mask: Tensor, levels: Sequence[PyramidLevel]) -> list[Tensor]:
    """The weights of a template mask on each of the template's levels (the rule of :mod:`kornia_lk.masks`).

    Args:
        mask: ``(B, 1, H, W)`` float weights in ``[0, 1]`` on the template's pixels, the pixels the levels'
            ``stride`` and ``offset`` refer to.
        levels: the template's levels, finest first.

    Returns:
        Per level ``(B, 1, h_l, w_l)`` weights in ``[0, 1]``.

    Example:
        >>> mask = torch.ones(1, 1, 8, 8)
        >>> mask[..., :, :2] = 0.0  # ignore the two left columns
        >>> level = PyramidLevel(torch.zeros(1, 1, 8, 8))
        >>> level_weights(mask, [level])[0][0, 0, 0].tolist()  # columns 0-2 touch an ignored pixel
        [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    windows = MaskWindows(mask)
    return [windows.weights(level) for level in levels]


def _integral(values: Tensor) -> Tensor:
    """``(B, H + 1, W + 1)`` summed-area table of ``(B, H, W)`` values, a zero row and column first."""
    table = values.cumsum(dim=-1, dtype=values.dtype).cumsum(dim=-2, dtype=values.dtype)
    return torch.nn.functional.pad(table, (1, 0, 1, 0))


def _windows(count: int, stride: float, offset: float, size: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """First and one-past-last template pixel ``(count,)`` of the windows ``|x - c| <= stride`` around the level
    pixels' centres ``c = stride * u + offset``, clipped to ``[0, size)`` (at least the nearest pixel)."""
    centres = torch.arange(count, dtype=torch.float64) * stride + offset  # on the CPU: a few values, in float64
    first = torch.ceil(centres - stride - 1e-6).clamp(0, size - 1)
    last = torch.floor(centres + stride + 1e-6).clamp(0, size - 1)
    nearest = centres.round().clamp(0, size - 1)
    first, last = torch.minimum(first, nearest), torch.maximum(last, nearest)
    return first.long().to(device), (last.long() + 1).to(device)


def _box(table: Tensor, y0: Tensor, y1: Tensor, x0: Tensor, x1: Tensor) -> Tensor:
    """``(B, h, w)`` sums over the boxes ``[y0, y1) x [x0, x1)`` of a summed-area table ``(B, H + 1, W + 1)``."""
    rows_end, rows_start = table[:, y1], table[:, y0]  # (B, h, W + 1)
    return rows_end[..., x1] - rows_end[..., x0] - rows_start[..., x1] + rows_start[..., x0]
