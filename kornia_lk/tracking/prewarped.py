"""Aligning a frame to a keyframe through the pre-warp: the frame resampled into the keyframe's geometry by the
start first (:mod:`kornia_lk.prewarp`), so that CNN features compare the two views in one geometry."""

from __future__ import annotations

from collections.abc import Callable

from torch import Tensor, nn

from kornia_lk.lk import LucasKanade, Template
from kornia_lk.prewarp import compose_result, prewarped_levels
from kornia_lk.result import AlignmentResult

__all__ = ["align_prewarped", "prewarps_by_default"]


def prewarps_by_default(warp: str, pyramid: nn.Module | Callable) -> bool:
    """Whether a tracker pre-warps when its ``prewarp`` setting is ``None``: for a pyramid with parameters (a CNN:
    its features are not equivariant to the scale and shear of a viewpoint change) and a warp that scales or shears
    (anything but a translation). Image pyramids are aligned on the frame's own levels, computed once per frame."""
    has_parameters = isinstance(pyramid, nn.Module) and any(True for _ in pyramid.parameters())
    return has_parameters and warp != "translation"


def align_prewarped(
    lk: LucasKanade, template: Template, frame: Tensor, start: Tensor, size: tuple[int, int]
) -> AlignmentResult:
    """Align ``frame`` to a keyframe's ``template`` (levels or prepared) from ``start``, pre-warped.

    The frame is resampled through each start into the keyframe's ``size``, its pyramid computed (one batch for all
    starts), the pixels that fell outside the frame ignored, and the rest aligned from the identity; the result is
    composed back with the start, so its matrix maps keyframe pixels to frame pixels as an
    :meth:`~kornia_lk.LucasKanade.align_levels` result does.

    Shape:
        - frame: ``(1, 3, H, W)``; start: ``(B, 3, 3)`` keyframe -> frame pixels.
    """
    return compose_result(lk.align_levels(template, prewarped_levels(lk.levels, frame, start, size)), start)
