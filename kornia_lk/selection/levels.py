"""Which channels of each level the LK layer aligns: all, per-level index subsets, or a selection's."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor

from kornia_lk.checks import channel_subsets
from kornia_lk.pyramids import PyramidLevel, level_label
from kornia_lk.selection.channels import ChannelSelection

__all__ = ["LevelChannels"]

Channels = Sequence[Tensor | Sequence[int] | None] | ChannelSelection | None


class LevelChannels:
    """The ``channels=`` argument of :class:`~kornia_lk.LucasKanade`, checked once and applied per level.

    Args:
        channels: ``None`` (all channels), per-level ``None`` / ``(C'_l,)`` index subsets (finest first), or a
            :class:`~kornia_lk.selection.ChannelSelection` with chosen channels, matched to levels by name
            (``level{i}`` for unnamed levels); a level that already holds the chosen channels (a
            :class:`~kornia_lk.selection.SelectedPyramid`'s output) is used as it is.
    """

    def __init__(self, channels: Channels) -> None:
        if isinstance(channels, ChannelSelection):
            channels.subsets()  # chosen channels are required
            self.selection, self.subsets = channels, None
            self.key: tuple | None = ("selection", tuple(tuple(c.tolist()) for c in channels.channels))
            return
        self.selection = None
        self.subsets = channel_subsets(channels)
        listed = self.subsets or []
        self._largest = [None if c is None else int(c.max()) for c in listed]  # known here: no sync per level
        self.key = None if self.subsets is None else tuple(None if c is None else tuple(c.tolist()) for c in listed)

    def check_count(self, num_levels: int) -> None:
        """Per-level subsets must number the pyramid's levels."""
        if self.subsets is not None and len(self.subsets) != num_levels:
            raise ValueError(f"channels has {len(self.subsets)} entries, the pyramid {num_levels} levels")

    def features(self, level: PyramidLevel, index: int) -> Tensor:
        """The aligned channels of ``level``, level ``index`` (0-based, finest first) of its pyramid."""
        features = level.features
        if self.selection is not None:
            subset = self.selection.level_subset(level_label(level, index), features.shape[1])
        else:
            subset = None if self.subsets is None else self.subsets[index]
            if subset is not None and self._largest[index] >= features.shape[1]:
                raise ValueError(
                    f"channels[{index}] indexes channel {self._largest[index]}, but level {index} has "
                    f"{features.shape[1]} channels"
                )
        return features if subset is None else features.index_select(1, subset.to(features.device))
