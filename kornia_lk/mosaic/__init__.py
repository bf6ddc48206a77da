"""Spherical mosaicing: rotation tracking against a keyframe map, equirectangular projection, feather blending.

The stages are separate, as in a stitching pipeline: :class:`RotationTracker` estimates world-from-camera rotations
(:mod:`~kornia_lk.mosaic.tracker`; its settings :class:`TrackerConfig` in :mod:`~kornia_lk.mosaic.config`, its parts
in :mod:`~kornia_lk.mosaic.quality`, :mod:`~kornia_lk.mosaic.prediction`, :mod:`~kornia_lk.mosaic.recovery`, the
global search :mod:`~kornia_lk.mosaic.search` (with :mod:`~kornia_lk.mosaic.evidence`),
:mod:`~kornia_lk.mosaic.tracked` and the map in :mod:`~kornia_lk.mosaic.keyframes`; after tracking,
:func:`refine_map` aligns every pair of overlapping keyframes and refines their rotations jointly,
:mod:`~kornia_lk.mosaic.consistency` and :mod:`~kornia_lk.mosaic.graph`), :func:`project_to_panorama` warps images
onto the sphere (:mod:`~kornia_lk.mosaic.projection`, which also states the axes), and :func:`feather_composite`
blends them (:mod:`~kornia_lk.mosaic.compositing`); :func:`render_panorama` chains the last two, and
:func:`coverage_image` pictures how many frames cover each of its pixels (:mod:`~kornia_lk.mosaic.coverage`).
Frames of different sizes are centred on one canvas (:mod:`~kornia_lk.mosaic.canvas`, :func:`render_frames`);
:func:`estimate_fov` finds the field of view of an uncalibrated sequence (:mod:`~kornia_lk.mosaic.focal`).
:func:`render_rotation_sequence` renders test sequences of a camera rotating in front of a real image. Inputs are
checked at these boundaries (:mod:`~kornia_lk.mosaic.checks`).
"""

from __future__ import annotations

from kornia_lk.mosaic.canvas import FrameCanvas, canvas_size, render_frames
from kornia_lk.mosaic.compositing import Panorama, feather_composite, feather_weights, render_panorama
from kornia_lk.mosaic.config import MOTION_MODELS, QUALITY_SOURCES, TrackerConfig
from kornia_lk.mosaic.consistency import MapRefinement, refine_map
from kornia_lk.mosaic.coverage import coverage_image, coverage_record
from kornia_lk.mosaic.focal import FovEstimate, estimate_fov
from kornia_lk.mosaic.keyframes import Keyframe, KeyframeMap, view_overlap
from kornia_lk.mosaic.projection import (
    camera_rays,
    equirectangular_rays,
    footprint_extent,
    lonlat_to_rays,
    pan_tilt_rotation,
    panorama_size,
    project_to_panorama,
    rays_to_lonlat,
    sample_panorama,
)
from kornia_lk.mosaic.quality import warped_gradient_ncc
from kornia_lk.mosaic.search import FOUND, RotationSearch, SearchStart, search_offsets
from kornia_lk.mosaic.synthetic import relight, render_rotation_sequence
from kornia_lk.mosaic.tracked import TrackedFrame
from kornia_lk.mosaic.tracker import CNN_BORDER_CROP, TRACKER_VGG16_LEVELS, RotationTracker

__all__ = [
    "CNN_BORDER_CROP",
    "FOUND",
    "MOTION_MODELS",
    "QUALITY_SOURCES",
    "TRACKER_VGG16_LEVELS",
    "FovEstimate",
    "FrameCanvas",
    "Keyframe",
    "KeyframeMap",
    "MapRefinement",
    "Panorama",
    "RotationSearch",
    "RotationTracker",
    "SearchStart",
    "TrackedFrame",
    "TrackerConfig",
    "camera_rays",
    "canvas_size",
    "coverage_image",
    "coverage_record",
    "equirectangular_rays",
    "estimate_fov",
    "feather_composite",
    "feather_weights",
    "footprint_extent",
    "lonlat_to_rays",
    "pan_tilt_rotation",
    "panorama_size",
    "project_to_panorama",
    "rays_to_lonlat",
    "refine_map",
    "relight",
    "render_frames",
    "render_panorama",
    "render_rotation_sequence",
    "sample_panorama",
    "search_offsets",
    "view_overlap",
    "warped_gradient_ncc",
]
