"""A pyramid restricted to a selection's channels, computing only what the selection needs where it can."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from torch import Tensor, nn

from kornia_lk.pyramids import (
    VGG16_LEVEL_NAMES,
    CroppedPyramid,
    DenseSIFTPyramid,
    ImagePyramid,
    PyramidLevel,
    ResizedPyramid,
    TorchvisionPyramid,
    VGG16Pyramid,
    as_levels,
    level_names,
)
from kornia_lk.selection.channels import ChannelSelection

__all__ = ["SelectedPyramid", "describe_pyramid", "select_levels"]


def describe_pyramid(pyramid: Callable) -> tuple[str, str | None]:
    """``(kind, weights)`` of a pyramid, as a :class:`~kornia_lk.selection.ChannelSelection` records it:
    ``("vgg16", "hed")``, ``("rgb", None)``, ``("torchvision:resnet", None)``, or the class name of any other
    module (weights files by their file name); resize, crop and selection wrappers are looked through.

    Example:
        >>> describe_pyramid(ImagePyramid(3, mode="gray"))
        ('gray', None)
    """
    while isinstance(pyramid, (ResizedPyramid, CroppedPyramid, SelectedPyramid)):
        pyramid = pyramid.pyramid
    if isinstance(pyramid, VGG16Pyramid):
        weights = pyramid.weights_name
        return "vgg16", weights if weights in (None, "hed", "imagenet") else Path(weights).name
    if isinstance(pyramid, ImagePyramid):
        return pyramid.mode, None
    if isinstance(pyramid, DenseSIFTPyramid):
        return "sift", None
    if isinstance(pyramid, TorchvisionPyramid):
        return f"torchvision:{pyramid.model_name}", None
    return type(pyramid).__name__, None


def select_levels(levels: Sequence[PyramidLevel], selection: ChannelSelection) -> list[PyramidLevel]:
    """``levels`` (finest first) with only the selection's chosen channels; levels that hold them already (a
    :class:`SelectedPyramid`'s output) pass unchanged. ``ValueError`` names a level the selection does not cover
    or whose channel count matches neither the level's nor the choice's."""
    selected = []
    for name, level in zip(level_names(levels), levels, strict=True):
        subset = selection.level_subset(name, level.features.shape[1])
        if subset is not None:
            level = level.with_features(level.features.index_select(1, subset.to(level.features.device)))
        selected.append(level)
    return selected


class SelectedPyramid(nn.Module):
    """A pyramid returning only a :class:`~kornia_lk.selection.ChannelSelection`'s chosen channels of each level.

    The selection must have been scored on this kind of pyramid with these weights and cover every level it
    returns (checked here for :class:`~kornia_lk.pyramids.VGG16Pyramid`, at the first call for other pyramids).
    With a :class:`~kornia_lk.pyramids.VGG16Pyramid` the last level's convolution computes only the selected
    output channels (its weights are sliced); every earlier level is computed in full, since all of its channels
    feed the next convolution, and then sliced. Other pyramids are run in full and sliced.

    Args:
        pyramid: the pyramid the selection was scored on.
        selection: a selection with chosen channels (:meth:`~kornia_lk.selection.ChannelSelection.choose`).

    Example:
        >>> from kornia_lk.selection import score_channels
        >>> pyramid = ImagePyramid(2, min_size=8)
        >>> selection = score_channels(pyramid, torch.rand(2, 3, 32, 32)).choose(count=2)
        >>> [level.features.shape[1] for level in SelectedPyramid(pyramid, selection)(torch.rand(1, 3, 32, 32))]
        [2, 2]
    """

    def __init__(self, pyramid: nn.Module | Callable, selection: ChannelSelection) -> None:
        super().__init__()
        if not isinstance(selection, ChannelSelection):
            raise TypeError(f"selection must be a ChannelSelection, got {type(selection).__name__}")
        if not callable(pyramid):
            raise ValueError(f"pyramid must be a module or callable returning levels, got {type(pyramid).__name__}")
        selection.subsets()  # chosen channels are required
        kind, weights = describe_pyramid(pyramid)
        names = None
        if isinstance(pyramid, VGG16Pyramid):
            names = [VGG16_LEVEL_NAMES[index] for index in pyramid.levels]
        selection.check_pyramid(kind, weights, names)
        self.pyramid = pyramid
        self.selection = selection

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        """The selected channels of the wrapped pyramid's levels of ``images`` ``(B, 3, H, W)``, finest first."""
        if isinstance(self.pyramid, VGG16Pyramid):
            levels = self.pyramid(images, channels=self.selection.subsets())
        else:
            levels = as_levels(self.pyramid(images), images.shape[-2], images.shape[-1])
        return select_levels(levels, self.selection)

    def extra_repr(self) -> str:
        return f"channels={[c.numel() for c in self.selection.channels]}, rule={self.selection.rule}"
