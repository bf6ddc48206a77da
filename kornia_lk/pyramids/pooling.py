"""2x2 max pooling for the CNN pyramids, with a faster inference path for contiguous (NCHW) CPU features.

ATen's CPU max pooling of NCHW features runs about ten times slower than the same pooling of channels-last features
(one 64x224x224 VGG-16 map: 19 ms against 1.1 ms on an AVX2 CPU, one thread). Two elementwise maxima over strided
views, rows first, give the same values in NCHW in about 1.6 ms; without a graph to build the pyramids use them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["max_pool_2x2"]


def max_pool_2x2(x: Tensor) -> Tensor:
    """``F.max_pool2d(x, kernel_size=2, stride=2)`` of ``(B, C, H, W)`` features: ``(B, C, H // 2, W // 2)``.

    Contiguous CPU features outside autograd take the maximum of row pairs, then of column pairs (the same values,
    NaN included: a window holding a NaN gives NaN); channels-last features, other devices and a graph that
    reaches ``x`` use ``max_pool2d`` itself (its gradient goes to one maximum of a window).

    Example:
        >>> x = torch.arange(16.0).view(1, 1, 4, 4)
        >>> max_pool_2x2(x)[0, 0].tolist()
        [[5.0, 7.0], [13.0, 15.0]]
    """
    tracked = torch.is_grad_enabled() and x.requires_grad
    small = x.ndim != 4 or min(x.shape[-2:]) < 2  # max_pool2d's own error for a window larger than the map
    if tracked or small or x.device.type != "cpu" or not x.is_contiguous():
        return F.max_pool2d(x, kernel_size=2, stride=2)
    height, width = (x.shape[-2] // 2) * 2, (x.shape[-1] // 2) * 2
    x = x[..., :height, :width]
    rows = torch.maximum(x[..., 0::2, :], x[..., 1::2, :])
    return torch.maximum(rows[..., 0::2], rows[..., 1::2])
