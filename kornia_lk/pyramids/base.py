"""The feature-pyramid interface: what every backbone hands to the LK layer."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from kornia_lk.checks import all_finite, check_count
from kornia_lk.geometry import input_from_level

__all__ = ["PyramidLevel", "as_levels", "compose_geometry", "level_label", "level_names", "pyramid_levels"]


@dataclass
class PyramidLevel:
    """One pyramid level: a feature map and where its pixels sit in the input image.

    A level pixel ``u`` (pixel-centre convention) lies at input pixel ``x = stride * u + offset``, per axis
    ``(x, y)``. A stride-2 average of pixels ``2u`` and ``2u + 1`` has offset ``0.5``; a pyramid built with
    ``align_corners=False`` resizing by a factor ``s`` has offset ``(s - 1) / 2``.

    Attributes:
        features: ``(B, C, H, W)`` feature map.
        stride: ``(sx, sy)`` input pixels per level pixel.
        offset: ``(ox, oy)`` input-pixel position of level pixel ``(0, 0)``.
        name: optional label (e.g. ``"relu4_3"``).
    """

    features: Tensor
    stride: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.features, Tensor):
            raise ValueError(f"features must be a (B, C, H, W) tensor, got {type(self.features).__name__}")
        if isinstance(self.stride, (int, float)):
            self.stride = (float(self.stride), float(self.stride))
        if isinstance(self.offset, (int, float)):
            self.offset = (float(self.offset), float(self.offset))
        self.stride = (float(self.stride[0]), float(self.stride[1]))
        self.offset = (float(self.offset[0]), float(self.offset[1]))
        if not all(math.isfinite(s) and s > 0 for s in self.stride):
            raise ValueError(f"stride must be finite and > 0 (input pixels per level pixel), got {self.stride}")
        if not all(math.isfinite(o) for o in self.offset):
            raise ValueError(f"offset must be finite, got {self.offset}")

    def input_from_level(self) -> Tensor:
        """``(3, 3)`` matrix mapping level pixels to input pixels, dtype/device of the features."""
        return input_from_level(self.stride, self.offset, self.features)

    def with_features(self, features: Tensor) -> PyramidLevel:
        """The same geometry with other features (e.g. a channel subset)."""
        return PyramidLevel(features, self.stride, self.offset, self.name)

    def cropped(self, margin: int, min_size: int = 16) -> PyramidLevel:
        """The level without ``margin`` level pixels on every side, its geometry kept exact (the offset moves).

        Convolution features near the edge depend on the network's zero padding rather than on the scene, so two
        views of a scene disagree there; cropping keeps the features that move with the scene. Levels whose
        smaller side is below ``min_size`` pixels are returned unchanged: there the border is a large part of
        the level, and cropping it costs more overlap and texture than its bias.

        Example:
            >>> level = PyramidLevel(torch.zeros(1, 8, 20, 30), stride=4.0, offset=1.5).cropped(2)
            >>> tuple(level.features.shape), level.offset
            ((1, 8, 16, 26), (9.5, 9.5))
        """
        margin = check_count(margin, "margin", minimum=0)
        min_size = check_count(min_size, "min_size", minimum=1)
        height, width = self.features.shape[-2:]
        if margin == 0 or min(height, width) < max(min_size, 2 * margin + 1):
            return self
        features = self.features[..., margin : height - margin, margin : width - margin]
        offset = (self.offset[0] + margin * self.stride[0], self.offset[1] + margin * self.stride[1])
        return PyramidLevel(features, self.stride, offset, self.name)


def level_label(level: PyramidLevel, index: int) -> str:
    """A level's name, or ``level{index}`` (``index`` 0-based, finest first) where it has none."""
    return level.name or f"level{index}"


def level_names(levels: Sequence[PyramidLevel]) -> list[str]:
    """The levels' names (:func:`level_label`), finest first.

    Example:
        >>> level_names([PyramidLevel(torch.zeros(1, 1, 4, 4), name="fine"), PyramidLevel(torch.zeros(1, 1, 2, 2))])
        ['fine', 'level1']
    """
    return [level_label(level, index) for index, level in enumerate(levels)]


def compose_geometry(
    outer: tuple[tuple[float, float], tuple[float, float]], inner: tuple[tuple[float, float], tuple[float, float]]
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Compose two ``(stride, offset)`` maps: ``outer(inner(u))``.

    Example:
        >>> compose_geometry(((2.0, 2.0), (0.5, 0.5)), ((2.0, 2.0), (0.5, 0.5)))
        ((4.0, 4.0), (1.5, 1.5))
    """
    (s1, o1), (s2, o2) = outer, inner
    stride = (s1[0] * s2[0], s1[1] * s2[1])
    offset = (s1[0] * o2[0] + o1[0], s1[1] * o2[1] + o1[1])
    return stride, offset


def as_levels(outputs: Sequence[Tensor | PyramidLevel], height: int, width: int) -> list[PyramidLevel]:
    """Wrap plain feature maps as :class:`PyramidLevel` objects, inferring their geometry from their size.

    A map of size ``(h, w)`` computed from an ``(height, width)`` image is taken to have stride
    ``(width / w, height / h)`` and offset ``(stride - 1) / 2`` (resizing with ``align_corners=False``, strided
    convolutions and poolings centred on their window). Pass :class:`PyramidLevel` objects where that is not so.

    Args:
        outputs: ``(B, C_l, H_l, W_l)`` tensors or levels, finest first.
        height: input image height.
        width: input image width.
    """
    levels = []
    for index, item in enumerate(outputs):
        if isinstance(item, PyramidLevel):
            levels.append(item)
            continue
        if not isinstance(item, Tensor) or item.ndim != 4:
            shape = tuple(item.shape) if isinstance(item, Tensor) else type(item).__name__
            raise ValueError(f"pyramid level {index} must be a (B, C, H, W) tensor or a PyramidLevel, got {shape}")
        sx, sy = width / item.shape[-1], height / item.shape[-2]
        levels.append(PyramidLevel(item, (sx, sy), ((sx - 1) / 2, (sy - 1) / 2)))
    return levels


def pyramid_levels(pyramid: Callable[[Tensor], Sequence[Tensor | PyramidLevel]], images: Tensor) -> list[PyramidLevel]:
    """Run a pyramid on ``(B, C, H, W)`` images and return its levels (:func:`as_levels`), finest first.

    Non-finite pixels (NaN marks pixels to ignore) never enter the pyramid: it runs on the images with those pixels
    set to 0, and the features that depend on them (found by one gradient-free pass over the images as given) are
    NaN, which the LK solver masks. So no NaN reaches a feature's gradient or the pyramid's weights; images that are
    finite everywhere cost one pass, as a plain call.

    Example:
        >>> images = torch.rand(1, 3, 8, 8)
        >>> images[..., 0, 0] = float("nan")
        >>> level = pyramid_levels(lambda x: [torch.nn.functional.avg_pool2d(x, 2)], images)[0]
        >>> torch.isnan(level.features[0, 0]).nonzero().tolist(), tuple(level.features.shape)
        ([[0, 0]], (1, 3, 4, 4))
    """
    height, width = images.shape[-2:]
    if all_finite(images):
        return as_levels(pyramid(images), height, width)
    finite = torch.isfinite(images)
    with torch.no_grad():
        probe = as_levels(pyramid(images), height, width)
    levels = as_levels(pyramid(torch.where(finite, images, torch.zeros_like(images))), height, width)
    return [
        level.with_features(
            torch.where(torch.isfinite(mark.features), level.features, torch.full_like(level.features, torch.nan))
        )
        for level, mark in zip(levels, probe, strict=True)
    ]
