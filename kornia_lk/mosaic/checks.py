"""Boundary checks of the mosaic stages: rotations, pose guesses, intrinsics, sizes, panorama extents and image
batches.

Images follow the rules of every image input, :func:`kornia_lk.checks.check_images` (and
:func:`kornia_lk.checks.check_unit_range` for the tracker's frames); :func:`check_image_batch` adds only what the
mosaic needs besides.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from kornia.geometry.liegroup import So3
from torch import Tensor

from kornia_lk.checks import check_images, check_unit_range

__all__ = [
    "ROTATION_TOLERANCE",
    "Extent",
    "check_extent",
    "check_frame",
    "check_frame_values",
    "check_image_batch",
    "check_intrinsics",
    "check_pose_guess",
    "check_rotations",
    "check_sequence_frame",
    "check_size",
]

#: A panorama's ``(lon_min, lon_max, lat_min, lat_max)`` in radians.
Extent = tuple[float, float, float, float]

#: Largest entry of ``|R^T R - I|`` of a pose guess taken as a rotation matrix (a guess stored with 4 decimals is
#: about 1e-4 off, a scaled or sheared matrix such as ``2 * I`` far more).
ROTATION_TOLERANCE = 1e-3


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


def check_pose_guess(rotation: Tensor, name: str = "rotation") -> Tensor:
    """One world-from-camera rotation given as a guess: a ``(3, 3)`` (or ``(1, 3, 3)``) rotation matrix, orthonormal
    within :data:`ROTATION_TOLERANCE` (largest entry of ``|R^T R - I|``) with determinant +1, or a ``(3,)`` (or
    ``(1, 3)``) axis-angle vector in radians; finite and floating either way. Returns the ``(3, 3)`` rotation matrix
    (a matrix off by more than rounding is replaced by its nearest rotation); errors name ``name`` and the rule.

    Example:
        >>> check_pose_guess(torch.tensor([0.0, 0.1, 0.0])).shape
        torch.Size([3, 3])
        >>> check_pose_guess(2 * torch.eye(3))
        Traceback (most recent call last):
        ...
        ValueError: rotation must be a rotation matrix (R^T R = I within 0.001, det +1), got |R^T R - I| up to 3
    """
    rule = "a (3, 3) rotation matrix or a (3,) axis-angle vector (radians)"
    if not isinstance(rotation, Tensor):
        raise ValueError(f"{name} must be {rule}, got {type(rotation).__name__}")
    if not rotation.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor ({rule}), got {rotation.dtype}")
    shape = tuple(rotation.shape)
    if shape in ((3,), (1, 3)):
        if not bool(torch.isfinite(rotation).all()):
            raise ValueError(f"{name} must be finite, got the axis-angle vector {rotation.tolist()}")
        return So3.exp(rotation.reshape(1, 3)).matrix()[0]
    if shape not in ((3, 3), (1, 3, 3)):
        raise ValueError(f"{name} must be {rule}, got shape {shape}")
    matrix = rotation.reshape(3, 3)
    if not bool(torch.isfinite(matrix).all()):
        raise ValueError(f"{name} must be finite, got {matrix.tolist()}")
    precise = matrix.double()
    deviation = float((precise.T @ precise - torch.eye(3, dtype=torch.float64)).abs().max())
    if deviation > ROTATION_TOLERANCE:
        raise ValueError(
            f"{name} must be a rotation matrix (R^T R = I within {ROTATION_TOLERANCE:g}, det +1), got |R^T R - I| "
            f"up to {deviation:.3g}"
        )
    if float(torch.linalg.det(precise)) < 0.0:
        raise ValueError(f"{name} must be a rotation matrix (det +1), got a reflection (det -1)")
    if deviation > 16 * torch.finfo(matrix.dtype).eps:  # off by more than rounding: the nearest rotation
        u, _, vh = torch.linalg.svd(precise)
        matrix = (u @ vh).to(matrix.dtype)
    return matrix


def check_frame_values(frame: Tensor, name: str = "frame") -> None:
    """Finite values of a float frame lie in ``[0, 1]`` (:func:`kornia_lk.checks.check_unit_range`): a 0-255 frame
    is refused rather than tracked as an over-exposed one; non-finite values are left to the caller."""
    try:
        check_unit_range(frame, name)
    except ValueError as error:
        if float(torch.nan_to_num(frame, nan=0.0, posinf=0.0, neginf=0.0).amax()) > 1.0:
            raise ValueError(f"{error}: divide 8-bit (0-255) values by 255") from None
        raise


def check_frame(frame: Tensor, name: str = "frame") -> Tensor:
    """One RGB video frame: ``(1, 3, H, W)`` or ``(3, H, W)`` (returned as ``(1, 3, H, W)``), floating, at least 8x8
    pixels, finite values in ``[0, 1]`` (:func:`check_frame_values`); errors name ``name``."""
    if isinstance(frame, Tensor) and frame.ndim == 3:
        frame = frame[None]
    check_image_batch(frame, name, channels=3)
    if frame.shape[0] != 1:
        raise ValueError(f"{name} must be a (1, 3, H, W) or (3, H, W) RGB tensor, got {tuple(frame.shape)}")
    if min(frame.shape[-2:]) < 8:
        raise ValueError(f"{name} must be at least 8x8 pixels, got {tuple(frame.shape[-2:])}")
    check_frame_values(frame, name)
    return frame


def check_sequence_frame(
    frame: Tensor, size: tuple[int, int] | None, setup: Callable[[Tensor], None], name: str = "frame"
) -> Tensor:
    """A frame of a tracked sequence: :func:`check_frame`, then ``setup(frame)`` for the first one (``size`` still
    ``None``), else the same ``(H, W)`` as the first frame (``size``) or a ``ValueError``. Returns the frame
    ``(1, 3, H, W)``; the trackers of :mod:`kornia_lk.mosaic` and :mod:`kornia_lk.tracking` share this rule."""
    frame = check_frame(frame, name)
    if size is None:
        setup(frame)
    elif tuple(frame.shape[-2:]) != tuple(size):
        raise ValueError(f"{name} must be {tuple(size)} (H, W) like the first frame, got {tuple(frame.shape[-2:])}")
    return frame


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
