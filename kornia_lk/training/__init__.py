"""Fine-tuning feature pyramids for alignment with Lightning: pair datasets with exact ground truth, a data module,
the LK-unrolling :class:`AlignmentModule` and its loss, and loading fine-tuned pyramids from checkpoints."""

from __future__ import annotations

from kornia_lk.training.checkpoints import load_pyramid, read_metadata
from kornia_lk.training.datamodule import AlignmentDataModule, split_scenes
from kornia_lk.training.datasets import SyntheticPairs, TimeLapsePairs, image_files
from kornia_lk.training.loss import AlignmentLoss, corner_distance, rotation_angle, warp_errors
from kornia_lk.training.module import AlignmentModule
from kornia_lk.training.photometric import Photometric
from kornia_lk.training.warps import crop_intrinsics, random_homography, random_rotation

__all__ = [
    "AlignmentDataModule",
    "AlignmentLoss",
    "AlignmentModule",
    "Photometric",
    "SyntheticPairs",
    "TimeLapsePairs",
    "corner_distance",
    "crop_intrinsics",
    "image_files",
    "load_pyramid",
    "random_homography",
    "random_rotation",
    "read_metadata",
    "rotation_angle",
    "split_scenes",
    "warp_errors",
]
