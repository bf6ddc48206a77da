"""Image gradients for the template side of the solver, by slicing (several times faster than a convolution)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["image_gradient", "sobel_support"]


def image_gradient(images: Tensor, mode: str = "sobel", scale: tuple[float, float] = (1.0, 1.0)) -> Tensor:
    """First derivatives along x and y of every channel, with replicated borders.

    The values equal :func:`kornia.filters.spatial_gradient` with ``normalized=True``: ``"sobel"`` is the 3x3
    Sobel pair divided by 8, ``"diff"`` the central difference ``(f(x + 1) - f(x - 1)) / 2``.

    Args:
        images: ``(B, C, H, W)``.
        mode: ``"sobel"`` or ``"diff"``.
        scale: factors ``(sx, sy)`` applied to the x and y derivatives (e.g. pixels per normalised unit).

    Returns:
        ``(B, 2, C, H, W)``: ``[:, 0]`` is ``d/dx`` (along columns), ``[:, 1]`` is ``d/dy`` (along rows).

    Example:
        >>> ramp = torch.arange(5.0).expand(1, 1, 4, 5)  # slope 1 along x; halved at the replicated border
        >>> image_gradient(ramp)[0, :, 0, 1]
        tensor([[0.5000, 1.0000, 1.0000, 1.0000, 0.5000],
                [0.0000, 0.0000, 0.0000, 0.0000, 0.0000]])
    """
    if mode not in ("sobel", "diff"):
        raise ValueError(f"mode must be 'sobel' or 'diff', got {mode!r}")
    padded = F.pad(images, (1, 1, 1, 1), mode="replicate")
    dx = padded[..., :, 2:] - padded[..., :, :-2]  # (B, C, H + 2, W)
    dy = padded[..., 2:, :] - padded[..., :-2, :]  # (B, C, H, W + 2)
    if mode == "diff":
        gradient, weight = torch.stack([dx[..., 1:-1, :], dy[..., :, 1:-1]], dim=1), 0.5
    else:
        gx = torch.add(dx[..., :-2, :] + dx[..., 2:, :], dx[..., 1:-1, :], alpha=2.0)
        gy = torch.add(dy[..., :, :-2] + dy[..., :, 2:], dy[..., :, 1:-1], alpha=2.0)
        gradient, weight = torch.stack([gx, gy], dim=1), 0.125
    factors = torch.tensor([weight * scale[0], weight * scale[1]], device=images.device, dtype=images.dtype)
    return gradient * factors.view(1, 2, 1, 1, 1)


def sobel_support(valid: Tensor) -> Tensor:
    """Where the 3x3 support of :func:`image_gradient` is valid: the minimum of ``(..., H, W)`` weights over each
    pixel's 3x3 neighbourhood inside the image (a 3x3 erosion; the border counts as valid, since the gradient
    replicates it), by shifted slices.

    Example:
        >>> valid = torch.ones(1, 1, 4, 5)
        >>> valid[..., 1, 1] = 0.0
        >>> sobel_support(valid)[0, 0]
        tensor([[0., 0., 0., 1., 1.],
                [0., 0., 0., 1., 1.],
                [0., 0., 0., 1., 1.],
                [1., 1., 1., 1., 1.]])
    """
    padded = F.pad(valid, (1, 1, 1, 1), value=1.0)
    rows = torch.minimum(torch.minimum(padded[..., :-2], padded[..., 1:-1]), padded[..., 2:])
    return torch.minimum(torch.minimum(rows[..., :-2, :], rows[..., 1:-1, :]), rows[..., 2:, :])
