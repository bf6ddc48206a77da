"""Where the rotation tracker scores its alignments: the level of each frame on which the gradient correlation
:func:`~kornia_lk.quality.warped_gradient_ncc` (:mod:`kornia_lk.quality`, re-exported here) is computed."""

from __future__ import annotations

from torch import Tensor

from kornia_lk.mosaic.config import QUALITY_SOURCES
from kornia_lk.pyramids import ImagePyramid, PyramidLevel
from kornia_lk.quality import warped_gradient_ncc

__all__ = ["QualityLevel", "warped_gradient_ncc"]


class QualityLevel:
    """The level on which a tracker scores its alignments, one per frame (and kept with each keyframe).

    With ``source="image"`` it is level ``level`` of the RGB Gaussian pyramid of the frame
    (:class:`~kornia_lk.pyramids.ImagePyramid`, at least 8 pixels a side), whatever pyramid the alignment used, so
    that one threshold means the same for every pyramid; with ``"features"`` it is level ``level`` of the
    alignment pyramid, clamped to its depth.

    Args:
        source: ``"image"`` or ``"features"`` (:data:`~kornia_lk.mosaic.QUALITY_SOURCES`).
        level: 0-based level index, 0 the finest.

    Example:
        >>> frame = torch.rand(1, 3, 32, 32)
        >>> QualityLevel("image", 1)(frame, []).features.shape
        torch.Size([1, 3, 16, 16])
    """

    def __init__(self, source: str = "image", level: int = 1) -> None:
        if source not in QUALITY_SOURCES:
            raise ValueError(f"quality_source must be one of {QUALITY_SOURCES}, got {source!r}")
        if level < 0:
            raise ValueError(f"quality_level must be >= 0 (a 0-based level index), got {level}")
        self.source = source
        self.level = level
        self._pyramid = ImagePyramid(level + 1, mode="rgb", min_size=8)

    def __call__(self, frame: Tensor, levels: list[PyramidLevel]) -> PyramidLevel:
        """The score level of ``frame`` ``(1, 3, H, W)`` whose alignment pyramid is ``levels`` (finest first)."""
        if self.source == "features":
            return levels[min(self.level, len(levels) - 1)]
        return self._pyramid(frame)[-1]
