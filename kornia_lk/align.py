"""One-call functional alignment: ``align(template, reference, warp="homography")``."""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.lk import LucasKanade, check_images
from kornia_lk.pyramids import PyramidLevel, compose_geometry
from kornia_lk.result import AlignmentResult
from kornia_lk.warps import Rotation, Warp, intrinsics_from_fov, make_warp

__all__ = ["align", "resolve_warp"]


def resolve_warp(warp: str | Warp, height: int, width: int, K: Tensor | None = None, fov: float | None = None) -> Warp:
    """A warp model from a name or instance; ``"rotation"`` takes ``K`` (pixels of the input images) or a
    horizontal field of view ``fov`` in degrees (principal point at the image centre)."""
    if isinstance(warp, str) and warp == "rotation" and K is None:
        if fov is None:
            raise ValueError("warp='rotation' needs intrinsics: pass K=(3, 3) or (B, 3, 3) tensor, or fov=degrees")
        K = intrinsics_from_fov(fov, height, width)
    return make_warp(warp, K)


def _check_unit_range(images: Tensor, name: str) -> None:
    finite = torch.isfinite(images)
    low = torch.where(finite, images, torch.ones_like(images)).amin()
    high = torch.where(finite, images, torch.zeros_like(images)).amax()
    if low < -1e-3 or high > 1.0 + 1e-3:
        raise ValueError(
            f"{name} values must lie in [0, 1] (float images), got range [{float(low):.3g}, {float(high):.3g}]"
        )


def _resized(images: Tensor, size: tuple[int, int]) -> Tensor:
    if tuple(images.shape[-2:]) == size:
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)


def align(
    template: Tensor,
    reference: Tensor,
    warp: str | Warp = "homography",
    pyramid="rgb",
    init: Tensor | None = None,
    *,
    K: Tensor | None = None,
    fov: float | None = None,
    max_size: int | None = None,
    **options,
) -> AlignmentResult:
    """Align ``reference`` to ``template`` with coarse-to-fine inverse-compositional Lucas-Kanade.

    Args:
        template: ``(B, C, H, W)`` float images in ``[0, 1]`` (``B = 1`` broadcasts over the references).
        reference: ``(B, C, H, W)`` float images in ``[0, 1]``, same size as the template.
        warp: ``"translation"``, ``"affine"``, ``"homography"``, ``"rotation"`` or a
            :class:`~kornia_lk.warps.Warp` (e.g. ``Rotation(K)``, ``K`` ``(3, 3)`` or ``(B, 3, 3)``).
        pyramid: ``"rgb"``, ``"gray"``, ``"vgg16"`` (13 conv layers, ``hed`` weights), ``"sift"`` (dense SIFT on a
            Gaussian pyramid) or any module mapping images to pyramid levels.
        init: ``None`` (identity), ``(B, P)`` warp parameters (axis-angle ``(B, 3)`` for rotations) or
            ``(B, 3, 3)`` pixel matrices in the convention of the result's ``matrix``.
        K: intrinsics ``(3, 3)`` or ``(B, 3, 3)`` in input pixels, for ``warp="rotation"``.
        fov: horizontal field of view in degrees, for ``warp="rotation"`` without ``K``.
        max_size: if given, both images are downscaled (antialiased) so that their longer side is at most this,
            aligned, and the result expressed back in the input images' pixels.
        **options: :class:`~kornia_lk.LucasKanade` options (``iterations``, ``tol``, ``damping``, ``robust``,
            ``robust_scale``, ``border``, ``channels``, ``detach``, ...).

    Returns:
        :class:`~kornia_lk.AlignmentResult` whose ``matrix`` ``(B, 3, 3)`` maps template pixels to reference
        pixels (``x_r ~ M x_t``) in the input images' own pixel coordinates.

    Example:
        >>> image = torch.rand(1, 3, 64, 80)
        >>> result = align(image, image, warp="affine", pyramid="gray")
        >>> result.matrix.shape, bool(result.converged[0])
        (torch.Size([1, 3, 3]), True)
    """
    check_images(template, "template")
    check_images(reference, "reference")
    _check_unit_range(template, "template")
    _check_unit_range(reference, "reference")
    if template.shape[-2:] != reference.shape[-2:]:
        raise ValueError(
            f"template and reference must have the same height and width, got {tuple(template.shape[-2:])} and "
            f"{tuple(reference.shape[-2:])}"
        )
    if max_size is not None and max_size < 8:
        raise ValueError(f"max_size must be >= 8 pixels, got {max_size}")
    height, width = template.shape[-2:]
    model = resolve_warp(warp, height, width, K=K, fov=fov)
    if isinstance(model, Rotation) and model.K.ndim == 3 and model.K.shape[0] not in (1, reference.shape[0]):
        raise ValueError(f"K has batch size {model.K.shape[0]}, expected 1 or {reference.shape[0]}")
    lk = LucasKanade(model, pyramid=pyramid, **options)

    scale = 1.0 if max_size is None else min(1.0, max_size / max(height, width))
    size = (max(2, round(height * scale)), max(2, round(width * scale)))
    sx, sy = width / size[1], height / size[0]
    outer = ((sx, sy), ((sx - 1) / 2, (sy - 1) / 2))

    def levels(images: Tensor) -> list[PyramidLevel]:
        resized = lk.levels(_resized(images, size))
        return [PyramidLevel(lv.features, *compose_geometry(outer, (lv.stride, lv.offset)), lv.name) for lv in resized]

    with torch.no_grad() if lk.detach else contextlib.nullcontext():  # the pyramids too, not only the iterations
        return lk.align_levels(levels(template), levels(reference), init)
