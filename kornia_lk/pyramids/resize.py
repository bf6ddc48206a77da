"""Image size: the one ``max_size`` rule (:func:`fit_size`), the one resize (:func:`resize_images`) and a pyramid
that works on resized images but reports its levels in the original pixels (:class:`ResizedPyramid`)."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence

import torch.nn.functional as F
from torch import Tensor, nn

from kornia_lk.checks import check_images
from kornia_lk.pyramids.base import PyramidLevel, as_levels, compose_geometry

__all__ = ["MaxSize", "ResizedPyramid", "fit_size", "resize_geometry", "resize_images", "resized_levels"]

#: A ``max_size``: an int (longer side at most that, aspect kept, never up), an exact ``(height, width)`` pair,
#: or ``None`` (the size unchanged).
MaxSize = int | tuple[int, int] | None

Geometry = tuple[tuple[float, float], tuple[float, float]]


def _is_int(value: object) -> bool:
    """An integer (Python, NumPy), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def fit_size(height: int, width: int, max_size: MaxSize) -> tuple[int, int]:
    """The ``(height, width)`` an image of ``height x width`` pixels is resized to under ``max_size``.

    Args:
        height: image height in pixels (>= 1).
        width: image width in pixels (>= 1).
        max_size: an int ``N`` (>= 2): the longer side becomes at most ``N``, the aspect ratio kept (sides rounded
            to the nearest pixel, at least 2) and images already small enough kept as they are (never up); an
            ``(h, w)`` pair of ints >= 2: exactly that size; ``None``: the size unchanged.

    Returns:
        ``(h, w)`` ints.

    Raises:
        ValueError: ``max_size`` is none of the above, or the image size is not positive ints.

    Example:
        >>> fit_size(750, 1333, 480)
        (270, 480)
        >>> fit_size(150, 225, 480)
        (150, 225)
        >>> fit_size(750, 1333, (224, 224))
        (224, 224)
        >>> fit_size(750, 1333, None)
        (750, 1333)
    """
    if not (_is_int(height) and _is_int(width) and height >= 1 and width >= 1):
        raise ValueError(f"image size must be positive ints (height, width), got ({height!r}, {width!r})")
    height, width = int(height), int(width)
    if max_size is None:
        return height, width
    if _is_int(max_size):
        max_size = int(max_size)
        if max_size < 2:
            raise ValueError(f"max_size must be an int >= 2 pixels, got {max_size}")
        if max(height, width) <= max_size:
            return height, width
        scale = max_size / max(height, width)
        return min(height, max(2, round(height * scale))), min(width, max(2, round(width * scale)))
    if (
        isinstance(max_size, Sequence)
        and not isinstance(max_size, str)
        and len(max_size) == 2
        and all(_is_int(side) and side >= 2 for side in max_size)
    ):
        return int(max_size[0]), int(max_size[1])
    raise ValueError(
        f"max_size must be an int >= 2 (longer side), an (height, width) pair of ints >= 2 or None, got {max_size!r}"
    )


def resize_images(images: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear, antialiased resize (``align_corners=False``) of ``(B, C, H, W)`` images to ``size``.

    A pixel ``u`` of the resized images lies at ``x = s u + (s - 1) / 2`` in the originals, with
    ``s = W / w`` (``H / h`` for ``y``); :func:`resize_geometry` gives that map. Values are not clamped.

    Args:
        images: ``(B, C, H, W)`` float images.
        size: ``(h, w)`` target size.

    Returns:
        ``(B, C, h, w)`` images, same dtype and device; ``images`` itself when it already has that size.

    Example:
        >>> images = torch.rand(2, 3, 40, 60)
        >>> resize_images(images, (20, 30)).shape
        torch.Size([2, 3, 20, 30])
        >>> resize_images(images, (40, 60)) is images
        True
    """
    check_images(images, min_side=1, floating=False)
    if (
        not isinstance(size, Sequence)
        or isinstance(size, str)
        or len(size) != 2
        or not all(_is_int(side) and side >= 1 for side in size)
    ):
        raise ValueError(f"size must be a (height, width) pair of positive ints, got {size!r}")
    size = (int(size[0]), int(size[1]))
    if tuple(images.shape[-2:]) == size:
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)


def resize_geometry(size_from: tuple[int, int], size_to: tuple[int, int]) -> Geometry:
    """The ``(stride, offset)`` map from the pixels of images resized to ``size_to`` to those of the originals.

    A resized pixel ``u`` lies at original pixel ``x = s u + (s - 1) / 2`` with ``s = width_from / width_to``
    (heights for ``y``; pixel centres at integers, ``align_corners=False`` resizing).

    Example:
        >>> resize_geometry((100, 200), (50, 100))
        ((2.0, 2.0), (0.5, 0.5))
    """
    sx, sy = size_from[1] / size_to[1], size_from[0] / size_to[0]
    return (sx, sy), ((sx - 1) / 2, (sy - 1) / 2)


def resized_levels(pyramid: nn.Module | Callable, images: Tensor, size: tuple[int, int]) -> list[PyramidLevel]:
    """The levels of ``pyramid`` run on ``images`` ``(B, C, H, W)`` resized to ``size`` ``(h, w)`` by
    :func:`resize_images`, their ``stride`` and ``offset`` composed with :func:`resize_geometry`: a level pixel ``u``
    lies at ``x = stride * u + offset`` in the pixels of ``images``.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> levels = resized_levels(ImagePyramid(1, mode="gray"), torch.rand(1, 3, 40, 60), (20, 30))
        >>> [(tuple(level.features.shape[-2:]), level.stride, level.offset) for level in levels]
        [((20, 30), (2.0, 2.0), (0.5, 0.5))]
    """
    outer = resize_geometry((images.shape[-2], images.shape[-1]), size)
    levels = as_levels(pyramid(resize_images(images, size)), *size)
    return [
        PyramidLevel(level.features, *compose_geometry(outer, (level.stride, level.offset)), level.name)
        for level in levels
    ]


class ResizedPyramid(nn.Module):
    """Run a pyramid on resized images, with the levels' geometry in the pixels of the images given.

    Each input is resized to ``fit_size(H, W, max_size)`` by :func:`resize_images`; the wrapped pyramid's levels of
    the resized images (plain tensors are turned into levels by :func:`~kornia_lk.pyramids.as_levels`) get their
    ``stride`` and ``offset`` composed with the resize map :func:`resize_geometry`, so that a level pixel ``u`` lies
    at ``x = stride * u + offset`` in the original images. Warps estimated on these levels are therefore in the
    original images' pixels.

    Args:
        pyramid: any pyramid module or callable mapping ``(B, C, h, w)`` images to levels.
        max_size: an int (longer side at most that, aspect kept, never up), an exact ``(h, w)`` pair, or ``None``
            (no resize); see :func:`fit_size`.

    Shape:
        - Input: ``(B, C, H, W)`` images.
        - Output: the wrapped pyramid's levels of the resized images, geometry in input pixels.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> pyramid = ResizedPyramid(ImagePyramid(2, mode="gray", min_size=8), 32)
        >>> levels = pyramid(torch.rand(1, 3, 48, 64))
        >>> [tuple(level.features.shape[-2:]) for level in levels]
        [(24, 32), (12, 16)]
        >>> [(level.stride, level.offset) for level in levels]
        [((2.0, 2.0), (0.5, 0.5)), ((4.0, 4.0), (1.5, 1.5))]
    """

    def __init__(self, pyramid: nn.Module | Callable, max_size: MaxSize) -> None:
        super().__init__()
        if not callable(pyramid):
            raise ValueError(f"pyramid must be a module or callable returning levels, got {type(pyramid).__name__}")
        fit_size(2, 2, max_size)  # checks max_size
        self.pyramid = pyramid
        self.max_size = max_size

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        """The wrapped pyramid's levels of ``images`` ``(B, C, H, W)`` resized, geometry in ``images``' pixels."""
        check_images(images, min_side=1)
        return resized_levels(self.pyramid, images, fit_size(images.shape[-2], images.shape[-1], self.max_size))

    def extra_repr(self) -> str:
        return f"max_size={self.max_size!r}"
