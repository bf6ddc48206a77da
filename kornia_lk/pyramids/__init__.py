"""Feature pyramids: any module mapping images to a list of :class:`PyramidLevel` (finest first)."""

from __future__ import annotations

import difflib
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
from kornia_lk.pyramids.torchvision_models import (
    BACKBONE_NAMES,
    backbone_levels,
    backbone_weights,
    torchvision_pyramid,
    unsupported_backbone,
    weights_cache_path,
)
from kornia_lk.pyramids.vgg import VGG16_CHANNELS, VGG16_LEVEL_NAMES, VGG16Pyramid

__all__ = [
    "BACKBONE_NAMES",
    "CNN_PYRAMID_NAMES",
    "DEFAULT_PRECISION",
    "PRECISIONS",
    "PYRAMID_NAMES",
    "TORCHVISION_PREFIX",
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
    "backbone_levels",
    "backbone_name",
    "backbone_weights",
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
    "torchvision_pyramid",
    "unsupported_backbone",
    "weights_cache_path",
]

#: Names accepted by :func:`make_pyramid`, the functional API and the command line, besides the torchvision
#: backbones of :data:`BACKBONE_NAMES`.
PYRAMID_NAMES = ("rgb", "gray", "vgg16", "sift")

#: The names among :data:`PYRAMID_NAMES` of CNN pyramids, which take ``weights=`` and ``precision=`` (as every
#: torchvision backbone name does).
CNN_PYRAMID_NAMES = ("vgg16",)

#: The prefix that names torchvision's model where a name is taken (``"torchvision:vgg16"``).
TORCHVISION_PREFIX = "torchvision:"


def backbone_name(pyramid: object) -> str | None:
    """The torchvision backbone a :func:`make_pyramid` name stands for, ``None`` for the other names and modules.

    Every name of :data:`BACKBONE_NAMES` but ``"vgg16"`` (the project's :class:`VGG16Pyramid`), and any of them
    after ``"torchvision:"``.

    Example:
        >>> backbone_name("resnet18"), backbone_name("torchvision:vgg16"), backbone_name("vgg16")
        ('resnet18', 'vgg16', None)
    """
    if not isinstance(pyramid, str):
        return None
    if pyramid.startswith(TORCHVISION_PREFIX):
        return pyramid.removeprefix(TORCHVISION_PREFIX)
    return pyramid if pyramid in BACKBONE_NAMES and pyramid not in PYRAMID_NAMES else None


def make_pyramid(pyramid: str | Callable, **kwargs) -> Callable:
    """A pyramid module from its name, or pass a module (any callable returning levels) through unchanged.

    Args:
        pyramid: ``"rgb"`` / ``"gray"`` (:class:`ImagePyramid`), ``"vgg16"`` (:class:`VGG16Pyramid`, ``hed``
            weights by default), ``"sift"`` (:class:`DenseSIFTPyramid`), a torchvision backbone of
            :data:`BACKBONE_NAMES` (``"resnet18"``, ``"convnext_tiny"``, ...; torchvision's VGG-16 as
            ``"torchvision:vgg16"``), built by :func:`torchvision_pyramid` with its ``DEFAULT`` weights unless
            ``weights=`` says otherwise, in eval mode), or a module.
        **kwargs: constructor arguments of the named pyramid (e.g. ``num_levels``, ``weights``, ``levels``,
            ``return_nodes``, ``precision``). ``precision="fp32"`` (or ``None``) is accepted by every name (the
            image and SIFT pyramids compute in the input's dtype); ``"bf16"`` only by the CNN pyramids.
    """
    if isinstance(pyramid, str):
        if pyramid in PYRAMID_NAMES and pyramid not in CNN_PYRAMID_NAMES and "precision" in kwargs:
            precision = kwargs.pop("precision")
            if precision is not None and check_precision(precision) != "fp32":
                raise ValueError(
                    f"precision={precision!r} applies to the CNN pyramids ({', '.join(CNN_PYRAMID_NAMES)} and the "
                    f"torchvision backbones), not {pyramid!r}, which computes in the input's dtype"
                )
        if pyramid in ("rgb", "gray"):
            return ImagePyramid(mode=pyramid, **kwargs)
        if pyramid == "vgg16":
            return VGG16Pyramid(**kwargs)
        if pyramid == "sift":
            return DenseSIFTPyramid(**kwargs)
        name = backbone_name(pyramid)
        if name is not None:
            return torchvision_pyramid(name, **kwargs)
        raise ValueError(_unknown(pyramid))
    if callable(pyramid):
        return pyramid
    raise ValueError(
        f"pyramid must be one of {PYRAMID_NAMES}, a torchvision backbone name or an nn.Module, got "
        f"{type(pyramid).__name__}"
    )


def _unknown(name: str) -> str:
    """The error of an unknown pyramid name: the valid names, and the closest ones."""
    reason = unsupported_backbone(name)
    if reason is not None:
        return f"pyramid {reason}, or name one of {', '.join(PYRAMID_NAMES)} or {', '.join(BACKBONE_NAMES)}"
    close = difflib.get_close_matches(name, (*PYRAMID_NAMES, *BACKBONE_NAMES), n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return (
        f"pyramid must be one of {', '.join(PYRAMID_NAMES)}, a torchvision backbone ({', '.join(BACKBONE_NAMES)}; "
        f"torchvision's VGG-16 as torchvision:vgg16) or an nn.Module, got {name!r}{hint}"
    )
