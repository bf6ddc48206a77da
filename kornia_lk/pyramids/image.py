"""Gaussian image pyramid (gray or RGB): kornia's ``pyrdown`` step, by slices (:mod:`~kornia_lk.pyramids.binomial`)."""

from __future__ import annotations

from kornia.color import rgb_to_grayscale
from torch import Tensor, nn

from kornia_lk.checks import check_count, check_images
from kornia_lk.pyramids.base import PyramidLevel, compose_geometry
from kornia_lk.pyramids.binomial import pyramid_down

__all__ = ["ImagePyramid"]


class ImagePyramid(nn.Module):
    """Classic coarse-to-fine pyramid: the image, then repeated 5x5 Gaussian blur and 2x downsampling.

    Level 0 (named ``level0``) is the input image itself (stride 1); each next level ``i`` (``level{i}``) halves
    the size (odd sides round down, and the stride is then ``in / out`` exactly). Levels stop early when a side
    would drop below ``min_size``.

    Args:
        num_levels: number of levels, an int >= 1 (the paper's baseline uses 5).
        mode: ``"rgb"`` keeps the channels, ``"gray"`` converts 3-channel images to one luminance channel.
        min_size: smallest side a level may have, an int >= 1 (the input image itself is always level 0).
        normalize: ``"std"`` standardises every level of every image per channel (zero mean, unit standard
            deviation over the image), which makes the alignment invariant to a global gain and bias of each
            channel, e.g. an exposure change (measurements in ``docs/lighting.md``); ``None`` (default) keeps the
            intensities.

    Raises:
        TypeError: ``num_levels`` or ``min_size`` is not an int (a float, a bool).
        ValueError: ``num_levels < 1``, ``min_size < 1``, an unknown ``mode`` or ``normalize``; in ``forward``,
            images that are not a floating-point ``(B, C, H, W)`` tensor with every dimension ``>= 1``.

    Shape:
        - Input: ``(B, C, H, W)``, ``C = 3`` for ``"gray"`` conversion (1-channel input is used as is).
        - Output: list of :class:`PyramidLevel`, finest first, features ``(B, C', H_l, W_l)``.

    Example:
        >>> levels = ImagePyramid(3, min_size=8)(torch.rand(1, 3, 32, 48))
        >>> [tuple(level.features.shape[-2:]) for level in levels], levels[2].stride, levels[2].offset
        ([(32, 48), (16, 24), (8, 12)], (4.0, 4.0), (1.5, 1.5))
        >>> [level.name for level in levels]
        ['level0', 'level1', 'level2']
    """

    def __init__(
        self, num_levels: int = 5, mode: str = "rgb", min_size: int = 20, normalize: str | None = None
    ) -> None:
        super().__init__()
        num_levels = check_count(num_levels, "num_levels", minimum=1)
        min_size = check_count(min_size, "min_size", minimum=1)
        if mode not in ("rgb", "gray"):
            raise ValueError(f"mode must be 'rgb' or 'gray', got {mode!r}")
        if normalize not in ("std", None):
            hint = " (normalize=True is now normalize='std')" if isinstance(normalize, bool) else ""
            raise ValueError(f"normalize must be 'std' or None, got {normalize!r}{hint}")
        self.num_levels = num_levels
        self.mode = mode
        self.min_size = min_size
        self.normalize = normalize

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        check_images(images, min_side=1)
        x = images
        if self.mode == "gray" and x.shape[1] == 3:
            x = rgb_to_grayscale(x)
        geometry = ((1.0, 1.0), (0.0, 0.0))
        levels = [PyramidLevel(x, *geometry, name="level0")]
        for index in range(1, self.num_levels):
            height, width = x.shape[-2:]
            if min(height // 2, width // 2) < self.min_size:
                break
            x = pyramid_down(x)
            sx, sy = width / x.shape[-1], height / x.shape[-2]
            geometry = compose_geometry(geometry, ((sx, sy), ((sx - 1) / 2, (sy - 1) / 2)))
            levels.append(PyramidLevel(x, *geometry, name=f"level{index}"))
        if self.normalize == "std":
            levels = [level.with_features(_standardise(level.features)) for level in levels]
        return levels

    def extra_repr(self) -> str:
        return (
            f"num_levels={self.num_levels}, mode={self.mode!r}, min_size={self.min_size}, normalize={self.normalize!r}"
        )


def _standardise(features: Tensor) -> Tensor:
    """Per image and channel: zero mean, unit standard deviation (a flat channel stays 0)."""
    mean = features.mean(dim=(-2, -1), keepdim=True)
    std = features.std(dim=(-2, -1), keepdim=True)
    return (features - mean) / std.clamp_min(1e-6)
