"""Random ground-truth warps of training pairs: 4-point homography perturbations and camera rotations.

Every matrix is a pixel matrix ``M`` (template -> reference, ``x_r ~ M x_t``, pixel centres at integers, see
:mod:`kornia_lk.geometry`). The draws are pure functions of the ``torch.Generator`` they are given (CPU), so that a
dataset item is reproducible from its seed alone.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.transform import get_perspective_transform
from torch import Tensor

from kornia_lk.checks import check_number
from kornia_lk.geometry import apply_matrix, image_corners
from kornia_lk.warps.rotation import intrinsics_from_fov
from kornia_lk.warps.so3 import rotation_matrix

__all__ = ["WARPS", "crop_intrinsics", "random_homography", "random_rotation", "random_warp", "warp_reach"]

#: Values of ``warp`` in the training datasets.
WARPS = ("homography", "rotation")

#: Corner displacements of :func:`random_homography` have lengths ``shift * w_i / mean(w)`` with
#: ``w_i ~ U(_LENGTH_LOW, 1)``: each corner moves by between ``0.4 shift`` and ``2.29 shift``.
_LENGTH_LOW = 0.25


def crop_intrinsics(height: int, width: int, fov: float, like: Tensor | None = None) -> Tensor:
    """Pinhole intrinsics of a ``(height, width)`` crop with a horizontal field of view of ``fov`` degrees.

    Square pixels, principal point at the crop's centre ``((width - 1) / 2, (height - 1) / 2)`` (pixel centres at
    integers), focal length ``width / 2 / tan(fov / 2)``: :func:`kornia_lk.warps.intrinsics_from_fov`.

    Args:
        height: crop height in pixels.
        width: crop width in pixels.
        fov: horizontal field of view in degrees, in ``(0, 180)``.
        like: a tensor whose dtype and device ``K`` takes (float32 on the CPU without it).

    Returns:
        ``(3, 3)`` matrix ``K``.

    Example:
        >>> crop_intrinsics(3, 5, 90.0)
        tensor([[2.5000, 0.0000, 2.0000],
                [0.0000, 2.5000, 1.0000],
                [0.0000, 0.0000, 1.0000]])
    """
    fov = check_number(fov, "fov", minimum=0.0, maximum=180.0, above=True, below=True)
    device, dtype = (None, None) if like is None else (like.device, like.dtype)
    return intrinsics_from_fov(fov, height, width, device=device, dtype=dtype)


def random_homography(
    height: int, width: int, shift: float, generator: torch.Generator, dtype: torch.dtype = torch.float64
) -> Tensor:
    """A random 4-point perturbation of the identity whose corner displacements have a mean length of ``shift``.

    The four outer corners of the template (those of :func:`kornia_lk.geometry.image_corners`, the ones
    :func:`kornia_lk.geometry.corner_error` measures) move in uniformly random directions by lengths
    ``shift * w_i / mean(w)``, ``w_i ~ U(0.25, 1)``: their mean is exactly ``shift`` (so the identity has a corner
    error of ``shift`` against the result), and no corner moves by more than ``2.29 shift``.

    Args:
        height: template height in pixels.
        width: template width in pixels.
        shift: mean corner displacement in pixels, ``>= 0``.
        generator: the CPU generator of every draw.
        dtype: dtype of the result (computed in float64).

    Returns:
        ``(3, 3)`` pixel matrix template -> reference.

    Example:
        >>> from kornia_lk.geometry import corner_error
        >>> m = random_homography(32, 48, 4.0, torch.Generator().manual_seed(0))
        >>> corner_error(m[None], torch.eye(3, dtype=m.dtype), 32, 48)
        tensor([4.0000], dtype=torch.float64)
    """
    shift = check_number(shift, "shift", minimum=0.0)
    corners = image_corners(height, width, dtype=torch.float64)
    weights = torch.rand(4, generator=generator, dtype=torch.float64) * (1.0 - _LENGTH_LOW) + _LENGTH_LOW
    angles = torch.rand(4, generator=generator, dtype=torch.float64) * (2.0 * math.pi)
    lengths = shift * weights / weights.mean()
    moved = corners + lengths[:, None] * torch.stack([angles.cos(), angles.sin()], dim=-1)
    matrix = get_perspective_transform(corners[None], moved[None])[0]
    return (matrix / matrix[2, 2]).to(dtype)


def random_rotation(K: Tensor, angle: float | Tensor, generator: torch.Generator) -> Tensor:
    """The pixel matrix ``K R K^-1`` of a camera rotation ``R = exp(angle * axis)``, axis uniform on the sphere.

    ``R`` maps the template's rays to the reference's (``x_r ~ K R K^-1 x_t``), the convention of
    :class:`kornia_lk.warps.Rotation`.

    Args:
        K: ``(3, 3)`` intrinsics of the crop (e.g. :func:`crop_intrinsics`).
        angle: rotation angle in radians.
        generator: the CPU generator drawing the axis.

    Returns:
        ``(3, 3)`` pixel matrix with the dtype and device of ``K`` (computed in float64).

    Example:
        >>> K = crop_intrinsics(32, 48, 60.0, like=torch.zeros((), dtype=torch.float64))
        >>> m = random_rotation(K, 0.1, torch.Generator().manual_seed(0))
        >>> rotation = torch.linalg.inv(K) @ m @ K
        >>> round(float(torch.arccos((rotation.trace() - 1) / 2)), 6)
        0.1
    """
    if not isinstance(K, Tensor) or K.shape != (3, 3):
        raise ValueError(f"K must be a (3, 3) intrinsics tensor, got {getattr(K, 'shape', type(K).__name__)}")
    angle = check_number(float(angle), "angle")
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm().clamp_min(1e-12)
    k = K.detach().to(device="cpu", dtype=torch.float64)
    matrix = k @ rotation_matrix(angle * axis) @ torch.linalg.inv(k)
    return matrix.to(device=K.device, dtype=K.dtype)


def random_warp(
    warp: str, height: int, width: int, magnitude: tuple[float, float], K: Tensor, generator: torch.Generator
) -> Tensor:
    """A float64 ``(3, 3)`` ground truth of kind ``warp`` with its size drawn from ``U(magnitude)``: a homography
    with that mean corner shift (pixels) or a rotation by that angle (radians) with intrinsics ``K``."""
    low, high = magnitude
    size = low + (high - low) * float(torch.rand((), generator=generator, dtype=torch.float64))
    if warp == "homography":
        return random_homography(height, width, size, generator)
    if warp == "rotation":
        return random_rotation(K.to(torch.float64), size, generator)
    raise ValueError(f"warp must be one of {WARPS}, got {warp!r}")


def warp_reach(warp: str, height: int, width: int, magnitude: float, K: Tensor) -> int:
    """How far, in pixels, outside a ``(height, width)`` template the reference of a warp of at most ``magnitude``
    reaches: the margin a source needs around the crop (a bound for homographies; for rotations the largest
    over 26 axes, so that the per-pair placement rarely needs more).

    Example:
        >>> warp_reach("homography", 32, 48, 4.0, crop_intrinsics(32, 48, 60.0))
        14
    """
    if warp == "homography":
        # corners move by <= shift / mean(w) <= 2.29 shift; the inverse's second-order terms add a little
        return math.ceil(1.25 * magnitude / ((1.0 + 3.0 * _LENGTH_LOW) / 4.0)) + 2
    if warp != "rotation":
        raise ValueError(f"warp must be one of {WARPS}, got {warp!r}")
    steps = torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)
    axes = torch.cartesian_prod(steps, steps, steps)
    axes = axes[axes.abs().sum(-1) > 0]
    axes = axes / axes.norm(dim=-1, keepdim=True)
    k = K.detach().to(device="cpu", dtype=torch.float64)
    inverse = k @ rotation_matrix(-magnitude * axes) @ torch.linalg.inv(k)  # reference -> template, (26, 3, 3)
    corners = image_corners(height, width, dtype=torch.float64)
    w = (torch.cat([corners, torch.ones(4, 1, dtype=torch.float64)], -1) @ inverse.transpose(-1, -2))[..., 2]
    if bool((w <= 1e-6).any()):  # some corner leaves the field of view: no finite box, cap the reach
        return 2 * max(height, width)
    mapped = apply_matrix(inverse, corners)
    beyond = torch.cat([-0.5 - mapped[..., 0], mapped[..., 0] - (width - 0.5)]).amax()
    beyond = torch.maximum(beyond, torch.cat([-0.5 - mapped[..., 1], mapped[..., 1] - (height - 0.5)]).amax())
    return min(math.ceil(float(beyond.clamp_min(0.0))) + 2, 2 * max(height, width))
