"""Exposure compensation of images projected onto a panorama: one gain per image (or per image and channel).

The gains minimise, like OpenCV's ``GainCompensator``,

``sum_{i != j} N_ij [ (g_i I_ij - g_j I_ji)^2 / sigma_e^2 + (1 - g_i)^2 / sigma_g^2 ]``

where ``N_ij`` is the number of panorama pixels seen by both images ``i`` and ``j`` and ``I_ij`` the mean of image
``i`` over that overlap. The first term equalises the overlaps, the second keeps the gains near 1 (it fixes the
common scale the first term leaves free). The minimum solves one ``N x N`` linear system (one per channel).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from kornia_lk.mosaic.checks import (
    Extent,
    check_extent,
    check_image_batch,
    check_intrinsics,
    check_rotations,
    check_size,
)
from kornia_lk.mosaic.projection import equirectangular_rays, project_to_panorama

__all__ = [
    "EXPOSURE_MODES",
    "GAIN_ERROR_SIGMA",
    "GAIN_PIXELS",
    "GAIN_SIGMA",
    "estimate_gains",
    "overlap_statistics",
    "solve_gains",
]

#: Exposure compensation modes of :func:`kornia_lk.mosaic.render_panorama`.
EXPOSURE_MODES = ("none", "gain")

#: ``sigma_e``: the overlap-difference scale, in units of images in [0, 1] (OpenCV's 10 grey levels of 255).
GAIN_ERROR_SIGMA = 10.0 / 255.0

#: ``sigma_g``: the prior's scale on the gains. OpenCV uses 0.1, which pulls the gains towards 1 (a 20% step between
#: two half-overlapping images mid-grey is corrected as 17.6%); 1.0 corrects it within 0.1% and still fixes the
#: common scale.
GAIN_SIGMA = 1.0

#: Pixels of the coarse canvas :func:`estimate_gains` measures the overlaps on.
GAIN_PIXELS = 1 << 16


def overlap_statistics(values: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Overlap areas ``N_ij`` and overlap means ``I_ij`` of ``N`` images on a common canvas.

    Args:
        values: ``(N, C, P)`` (or ``(N, C, Hp, Wp)``) images on the panorama.
        valid: ``(N, 1, P)`` (or ``(N, 1, Hp, Wp)``) bool, where each image projects.

    Returns:
        ``counts (N, N)`` (pixels seen by both ``i`` and ``j``; the diagonal is each image's area) and
        ``means (C, N, N)`` with ``means[c, i, j]`` the mean of channel ``c`` of image ``i`` over its overlap with
        ``j`` (0 where there is none).

    Example:
        >>> values = torch.tensor([[[1.0, 1.0, 0.0]], [[0.0, 2.0, 2.0]]])
        >>> valid = values > 0
        >>> counts, means = overlap_statistics(values, valid)
        >>> counts.tolist(), means[0].tolist()
        ([[2.0, 1.0], [1.0, 2.0]], [[1.0, 1.0], [2.0, 2.0]])
    """
    if not isinstance(values, Tensor) or values.ndim not in (3, 4) or not values.is_floating_point():
        raise ValueError(f"values must be a floating-point (N, C, P) or (N, C, Hp, Wp) tensor, got {_describe(values)}")
    n, c = values.shape[:2]
    if not isinstance(valid, Tensor) or valid.shape != (n, 1, *values.shape[2:]):
        raise ValueError(f"valid must be (N, 1, ...) = {(n, 1, *values.shape[2:])}, got {_describe(valid)}")
    flat = values.reshape(n, c, -1)
    mask = valid.reshape(n, -1).to(values.dtype)
    finite = torch.isfinite(flat).all(1)
    mask = mask * finite.to(values.dtype)
    flat = torch.where(finite[:, None], flat, torch.zeros_like(flat)) * mask[:, None]
    counts = mask @ mask.T
    sums = torch.einsum("icp,jp->cij", flat, mask)
    means = sums / counts.clamp_min(1.0)
    return counts, means


def solve_gains(
    counts: Tensor, means: Tensor, error_sigma: float = GAIN_ERROR_SIGMA, gain_sigma: float = GAIN_SIGMA
) -> Tensor:
    """Gains ``(C, N)`` minimising the module's least-squares cost from :func:`overlap_statistics`.

    An image that overlaps no other keeps the gain 1.

    Args:
        counts: ``(N, N)`` overlap areas.
        means: ``(C, N, N)`` overlap means; average the channels first (``C = 1``) for one gain per image.
        error_sigma: ``sigma_e`` (> 0), same units as the images.
        gain_sigma: ``sigma_g`` (> 0).

    Returns:
        ``(C, N)`` gains; multiply image ``i``'s channel ``c`` by ``gains[c, i]``.

    Example:
        >>> counts = torch.tensor([[100.0, 50.0], [50.0, 100.0]])
        >>> means = torch.tensor([[[0.5, 0.5], [0.6, 0.6]]])  # image 1 is 20% brighter on the overlap
        >>> gains = solve_gains(counts, means)
        >>> round(float(gains[0, 1] / gains[0, 0]), 3)
        0.834
    """
    if not isinstance(counts, Tensor) or counts.ndim != 2 or counts.shape[0] != counts.shape[1]:
        raise ValueError(f"counts must be an (N, N) tensor, got {_describe(counts)}")
    n = counts.shape[0]
    if not isinstance(means, Tensor) or means.ndim != 3 or means.shape[1:] != (n, n):
        raise ValueError(f"means must be a (C, N, N) = (C, {n}, {n}) tensor, got {_describe(means)}")
    for name, value in (("error_sigma", error_sigma), ("gain_sigma", gain_sigma)):
        if not isinstance(value, (int, float)) or not value > 0:
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    out_dtype = means.dtype if means.is_floating_point() else torch.float32
    dtype = torch.float64
    off = counts.to(dtype) * (1.0 - torch.eye(n, dtype=dtype, device=counts.device))
    means = means.to(dtype)
    alpha, beta = 1.0 / error_sigma**2, 1.0 / gain_sigma**2
    # d/dg_i of the cost (pairs counted in both orders, as in OpenCV's GainCompensator).
    diagonal = 2.0 * alpha * (off * means**2).sum(-1) + beta * off.sum(-1)  # (C, N)
    cross = -2.0 * alpha * off * means * means.transpose(-1, -2)  # (C, N, N)
    lonely = off.sum(-1) == 0
    diagonal = diagonal + lonely.to(dtype)  # an image without overlaps: 1 * g = 1
    rhs = beta * off.sum(-1) + lonely.to(dtype)
    system = cross + torch.diag_embed(diagonal)
    gains = torch.linalg.solve(system, rhs.expand_as(diagonal)[..., None])[..., 0]
    return gains.to(out_dtype)


def _describe(value: object) -> str:
    return str(tuple(value.shape)) + f" {value.dtype}" if isinstance(value, Tensor) else type(value).__name__


def estimate_gains(
    images: Tensor | Sequence[Tensor],
    rotations: Tensor | Sequence[Tensor],
    K: Tensor | Sequence[Tensor],
    extent: Extent,
    size: tuple[int, int],
    *,
    per_channel: bool = False,
    max_pixels: int = GAIN_PIXELS,
    error_sigma: float = GAIN_ERROR_SIGMA,
    gain_sigma: float = GAIN_SIGMA,
) -> Tensor:
    """Exposure gains of images on a panorama from their overlaps (:func:`overlap_statistics`, :func:`solve_gains`).

    The overlaps are measured on a coarser copy of the canvas, at most ``max_pixels`` pixels (same extent). Images
    of different sizes come as groups of one size each: ``images``, ``rotations`` and ``K`` are then sequences of
    the groups' tensors, and the gains of all groups are fitted together.

    Args:
        images: ``(N, C, H, W)`` images, or a sequence of groups ``(n_g, C, H_g, W_g)``.
        rotations: ``(N, 3, 3)`` world-from-camera rotations, or a sequence ``(n_g, 3, 3)``, one per group.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics, or a sequence of ``(3, 3)`` or ``(n_g, 3, 3)``, one per group.
        extent: the panorama's ``(lon_min, lon_max, lat_min, lat_max)``.
        size: the panorama's ``(Hp, Wp)``.
        per_channel: one gain per image and channel instead of one per image (from the channels' mean).
        max_pixels: pixels of the canvas the overlaps are measured on.

    Returns:
        ``(N, C)`` gains (the same across channels unless ``per_channel``), the groups' images one after the other.

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
        >>> gains = estimate_gains(torch.rand(2, 3, 48, 48), pan_tilt_rotation(torch.tensor([0.0, 0.4])), K,
        ...                        (-0.7, 1.1, -0.65, 0.65), (46, 62))
        >>> gains.shape
        torch.Size([2, 3])
    """
    if isinstance(max_pixels, bool) or not isinstance(max_pixels, int) or max_pixels < 1:
        raise ValueError(f"max_pixels must be a positive int, got {max_pixels!r}")
    grouped = not isinstance(images, Tensor)
    groups = list(zip(images, rotations, K, strict=True)) if grouped else [(images, rotations, K)]
    if not groups:
        raise ValueError("images must hold at least one group")
    checked = []
    for index, (group, group_rotations, group_K) in enumerate(groups):
        name = f"images[{index}]" if grouped else "images"
        group = check_image_batch(group, name)
        group_rotations = check_rotations(group_rotations, name.replace("images", "rotations"), batch=group.shape[0])
        checked.append((group, group_rotations, check_intrinsics(group_K, batch=group.shape[0])))
    channels = checked[0][0].shape[1]
    if any(group.shape[1] != channels for group, _, _ in checked):
        found = [group.shape[1] for group, _, _ in checked]
        raise ValueError(f"images: every group must have {channels} channels, got {found}")
    extent = check_extent(extent)
    height, width = check_size(size)
    scale = min(1.0, math.sqrt(max_pixels / (height * width)))
    coarse = (max(1, int(height * scale)), max(1, int(width * scale)))
    like = checked[0][0]
    rays = equirectangular_rays(extent, coarse, device=like.device, dtype=like.dtype)
    chunk = max(1, (1 << 25) // (channels * coarse[0] * coarse[1]))
    values, valid = [], []
    for group, group_rotations, group_K in checked:
        for start in range(0, group.shape[0], chunk):
            part = slice(start, start + chunk)
            k_part = group_K if group_K.shape[0] == 1 else group_K[part]
            v, m = project_to_panorama(group[part], group_rotations[part], k_part, rays)
            values.append(v.flatten(2))
            valid.append(m.flatten(2))
    values, valid = torch.cat(values), torch.cat(valid)
    count = values.shape[0]
    if not per_channel:
        values = values.mean(1, keepdim=True)
    counts, means = overlap_statistics(values, valid)
    gains = solve_gains(counts, means, error_sigma, gain_sigma)  # (C|1, N)
    return gains.T.expand(count, channels).contiguous()
