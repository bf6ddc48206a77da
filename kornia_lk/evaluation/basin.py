"""Convergence basins: from which starting warps Lucas-Kanade reaches the ground truth, per pyramid level."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from numbers import Integral

import torch
from torch import Tensor

from kornia_lk.evaluation.landscape import (
    _center,
    _check_axes,
    _check_count,
    _check_number,
    _check_pyramids,
    _check_warp,
    axis_labels,
    detached,
    grid_values,
    parameter_grid,
)
from kornia_lk.geometry import apply_matrix, image_corners
from kornia_lk.lk import LucasKanade
from kornia_lk.pyramids import PyramidLevel, level_names
from kornia_lk.warps import Warp

__all__ = ["ConvergenceBasin", "Progress", "check_basin_settings", "convergence_basin"]

#: A progress callback: ``progress(done, total, name)`` after each run (``name`` a level name or ``"whole"``).
Progress = Callable[[int, int, str], None]


@dataclass
class ConvergenceBasin:
    """Which grid starting points converge to the ground truth, level by level and coarse-to-fine.

    Grid point ``(i, j)`` starts from ``truth`` with parameter ``axes[0]`` offset by ``values[0][i]`` and
    ``axes[1]`` by ``values[1][j]``.

    Attributes:
        success: ``(L, Na, Nb)`` bool: LK on that level alone ended within ``threshold`` of the truth.
        final_error: ``(L, Na, Nb)`` error of the final warp (radians for rotations, mean corner pixels otherwise).
        iterations: ``(L, Na, Nb)`` iterations run.
        area: ``(L,)`` fraction of grid points in the basin.
        area_units: ``(L,)`` ``area`` times the grid's parameter area ``span_a * span_b``.
        whole_success: ``(Na, Nb)`` the same for the whole coarse-to-fine schedule, as are ``whole_error``,
            ``whole_iterations``, ``whole_area`` and ``whole_area_units`` (``None`` when not run).
        axes: the two parameter indices offset.
        values: ``(Na,)``, ``(Nb,)`` offsets.
        truth: ``(P,)`` ground-truth parameters.
        threshold: the success threshold.
        levels: the level indices that ran alone (finest first, 0-based); rows of ``success`` of levels that did
            not run are ``False`` with ``NaN`` errors.
        names: level names.
        strides: level strides ``(sx, sy)``.
        labels: axis labels for plots.
    """

    success: Tensor
    final_error: Tensor
    iterations: Tensor
    area: Tensor
    area_units: Tensor
    whole_success: Tensor | None
    whole_error: Tensor | None
    whole_iterations: Tensor | None
    whole_area: Tensor | None
    whole_area_units: Tensor | None
    axes: tuple[int, int]
    values: tuple[Tensor, Tensor]
    truth: Tensor
    threshold: float
    levels: list[int]
    names: list[str]
    strides: list[tuple[float, float]]
    labels: tuple[str, str]

    @property
    def grid_area(self) -> float:
        """The grid's parameter area ``span_a * span_b``."""
        return _span(self.values[0]) * _span(self.values[1])


def check_basin_settings(
    iterations: object = 1000,
    threshold: object = 0.07,
    chunk_size: object = None,
    stall: object = 0.5,
    stall_window: object = 25,
    image_size: object = None,
) -> tuple:
    """The scalar settings of :func:`convergence_basin`, checked (``TypeError`` / ``ValueError`` naming the
    argument) and returned as ``(iterations, threshold, chunk_size, stall, stall_window, image_size)``; a basin
    study checks them before any features are computed."""
    iterations = _check_count(iterations, "iterations", 1)
    threshold = _check_number(threshold, "threshold", minimum=0.0, above=True)
    if chunk_size is not None:
        chunk_size = _check_count(chunk_size, "chunk_size", 1)
    if stall is not None:
        stall = _check_number(stall, "stall", minimum=0.0, above=True)
    stall_window = _check_count(stall_window, "stall_window", 1)
    if image_size is not None:
        if (
            not isinstance(image_size, Sequence)
            or len(image_size) != 2
            or any(isinstance(side, bool) or not isinstance(side, Integral) or side < 1 for side in image_size)
        ):
            raise ValueError(f"image_size must be a (height, width) pair of positive ints, got {image_size!r}")
        image_size = (int(image_size[0]), int(image_size[1]))
    return iterations, threshold, chunk_size, stall, stall_window, image_size


def _level_indices(levels: object) -> list[int]:
    """``levels`` as a list of ints: a sequence (or 1-D tensor, array) of integers, bools and floats refused."""
    items = None if isinstance(levels, (str, bytes)) or not hasattr(levels, "__iter__") else list(levels)
    indices = []
    for item in items or []:
        if isinstance(item, Tensor) and item.numel() == 1 and not item.is_floating_point() and item.dtype != torch.bool:
            item = item.item()
        if isinstance(item, bool) or not isinstance(item, Integral):
            items = None
            break
        indices.append(int(item))
    if items is None:
        raise ValueError(f"levels must be a sequence of level indices (ints, 0-based, finest first), got {levels!r}")
    return indices


def _span(values: Tensor) -> float:
    return float(values.max() - values.min())


def _reach(warp: Warp, starts: Tensor, truth: Tensor, image_size: tuple[int, int]) -> float:
    """Largest displacement, in input pixels, of an image corner between a grid start and the truth."""
    corners = image_corners(*image_size, device=starts.device, dtype=starts.dtype)
    moved = apply_matrix(warp.matrix(starts), corners) - apply_matrix(warp.matrix(truth[None]), corners)
    return float(moved.norm(dim=-1).amax())


def _progress(progress: bool | Progress | None, total: int) -> tuple[Progress | None, Callable[[], None]]:
    """A callback and a closer from ``progress``: ``True`` shows a tqdm bar over the runs."""
    if progress is None or progress is False:
        return None, lambda: None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="basin", unit="run")

        def update(done: int, total: int, name: str) -> None:
            bar.set_postfix_str(name)
            bar.update(1)

        return update, bar.close
    if callable(progress):
        return progress, lambda: None
    raise ValueError(f"progress must be None, a bool or a callable, got {type(progress).__name__}")


@torch.no_grad()
def convergence_basin(
    template_levels: Sequence[PyramidLevel],
    reference_levels: Sequence[PyramidLevel],
    warp: Warp,
    truth: Tensor,
    axes: Sequence[int] = (1, 0),
    values: Tensor | Sequence[Tensor] | None = None,
    extent: float | Sequence[float] = 0.2,
    n: int | Sequence[int] = 11,
    iterations: int = 1000,
    threshold: float = 0.07,
    tol: float = 1e-2,
    levels: Sequence[int] | None = None,
    whole: bool = True,
    image_size: tuple[int, int] | None = None,
    chunk_size: int | None = None,
    progress: bool | Progress | None = None,
    stall: float | None = 0.5,
    stall_window: int = 25,
    **lk_options,
) -> ConvergenceBasin:
    """Run Lucas-Kanade from every point of a 2-D grid around the ground truth, per level and coarse-to-fine.

    Every grid point is one batch element of a single :meth:`~kornia_lk.LucasKanade.align_levels` call per run
    (or of a few, with ``chunk_size``); samples that stop (step below ``tol``, warp left the image, stalled, ...)
    are dropped from the batch as they finish.

    Stalling: fine levels started far away often creep, a few hundredths of a pixel per iteration, until the cap.
    With ``stall`` set, a sample stops (:attr:`~kornia_lk.solver.Status.STALLED`, counted as where it stands) when
    over ``stall_window`` iterations it moved less than ``stall * reach * stall_window / iterations`` level pixels,
    ``reach`` being the largest corner displacement between a grid start and the truth: at that pace it could not
    cross ``stall`` times the grid within the iteration cap. Per-level runs use their level's pixels; the whole
    schedule uses the coarsest level's (the smallest) tolerance on every level. ``None`` runs every sample to
    ``tol`` or the cap. Run (a) is each level in ``levels`` alone (a schedule with iterations
    on that level only), run (b) the whole schedule with ``iterations`` on every level. A point succeeds when
    ``warp.error(final, truth) < threshold``. ``KeyboardInterrupt`` propagates (a progress bar is closed first).

    Args:
        template_levels: template pyramid, finest first, batch 1.
        reference_levels: reference pyramid, same geometry, batch 1.
        warp: the warp model in input-image pixels.
        truth: ``(P,)`` or ``(1, P)`` finite ground-truth parameters (template -> reference, input-frame
            convention; use ``warp.from_matrix`` for a pixel matrix).
        axes: the two parameter indices offset; default ``(1, 0)``: pan then tilt for rotations.
        values: offsets per axis (see :func:`~kornia_lk.evaluation.grid_values`); ``None`` uses ``extent``, ``n``.
        extent: half-width of the symmetric offsets when ``values`` is ``None``.
        n: points per axis when ``values`` is ``None``.
        iterations: iteration cap per level, an int >= 1.
        threshold: success threshold, finite and > 0, in the units of ``warp.error`` (radians for rotations; for
            matrix warps mean corner error in pixels of an image of ``image_size``).
        tol: solver step tolerance in level pixels (early stopping).
        levels: level indices (0-based, finest first) to run alone; default all, ``[]`` none.
        whole: also run the whole coarse-to-fine schedule.
        image_size: ``(H, W)`` for corner errors; default from the finest level's geometry.
        chunk_size: grid points per batched run (``None``: all at once).
        progress: ``True`` for a tqdm bar, or a callback ``progress(done, total, name)`` after each run.
        stall: the stalling rule's fraction of the grid's reach (see above); ``None`` turns it off.
        stall_window: iterations between stall checks.
        **lk_options: further :class:`~kornia_lk.LucasKanade` arguments (``robust``, ``damping``, ``border``, ...).

    Returns:
        :class:`ConvergenceBasin`.

    Raises:
        ValueError: a setting outside its rule (NaN or non-finite ``truth``, ``extent`` or ``threshold``,
            ``iterations < 1``, ...); the message names the argument.
        TypeError: a setting of the wrong type (a float ``iterations``, a warp that is not a
            :class:`~kornia_lk.warps.Warp`, levels that are not :class:`~kornia_lk.pyramids.PyramidLevel`).

    Shape:
        - level features: ``(1, C_l, H_l, W_l)``.
        - Output success: ``(L, Na, Nb)``.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> from kornia_lk.warps import Rotation
        >>> levels, warp = ImagePyramid(2, min_size=8)(torch.rand(1, 3, 32, 32)), Rotation.from_fov(60.0, 32, 32)
        >>> basin = convergence_basin(levels, levels, warp, torch.zeros(3), n=3, extent=0.01, iterations=20)
        >>> basin.success.shape, bool(basin.whole_success.all())
        (torch.Size([2, 3, 3]), True)
    """
    _check_pyramids(template_levels, reference_levels)
    axes = _check_axes(_check_warp(warp), axes)
    num_levels = len(template_levels)
    run_levels = list(range(num_levels)) if levels is None else _level_indices(levels)
    if any(not 0 <= level < num_levels for level in run_levels):
        raise ValueError(f"levels must be indices in [0, {num_levels}), got {run_levels}")
    iterations, threshold, chunk_size, stall, stall_window, image_size = check_basin_settings(
        iterations, threshold, chunk_size, stall, stall_window, image_size
    )
    like = reference_levels[0].features
    warp = warp.to(device=like.device, dtype=like.dtype)
    truth = _center(warp, truth, like, "truth")
    values = grid_values(values, extent, n, like)
    starts = parameter_grid(truth, axes, values)
    if image_size is None:
        finest = template_levels[0]
        height, width = finest.features.shape[-2:]
        image_size = (round(height * finest.stride[1]), round(width * finest.stride[0]))
    grid_shape = (values[0].numel(), values[1].numel())
    grid_area = _span(values[0]) * _span(values[1])
    template_levels, reference_levels = detached(template_levels), detached(reference_levels)

    strides = [max(level.stride) for level in template_levels]
    reach = _reach(warp, starts, truth, image_size)

    def stall_options(stride: float) -> dict:
        if stall is None:
            return {}
        return {"stall_window": stall_window, "stall_tol": stall * reach / stride * stall_window / iterations}

    def run(schedule: int | list[int], stride: float) -> tuple[Tensor, Tensor, Tensor]:
        options = {**stall_options(stride), **lk_options}
        lk = LucasKanade(warp, pyramid=None, iterations=schedule, tol=tol, detach=True, **options)
        size = starts.shape[0] if chunk_size is None else chunk_size
        errors, counts = [], []
        for first in range(0, starts.shape[0], size):
            init = starts[first : first + size]
            batch = init.shape[0]
            result = lk.align_levels(template_levels, reference_levels, init)
            errors.append(warp.error(result.params, truth.expand(batch, -1), *image_size))
            counts.append(result.iterations.sum(dim=1))
        error = torch.cat(errors).view(grid_shape)
        return error < threshold, error, torch.cat(counts).view(grid_shape)

    names = level_names(template_levels)
    success = torch.zeros(num_levels, *grid_shape, dtype=torch.bool, device=like.device)
    final_error = torch.full((num_levels, *grid_shape), float("nan"), device=like.device, dtype=like.dtype)
    counts = torch.zeros(num_levels, *grid_shape, dtype=torch.long, device=like.device)
    whole_result = None
    total = len(run_levels) + int(whole)
    callback, close = _progress(progress, total)
    try:
        for done, level in enumerate(run_levels, start=1):
            schedule = [0] * num_levels
            schedule[level] = iterations
            success[level], final_error[level], counts[level] = run(schedule, strides[level])
            if callback is not None:
                callback(done, total, names[level])
        if whole:
            whole_result = run(iterations, max(strides))
            if callback is not None:
                callback(total, total, "whole")
    finally:
        close()

    area = success.flatten(1).to(like.dtype).mean(dim=1)
    whole_area = None if whole_result is None else whole_result[0].to(like.dtype).mean()
    return ConvergenceBasin(
        success=success,
        final_error=final_error,
        iterations=counts,
        area=area,
        area_units=area * grid_area,
        whole_success=None if whole_result is None else whole_result[0],
        whole_error=None if whole_result is None else whole_result[1],
        whole_iterations=None if whole_result is None else whole_result[2],
        whole_area=whole_area,
        whole_area_units=None if whole_area is None else whole_area * grid_area,
        axes=axes,
        values=values,
        truth=truth,
        threshold=float(threshold),
        levels=run_levels,
        names=names,
        strides=[level.stride for level in template_levels],
        labels=axis_labels(warp, axes),
    )
