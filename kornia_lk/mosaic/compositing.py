"""Feather blending of images projected onto a panorama, and the panorama renderer built on it.

:func:`render_panorama` optionally equalises the images' exposures first (:mod:`kornia_lk.mosaic.exposure`) and
blends with a Laplacian pyramid instead of feathering (:mod:`kornia_lk.mosaic.blending`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from kornia_lk.mosaic.blending import BLEND_MODES, MultibandAccumulator
from kornia_lk.mosaic.checks import (
    Extent,
    check_extent,
    check_image_batch,
    check_intrinsics,
    check_rotations,
    check_size,
)
from kornia_lk.mosaic.exposure import EXPOSURE_MODES, estimate_gains
from kornia_lk.mosaic.projection import (
    equirectangular_rays,
    footprint_extent,
    panorama_size,
    project_to_panorama,
    sample_panorama,
)

__all__ = ["ImageGroup", "Panorama", "composite_groups", "feather_composite", "feather_weights", "render_panorama"]

#: Values (images x channels x panorama pixels) projected at once by :func:`render_panorama`.
CHUNK_ELEMENTS = 1 << 25


def feather_weights(
    height: int, width: int, device: torch.device | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Feathering weights of an image: the product of the normalised distances to the image's edges.

    ``w(x, y) = min(x, W - 1 - x) / ((W - 1) / 2) * min(y, H - 1 - y) / ((H - 1) / 2)`` (pixel centres at
    integers): 1 at the centre, falling linearly to 0 on the outermost pixels along each axis. A side of 1 pixel
    has weight 1 along it.

    Shape:
        - Output: ``(1, H, W)``.

    Example:
        >>> feather_weights(3, 5)
        tensor([[[0.0000, 0.0000, 0.0000, 0.0000, 0.0000],
                 [0.0000, 0.5000, 1.0000, 0.5000, 0.0000],
                 [0.0000, 0.0000, 0.0000, 0.0000, 0.0000]]])
    """
    height, width = check_size((height, width), "(height, width)")

    def ramp(n: int) -> Tensor:
        if n == 1:
            return torch.ones(1, device=device, dtype=dtype)
        x = torch.arange(n, device=device, dtype=dtype)
        return torch.minimum(x, (n - 1) - x) / ((n - 1) / 2)

    return (ramp(height)[:, None] * ramp(width)[None, :])[None]


def _check_composite(values: Tensor, weights: Tensor) -> None:
    """Panorama layers, not images: a canvas may be one pixel high, so only shape and dtype are checked."""
    for name, layers in (("values", values), ("weights", weights)):
        if not isinstance(layers, Tensor) or layers.ndim != 4 or min(layers.shape) < 1:
            shape = tuple(layers.shape) if isinstance(layers, Tensor) else type(layers).__name__
            raise ValueError(f"{name} must be a non-empty (N, C, Hp, Wp) tensor, got {shape}")
        if not layers.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got {layers.dtype}")
    n, _, h, w = values.shape
    if weights.shape != (n, 1, h, w):
        raise ValueError(f"weights must be (N, 1, Hp, Wp) = {(n, 1, h, w)} for values {tuple(values.shape)}")


def _accumulate(values: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted sum ``(C, Hp, Wp)`` and total weight ``(1, Hp, Wp)``; non-finite values count as weight 0."""
    finite = torch.isfinite(values).all(1, keepdim=True) & torch.isfinite(weights)
    weights = torch.where(finite, weights.clamp_min(0.0), torch.zeros_like(weights))
    values = torch.where(finite, values, torch.zeros_like(values))
    return (values * weights).sum(0), weights.sum(0)


def _normalise(total: Tensor, weight: Tensor) -> Tensor:
    covered = weight > 0
    return torch.where(covered, total / torch.where(covered, weight, torch.ones_like(weight)), torch.zeros_like(total))


def feather_composite(values: Tensor, weights: Tensor) -> Tensor:
    """Weighted mean of ``N`` projected images: ``sum_n w_n v_n / sum_n w_n`` where ``sum_n w_n > 0``, else 0.

    Negative weights count as 0; a sample whose value or weight is not finite is left out.

    Args:
        values: ``(N, C, Hp, Wp)`` images on the panorama (e.g. from :func:`project_to_panorama`).
        weights: ``(N, 1, Hp, Wp)`` their weights (0 where an image does not project).

    Returns:
        ``(C, Hp, Wp)`` composite.

    Example:
        >>> values = torch.stack([torch.zeros(1, 1, 3), torch.ones(1, 1, 3)])
        >>> weights = torch.tensor([[[[1.0, 1.0, 0.0]]], [[[0.0, 3.0, 0.0]]]])
        >>> feather_composite(values, weights)
        tensor([[[0.0000, 0.7500, 0.0000]]])
    """
    _check_composite(values, weights)
    return _normalise(*_accumulate(values, weights))


class ImageGroup(NamedTuple):
    """Images of one size for :func:`composite_groups`.

    Attributes:
        images: ``(n, C, H, W)``.
        rotations: ``(n, 3, 3)`` world-from-camera rotations.
        K: ``(1, 3, 3)`` or ``(n, 3, 3)`` intrinsics in pixels of ``images``.
    """

    images: Tensor
    rotations: Tensor
    K: Tensor


@dataclass
class Panorama:
    """An equirectangular panorama (see :mod:`kornia_lk.mosaic.projection` for the axes).

    Attributes:
        image: ``(C, Hp, Wp)`` feather-blended colours, 0 where nothing projects.
        weight: ``(1, Hp, Wp)`` total feathering weight, 0 where nothing projects.
        extent: ``(lon_min, lon_max, lat_min, lat_max)`` in radians, the canvas' outer edges.
        gains: ``(N, C)`` exposure gains the images were multiplied by, or ``None`` (``exposure="none"``).
        blend: ``"feather"`` or ``"multiband"``, how ``image`` was blended.
        coverage: ``(1, Hp, Wp)`` int32, the number of images whose footprint contains each pixel (0 where nothing
            projects; :mod:`~kornia_lk.mosaic.coverage` pictures and sums it up), or ``None``.
    """

    image: Tensor
    weight: Tensor
    extent: Extent
    gains: Tensor | None = None
    blend: str = "feather"
    coverage: Tensor | None = None

    @property
    def size(self) -> tuple[int, int]:
        """``(Hp, Wp)``."""
        return int(self.image.shape[-2]), int(self.image.shape[-1])

    def view(self, rotations: Tensor, K: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """Pinhole views ``(N, C, H, W)`` of the panorama and their validity ``(N, 1, H, W)`` (covered pixels).

        Args:
            rotations: ``(N, 3, 3)`` or ``(3, 3)`` world-from-camera rotations.
            K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics.
            size: ``(H, W)``.
        """
        both = torch.cat([self.image, self.weight], dim=0)
        views, valid = sample_panorama(both, self.extent, rotations, K, size)
        covered = valid & (views[:, -1:] > 0)
        return views[:, :-1] * covered.to(views.dtype), covered


def render_panorama(
    images: Tensor,
    rotations: Tensor,
    K: Tensor,
    size: tuple[int, int] | None = None,
    extent: Extent | None = None,
    *,
    max_size: int = 4096,
    margin: float = math.radians(2.0),
    exposure: str = "none",
    per_channel: bool = False,
    blend: str = "feather",
    levels: int | None = None,
) -> Panorama:
    """Project images taken by a camera rotating in place onto an equirectangular panorama and feather-blend them.

    Each image is sampled at the panorama's rays (:func:`project_to_panorama`) together with its
    :func:`feather_weights`, and the samples are blended with :func:`feather_composite`. Images are projected in
    chunks of about ``CHUNK_ELEMENTS`` values, so memory stays bounded for long sequences.

    Args:
        images: ``(N, C, H, W)`` images (e.g. the keyframes).
        rotations: ``(N, 3, 3)`` world-from-camera rotations (``R_wc``: camera rays to world rays).
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics in pixels of ``images``.
        size: ``(Hp, Wp)``, or ``None`` for :func:`panorama_size` (about ``f`` pixels per radian, the longer side
            at most ``max_size``).
        extent: ``(lon_min, lon_max, lat_min, lat_max)`` radians, or ``None`` for :func:`footprint_extent` (the
            images' bounding box on the sphere plus ``margin``).
        max_size: cap on the longer side when ``size`` is ``None``.
        margin: radians around the footprints when ``extent`` is ``None``.
        exposure: ``"none"``, or ``"gain"`` to multiply each image by the gain
            :func:`~kornia_lk.mosaic.exposure.estimate_gains` finds from the overlaps before blending.
        per_channel: with ``exposure="gain"``, one gain per image and colour channel.
        blend: ``"feather"`` (weighted mean by :func:`feather_weights`) or ``"multiband"``: each panorama pixel
            goes to the image whose feather weight is highest there, and these seam masks blend the images'
            Laplacian pyramids (:class:`~kornia_lk.mosaic.blending.MultibandAccumulator`, one image at a time).
        levels: multiband pyramid levels below the finest (``None``: :func:`~kornia_lk.mosaic.blending.default_levels`).

    Returns:
        :class:`Panorama` with ``image (C, Hp, Wp)``, ``weight (1, Hp, Wp)``, the ``extent`` used, the gains and
        the ``coverage (1, Hp, Wp)`` (images per pixel).

    Memory: feathering holds about ``CHUNK_ELEMENTS`` projected values at once; multiband adds the blended pyramid
    and, per image, about ``8 (C + 2) Hp Wp`` values.

    Example:
        >>> K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> pano = render_panorama(torch.rand(2, 3, 48, 48), pan_tilt_rotation(torch.tensor([0.0, 0.4])), K)
        >>> pano.image.shape, pano.weight.shape
        (torch.Size([3, 46, 62]), torch.Size([1, 46, 62]))
    """
    images = check_image_batch(images, "images")
    count, _, height, width = images.shape
    rotations = check_rotations(rotations, "rotations", batch=count)
    K = check_intrinsics(K, batch=count)
    extent = footprint_extent(rotations, K, (height, width), margin) if extent is None else check_extent(extent)
    size = panorama_size(extent, K, max_size) if size is None else check_size(size)
    group = ImageGroup(images, rotations, K)
    return composite_groups(
        [group], extent, size, exposure=exposure, per_channel=per_channel, blend=blend, levels=levels
    )


def composite_groups(
    groups: Sequence[ImageGroup],
    extent: Extent,
    size: tuple[int, int],
    *,
    exposure: str = "none",
    per_channel: bool = False,
    blend: str = "feather",
    levels: int | None = None,
) -> Panorama:
    """The compositing stage of :func:`render_panorama` over groups of images, each group of one size: the gains
    are fitted over every image of every group at once, the feather weights of an image are its own size's, and
    multi-band seams go to the image of highest feather weight among all groups.

    Args:
        groups: checked :class:`ImageGroup` s (:func:`render_panorama`'s boundary checks are not repeated here).
        extent: ``(lon_min, lon_max, lat_min, lat_max)`` radians.
        size: ``(Hp, Wp)``.
        exposure: ``"none"`` or ``"gain"``, as :func:`render_panorama`'s.
        per_channel: with ``exposure="gain"``, one gain per image and colour channel.
        blend: ``"feather"`` or ``"multiband"``, as :func:`render_panorama`'s.
        levels: multiband pyramid levels below the finest (``None``: the default for the panorama's size).

    Returns:
        :class:`Panorama`; its ``gains`` ``(N, C)`` in the order of the groups' images, one group after the other.

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
        >>> K_wide = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])  # a 32x48 frame
        >>> groups = [ImageGroup(torch.rand(1, 3, 48, 48), pan_tilt_rotation(torch.tensor([0.0])), K[None]),
        ...           ImageGroup(torch.rand(1, 3, 32, 48), pan_tilt_rotation(torch.tensor([0.4])), K_wide[None])]
        >>> pano = composite_groups(groups, (-0.7, 1.1, -0.65, 0.65), (46, 62), exposure="gain", blend="multiband")
        >>> pano.image.shape, pano.gains.shape
        (torch.Size([3, 46, 62]), torch.Size([2, 3]))
    """
    if exposure not in EXPOSURE_MODES:
        raise ValueError(f"exposure must be one of {EXPOSURE_MODES}, got {exposure!r}")
    if blend not in BLEND_MODES:
        raise ValueError(f"blend must be one of {BLEND_MODES}, got {blend!r}")
    like = groups[0].images
    channels = like.shape[1]
    gains = None
    if exposure == "gain":
        gains = estimate_gains(
            [g.images for g in groups], [g.rotations for g in groups], [g.K for g in groups], extent, size,
            per_channel=per_channel,
        )  # fmt: skip
        start, scaled = 0, []
        for g in groups:
            part = gains[start : start + g.images.shape[0]]
            scaled.append(ImageGroup(g.images * part[:, :, None, None], g.rotations, g.K))
            start += g.images.shape[0]
        groups = scaled
    rays = equirectangular_rays(extent, size, device=like.device, dtype=like.dtype)
    chunk = max(1, CHUNK_ELEMENTS // ((channels + 1) * size[0] * size[1]))
    total = like.new_zeros(channels, *size)
    weight = like.new_zeros(1, *size)
    strongest = like.new_zeros(1, *size)
    coverage = torch.zeros(1, *size, dtype=torch.int32, device=like.device)

    def project(g: ImageGroup, part: slice) -> tuple[Tensor, Tensor, Tensor]:
        block = g.images[part]
        feather = feather_weights(*block.shape[-2:], device=block.device, dtype=block.dtype)
        stacked = torch.cat([block, feather.expand(block.shape[0], -1, -1, -1)], dim=1)
        k_part = g.K if g.K.shape[0] == 1 else g.K[part]
        values, valid = project_to_panorama(stacked, g.rotations[part], k_part, rays)
        return values[:, :channels], values[:, channels:] * valid.to(values.dtype), valid

    for g in groups:
        for start in range(0, g.images.shape[0], chunk):
            values, weights, valid = project(g, slice(start, start + chunk))
            part_total, part_weight = _accumulate(values, weights)
            total, weight = total + part_total, weight + part_weight
            coverage += valid.sum(0, dtype=torch.int32)
            strongest = torch.maximum(strongest, torch.nan_to_num(weights, nan=0.0).amax(0))
    if blend == "feather":
        return Panorama(_normalise(total, weight), weight, extent, gains, blend, coverage)
    accumulator = MultibandAccumulator(channels, size, levels, like.device, like.dtype)
    for g in groups:
        for index in range(g.images.shape[0]):
            values, weights, valid = project(g, slice(index, index + 1))
            seam = ((weights >= strongest) & (weights > 0)).to(values.dtype)
            accumulator.add(values, seam, valid)
    image, _ = accumulator.result()
    image = torch.where(weight > 0, image, torch.zeros_like(image))
    return Panorama(image, weight, extent, gains, blend, coverage)
