"""Boundary checks of the mosaic stages: rotations, intrinsics, sizes, panorama extents and image batches.

Images follow the rule of every image input, :func:`kornia_lk.checks.check_images`; :func:`check_image_batch`
adds only what the mosaic needs besides.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from kornia_lk.checks import check_images

__all__ = ["Extent", "check_extent", "check_image_batch", "check_intrinsics", "check_rotations", "check_size"]

#: A panorama's ``(lon_min, lon_max, lat_min, lat_max)`` in radians.
Extent = tuple[float, float, float, float]


def check_rotations(rotations: Tensor, name: str, batch: int | None = None) -> Tensor:
    """``(N, 3, 3)`` floating rotations (a single ``(3, 3)`` becomes ``(1, 3, 3)``); errors name ``name``."""
    if not isinstance(rotations, Tensor):
        raise ValueError(f"{name} must be a (N, 3, 3) tensor of rotation matrices, got {type(rotations).__name__}")
    if rotations.ndim == 2 and rotations.shape == (3, 3):
        rotations = rotations[None]
    if rotations.ndim != 3 or rotations.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must be a (N, 3, 3) tensor of rotation matrices, got {tuple(rotations.shape)}")
    if not rotations.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {rotations.dtype}")
    if batch is not None and rotations.shape[0] != batch:
        raise ValueError(f"{name} must hold {batch} rotations, got {rotations.shape[0]}")
    if not torch.isfinite(rotations).all():
        raise ValueError(f"{name} must be finite")
    return rotations


def check_intrinsics(K: Tensor, name: str = "K", batch: int | None = None) -> Tensor:
    """``(3, 3)`` or ``(N, 3, 3)`` floating, finite, invertible intrinsics, returned as ``(1|N, 3, 3)``."""
    if not isinstance(K, Tensor) or K.shape[-2:] != (3, 3) or K.ndim not in (2, 3):
        shape = tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__
        raise ValueError(f"{name} must be a (3, 3) or (N, 3, 3) intrinsics tensor, got {shape}")
    if not K.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {K.dtype}")
    K = K.reshape(-1, 3, 3)
    if batch is not None and K.shape[0] not in (1, batch):
        raise ValueError(f"{name} must be (3, 3) or ({batch}, 3, 3), got {tuple(K.shape)}")
    if not torch.isfinite(K).all() or (torch.det(K.double()).abs() < 1e-12).any():
        raise ValueError(f"{name} must be finite and invertible")
    return K


def check_size(size: tuple[int, int], name: str = "size") -> tuple[int, int]:
    """A ``(height, width)`` pair of positive ints."""
    if not isinstance(size, (tuple, list)) or len(size) != 2 or any(int(s) != s or s < 1 for s in size):
        raise ValueError(f"{name} must be a (height, width) pair of positive ints, got {size!r}")
    return int(size[0]), int(size[1])


def check_extent(extent: Extent, name: str = "extent") -> Extent:
    """``(lon_min, lon_max, lat_min, lat_max)`` radians with ``0 < lon span <= 2 pi`` and ``-pi/2 <= lat <= pi/2``."""
    if not isinstance(extent, (tuple, list)) or len(extent) != 4:
        raise ValueError(f"{name} must be (lon_min, lon_max, lat_min, lat_max) in radians, got {extent!r}")
    lon_min, lon_max, lat_min, lat_max = (float(v) for v in extent)
    if not all(math.isfinite(v) for v in (lon_min, lon_max, lat_min, lat_max)):
        raise ValueError(f"{name} must be finite, got {extent!r}")
    if not 0.0 < lon_max - lon_min <= 2.0 * math.pi + 1e-9:
        raise ValueError(f"{name} needs 0 < lon_max - lon_min <= 2 pi, got {extent!r}")
    if not -math.pi / 2 - 1e-9 <= lat_min < lat_max <= math.pi / 2 + 1e-9:
        raise ValueError(f"{name} needs -pi/2 <= lat_min < lat_max <= pi/2, got {extent!r}")
    return lon_min, lon_max, lat_min, lat_max


def check_image_batch(images: Tensor, name: str, channels: int | None = None) -> Tensor:
    """The images of the mosaic stages: :func:`kornia_lk.checks.check_images` (a floating ``(N, C, H, W)`` tensor of
    at least 2x2 pixels, the rule of every image input), plus what the mosaic needs besides: at least one image and
    one channel, and exactly ``channels`` channels when given. Returns ``images``; errors name ``name``."""
    check_images(images, name)
    if images.shape[0] < 1 or images.shape[1] < 1:
        raise ValueError(f"{name} must hold at least one image of at least one channel, got {tuple(images.shape)}")
    if channels is not None and images.shape[1] != channels:
        raise ValueError(f"{name} must have {channels} channels (N, {channels}, H, W), got {tuple(images.shape)}")
    return images
