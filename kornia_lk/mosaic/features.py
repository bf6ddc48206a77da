"""The tracker's feature pyramid: built from a name, in eval mode, border-cropped for CNNs, restricted to a channel
selection."""

from __future__ import annotations

from collections.abc import Callable

from torch import nn

from kornia_lk.pyramids import CroppedPyramid, TorchvisionPyramid, VGG16Pyramid, make_pyramid
from kornia_lk.selection import ChannelSelection, SelectedPyramid

__all__ = ["CNN_BORDER_CROP", "TRACKER_VGG16_LEVELS", "tracker_pyramid"]

#: VGG-16 levels of ``pyramid="vgg16"`` when ``pyramid_options`` names none: relu2_2 (112x112 on a 224x224 frame)
#: makes the rotation precise, relu5_3 (14x14) gives the wide basin; the other levels are not computed.
TRACKER_VGG16_LEVELS = ("relu2_2", "relu3_3", "relu4_3", "relu5_3")

#: Level pixels cropped from every side of a convolutional backbone's levels when ``border_crop`` is ``None``.
CNN_BORDER_CROP = 2


def tracker_pyramid(
    pyramid: str | nn.Module | Callable,
    pyramid_options: dict | None,
    border_crop: int | None,
    channels: ChannelSelection | None = None,
) -> tuple[nn.Module | Callable, CroppedPyramid, int]:
    """The pyramid a tracker was asked for, and the one it aligns with.

    Args:
        pyramid: a name (:func:`~kornia_lk.pyramids.make_pyramid`; ``"vgg16"`` computes ``TRACKER_VGG16_LEVELS``
            unless ``pyramid_options`` names ``levels``) or a module; modules are put in ``eval()`` mode.
        pyramid_options: constructor arguments of a named pyramid.
        border_crop: level pixels cropped on every side; ``None``: ``CNN_BORDER_CROP`` for CNN backbones, else 0.
        channels: a :class:`~kornia_lk.selection.ChannelSelection` with chosen channels, or ``None`` for all.

    Returns:
        ``(pyramid, aligned, border_crop)``: the pyramid as built, the cropped (and selected) pyramid the
        alignments use, and the crop in use.
    """
    pyramid_options = dict(pyramid_options or {})
    if isinstance(pyramid, str) and pyramid == "vgg16":
        pyramid_options.setdefault("levels", list(TRACKER_VGG16_LEVELS))
    pyramid = make_pyramid(pyramid, **pyramid_options)
    if isinstance(pyramid, nn.Module):
        pyramid.eval()
    if border_crop is None:
        border_crop = CNN_BORDER_CROP if isinstance(pyramid, (VGG16Pyramid, TorchvisionPyramid)) else 0
    if channels is not None and not isinstance(channels, ChannelSelection):
        raise TypeError(f"channels must be a ChannelSelection or None, got {type(channels).__name__}")
    selected = pyramid if channels is None else SelectedPyramid(pyramid, channels)
    return pyramid, CroppedPyramid(selected, border_crop), border_crop
