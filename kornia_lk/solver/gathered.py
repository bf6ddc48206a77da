"""The CPU's residual pass for many channels: bilinear samples gathered as channels-last rows.

``grid_sample`` on the CPU interpolates one channel plane at a time, so every channel repeats the four scattered
reads of every point. With the reference stored channels last, a neighbour of a point is one contiguous row of
``C`` values, and the bilinear value of every channel is the weighted sum of four rows: one weighted gather
(``embedding_bag``'s ``"sum"`` mode with per-row weights) forms it in one pass, and the residual and its two
channel reductions follow on the same rows while they are in cache. From about 32 channels this is several times
faster than the planes of :func:`~kornia_lk.solver.sampling.sample` (``docs/benchmarks.md``); with fewer, the
per-point work of the indices dominates and ``grid_sample`` stays faster.

The values are those of ``grid_sample`` (bilinear, ``align_corners=True``, zeros outside) up to float rounding, and
so are the gradients with respect to the points (a graph through a coarser level's parameters, in training); a
pass whose graph reaches the features themselves samples whole volumes with ``grid_sample`` instead
(:class:`~kornia_lk.solver.cost.LevelCost`'s rule).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["GATHER_MIN_CHANNELS", "GatheredReference", "channels_last_rows"]

#: Channels from which the CPU path gathers channels-last rows instead of sampling channel planes.
GATHER_MIN_CHANNELS = 32

#: Values per block of gathered rows (a megabyte of float32 per row block: large enough that the per-block operator
#: overhead stays small, 1-14% faster than half of it on an AVX2 CPU, and small enough for the caches).
GATHER_BLOCK_ELEMENTS = 1 << 18


def channels_last_rows(features: Tensor) -> Tensor:
    """``(..., C, H, W)`` features as ``(..., H * W, C)`` rows, one per pixel (a copy: one two-dimensional
    transpose per image)."""
    *lead, channels, height, width = features.shape
    planes = features.reshape(-1, channels, height * width)
    rows = features.new_empty(planes.shape[0], height * width, channels)
    _transpose_into(rows, planes)
    return rows.view(*lead, height * width, channels)


def _transpose_into(rows: Tensor, planes: Tensor) -> None:
    """Copy ``(M, C, N)`` planes into ``(M, N, C)`` rows, one two-dimensional transpose per image: the copy's
    two-dimensional transpose runs about twice as fast as one over the leading dimension (this is done once per
    level and template or reference, not per iteration)."""
    for image in range(planes.shape[0]):
        rows[image].copy_(planes[image].t())


class GatheredReference:
    """A reference level stored as channels-last rows with a zero row before and after every image.

    Row ``s (H W + 2) + 1 + p`` of ``table`` is pixel ``p = y W + x`` of reference ``s``; the zero rows stand in
    for the neighbours beyond the first and last pixel (a neighbour beyond the left or right edge has weight 0).

    Args:
        reference: ``(B, C, H', W')`` finite features.
    """

    def __init__(self, reference: Tensor) -> None:
        batch, channels, height, width = reference.shape
        self.channels, self.height, self.width = channels, height, width
        self.stride = height * width + 2
        table = reference.new_empty(batch, self.stride, channels)
        table[:, 0].zero_()
        table[:, -1].zero_()
        channels_last = reference.permute(0, 2, 3, 1)
        if channels_last.is_contiguous():  # channels-last features: one contiguous copy
            table[:, 1:-1].copy_(channels_last.reshape(batch, height * width, channels))
        else:
            _transpose_into(table[:, 1:-1], reference.reshape(batch, channels, height * width))
        self.table = table.view(batch * self.stride, channels)

    def reductions(
        self, grid: Tensor, rows: Tensor | None, template: Tensor, gradient: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``sum_c e^2`` and ``sum_c g e`` of the residual ``e = V_r(W(x)) - V_t(x)`` of every sample.

        Args:
            grid: ``(b, H, W, 2)`` normalised points of the warped template pixels in the reference.
            rows: ``(b,)`` the reference image of every sample, or ``None``: reference ``0`` for all of them (one
                reference shared by every sample) or, for a reference batch of ``b``, sample ``s`` on image ``s``.
            template: ``(1|b, N, C)`` template rows (:func:`channels_last_rows`), ``N = H W``.
            gradient: ``(1|b, 2, N, C)`` template gradient rows.

        Returns:
            ``(b, N)`` and ``(b, 2, N)``.
        """
        b = grid.shape[0]
        n = grid.shape[1] * grid.shape[2]
        points_of = grid.reshape(b, n, 2)
        if rows is None and self.table.shape[0] > self.stride:
            rows = torch.arange(b, device=grid.device)  # sample s on reference s
        channels = self.channels
        per_block = max(1, GATHER_BLOCK_ELEMENTS // (n * channels))  # whole samples per block, or
        points = n if per_block > 1 else max(1, GATHER_BLOCK_ELEMENTS // channels)  # points of one sample
        squared, vector = [], []
        for first in range(0, b, per_block):
            samples = slice(first, first + per_block)
            # Indices and weights per block of samples, so that their memory does not grow with the batch.
            neighbours, weights = self._neighbours(points_of[samples], None if rows is None else rows[samples])
            for start in range(0, n, points):
                block = slice(start, start + points)
                # The weighted sum of every point's four neighbour rows, in one pass (embedding_bag's "sum" mode).
                values = F.embedding_bag(
                    neighbours[:, block].reshape(-1, 4),
                    self.table,
                    per_sample_weights=weights[:, block].reshape(-1, 4),
                    mode="sum",
                )
                residual = values.view(neighbours.shape[0], -1, channels).sub_(_rows_of(template, samples, block))
                squared.append(torch.linalg.vector_norm(residual, dim=-1).square())
                vector.append((_rows_of(gradient, samples, block, dim=2) * residual.unsqueeze(1)).sum(-1))
        return _assemble(squared, b, per_block > 1), _assemble(vector, b, per_block > 1)

    def _neighbours(self, points: Tensor, rows: Tensor | None) -> tuple[Tensor, Tensor]:
        """The table rows of the four neighbours of every point ``(b, N, 4)`` (upper left, upper right, lower left,
        lower right) of ``(b, N, 2)`` normalised ``points`` on the references ``rows`` ``(b,)`` (``None``: reference
        0), and their bilinear weights ``(b, N, 4)``, 0 for a neighbour outside the image."""
        height, width = self.height, self.width
        x = ((points[..., 0] + 1.0) * ((width - 1) / 2.0)).clamp_(-2.0, width + 1.0)
        y = ((points[..., 1] + 1.0) * ((height - 1) / 2.0)).clamp_(-2.0, height + 1.0)
        x0, y0 = x.floor(), y.floor()
        fx, fy = x - x0, y - y0
        xi, yi = x0.long(), y0.long()
        left = ((xi >= 0) & (xi < width)).to(fx.dtype) * (1.0 - fx)
        right = ((xi >= -1) & (xi < width - 1)).to(fx.dtype) * fx
        top = ((yi >= 0) & (yi < height)).to(fy.dtype) * (1.0 - fy)
        bottom = ((yi >= -1) & (yi < height - 1)).to(fy.dtype) * fy
        weights = torch.stack([left * top, right * top, left * bottom, right * bottom], dim=-1)
        base = 0 if rows is None else (rows * self.stride)[:, None]
        last = self.stride - 2  # the last pixel's row: its right neighbour is the zero row after it
        pixel = yi * width + xi + 1
        upper = pixel.clamp(0, last) + base
        lower = (pixel + width).clamp(0, last) + base
        return torch.stack([upper, upper + 1, lower, lower + 1], dim=-1), weights


def _rows_of(values: Tensor, samples: slice, block: slice, dim: int = 1) -> Tensor:
    """The rows ``block`` (along ``dim``, the pixel axis) of the samples ``samples`` of a ``(1|b, ...)`` tensor."""
    selected = values if values.shape[0] == 1 else values[samples]
    return selected.narrow(dim, block.start, min(block.stop, values.shape[dim]) - block.start)


def _assemble(parts: list[Tensor], b: int, whole_samples: bool) -> Tensor:
    """The blocks of :meth:`GatheredReference.reductions` as one ``(b, ..., N)`` tensor."""
    if whole_samples:
        return torch.cat(parts)
    per_sample = len(parts) // b
    return torch.cat([torch.cat(parts[i * per_sample : (i + 1) * per_sample], dim=-1) for i in range(b)])
