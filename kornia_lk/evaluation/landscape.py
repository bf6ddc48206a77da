"""Cost landscapes: the alignment cost over a 2-D grid of warp parameters, per pyramid level."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from numbers import Integral, Real

import torch
from torch import Tensor

from kornia_lk.lk import LucasKanade
from kornia_lk.pyramids import PyramidLevel, level_names
from kornia_lk.solver.options import SolverOptions
from kornia_lk.warps import Warp

__all__ = ["CostLandscape", "axis_labels", "cost_landscape", "grid_values", "parameter_grid"]


def _check_number(value: object, name: str, minimum: float | None = None, above: bool = False) -> float:
    """A finite real number (not a bool) ``>= minimum`` (``> minimum`` with ``above``); ``TypeError`` or
    ``ValueError`` naming ``name`` and the rule otherwise."""
    rule = "a finite number" + ("" if minimum is None else f" {'>' if above else '>='} {minimum:g}")
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be {rule}, got {value!r} ({type(value).__name__})")
    number = float(value)
    ok = math.isfinite(number) and (minimum is None or (number > minimum if above else number >= minimum))
    if not ok:
        raise ValueError(f"{name} must be {rule}, got {value!r}")
    return number


def _check_count(value: object, name: str, minimum: int) -> int:
    """An int (not a bool, not a float) ``>= minimum``; ``TypeError`` or ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an int >= {minimum}, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value}")
    return int(value)


def _pair(value: object) -> tuple:
    """The items of a sequence (or 1-D tensor), else ``value`` twice (one setting for both axes)."""
    if isinstance(value, Tensor) and value.ndim == 0:
        return (value.item(), value.item())
    if isinstance(value, (Sequence, Tensor)) and not isinstance(value, str):
        return tuple(v.item() if isinstance(v, Tensor) else v for v in value)
    return (value, value)


#: Names of the axis-angle components of :class:`~kornia_lk.warps.Rotation` for ``x_r ~ K R K^-1 x_t``: a rotation
#: about the camera ``x`` axis moves the image vertically (tilt), one about ``y`` horizontally (pan).
ROTATION_AXIS_NAMES = ("tilt", "pan", "roll")


@dataclass
class CostLandscape:
    """The cost of a grid of warps, one map per pyramid level.

    Attributes:
        costs: ``(L, Na, Nb)`` mean cost per valid template pixel (the solver's cost, e.g. the mean squared
            residual for L2) of the warp ``center`` with parameters ``axes[0]``, ``axes[1]`` offset by
            ``values[0][i]``, ``values[1][j]``; levels finest first.
        overlap: ``(L, Na, Nb)`` weighted fraction of template pixels inside the reference (a cost with little
            overlap is computed from few pixels).
        axes: the two parameter indices that vary.
        values: ``(Na,)`` and ``(Nb,)`` offsets along ``axes[0]`` and ``axes[1]`` (warp input-frame units).
        center: ``(P,)`` parameters at the grid's centre (input-frame convention).
        names: level names (``"level0"`` ... where a level has none: 0-based, finest first).
        strides: level strides ``(sx, sy)`` in input pixels.
        labels: axis labels for plots.
    """

    costs: Tensor
    overlap: Tensor
    axes: tuple[int, int]
    values: tuple[Tensor, Tensor]
    center: Tensor
    names: list[str]
    strides: list[tuple[float, float]]
    labels: tuple[str, str]

    @property
    def minimum(self) -> Tensor:
        """``(L, 2)`` grid indices ``(i, j)`` of the smallest cost of each level (NaNs ignored)."""
        flat = torch.nan_to_num(self.costs, nan=float("inf")).flatten(1).argmin(dim=1)
        nb = self.costs.shape[-1]
        return torch.stack([flat // nb, flat % nb], dim=1)


def axis_labels(warp: Warp, axes: tuple[int, int]) -> tuple[str, str]:
    """Plot labels of two parameter indices: ``"pan (rad)"`` etc. for rotations, ``"p[i]"`` otherwise."""
    if warp.name == "rotation":
        return tuple(f"{ROTATION_AXIS_NAMES[a]} (rad)" for a in axes)  # type: ignore[return-value]
    return tuple(f"p[{a}]" for a in axes)  # type: ignore[return-value]


def grid_values(
    values: Tensor | Sequence[Tensor] | None = None,
    extent: float | Sequence[float] = 0.1,
    n: int | Sequence[int] = 21,
    like: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The two 1-D offset vectors of a grid.

    Args:
        values: one ``(N,)`` tensor for both axes, a pair of them, or ``None`` to use ``extent`` and ``n``; finite.
        extent: half-width of the symmetric interval ``[-extent, extent]`` (one for both axes, or a pair), finite
            and ``>= 0``.
        n: number of points per axis (one int, or a pair), ``>= 1``; odd counts put a point at 0.
        like: tensor whose device and dtype the values take.

    Returns:
        ``(Na,)`` and ``(Nb,)`` offsets.

    Raises:
        ValueError: a NaN, infinite or negative ``extent``, ``n < 1``, or ``values`` that are not non-empty, finite
            1-D tensors.
        TypeError: ``extent`` or ``n`` of the wrong type (a string, a float count, a bool).
    """
    like = like if like is not None else torch.zeros(())
    if values is None:
        extents, counts = _pair(extent), _pair(n)
        if len(extents) != 2:
            raise ValueError(f"extent must be a number or a pair of numbers, got {extent!r}")
        if len(counts) != 2:
            raise ValueError(f"n must be an int or a pair of ints, got {n!r}")
        extents = tuple(_check_number(e, "extent", minimum=0.0) for e in extents)
        counts = tuple(_check_count(c, "n", 1) for c in counts)
        pair = tuple(
            torch.linspace(-e, e, c) if c > 1 else torch.zeros(1) for e, c in zip(extents, counts, strict=True)
        )
    elif isinstance(values, Tensor):
        pair = (values, values)
    else:
        pair = tuple(values)
    if len(pair) != 2 or any(not isinstance(v, Tensor) or v.ndim != 1 or v.numel() == 0 for v in pair):
        raise ValueError("values must be a non-empty 1-D tensor or a pair of them")
    if not all(bool(torch.isfinite(v).all()) for v in pair):
        raise ValueError("values must be finite offsets (no NaN or inf)")
    return tuple(v.to(device=like.device, dtype=like.dtype) for v in pair)  # type: ignore[return-value]


def parameter_grid(center: Tensor, axes: tuple[int, int], values: tuple[Tensor, Tensor]) -> Tensor:
    """Parameters of every grid point, row-major over ``(values[0], values[1])``.

    Args:
        center: ``(P,)`` or ``(1, P)`` parameters.
        axes: the two parameter indices offset.
        values: ``(Na,)`` and ``(Nb,)`` offsets.

    Returns:
        ``(Na * Nb, P)`` parameters; point ``(i, j)`` is row ``i * Nb + j``.

    Example:
        >>> parameter_grid(torch.zeros(3), (1, 0), (torch.tensor([-1.0, 1.0]), torch.tensor([0.5])))
        tensor([[ 0.5000, -1.0000,  0.0000],
                [ 0.5000,  1.0000,  0.0000]])
    """
    center = center.reshape(1, -1)
    a, b = torch.meshgrid(values[0].to(center), values[1].to(center), indexing="ij")
    params = center.repeat(a.numel(), 1)
    params[:, axes[0]] = params[:, axes[0]] + a.reshape(-1)
    params[:, axes[1]] = params[:, axes[1]] + b.reshape(-1)
    return params


def _check_warp(warp: object) -> Warp:
    if not isinstance(warp, Warp):
        raise TypeError(f"warp must be a Warp (e.g. Rotation(K), Homography()), got {type(warp).__name__}")
    return warp


def _check_axes(warp: Warp, axes: Sequence[int]) -> tuple[int, int]:
    rule = f"axes must be two distinct parameter indices in [0, {warp.num_params})"
    if isinstance(axes, (str, bytes)) or not isinstance(axes, Sequence):
        raise ValueError(f"{rule}, got {axes!r}")
    if any(isinstance(a, bool) or not isinstance(a, Integral) for a in axes):
        raise ValueError(f"{rule} (ints), got {tuple(axes)!r}")
    axes = tuple(int(a) for a in axes)
    if len(axes) != 2 or axes[0] == axes[1] or not all(0 <= a < warp.num_params for a in axes):
        raise ValueError(f"{rule}, got {axes}")
    return axes  # type: ignore[return-value]


def _check_pyramids(template_levels: Sequence[PyramidLevel], reference_levels: Sequence[PyramidLevel]) -> None:
    for name, levels in (("template_levels", template_levels), ("reference_levels", reference_levels)):
        if not isinstance(levels, Sequence) or not all(isinstance(level, PyramidLevel) for level in levels):
            raise TypeError(
                f"{name} must be a sequence of PyramidLevel (e.g. a pyramid's output), got {type(levels).__name__}"
            )
    if len(template_levels) != len(reference_levels) or not template_levels:
        raise ValueError(
            f"template and reference pyramids must have the same, non-zero number of levels, got "
            f"{len(template_levels)} and {len(reference_levels)}"
        )
    names = level_names(template_levels)
    for name, tpl, ref in zip(names, template_levels, reference_levels, strict=True):
        if tpl.features.shape[0] != 1 or ref.features.shape[0] != 1:
            raise ValueError(
                f"level {name}: template and reference must have batch size 1, got "
                f"{tpl.features.shape[0]} and {ref.features.shape[0]}"
            )
        if tpl.features.shape != ref.features.shape:
            raise ValueError(
                f"level {name}: template {tuple(tpl.features.shape)} and reference "
                f"{tuple(ref.features.shape)} features differ in shape"
            )
        if tpl.features.dtype != ref.features.dtype or tpl.features.device != ref.features.device:
            raise ValueError(
                f"level {name}: template ({tpl.features.dtype}, {tpl.features.device}) and reference "
                f"({ref.features.dtype}, {ref.features.device}) features differ in dtype or device"
            )


def _center(warp: Warp, center: Tensor | None, like: Tensor, name: str = "center") -> Tensor:
    if center is None:
        return warp.identity(1, device=like.device, dtype=like.dtype)[0]
    center = torch.as_tensor(center).to(device=like.device, dtype=like.dtype).reshape(-1)
    if center.numel() != warp.num_params:
        raise ValueError(
            f"{name} must hold {warp.num_params} parameters for the {warp.name} warp, got {center.numel()}"
        )
    if not bool(torch.isfinite(center).all()):
        raise ValueError(f"{name} must be finite parameters, got {center.tolist()}")
    return center


def detached(levels: Sequence[PyramidLevel]) -> list[PyramidLevel]:
    """The levels with their features detached from any autograd graph."""
    return [level.with_features(level.features.detach()) for level in levels]


def _lk_arguments(options: SolverOptions) -> dict:
    """:class:`~kornia_lk.LucasKanade` arguments that give its solver exactly ``options``."""
    return {option.name: getattr(options, option.name) for option in fields(options)}


@torch.no_grad()
def cost_landscape(
    template_levels: Sequence[PyramidLevel],
    reference_levels: Sequence[PyramidLevel],
    warp: Warp,
    axes: Sequence[int] = (1, 0),
    values: Tensor | Sequence[Tensor] | None = None,
    extent: float | Sequence[float] = 0.1,
    n: int | Sequence[int] = 21,
    center: Tensor | None = None,
    options: SolverOptions | None = None,
    chunk_size: int = 256,
) -> CostLandscape:
    """Evaluate the alignment cost at every point of a 2-D grid of warp parameters, on every pyramid level.

    The cost is the one the solver minimises, from :meth:`~kornia_lk.LucasKanade.cost_at` (with the default L2
    options: the mean over valid template pixels, weighted by the soft border of the reference, of the squared
    residual summed over channels), for the warp mapping template pixels to reference pixels. The template side
    is prepared once (:meth:`~kornia_lk.LucasKanade.prepare`); the grid points go through ``cost_at`` as batches
    of ``chunk_size`` to bound memory.

    Args:
        template_levels: template pyramid, finest first, batch 1.
        reference_levels: reference pyramid, same geometry, batch 1.
        warp: the warp model, in input-image pixels (the LK layer expresses it in each level's frame).
        axes: the two parameter indices that vary. The default ``(1, 0)`` is pan (rotation about the camera ``y``
            axis) then tilt (about ``x``) for :class:`~kornia_lk.warps.Rotation`.
        values: offsets per axis (see :func:`grid_values`); ``None`` uses ``extent`` and ``n``.
        extent: half-width of the symmetric offsets when ``values`` is ``None``.
        n: points per axis when ``values`` is ``None``.
        center: ``(P,)`` or ``(1, P)`` parameters at the grid's centre (default: the identity).
        options: solver options (robust loss, border); default :class:`~kornia_lk.solver.SolverOptions`.
        chunk_size: grid points evaluated at once.

    Returns:
        :class:`CostLandscape`.

    Shape:
        - level features: ``(1, C_l, H_l, W_l)``.
        - Output costs: ``(L, Na, Nb)``.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> from kornia_lk.warps import Rotation
        >>> levels = ImagePyramid(2, min_size=8)(torch.rand(1, 3, 32, 32))
        >>> land = cost_landscape(levels, levels, Rotation.from_fov(60.0, 32, 32), extent=0.05, n=5)
        >>> land.costs.shape, land.minimum.tolist()
        (torch.Size([2, 5, 5]), [[2, 2], [2, 2]])
    """
    _check_pyramids(template_levels, reference_levels)
    axes = _check_axes(_check_warp(warp), axes)
    chunk_size = _check_count(chunk_size, "chunk_size", 1)
    if options is not None and not isinstance(options, SolverOptions):
        raise TypeError(f"options must be a SolverOptions or None, got {type(options).__name__}")
    like = reference_levels[0].features
    warp = warp.to(device=like.device, dtype=like.dtype)
    center = _center(warp, center, like)
    values = grid_values(values, extent, n, like)
    params = parameter_grid(center, axes, values)
    lk = LucasKanade(warp, pyramid=None, detach=True, **_lk_arguments(options or SolverOptions()))
    prepared = lk.prepare(detached(template_levels))
    reference_levels = detached(reference_levels)
    chunks = [lk.cost_at(prepared, reference_levels, chunk) for chunk in params.split(chunk_size)]
    shape = (len(template_levels), values[0].numel(), values[1].numel())
    return CostLandscape(
        costs=torch.cat([chunk.cost for chunk in chunks], dim=1).view(shape),
        overlap=torch.cat([chunk.overlap for chunk in chunks], dim=1).view(shape),
        axes=axes,
        values=values,
        center=center,
        names=level_names(template_levels),
        strides=[level.stride for level in template_levels],
        labels=axis_labels(warp, axes),
    )
