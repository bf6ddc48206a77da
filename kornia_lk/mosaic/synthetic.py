"""Synthetic sequences of a camera rotating in place in front of a real image (exact for pure rotation)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.mosaic.projection import (
    _normalised_grid,
    camera_rays,
    check_image_batch,
    check_intrinsics,
    check_rotations,
    check_size,
    pixel_coordinates,
)

__all__ = ["relight", "render_rotation_sequence"]


def _antialiased(sources: Tensor, K_source: Tensor, focal: float) -> tuple[Tensor, Tensor]:
    """Downscale the sources (antialiased) where the frames see them at a coarser scale; intrinsics follow."""
    source_focal = float((K_source[0, 0].abs() + K_source[1, 1].abs()) / 2)
    scale = focal / source_focal
    if scale >= 1.0:
        return sources, K_source
    height, width = sources.shape[-2:]
    size = (max(2, round(height * scale)), max(2, round(width * scale)))
    resized = F.interpolate(sources, size=size, mode="bilinear", align_corners=False, antialias=True)
    sx, sy = size[1] / width, size[0] / height
    # Pixel-centre convention: x' = s (x + 0.5) - 0.5.
    frame = K_source.new_tensor([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return resized, frame @ K_source


def render_rotation_sequence(
    sources: Tensor,
    K_source: Tensor,
    K: Tensor,
    rotations: Tensor,
    size: tuple[int, int],
    lighting: Tensor | None = None,
    *,
    antialias: bool = True,
    return_valid: bool = False,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """Frames of a virtual camera rotating in place in front of a real (planar, distant) image.

    The source images are taken by a camera at the same centre with the identity pose and intrinsics
    ``K_source``. Frame ``t`` has world-from-camera rotation ``R_t`` (camera rays to world rays, axes ``x`` right,
    ``y`` down, ``z`` forward) and intrinsics ``K``: its pixel ``x`` sees the world ray ``d = R_t K^-1 x``, which
    the source camera sees at pixel ``K_source d`` (sampled bilinearly, pixel centres at integers). Any two frames
    are therefore related exactly by the rotation warp ``x_b ~ K R_b^T R_a K^-1 x_a``. Pixels whose ray points
    behind the source camera or falls outside the source image are 0.

    Args:
        sources: ``(S, 3, Hs, Ws)`` source images (e.g. frames of one static webcam at different hours).
        K_source: ``(3, 3)`` intrinsics of the sources, in their pixels.
        K: ``(3, 3)`` intrinsics of the frames, in their pixels.
        rotations: ``(T, 3, 3)`` world-from-camera rotations of the frames.
        size: ``(H, W)`` of the frames.
        lighting: ``None`` (every frame shows source 0) or ``(T,)`` floats in ``[0, S - 1]``: frame ``t`` blends
            sources ``floor(l_t)`` and ``floor(l_t) + 1`` linearly, so the lighting changes along the sequence.
        antialias: downscale the sources first (antialiased) when the frames see them at a coarser scale
            (``K``'s focal length below ``K_source``'s), which avoids aliasing; ``K_source`` is adjusted so the
            geometry is unchanged.
        return_valid: also return the validity mask.

    Returns:
        frames ``(T, 3, H, W)``, the rotations ``(T, 3, 3)`` (in the frames' dtype), and with ``return_valid`` a
        ``(T, 1, H, W)`` bool mask of the pixels that see the source image.

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> K = torch.tensor([[32.0, 0.0, 31.5], [0.0, 32.0, 23.5], [0.0, 0.0, 1.0]])
        >>> frames, rotations = render_rotation_sequence(
        ...     torch.rand(1, 3, 48, 64), K, K, pan_tilt_rotation(torch.linspace(0.0, 0.2, 5)), (48, 64)
        ... )
        >>> frames.shape, rotations.shape
        (torch.Size([5, 3, 48, 64]), torch.Size([5, 3, 3]))
    """
    sources = check_image_batch(sources, "sources")
    count, channels, src_h, src_w = sources.shape
    K_source = check_intrinsics(K_source, "K_source", batch=1)[0].to(sources)
    K = check_intrinsics(K, "K", batch=1)[0].to(sources)
    rotations = check_rotations(rotations, "rotations").to(sources)
    steps = rotations.shape[0]
    height, width = check_size(size)
    if lighting is None:
        lighting = torch.zeros(steps, device=sources.device, dtype=sources.dtype)
    else:
        lighting = torch.as_tensor(lighting, device=sources.device, dtype=sources.dtype)
        if lighting.shape != (steps,):
            raise ValueError(
                f"lighting must be None or a ({steps},) tensor (one value per rotation), got shape "
                f"{tuple(lighting.shape)}"
            )
        if not torch.isfinite(lighting).all() or lighting.min() < 0 or lighting.max() > count - 1:
            raise ValueError(f"lighting values must lie in [0, S - 1] = [0, {count - 1}] (S sources)")
    if antialias:
        focal = float((K[0, 0].abs() + K[1, 1].abs()) / 2)
        sources, K_source = _antialiased(sources, K_source, focal)
        src_h, src_w = sources.shape[-2:]

    _, rays = camera_rays(K, (height, width))  # (1, P, 3)
    world = rays @ rotations.transpose(-1, -2)  # (T, P, 3): R_t K^-1 x
    pixels, in_front = pixel_coordinates(world, K_source[None])
    x, y = pixels[..., 0], pixels[..., 1]
    valid = in_front & (x >= 0) & (x <= src_w - 1) & (y >= 0) & (y <= src_h - 1)
    grid = _normalised_grid(pixels, src_h, src_w).masked_fill(~valid[..., None], -2.0).view(steps, height, width, 2)

    low = lighting.floor().long().clamp(0, count - 1)
    high = (low + 1).clamp(max=count - 1)
    blend = (lighting - low.to(lighting.dtype)).view(steps, 1, 1, 1)
    frames = torch.empty(steps, channels, height, width, device=sources.device, dtype=sources.dtype)
    chunk = max(1, (1 << 24) // (channels * src_h * src_w))
    for start in range(0, steps, chunk):
        part = slice(start, start + chunk)

        def sample(index: Tensor, part: slice = part) -> Tensor:
            return F.grid_sample(
                sources.index_select(0, index[part]),
                grid[part],
                mode="bilinear",
                padding_mode="zeros",
                align_corners=True,
            )

        frame = sample(low)
        if bool((blend[part] > 0).any()):
            frame = (1 - blend[part]) * frame + blend[part] * sample(high)
        frames[part] = frame
    valid = valid.view(steps, 1, height, width)
    frames = frames * valid.to(frames.dtype)
    if return_valid:
        return frames, rotations, valid
    return frames, rotations


def relight(frames: Tensor, amount: Tensor | float) -> Tensor:
    """A photometric change that leaves the geometry exact: darker (a gamma up to 2.5), warmer (blue down to 60%,
    green to 80%) and a shadow that darkens the bottom-right corner of the frame by up to 80%, all growing with
    ``amount`` (0: unchanged, 1: the strongest). Lighting from real frames of a webcam taken at other hours moves
    a little with the camera's own shake; this one does not, so a tracker's error under it is its own.

    Args:
        frames: ``(T, 3, H, W)`` images, values in [0, 1].
        amount: one value, or one per frame ``(T,)``, in [0, 1].

    Returns:
        ``(T, 3, H, W)`` relit frames in [0, 1].

    Example:
        >>> frames = torch.full((2, 3, 4, 4), 0.5)
        >>> relit = relight(frames, torch.tensor([0.0, 1.0]))
        >>> torch.equal(relit[0], frames[0]), round(float(relit[1, 0, 0, 0]), 4)
        (True, 0.1768)
    """
    frames = check_image_batch(frames, "frames", channels=3)
    count, _, height, width = frames.shape
    like = dict(device=frames.device, dtype=frames.dtype)
    amount = torch.as_tensor(amount, **like).reshape(-1)
    if amount.numel() == 1:
        amount = amount.expand(count)
    if amount.numel() != count:
        raise ValueError(f"amount must be one value or one per frame ({count}), got {amount.numel()} values")
    if not bool(((amount >= 0) & (amount <= 1)).all()):
        raise ValueError(f"amount must be in [0, 1], got {amount.tolist()}")
    t = amount.view(count, 1, 1, 1)
    corner = torch.linspace(0.0, 1.0, height, **like).view(-1, 1) * torch.linspace(0.0, 1.0, width, **like).view(1, -1)
    tint = torch.tensor([1.0, 0.8, 0.6], **like).view(1, 3, 1, 1)
    shaded = frames.clamp(0.0, 1.0) ** (1.0 + 1.5 * t) * (1.0 - 0.8 * t * corner)
    return (shaded * (1.0 - t + t * tint)).clamp(0.0, 1.0)
