"""Bilinear sampling of reference features and the channel reductions of the residual, in one pass.

Per pixel the solver needs only ``sum_c e^2`` and ``sum_c g e`` (``e = V_r(W(x)) - V_t(x)`` the residual, ``g`` the
template gradient), so the sampled volume is reduced over channels as it is produced. How it is produced is the
one device-dependent choice of the solver, made by one switch (``cpu_tiling``):

- generic (accelerators): every sample and channel at once;
- CPU tiling: chunks of samples, or channel blocks of one sample, so that every temporary holds about
  :data:`CPU_BLOCK_ELEMENTS` values and stays in cache (whole volumes would allocate and page-fault tens of
  megabytes per iteration); a single sample's channels are sampled as a batch of planes, which keeps the CPU
  sampler in cache (2-3x faster for many channels). From
  :data:`~kornia_lk.solver.gathered.GATHER_MIN_CHANNELS` channels the level's cost gathers channels-last rows
  instead (:mod:`~kornia_lk.solver.gathered`, another 2-4x).

Both give the same values up to float rounding.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["CPU_BLOCK_ELEMENTS", "residual_reductions", "sample"]

#: Values per channel block in the CPU-tiled residual pass.
CPU_BLOCK_ELEMENTS = 1 << 19

_GRID_SAMPLE = dict(mode="bilinear", padding_mode="zeros", align_corners=True)


def sample(reference: Tensor, grid: Tensor, cpu_tiling: bool = False) -> Tensor:
    """Bilinear samples of features at normalised points (``grid_sample``, ``align_corners=True``, zeros outside).

    Args:
        reference: ``(b, C, H', W')`` features, or ``(1, C, H', W')``: one reference for every sample, read as it
            is (an expanded reference would be copied per sample by the sampler).
        grid: ``(b, H, W, 2)`` normalised ``(x, y)`` points.
        cpu_tiling: sample a single sample's channels as a batch of planes (see the module docstring).

    Returns:
        ``(b, C, H, W)``.
    """
    b, height, width = grid.shape[:3]
    channels = reference.shape[1]
    if reference.shape[0] == 1 and b > 1:
        tall = grid.reshape(1, b * height, width, 2)  # the samples' grids stacked into one tall grid
        sampled = F.grid_sample(reference, tall, **_GRID_SAMPLE)  # (1, C, b H, W)
        return sampled.view(channels, b, height, width).transpose(0, 1)
    if cpu_tiling and b == 1 and channels > 1:
        planes = reference.reshape(channels, 1, *reference.shape[-2:])
        sampled = F.grid_sample(planes, grid.expand(channels, -1, -1, -1), **_GRID_SAMPLE)
        return sampled.view(1, channels, height, width)
    return F.grid_sample(reference, grid, **_GRID_SAMPLE)


def residual_reductions(
    reference: Tensor, template: Tensor, gradient: Tensor, grid: Tensor, cpu_tiling: bool = False
) -> tuple[Tensor, Tensor]:
    """``sum_c e^2`` and ``sum_c g e`` of the residual ``e = V_r(W(x)) - V_t(x)``.

    Args:
        reference: ``(b|1, C, H', W')`` reference features.
        template: ``(b|1, C, H, W)`` template features.
        gradient: ``(b|1, 2, C, H, W)`` template gradients.
        grid: ``(b, H, W, 2)`` normalised points of the warped template pixels in the reference.
        cpu_tiling: tile the work for the CPU's caches (see the module docstring).

    Returns:
        ``(b, H * W)`` and ``(b, 2, H * W)``.
    """
    b, channels = grid.shape[0], reference.shape[1]
    n = grid.shape[1] * grid.shape[2]
    if not cpu_tiling:
        return _reduce_channels(reference, template, gradient, grid, channels, False)
    chunk = max(1, CPU_BLOCK_ELEMENTS // (n * channels))
    block = channels if chunk > 1 else max(1, CPU_BLOCK_ELEMENTS // n)
    if chunk >= b:
        return _reduce_channels(reference, template, gradient, grid, block, True)
    squared, vector = [], []
    for first in range(0, b, chunk):
        rows = slice(first, first + chunk)
        parts = [t if t.shape[0] == 1 else t[rows] for t in (reference, template, gradient)]
        squared_rows, vector_rows = _reduce_channels(*parts, grid[rows], block, True)
        squared.append(squared_rows)
        vector.append(vector_rows)
    return torch.cat(squared), torch.cat(vector)


def _reduce_channels(
    reference: Tensor, template: Tensor, gradient: Tensor, grid: Tensor, block: int, cpu_tiling: bool
) -> tuple[Tensor, Tensor]:
    """The reductions of :func:`residual_reductions` for one chunk of samples, ``block`` channels at a time."""
    squared = vector = None
    for start in range(0, reference.shape[1], block):
        part = slice(start, start + block)
        residual = sample(reference[:, part], grid, cpu_tiling).sub_(template[:, part])  # in the fresh samples
        squared_part = (residual * residual).sum(1)
        vector_part = (gradient[:, :, part] * residual.unsqueeze(1)).sum(2)
        squared = squared_part if squared is None else squared + squared_part
        vector = vector_part if vector is None else vector + vector_part
    return squared.flatten(1), vector.flatten(2)
