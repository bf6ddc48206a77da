"""The boundary checks of the LK layer: inputs are checked here, once, and trusted below."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from kornia_lk.pyramids import PyramidLevel

__all__ = ["channel_subsets", "check_images", "check_level_pair", "check_pair", "check_unit_range"]


def channel_subsets(channels: Sequence[Tensor | Sequence[int] | None] | None) -> list[Tensor | None] | None:
    """Per-level channel subsets as ``(C',)`` int64 CPU tensors (checked once, here)."""
    if channels is None:
        return None
    subsets: list[Tensor | None] = []
    for index, subset in enumerate(channels):
        if subset is None:
            subsets.append(None)
            continue
        values = torch.as_tensor(subset).detach().cpu()
        if values.ndim != 1 or values.numel() == 0 or values.is_floating_point() or values.dtype == torch.bool:
            raise ValueError(f"channels[{index}] must be a non-empty 1-D integer index tensor, got {subset!r}")
        if int(values.min()) < 0:
            raise ValueError(f"channels[{index}] must hold channel indices >= 0, got {values.tolist()}")
        subsets.append(values.to(torch.long))
    return subsets


def check_level_pair(
    template: PyramidLevel, reference: PyramidLevel, tpl: Tensor, ref: Tensor, level: int, batch: int
) -> None:
    """The template and reference features ``tpl``, ``ref`` of one level agree in channels, size and geometry, and
    their batches are 1 or ``batch``; errors name the level."""
    name = template.name or f"level{level}"
    if tpl.shape[1:] != ref.shape[1:]:
        raise ValueError(
            f"level {name}: template features {tuple(tpl.shape)} and reference features {tuple(ref.shape)} differ "
            "in (C, H, W)"
        )
    if (template.stride, template.offset) != (reference.stride, reference.offset):
        raise ValueError(f"level {name}: template and reference levels have different geometry")
    if tpl.shape[0] not in (1, batch):
        raise ValueError(f"level {name}: template batch {tpl.shape[0]} must be 1 or {batch}")
    if ref.shape[0] not in (1, batch):
        raise ValueError(f"level {name}: reference batch {ref.shape[0]} must be 1 or {batch}")


def check_images(images: Tensor, name: str) -> None:
    """Boundary check: a floating ``(B, C, H, W)`` tensor of at least 2x2 pixels; errors name ``name``."""
    if not isinstance(images, Tensor):
        raise ValueError(f"{name} must be a (B, C, H, W) tensor, got {type(images).__name__}")
    if images.ndim != 4:
        raise ValueError(f"{name} must be a (B, C, H, W) tensor, got shape {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor with values in [0, 1], got {images.dtype}")
    if min(images.shape[-2:]) < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got {tuple(images.shape[-2:])}")


def check_pair(template: Tensor, reference: Tensor) -> None:
    """Boundary check of an image pair: both pass :func:`check_images` and :func:`check_unit_range`, with the same
    ``(C, H, W)``, and a template batch of 1 or that of the reference."""
    check_images(template, "template")
    check_images(reference, "reference")
    if template.shape[-2:] != reference.shape[-2:]:
        raise ValueError(
            f"template and reference must have the same height and width, got {tuple(template.shape[-2:])} and "
            f"{tuple(reference.shape[-2:])}"
        )
    if template.shape[1] != reference.shape[1]:
        raise ValueError(
            f"template and reference must have the same number of channels, got {template.shape[1]} and "
            f"{reference.shape[1]}"
        )
    if template.shape[0] not in (1, reference.shape[0]):
        raise ValueError(
            f"template batch size must be 1 or that of reference ({reference.shape[0]}), got {template.shape[0]}"
        )
    check_unit_range(template, "template")
    check_unit_range(reference, "reference")


def check_unit_range(images: Tensor, name: str) -> None:
    """Finite values of float images lie in ``[0, 1]`` (a small tolerance); errors name ``name``."""
    finite = torch.isfinite(images)
    low = torch.where(finite, images, torch.ones_like(images)).amin()
    high = torch.where(finite, images, torch.zeros_like(images)).amax()
    if low < -1e-3 or high > 1.0 + 1e-3:
        raise ValueError(
            f"{name} values must lie in [0, 1] (float images), got range [{float(low):.3g}, {float(high):.3g}]"
        )
