"""Channel selection: score a pyramid's channels (texturedness, stability), choose a subset, align on it.

A :class:`ChannelSelection` holds per-level scores from :func:`score_channels` and the channels chosen from them
(:meth:`~ChannelSelection.choose`); pass it as ``LucasKanade(channels=selection)``, ``align(..., channels=...)``,
to the mosaic tracker, or wrap a pyramid in :class:`SelectedPyramid`. Saved as JSON, it is checked against the
pyramid it is used with.
"""

from __future__ import annotations

from kornia_lk.selection.channels import CRITERIA, ChannelSelection
from kornia_lk.selection.pyramid import SelectedPyramid, describe_pyramid, select_levels
from kornia_lk.selection.scores import channel_energy, instability, level_instability, texturedness
from kornia_lk.selection.scoring import DEAD_FRACTION, score_channels

__all__ = [
    "CRITERIA",
    "DEAD_FRACTION",
    "ChannelSelection",
    "SelectedPyramid",
    "channel_energy",
    "describe_pyramid",
    "instability",
    "level_instability",
    "score_channels",
    "select_levels",
    "texturedness",
]
