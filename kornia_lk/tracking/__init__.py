"""Planar tracking through a sequence with any warp: keyframes, loss detection, a region of interest.

:class:`PlanarTracker` aligns each frame to a keyframe with the inverse-compositional LK layer and reports the
matrix from first-frame pixels to the frame's (:mod:`~kornia_lk.tracking.tracker`); its settings are
:class:`TrackingConfig` (:mod:`~kornia_lk.tracking.config`), its state :mod:`~kornia_lk.tracking.keyframes`, the
region of interest :mod:`~kornia_lk.tracking.region`, and what it reports :class:`FrameTrack` and :class:`Track`
(:mod:`~kornia_lk.tracking.result`). Alignments are scored with :mod:`kornia_lk.quality`. Stabilised frames are the
frames warped into the first frame's geometry, :func:`kornia_lk.visualize.warp_to_template`.
"""

from __future__ import annotations

from kornia_lk.tracking.config import MOTION_MODELS, TRACKING_WARPS, TrackingConfig
from kornia_lk.tracking.keyframes import PlaneKeyframe
from kornia_lk.tracking.region import check_region
from kornia_lk.tracking.result import KEYFRAME, LOST, RELOCALISED, STATUSES, TRACKED, FrameTrack, Track
from kornia_lk.tracking.tracker import PlanarTracker

__all__ = [
    "KEYFRAME",
    "LOST",
    "MOTION_MODELS",
    "RELOCALISED",
    "STATUSES",
    "TRACKED",
    "TRACKING_WARPS",
    "FrameTrack",
    "PlanarTracker",
    "PlaneKeyframe",
    "Track",
    "TrackingConfig",
    "check_region",
]
