"""Pictures of an alignment: the reference warped into the template's frame, and ways to compare it with the template.

All take and return ``(B, C, H, W)`` float images in ``[0, 1]`` (any device and dtype); ``matrix`` is the
result's ``(B, 3, 3)`` template -> reference pixel matrix (``matrix`` of :class:`~kornia_lk.result.AlignmentResult`).
Where the warp is right, the warped reference and the template agree pixel for pixel: a checkerboard shows no
step at the tile edges, a blend no double contours, the difference is dark.
"""

from __future__ import annotations

import torch
from torch import Tensor

from kornia_lk.prewarp import resample_reference

__all__ = ["blend", "checkerboard", "difference", "warp_to_template"]


def warp_to_template(reference: Tensor, matrix: Tensor, size: tuple[int, int] | None = None) -> Tensor:
    """The reference resampled in the template's frame, ``out(x) = reference(M x)``, black where ``M x`` falls
    outside the reference (bilinear, pixel centres at integers, through kornia's ``warp_perspective``).

    Args:
        reference: ``(B|1, C, H, W)`` reference images.
        matrix: ``(B, 3, 3)`` or ``(3, 3)`` template -> reference pixel matrices.
        size: ``(h, w)`` of the template; default the reference's size.

    Returns:
        ``(B, C, h, w)``.

    Example:
        >>> reference = torch.rand(1, 3, 8, 8)
        >>> torch.allclose(warp_to_template(reference, torch.eye(3)), reference, atol=1e-6)
        True
    """
    if not isinstance(reference, Tensor) or reference.ndim != 4:
        raise ValueError(f"reference must be a (B, C, H, W) tensor, got {getattr(reference, 'shape', reference)!r}")
    if not isinstance(matrix, Tensor) or matrix.shape[-2:] != (3, 3) or matrix.ndim not in (2, 3):
        raise ValueError(f"matrix must be (3, 3) or (B, 3, 3), got {getattr(matrix, 'shape', matrix)!r}")
    matrix = matrix[None] if matrix.ndim == 2 else matrix
    image, valid = resample_reference(reference, matrix.to(reference), size or tuple(reference.shape[-2:]))
    return image * valid.to(image.dtype)


def checkerboard(first: Tensor, second: Tensor, tile: int = 32) -> Tensor:
    """Square tiles of ``tile`` pixels taken alternately from two images of one size (``first`` top left).

    Example:
        >>> board = checkerboard(torch.zeros(1, 1, 4, 4), torch.ones(1, 1, 4, 4), tile=2)
        >>> board[0, 0].tolist()
        [[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]]
    """
    _check_same(first, second)
    if isinstance(tile, bool) or not isinstance(tile, int) or tile < 1:
        raise ValueError(f"tile must be a positive int (pixels), got {tile!r}")
    height, width = first.shape[-2:]
    rows = torch.arange(height, device=first.device)[:, None] // tile
    cols = torch.arange(width, device=first.device)[None, :] // tile
    first_tiles = (rows + cols) % 2 == 0
    return torch.where(first_tiles, first, second)


def blend(first: Tensor, second: Tensor, alpha: float = 0.5) -> Tensor:
    """``alpha * first + (1 - alpha) * second``, ``alpha`` in ``[0, 1]``."""
    _check_same(first, second)
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
    return alpha * first + (1.0 - alpha) * second


def difference(first: Tensor, second: Tensor, gain: float = 1.0) -> Tensor:
    """``min(gain * |first - second|, 1)``: black where the images agree."""
    _check_same(first, second)
    if not float(gain) > 0.0:
        raise ValueError(f"gain must be > 0, got {gain!r}")
    return (gain * (first - second).abs()).clamp(max=1.0)


def _check_same(first: Tensor, second: Tensor) -> None:
    if not isinstance(first, Tensor) or not isinstance(second, Tensor) or first.ndim != 4:
        raise ValueError("images must be (B, C, H, W) tensors")
    if first.shape[-2:] != second.shape[-2:] or first.shape[1] != second.shape[1]:
        raise ValueError(
            f"images must have one channel count and size, got {tuple(first.shape)} and {tuple(second.shape)}"
        )
