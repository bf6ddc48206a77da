"""How well an alignment explains the images: the gradient correlation behind ``AlignmentResult.quality``.

``converged`` only says that the last step was small; an alignment can converge far from the truth (raw RGB on a
day/night pair ends 0.21 rad off from a 0.10 rad start and says "converged"). The score here compares the images
themselves: the normalised cross-correlation of the image gradients of the template and of the reference warped
by the result (:func:`warped_gradient_ncc`), on gray images resized so that their longer side is at most
:data:`QUALITY_MAX_SIZE` pixels (:func:`quality_level`), whatever pyramid the alignment used, so that one
threshold means the same for every pyramid. It is 1 for identical images, about 0 for unrelated ones or a flat
image, ignores a bias and a gain of each image (an exposure change), and falls quickly with misregistration:
:data:`GOOD_QUALITY` separates correct from wrong alignments on the real pairs measured in ``docs/tracking.md``.

It is cheap next to an alignment (one gray resize, one bilinear sample and two Sobel filters per image at no
more than 320 px) and builds no autograd graph.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from kornia.color import rgb_to_grayscale
from torch import Tensor

from kornia_lk.checks import all_finite
from kornia_lk.geometry import map_pixel_grid
from kornia_lk.pyramids.base import PyramidLevel
from kornia_lk.pyramids.resize import fit_size, resize_geometry, resize_images
from kornia_lk.result import AlignmentResult
from kornia_lk.solver.gradients import image_gradient, sobel_support

__all__ = [
    "GOOD_QUALITY",
    "QUALITY_MAX_SIZE",
    "image_quality",
    "quality_level",
    "warped_gradient_ncc",
    "with_quality",
]

#: Longer side, in pixels, of the gray images :func:`image_quality` compares (larger images are downscaled).
QUALITY_MAX_SIZE = 320

#: A threshold on ``AlignmentResult.quality``: correct alignments of the measured real pairs score above it,
#: wrong ones (a few pixels off at the scoring size, another scene, a converged runaway) below it.
GOOD_QUALITY = 0.5


def warped_gradient_ncc(
    template: PyramidLevel,
    reference: PyramidLevel,
    matrix: Tensor,
    min_valid: float = 0.1,
    mask: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """How well a warp explains the reference: normalised cross-correlation of template and warped reference
    gradients.

    The reference level is sampled (bilinearly) at the template level's pixels mapped by ``matrix``; both are
    differentiated (normalised Sobel, :func:`~kornia_lk.solver.gradients.image_gradient`), and over the template
    pixels whose 3x3 neighbourhood lands inside the reference (between its outermost pixel centres) every gradient
    channel of both is made zero-mean; the score is
    ``sum a b / sqrt(sum a^2 sum b^2)`` over pixels, channels and the two directions. It ignores a bias per image
    and channel, and a gain common to the channels (an exposure change). Unlike a correlation of the features
    themselves it falls quickly with misregistration, so a warp that converged a few pixels off scores low too
    (measured scores: ``docs/tracking.md``, ``docs/mosaic.md``). Samples overlapping less than ``min_valid``, or
    without texture (a flat image), score 0. Template and reference levels may have different sizes.

    Args:
        template: template level, features ``(1|B, C, h, w)``.
        reference: reference level, features ``(1|B, C, h', w')``, the same channels.
        matrix: ``(B, 3, 3)`` pixel matrices mapping template pixels to reference pixels in **input-image**
            pixels (the ``matrix`` of an :class:`~kornia_lk.result.AlignmentResult`).
        min_valid: smallest fraction of template pixels (of the ``mask``'s weight, where given) inside the reference.
        mask: optional ``(1|B, 1, h, w)`` bool or float weights in ``[0, 1]`` on the template level's pixels (0:
            leave the pixel out, e.g. outside a region of interest); the fraction used is then that of its weight.

    Returns:
        scores ``(B,)`` in ``[-1, 1]`` and the fractions ``(B,)`` of template pixels used.

    Shape:
        - ``matrix``: ``(B, 3, 3)``; template and reference features broadcast their batch of 1 to ``B``.
        - Output: ``(B,)``, ``(B,)``, in ``matrix``'s dtype.

    Example:
        >>> level = PyramidLevel(torch.rand(1, 3, 16, 16))
        >>> scores, used = warped_gradient_ncc(level, level, torch.eye(3)[None])
        >>> round(float(scores), 4), round(float(used), 4)
        (1.0, 1.0)
    """
    tpl, ref = template.features, reference.features
    batch = matrix.shape[0]
    h, w = tpl.shape[-2:]
    level_matrix = (
        torch.linalg.inv(reference.input_from_level().to(matrix)) @ matrix @ template.input_from_level().to(matrix)
    )
    # Template level pixels -> reference level pixels.
    x, y, ahead = map_pixel_grid(level_matrix.to(tpl.device), h, w, min_depth=1e-9)
    rh, rw = ref.shape[-2:]
    inside = ahead & (x >= 0) & (x <= rw - 1) & (y >= 0) & (y <= rh - 1) & torch.isfinite(x + y)
    grid = torch.stack([x * (2.0 / max(rw - 1, 1)) - 1.0, y * (2.0 / max(rh - 1, 1)) - 1.0], dim=-1)
    grid = grid.masked_fill(~inside[..., None], -2.0).view(batch, h, w, 2).to(ref.dtype)
    sampled = F.grid_sample(ref.expand(batch, -1, -1, -1), grid, mode="bilinear", align_corners=True)
    finite = torch.isfinite(sampled).all(1) & torch.isfinite(tpl).all(1)  # (B, h, w)
    valid = (inside.view(batch, 1, h, w) & finite[:, None]).to(ref.dtype)
    # Erode by the 3x3 gradient support where samples are missing (the template border is replicated for both).
    valid = sobel_support(valid)
    if mask is not None:
        weights = _check_mask(mask, batch, (h, w)).to(valid)
        valid = valid * weights
    a = image_gradient(torch.nan_to_num(tpl)).flatten(1, 2).expand(batch, -1, -1, -1).flatten(2)  # (B, 2C, N)
    b = image_gradient(torch.nan_to_num(sampled)).flatten(1, 2).flatten(2)
    mask_flat = valid.flatten(2)  # (B, 1, N)
    count = mask_flat.sum(-1, keepdim=True).clamp_min(1.0)
    a = (a - (a * mask_flat).sum(-1, keepdim=True) / count) * mask_flat
    b = (b - (b * mask_flat).sum(-1, keepdim=True) / count) * mask_flat
    numerator = (a * b).sum((1, 2))
    energy_a, energy_b = (a * a).sum((1, 2)), (b * b).sum((1, 2))
    if mask is None:
        used = mask_flat.mean((1, 2))
    else:
        used = mask_flat.sum((1, 2)) / weights.expand(batch, -1, -1, -1).sum((1, 2, 3)).clamp_min(1e-12)
    # Flat: a gradient energy below float rounding of the features' own scale.
    scale = (tpl.detach().abs().amax() + 1.0) ** 2 * torch.finfo(ref.dtype).eps * count.squeeze((1, 2))
    flat = (energy_a <= scale) | (energy_b <= scale)
    denominator = (energy_a * energy_b).sqrt().clamp_min(torch.finfo(ref.dtype).tiny)
    scores = torch.where(flat | (used < min_valid), torch.zeros_like(numerator), numerator / denominator)
    return scores.to(matrix.dtype), used.to(matrix.dtype)


def _check_mask(mask: Tensor, batch: int, size: tuple[int, int]) -> Tensor:
    """A ``(1|B, 1, h, w)`` mask as float weights; errors name ``mask`` and the expected shape."""
    if not isinstance(mask, Tensor) or mask.ndim != 4 or mask.shape[1] != 1 or tuple(mask.shape[-2:]) != size:
        shape = tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"mask must be a (1|{batch}, 1, {size[0]}, {size[1]}) tensor on the template, got {shape}")
    if mask.shape[0] not in (1, batch):
        raise ValueError(f"mask batch must be 1 or {batch}, got {mask.shape[0]}")
    weights = mask.float() if mask.dtype == torch.bool or not mask.is_floating_point() else mask
    return weights.nan_to_num(0.0).clamp(0.0, 1.0)


def _gray(images: Tensor) -> Tensor:
    """``(B, 1, H, W)`` luminance of 3-channel images, the channel mean of others, in a float32/float64 dtype."""
    if images.dtype not in (torch.float32, torch.float64):
        images = images.float()
    if images.shape[1] == 3:
        return rgb_to_grayscale(images)
    return images.mean(1, keepdim=True)


def quality_level(images: Tensor, max_size: int | None = QUALITY_MAX_SIZE) -> PyramidLevel:
    """The level :func:`image_quality` scores on: the gray images, resized (antialiased) so that the longer side
    is at most ``max_size`` pixels (never up), their geometry in the input images' pixels.

    Non-finite pixels stay out: every resized pixel that depends on one is NaN (ignored by the score).

    Args:
        images: ``(B, C, H, W)`` float images (3 channels: luminance; otherwise the channel mean).
        max_size: longer side of the level, ``None`` for the input size.

    Returns:
        A :class:`~kornia_lk.pyramids.PyramidLevel` with ``(B, 1, h, w)`` features.

    Example:
        >>> level = quality_level(torch.rand(1, 3, 480, 640))
        >>> tuple(level.features.shape), level.stride
        ((1, 1, 240, 320), (2.0, 2.0))
    """
    if not isinstance(images, Tensor) or images.ndim != 4 or not images.is_floating_point():
        shape = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
        raise ValueError(f"images must be a floating-point (B, C, H, W) tensor, got {shape}")
    size_in = (int(images.shape[-2]), int(images.shape[-1]))
    size = fit_size(*size_in, max_size)
    complete = all_finite(images)
    finite = None if complete else torch.isfinite(images).all(1, keepdim=True)
    gray = _gray(images if complete else torch.where(finite, images, torch.zeros_like(images)))
    gray = resize_images(gray, size)
    if finite is not None:
        support = resize_images(finite.to(gray.dtype), size)
        gray = torch.where(support > 1.0 - 1e-4, gray, torch.full_like(gray, float("nan")))
    return PyramidLevel(gray, *resize_geometry(size_in, size), name="quality")


def _facing(matrix: Tensor, size: tuple[int, int]) -> Tensor:
    """``matrix`` scaled by the sign that gives the template's centre a positive homogeneous coordinate: a
    homography and its negative are one warp (ground-truth files hold either), and the score keeps the points
    mapped with a positive one."""
    height, width = size
    centre = torch.tensor([(width - 1) / 2.0, (height - 1) / 2.0, 1.0], device=matrix.device, dtype=matrix.dtype)
    w = matrix[:, 2] @ centre
    return matrix * torch.where(w < 0, -1.0, 1.0).to(matrix)[:, None, None]


def _mask_level(mask: Tensor, size: tuple[int, int]) -> Tensor:
    """A template mask ``(B|1, 1, H, W)`` as weights on a level of ``size`` (antialiased resize, in ``[0, 1]``)."""
    weights = mask.float() if mask.dtype == torch.bool or not mask.is_floating_point() else mask
    return resize_images(weights.nan_to_num(0.0), size).clamp(0.0, 1.0)


@torch.no_grad()
def image_quality(
    template: Tensor,
    reference: Tensor,
    matrix: Tensor,
    mask: Tensor | None = None,
    max_size: int | None = QUALITY_MAX_SIZE,
) -> Tensor:
    """The quality of a template -> reference warp of images: :func:`warped_gradient_ncc` of their
    :func:`quality_level` (gray, longer side at most ``max_size``).

    Args:
        template: ``(1|B, C, Ht, Wt)`` float images.
        reference: ``(1|B, C, Hr, Wr)`` float images (any size; the same channel count is not needed).
        matrix: ``(B, 3, 3)`` template -> reference pixel matrices (input pixels), e.g. ``result.matrix``.
        mask: optional ``(1|B, 1, Ht, Wt)`` bool or float weights in ``[0, 1]`` on the template (0 = ignore).
        max_size: longer side of the images compared, ``None`` for their input size.

    Returns:
        ``(B,)`` scores in ``[-1, 1]`` (``AlignmentResult.quality``), no autograd graph; 0 where less than
        10% of the template (of the mask) lands inside the reference, or where either image is flat.

    Example:
        >>> image = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 64, 64), 3, 1, 1)
        >>> shift = torch.tensor([[[1.0, 0.0, 3.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> right, wrong = image_quality(image, image, torch.eye(3)[None]), image_quality(image, image, shift)
        >>> round(float(right), 3), bool(wrong < 0.5)
        (1.0, True)
    """
    if not isinstance(matrix, Tensor) or matrix.ndim != 3 or matrix.shape[-2:] != (3, 3):
        raise ValueError(f"matrix must be a (B, 3, 3) tensor, got {getattr(matrix, 'shape', matrix)!r}")
    for name, images in (("template", template), ("reference", reference)):
        if not isinstance(images, Tensor) or images.ndim != 4 or images.shape[0] not in (1, matrix.shape[0]):
            shape = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"{name} must be a (1|{matrix.shape[0]}, C, H, W) tensor, got {shape}")
    tpl, ref = quality_level(template, max_size), quality_level(reference, max_size)
    matrix = _facing(matrix.detach(), template.shape[-2:])
    weights = None if mask is None else _mask_level(mask, tuple(tpl.features.shape[-2:]))
    dtype = matrix.dtype if matrix.dtype == torch.float64 else torch.float32
    scores, _ = warped_gradient_ncc(tpl, ref, matrix.to(tpl.features.device, dtype), mask=weights)
    return scores


def with_quality(
    result: AlignmentResult, template: Tensor, reference: Tensor, mask: Tensor | None = None
) -> AlignmentResult:
    """``result`` with its ``AlignmentResult.quality`` computed from the images it aligned
    (:func:`image_quality`; for results of :meth:`~kornia_lk.lk.LucasKanade.align_levels`, which has no images).

    Args:
        result: an alignment of ``reference`` to ``template``.
        template: ``(1|B, C, Ht, Wt)`` images; reference: ``(1|B, C, Hr, Wr)``.
        mask: the template mask of the alignment, if any.

    Example:
        >>> import kornia_lk
        >>> image = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 48, 64), 3, 1, 1)
        >>> lk = kornia_lk.LucasKanade("translation", pyramid="gray")
        >>> result = lk.align_levels(lk.levels(image), lk.levels(image))
        >>> result.quality is None, round(float(with_quality(result, image, image).quality), 3)
        (True, 1.0)
    """
    quality = image_quality(template, reference, result.matrix, mask=mask).to(result.matrix.dtype)
    return dataclasses.replace(result, quality=quality)
