"""Channel scores: texturedness (the structure tensor's smallest eigenvalue) and instability (warped SSD)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from kornia.geometry.transform import warp_perspective
from torch import Tensor

from kornia_lk.pyramids import PyramidLevel, pyramid_levels
from kornia_lk.solver.gradients import image_gradient, sobel_support

__all__ = ["channel_energy", "instability", "level_instability", "texturedness"]


def _float_features(level: PyramidLevel | Tensor) -> Tensor:
    """A level's ``(B, C, H, W)`` features in float32, or float64 where they are (the solver's dtypes)."""
    features = level.features if isinstance(level, PyramidLevel) else level
    return features if features.dtype in (torch.float32, torch.float64) else features.float()


def _finite_mean(values: Tensor, valid: Tensor) -> Tensor:
    """Mean over the last two axes of ``values`` where ``valid``; ``NaN`` where nothing is valid."""
    total = torch.where(valid, values, torch.zeros_like(values)).sum(dim=(-2, -1))
    return total / valid.sum(dim=(-2, -1)).to(values.dtype)


@torch.no_grad()
def texturedness(levels: Sequence[PyramidLevel] | Sequence[Tensor], gradient: str = "sobel") -> list[Tensor]:
    """Per level and channel, the smallest eigenvalue of the channel's 2x2 structure tensor over the image.

    The structure tensor of channel ``f`` is ``G_f = sum_x [gx^2, gx gy; gx gy, gy^2]`` with the derivatives the
    LK solver uses (:func:`~kornia_lk.solver.gradients.image_gradient`, ``gradient`` as in
    :class:`~kornia_lk.solver.SolverOptions`), in level pixels; its smallest eigenvalue is large only where the
    channel has texture in two directions (a ramp or a single edge gives 0). The sum is divided by the number of
    pixels (a mean), so that frames of different sizes weigh equally. Non-finite pixels are left out.

    Args:
        levels: pyramid levels or ``(B, C, H, W)`` feature maps.
        gradient: ``"sobel"`` or ``"diff"``.

    Returns:
        Per level ``(B, C)`` scores (one row per frame), float32 or the features' float dtype.

    Example:
        >>> x = torch.arange(16.0).expand(1, 1, 16, 16)  # a ramp: one gradient direction
        >>> textured = torch.rand(1, 1, 16, 16, generator=torch.Generator().manual_seed(0))
        >>> scores = texturedness([torch.cat([x, textured, torch.zeros_like(x)], dim=1)])[0]
        >>> bool(scores[0, 1] > scores[0, 0]), scores[0, 0].abs().item() < 1e-6, scores[0, 2].item()
        (True, True, 0.0)
    """
    scores = []
    for level in levels:
        features = _float_features(level)
        if features.ndim != 4:
            raise ValueError(f"levels must hold (B, C, H, W) features, got {tuple(features.shape)}")
        valid = torch.isfinite(features)
        grad = image_gradient(torch.where(valid, features, torch.zeros_like(features)), gradient)
        # A pixel's gradient is valid where it and its 3x3 neighbours are (the Sobel support).
        around = sobel_support(valid.to(features.dtype)) > 0.5
        gx, gy = grad[:, 0], grad[:, 1]
        a, b, c = _finite_mean(gx * gx, around), _finite_mean(gx * gy, around), _finite_mean(gy * gy, around)
        half_trace, half_gap = (a + c) / 2, (a - c) / 2
        smallest = half_trace - torch.sqrt(half_gap * half_gap + b * b)
        scores.append(torch.nan_to_num(smallest.clamp_min(0.0), nan=0.0))
    return scores


@torch.no_grad()
def channel_energy(levels: Sequence[PyramidLevel] | Sequence[Tensor]) -> list[Tensor]:
    """Per level ``(B, C)``: each channel's root mean square over the image (finite pixels only; 0 where none)."""
    energies = []
    for level in levels:
        features = _float_features(level)
        valid = torch.isfinite(features)
        energies.append(torch.nan_to_num(_finite_mean(features.square(), valid), nan=0.0).sqrt())
    return energies


@torch.no_grad()
def level_instability(first: PyramidLevel, others: PyramidLevel, warps: Tensor | None = None) -> Tensor:
    """Normalised SSD of one level between the first frame's features warped into each other frame and theirs.

    For channel ``f`` and frame ``i``: ``sum_x (F1w_f - Fi_f)^2 / sum_x (F1w_f^2 + Fi_f^2)`` over the pixels where
    the warped first frame is defined, in ``[0, 2]`` for any scale of the channel (0: identical; about 1 for
    unrelated maps), so that the score does not follow the channel's energy. ``NaN`` where a channel is zero on
    both sides.

    Args:
        first: the first frame's level, batch 1.
        others: the other frames' level, batch ``N``, same geometry.
        warps: ``(N, 3, 3)`` pixel matrices from the first frame's input pixels to frame ``i``'s (the
            template -> reference convention of the LK result), or ``None`` for identity (a fixed camera).

    Returns:
        ``(N, C)`` scores.
    """
    tpl = _float_features(first)
    ref = others.features.to(tpl.dtype)
    if tpl.shape[0] != 1 or tpl.shape[1:] != ref.shape[1:]:
        raise ValueError(
            f"first must be one frame with the others' (C, H, W), got {tuple(tpl.shape)} and {tuple(ref.shape)}"
        )
    valid = torch.isfinite(tpl).expand_as(ref) & torch.isfinite(ref)
    warped = tpl.expand_as(ref)
    if warps is not None:
        if warps.shape != (ref.shape[0], 3, 3):
            raise ValueError(f"warps must be ({ref.shape[0]}, 3, 3) pixel matrices, got {tuple(warps.shape)}")
        to_input = first.input_from_level().to(tpl)
        level_warps = torch.linalg.inv(to_input) @ warps.to(tpl) @ to_input
        size = tuple(ref.shape[-2:])
        finite = torch.where(torch.isfinite(tpl), tpl, torch.zeros_like(tpl)).expand_as(ref)
        warped = warp_perspective(finite, level_warps, size, align_corners=True, padding_mode="zeros")
        inside = warp_perspective(
            torch.isfinite(tpl).to(tpl.dtype).expand(ref.shape[0], 1, *size), level_warps, size, align_corners=True
        )
        valid = (inside > 0.999) & torch.isfinite(ref)
    zero = torch.zeros((), dtype=ref.dtype, device=ref.device)
    ssd = torch.where(valid, (warped - ref).square(), zero).sum(dim=(-2, -1))
    energy = torch.where(valid, warped.square() + ref.square(), zero).sum(dim=(-2, -1))
    return torch.where(energy > 0, ssd / energy.clamp_min(torch.finfo(ref.dtype).tiny), torch.nan)


@torch.no_grad()
def instability(
    pyramid: Callable[[Tensor], Sequence[Tensor | PyramidLevel]], frames: Tensor, warps: Tensor | None = None
) -> list[Tensor]:
    """Per level and channel, the mean over frames 2..N of :func:`level_instability` against frame 1.

    Args:
        pyramid: any pyramid (a module mapping images to levels).
        frames: ``(N, 3, H, W)`` images in ``[0, 1]`` of one sequence, ``N >= 2``; the first is the reference.
        warps: ``(N, 3, 3)`` pixel matrices from frame 1 to frame ``i`` (row 0 is ignored; identity for a fixed
            camera), or ``None`` for identity throughout.

    Returns:
        Per level ``(C,)`` scores (lower: more stable), ``NaN`` for channels zero throughout.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> frames = torch.rand(1, 3, 32, 32).expand(3, -1, -1, -1)
        >>> [float(score.max()) for score in instability(ImagePyramid(2, min_size=8), frames)]
        [0.0, 0.0]
    """
    if frames.ndim != 4 or frames.shape[0] < 2:
        raise ValueError(f"frames must be (N, C, H, W) with N >= 2, got {tuple(frames.shape)}")
    if warps is not None and (not isinstance(warps, Tensor) or warps.shape != (frames.shape[0], 3, 3)):
        shape = tuple(warps.shape) if isinstance(warps, Tensor) else type(warps).__name__
        raise ValueError(f"warps must be ({frames.shape[0]}, 3, 3) pixel matrices or None, got {shape}")
    levels = pyramid_levels(pyramid, frames)
    rest = None if warps is None else warps[1:]
    return [
        level_instability(
            level.with_features(level.features[:1]), level.with_features(level.features[1:]), rest
        ).nanmean(dim=0)
        for level in levels
    ]
