"""Feature pyramids: any module mapping images to a list of :class:`PyramidLevel` (finest first)."""

from __future__ import annotations

from collections.abc import Callable

from kornia_lk.pyramids.backbone import TorchvisionPyramid, imagenet_normalize
from kornia_lk.pyramids.base import (
    PyramidLevel,
    as_levels,
    compose_geometry,
    level_label,
    level_names,
    pyramid_levels,
)
from kornia_lk.pyramids.crop import CroppedPyramid
from kornia_lk.pyramids.image import ImagePyramid
from kornia_lk.pyramids.precision import DEFAULT_PRECISION, PRECISIONS, check_precision
from kornia_lk.pyramids.resize import ResizedPyramid, fit_size, resize_geometry, resize_images
from kornia_lk.pyramids.sift import DenseSIFTPyramid, dense_sift_geometry
from kornia_lk.pyramids.vgg import VGG16_CHANNELS, VGG16_LEVEL_NAMES, VGG16Pyramid

__all__ = [
    "CNN_PYRAMID_NAMES",
    "DEFAULT_PRECISION",
    "PRECISIONS",
    "PYRAMID_NAMES",
    "VGG16_CHANNELS",
    "VGG16_LEVEL_NAMES",
    "CroppedPyramid",
    "DenseSIFTPyramid",
    "ImagePyramid",
    "PyramidLevel",
    "ResizedPyramid",
    "TorchvisionPyramid",
    "VGG16Pyramid",
    "as_levels",
    "compose_geometry",
    "dense_sift_geometry",
    "fit_size",
    "imagenet_normalize",
    "level_label",
    "level_names",
    "make_pyramid",
    "pyramid_levels",
    "resize_geometry",
    "resize_images",
]

#: Names accepted by :func:`make_pyramid`, the functional API and the command line.
PYRAMID_NAMES = ("rgb", "gray", "vgg16", "sift")

#: The names among :data:`PYRAMID_NAMES` of CNN pyramids, which take ``weights=`` and ``precision=``.
CNN_PYRAMID_NAMES = ("vgg16",)


def make_pyramid(pyramid: str | Callable, **kwargs) -> Callable:
    """A pyramid module from its name, or pass a module (any callable returning levels) through unchanged.

    Args:
        pyramid: ``"rgb"`` / ``"gray"`` (:class:`ImagePyramid`), ``"vgg16"`` (:class:`VGG16Pyramid`, ``hed``
            weights by default) or ``"sift"`` (:class:`DenseSIFTPyramid`), or a module.
        **kwargs: constructor arguments of the named pyramid (e.g. ``num_levels``, ``weights``, ``levels``,
            ``precision``). ``precision="fp32"`` (or ``None``) is accepted by every name (the image and SIFT
            pyramids compute in the input's dtype); ``"bf16"`` only by the CNN pyramids.
    """
    if isinstance(pyramid, str):
        if pyramid in PYRAMID_NAMES and pyramid not in CNN_PYRAMID_NAMES and "precision" in kwargs:
            precision = kwargs.pop("precision")
            if precision is not None and check_precision(precision) != "fp32":
                raise ValueError(
                    f"precision={precision!r} applies to the CNN pyramids ({', '.join(CNN_PYRAMID_NAMES)}), "
                    f"not {pyramid!r}, which computes in the input's dtype"
                )
        if pyramid in ("rgb", "gray"):
            return ImagePyramid(mode=pyramid, **kwargs)
        if pyramid == "vgg16":
            return VGG16Pyramid(**kwargs)
        if pyramid == "sift":
            return DenseSIFTPyramid(**kwargs)
        raise ValueError(f"pyramid must be one of {PYRAMID_NAMES} or an nn.Module, got {pyramid!r}")
    if callable(pyramid):
        return pyramid
    raise ValueError(f"pyramid must be one of {PYRAMID_NAMES} or an nn.Module, got {type(pyramid).__name__}")
