"""Feature pyramids: any module mapping images to a list of :class:`PyramidLevel` (finest first)."""

from __future__ import annotations

from kornia_lk.pyramids.base import PyramidLevel, as_levels, compose_geometry
from kornia_lk.pyramids.image import ImagePyramid

__all__ = ["PYRAMID_NAMES", "ImagePyramid", "PyramidLevel", "as_levels", "compose_geometry", "make_pyramid"]

#: Names accepted by :func:`make_pyramid`, the functional API and the command line.
PYRAMID_NAMES = ("rgb", "gray")


def make_pyramid(pyramid, **kwargs):
    """A pyramid module from its name (``"rgb"``, ``"gray"``) or pass a module through unchanged."""
    if isinstance(pyramid, str):
        if pyramid in ("rgb", "gray"):
            return ImagePyramid(mode=pyramid, **kwargs)
        raise ValueError(f"pyramid must be one of {PYRAMID_NAMES} or an nn.Module, got {pyramid!r}")
    if callable(pyramid):
        return pyramid
    raise ValueError(f"pyramid must be one of {PYRAMID_NAMES} or an nn.Module, got {type(pyramid).__name__}")
