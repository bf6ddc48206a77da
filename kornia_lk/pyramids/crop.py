"""A pyramid whose levels lose a border: for backbones whose features near the image edge depend on padding."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor, nn

from kornia_lk.checks import check_count
from kornia_lk.pyramids.base import PyramidLevel, as_levels

__all__ = ["CroppedPyramid"]


class CroppedPyramid(nn.Module):
    """Wrap a pyramid so that every level loses ``margin`` level pixels on every side
    (:meth:`~kornia_lk.pyramids.PyramidLevel.cropped`; the geometry stays exact, levels whose smaller side is
    below ``min_size`` stay whole).

    Convolution features near the image edge depend on the zero padding, not only on the scene, so they do not move
    with it; under a warp that scales the image (a homography's zoom) they bias the alignment. Template and
    reference must both be cropped (the LK layer aligns levels of equal size), which wrapping the pyramid does.

    Args:
        pyramid: any pyramid module or callable mapping ``(B, C, H, W)`` images to levels.
        margin: level pixels removed on every side, an int >= 0.
        min_size: levels with a smaller side below this are kept whole, an int >= 1.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> levels = CroppedPyramid(ImagePyramid(2, mode="gray", min_size=8), 2)(torch.rand(1, 3, 40, 40))
        >>> [tuple(level.features.shape[-2:]) for level in levels], levels[0].offset
        ([(36, 36), (16, 16)], (2.0, 2.0))
    """

    def __init__(self, pyramid: nn.Module | Callable, margin: int, min_size: int = 16) -> None:
        super().__init__()
        if not callable(pyramid):
            raise ValueError(f"pyramid must be a module or callable returning levels, got {type(pyramid).__name__}")
        self.pyramid = pyramid
        self.margin = check_count(margin, "margin", minimum=0)
        self.min_size = check_count(min_size, "min_size", minimum=1)

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        """The wrapped pyramid's levels of ``images`` ``(B, C, H, W)``, cropped."""
        levels = as_levels(self.pyramid(images), images.shape[-2], images.shape[-1])
        return [level.cropped(self.margin, self.min_size) for level in levels]

    def extra_repr(self) -> str:
        return f"margin={self.margin}, min_size={self.min_size}"
