"""kornia-lk: robust dense image alignment over any feature pyramid."""

from __future__ import annotations

from kornia_lk.lk import LucasKanade, align
from kornia_lk.prepared import LevelCosts, PreparedTemplate
from kornia_lk.pyramids import DenseSIFTPyramid, ImagePyramid, PyramidLevel, TorchvisionPyramid, VGG16Pyramid
from kornia_lk.result import AlignmentResult
from kornia_lk.roi import crop_region
from kornia_lk.selection import ChannelSelection, SelectedPyramid, score_channels
from kornia_lk.solver import SolverOptions, Status
from kornia_lk.warps import Affine, Homography, Rotation, Translation, Warp

__all__ = [
    "Affine",
    "AlignmentResult",
    "ChannelSelection",
    "DenseSIFTPyramid",
    "Homography",
    "ImagePyramid",
    "LevelCosts",
    "LucasKanade",
    "PreparedTemplate",
    "PyramidLevel",
    "Rotation",
    "SelectedPyramid",
    "SolverOptions",
    "Status",
    "TorchvisionPyramid",
    "Translation",
    "VGG16Pyramid",
    "Warp",
    "align",
    "crop_region",
    "score_channels",
]

__version__ = "0.1.0"
