"""``max_size`` for a template and a reference of different sizes: one scale factor for both images.

Lucas-Kanade from the identity expects the scene at the same scale in both images, so the two images are resized by
one factor (up to the rounding of each side to whole pixels), never each to its own ``max_size``:

- an int ``N``: the factor that brings the longer side of the larger image to at most ``N`` (never up);
- an ``(h, w)`` pair: the template becomes exactly ``h x w`` and the reference is resized by the same factors per
  axis.

For images of one size this is :func:`~kornia_lk.pyramids.fit_size` on each. The levels' geometry is composed with
each image's own resize (:class:`ScaledPyramid`), so results stay in the input images' pixels.
"""

from __future__ import annotations

from collections.abc import Callable
from numbers import Integral

from torch import Tensor, nn

from kornia_lk.checks import check_images
from kornia_lk.pyramids.base import PyramidLevel
from kornia_lk.pyramids.resize import MaxSize, fit_size, resized_levels

__all__ = ["ScaledPyramid", "pair_scale", "scaled_size"]


def pair_scale(
    template_size: tuple[int, int], reference_size: tuple[int, int], max_size: MaxSize
) -> tuple[float, float]:
    """The ``(sy, sx)`` factors that resize both images under ``max_size`` (the rule of :mod:`kornia_lk.sizes`).

    Example:
        >>> pair_scale((96, 128), (256, 320), 160)  # the reference's 320 px side becomes 160: both halved
        (0.5, 0.5)
        >>> pair_scale((96, 128), (256, 320), (48, 32))  # the template exactly 48x32
        (0.5, 0.25)
    """
    size = fit_size(*template_size, max_size)  # checks max_size
    if max_size is None:
        return 1.0, 1.0
    if isinstance(max_size, Integral):
        longest = max(*template_size, *reference_size)
        scale = min(1.0, max_size / longest)
        return scale, scale
    return size[0] / template_size[0], size[1] / template_size[1]


def scaled_size(size: tuple[int, int], scale: tuple[float, float]) -> tuple[int, int]:
    """``(h, w)`` of an image of ``size`` resized by ``scale = (sy, sx)``: sides rounded, at least 2 (no larger
    than the image for factors <= 1), as :func:`~kornia_lk.pyramids.fit_size` rounds them.

    Example:
        >>> scaled_size((256, 320), (0.5, 0.5)), scaled_size((97, 129), (0.5, 0.5))
        ((128, 160), (48, 64))
    """
    sides = []
    for side, factor in zip(size, scale, strict=True):
        target = max(2, round(side * factor))
        sides.append(min(side, target) if factor <= 1.0 else target)
    return sides[0], sides[1]


class ScaledPyramid(nn.Module):
    """Run a pyramid on images resized by fixed factors, with the levels' geometry in the given images' pixels.

    Every image is resized to :func:`scaled_size` (bilinear, antialiased, :func:`~kornia_lk.pyramids.resize_images`)
    and the wrapped pyramid's levels get the resize map composed into their ``stride`` and ``offset``, as
    :class:`~kornia_lk.pyramids.ResizedPyramid` does for one ``max_size`` per image.

    Args:
        pyramid: any pyramid module or callable mapping ``(B, C, h, w)`` images to levels.
        scale: ``(sy, sx)`` factors, e.g. from :func:`pair_scale`.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> pyramid = ScaledPyramid(ImagePyramid(1, mode="gray"), (0.5, 0.5))
        >>> [(tuple(level.features.shape[-2:]), level.stride) for level in pyramid(torch.rand(1, 3, 40, 60))]
        [((20, 30), (2.0, 2.0))]
    """

    def __init__(self, pyramid: nn.Module | Callable, scale: tuple[float, float]) -> None:
        super().__init__()
        if not callable(pyramid):
            raise ValueError(f"pyramid must be a module or callable returning levels, got {type(pyramid).__name__}")
        if len(scale) != 2 or not all(float(s) > 0 for s in scale):
            raise ValueError(f"scale must be (sy, sx) factors > 0, got {scale!r}")
        self.pyramid = pyramid
        self.scale = (float(scale[0]), float(scale[1]))

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        """The wrapped pyramid's levels of ``images`` ``(B, C, H, W)`` resized, geometry in ``images``' pixels."""
        check_images(images, min_side=1)
        return resized_levels(self.pyramid, images, scaled_size((images.shape[-2], images.shape[-1]), self.scale))

    def extra_repr(self) -> str:
        return f"scale={self.scale!r}"
