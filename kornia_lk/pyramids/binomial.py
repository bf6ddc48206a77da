"""The Gaussian pyramid's step down, by slices: the 5x5 binomial blur and the halving of kornia's ``pyrdown``.

A 5x5 convolution of images with one to a few channels runs through a general convolution kernel that costs
several times more than the blur itself (measured in ``docs/benchmarks.md``); the blur is separable, so two passes
of shifted slices give the same values at a fraction of the time.
"""

from __future__ import annotations

import torch.nn.functional as F
from kornia.geometry.transform import pyrdown
from torch import Tensor

__all__ = ["binomial_blur", "pyramid_down"]


def binomial_blur(images: Tensor) -> Tensor:
    """The 5x5 binomial blur ``[1, 4, 6, 4, 1]^T [1, 4, 6, 4, 1] / 256`` with reflected borders (kornia's
    ``filter2d`` with the pyramid kernel and ``border_type="reflect"``).

    Shape:
        - images: ``(B, C, H, W)`` with ``H, W >= 3``; output: the same.

    Example:
        >>> binomial_blur(torch.ones(1, 1, 4, 5)).allclose(torch.ones(1, 1, 4, 5))
        True
    """
    p = F.pad(images, (2, 2, 2, 2), mode="reflect")
    rows = p[..., :, :-4] + p[..., :, 4:] + 4.0 * (p[..., :, 1:-3] + p[..., :, 3:-1]) + 6.0 * p[..., :, 2:-2]
    blurred = rows[..., :-4, :] + rows[..., 4:, :]
    blurred = blurred.add_(rows[..., 1:-3, :] + rows[..., 3:-1, :], alpha=4.0).add_(rows[..., 2:-2, :], alpha=6.0)
    return blurred.mul_(1.0 / 256.0)


def pyramid_down(images: Tensor) -> Tensor:
    """One pyramid level down, as kornia's ``pyrdown``: :func:`binomial_blur`, then a bilinear resize to
    ``(H // 2, W // 2)`` (``align_corners=False``: for even sides the mean of each 2x2 block).

    Sides below 3 pixels, which a reflected 2-pixel border does not fit, go through kornia's ``pyrdown`` itself.

    Shape:
        - images: ``(B, C, H, W)``; output: ``(B, C, H // 2, W // 2)``.

    Example:
        >>> image = torch.rand(1, 3, 17, 24)
        >>> pyramid_down(image).shape, bool(torch.allclose(pyramid_down(image), pyrdown(image), atol=1e-6))
        (torch.Size([1, 3, 8, 12]), True)
    """
    height, width = images.shape[-2:]
    if min(height, width) < 3:
        return pyrdown(images)
    return F.interpolate(binomial_blur(images), size=(height // 2, width // 2), mode="bilinear", align_corners=False)
