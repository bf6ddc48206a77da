"""Multi-band (Laplacian pyramid) blending of images projected onto a panorama, one image at a time.

Each image's Laplacian pyramid is blended with the Gaussian pyramid of its weight (Burt and Adelson's multiresolution
spline, OpenCV's ``MultiBandBlender``): fine detail switches sharply at the seam, coarse shading (an exposure
difference) over a width that doubles with every level. Before its pyramid is built, each image is extended past the
pixels it covers (a push-pull fill: its normalised Gaussian pyramid, coarse to fine), so that its own border does not
leak a dark ring into the coarse bands. :class:`MultibandAccumulator` keeps only the blended pyramid (about 4/3 of
``C + 1`` panorama-sized layers) between images, so memory does not grow with their number.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.geometry.transform import pyrdown, pyrup
from torch import Tensor

__all__ = ["BLEND_MODES", "MultibandAccumulator", "default_levels", "fill_outside", "multiband_composite"]

#: Blending modes of :func:`kornia_lk.mosaic.render_panorama`.
BLEND_MODES = ("feather", "multiband")

#: Most pyramid levels (below the finest) :func:`default_levels` chooses: 5 bands-below like OpenCV's default.
MAX_LEVELS = 5


def default_levels(size: tuple[int, int]) -> int:
    """Levels below the finest for a panorama of ``size = (Hp, Wp)``: at most 5, the coarsest at least 4 pixels.

    Example:
        >>> default_levels((46, 62)), default_levels((1024, 2048)), default_levels((3, 100))
        (3, 5, 0)
    """
    return max(0, min(MAX_LEVELS, math.floor(math.log2(max(min(size), 1) / 4.0))))


def _check_levels(levels: int) -> int:
    if isinstance(levels, bool) or not isinstance(levels, int) or not 0 <= levels <= 16:
        raise ValueError(f"levels must be an int in [0, 16], got {levels!r}")
    return levels


def _up(image: Tensor, size: tuple[int, int]) -> Tensor:
    if image.ndim == 3:
        return pyrup(image[None])[0, :, : size[0], : size[1]]
    return pyrup(image)[..., : size[0], : size[1]]


def fill_outside(values: Tensor, valid: Tensor, levels: int) -> Tensor:
    """Extend images past their valid pixels with their normalised Gaussian pyramid (push-pull), coarse to fine.

    Valid pixels keep their values; the others get the blurred colour of the nearest valid ones (the images' mean
    beyond the coarsest level's reach).

    Args:
        values: ``(N, C, H, W)`` images; ``H`` and ``W`` multiples of ``2**levels``.
        valid: ``(N, 1, H, W)`` bool or float in [0, 1].
        levels: pyramid levels below the finest.

    Returns:
        ``(N, C, H, W)`` filled images.

    Example:
        >>> values = torch.tensor([[[[1.0, 1.0, 0.0, 0.0]]]])
        >>> fill_outside(values, values > 0, 0)
        tensor([[[[1., 1., 1., 1.]]]])
    """
    mask = valid.to(values.dtype)
    masked = torch.where(mask > 0, values, torch.zeros_like(values)) * mask
    pairs = [(masked, mask)]
    for _ in range(levels):
        masked, mask = pyrdown(masked), pyrdown(mask)
        pairs.append((masked, mask))
    masked, mask = pairs[-1]
    area = mask.sum((-2, -1), keepdim=True)
    mean = masked.sum((-2, -1), keepdim=True) / area.clamp_min(torch.finfo(values.dtype).tiny)
    eps = 1e-6
    filled = torch.where(mask > eps, masked / mask.clamp_min(eps), mean.expand_as(masked))
    for masked, mask in reversed(pairs[:-1]):
        up = _up(filled, masked.shape[-2:])
        filled = torch.where(mask > eps, masked / mask.clamp_min(eps), up)
    return torch.where(valid.bool(), values, filled)


class MultibandAccumulator:
    """The blended Laplacian pyramid of a panorama, built one image (or a few) at a time.

    Args:
        channels: ``C``.
        size: ``(Hp, Wp)`` of the panorama.
        levels: pyramid levels below the finest (``None``: :func:`default_levels`); 0 is a plain weighted mean.
        device: of the accumulated layers.
        dtype: of the accumulated layers.

    Memory: the accumulated pyramid is about ``4/3 (C + 1) Hp Wp`` values; each :meth:`add` of ``n`` images needs
    about ``8 n (C + 1)`` values per pixel of the images' bounding box on the canvas (plus a margin of
    ``4 * 2**levels`` pixels) while it runs: a pyramid is built over that window only.

    Example:
        >>> acc = MultibandAccumulator(1, (8, 8), levels=2)
        >>> acc.add(torch.full((1, 1, 8, 8), 0.5), torch.ones(1, 1, 8, 8), torch.ones(1, 1, 8, 8, dtype=torch.bool))
        >>> acc.result()[0].allclose(torch.full((1, 8, 8), 0.5))
        True
    """

    def __init__(
        self,
        channels: int,
        size: tuple[int, int],
        levels: int | None = None,
        device: torch.device | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        self.size = (int(size[0]), int(size[1]))
        if min(self.size) < 1 or not isinstance(channels, int) or channels < 1:
            raise ValueError(f"channels must be >= 1 and size (Hp, Wp) positive, got {channels!r}, {size!r}")
        self.levels = default_levels(self.size) if levels is None else _check_levels(levels)
        step = 1 << self.levels
        self.padded = (-(-self.size[0] // step) * step, -(-self.size[1] // step) * step)
        dtype = dtype or torch.get_default_dtype()
        self.sums = [
            torch.zeros(channels, self.padded[0] >> k, self.padded[1] >> k, device=device, dtype=dtype)
            for k in range(self.levels + 1)
        ]
        self.weights = [torch.zeros(1, *s.shape[-2:], device=device, dtype=dtype) for s in self.sums]
        self.covered = torch.zeros(1, *self.size, device=device, dtype=torch.bool)

    def _pad(self, layers: Tensor) -> Tensor:
        pad_h, pad_w = self.padded[0] - self.size[0], self.padded[1] - self.size[1]
        return F.pad(layers, (0, pad_w, 0, pad_h)) if pad_h or pad_w else layers

    def _window(self, valid: Tensor) -> tuple[slice | None, slice | None]:
        """Rows and columns of the padded canvas an image's pyramid needs: its valid pixels' bounding box and a
        margin the coarsest band's weights do not reach past, on the coarsest level's grid (``None``: empty)."""
        found = []
        step, margin = 1 << self.levels, 4 << self.levels
        for axis, stop in ((1, self.padded[0]), (0, self.padded[1])):
            where = valid.any(axis).nonzero()
            if where.numel() == 0:
                return None, None
            low = max(0, (int(where[0]) - margin) // step * step)
            high = min(stop, -(-(int(where[-1]) + 1 + margin) // step) * step)
            found.append(slice(low, high))
        return found[0], found[1]

    def add(self, values: Tensor, weights: Tensor, valid: Tensor) -> None:
        """Blend ``n`` more images in.

        Args:
            values: ``(n, C, Hp, Wp)`` images on the panorama.
            weights: ``(n, 1, Hp, Wp)`` their blending weights (>= 0; 0 outside ``valid``).
            valid: ``(n, 1, Hp, Wp)`` bool, where each image projects.
        """
        shape = (values.shape[0], 1, *self.size)
        if values.ndim != 4 or values.shape[1] != self.sums[0].shape[0] or values.shape[-2:] != self.size:
            raise ValueError(
                f"values must be (n, {self.sums[0].shape[0]}, {self.size[0]}, {self.size[1]}), got "
                f"{tuple(values.shape)}"
            )
        for name, tensor in (("weights", weights), ("valid", valid)):
            if tensor.shape != shape:
                raise ValueError(f"{name} must be {shape} for values {tuple(values.shape)}, got {tuple(tensor.shape)}")
        valid = valid.bool() & torch.isfinite(values).all(1, keepdim=True) & torch.isfinite(weights)
        dtype = self.sums[0].dtype
        values = torch.where(valid, values.to(dtype), torch.zeros((), dtype=dtype, device=values.device))
        weights = torch.where(
            valid, weights.to(dtype).clamp_min(0.0), torch.zeros((), dtype=dtype, device=values.device)
        )
        self.covered |= (weights > 0).any(0)
        rows, columns = self._window(valid.any(0)[0])
        if rows is None:
            return
        values, valid, weight = (self._pad(t)[..., rows, columns] for t in (values, valid, weights))
        image = fill_outside(values, valid, self.levels)
        for k in range(self.levels + 1):
            if k < self.levels:
                coarser = pyrdown(image)
                band = image - _up(coarser, image.shape[-2:])
            else:
                band = image
            window = (slice(rows.start >> k, rows.stop >> k), slice(columns.start >> k, columns.stop >> k))
            self.sums[k][:, window[0], window[1]] += (band * weight).sum(0)
            self.weights[k][:, window[0], window[1]] += weight.sum(0)
            if k < self.levels:
                image, weight = coarser, pyrdown(weight)

    def result(self) -> tuple[Tensor, Tensor]:
        """The collapsed panorama ``(C, Hp, Wp)`` (0 where no weight) and where it is covered ``(1, Hp, Wp)`` bool."""
        image = None
        for total, weight in zip(reversed(self.sums), reversed(self.weights), strict=True):
            tiny = torch.finfo(total.dtype).tiny
            band = torch.where(weight > tiny, total / weight.clamp_min(tiny), torch.zeros_like(total))
            image = band if image is None else band + _up(image, band.shape[-2:])
        image = image[:, : self.size[0], : self.size[1]]
        return torch.where(self.covered, image, torch.zeros_like(image)), self.covered


def multiband_composite(
    values: Tensor, weights: Tensor, levels: int | None = None, valid: Tensor | None = None
) -> Tensor:
    """Multi-band blend of ``N`` projected images (weights 0 where an image does not project).

    Args:
        values: ``(N, C, Hp, Wp)`` images on the panorama.
        weights: ``(N, 1, Hp, Wp)`` their weights, e.g. one-hot seam masks; a sample is an image's where its
            weight is > 0.
        levels: pyramid levels below the finest (``None``: :func:`default_levels`).
        valid: ``(N, 1, Hp, Wp)`` bool, where each image has content (``None``: where its weight is > 0). Give it
            when the weights are seam masks: an image's pixels past its seam then feed its coarse bands.

    Returns:
        ``(C, Hp, Wp)`` composite, 0 where every weight is 0.

    Example:
        >>> values = torch.stack([torch.zeros(1, 8, 8), torch.ones(1, 8, 8)])
        >>> weights = torch.stack([torch.ones(1, 8, 8), torch.zeros(1, 8, 8)])
        >>> multiband_composite(values, weights, levels=2).abs().max().item()
        0.0
    """
    for name, layers in (("values", values), ("weights", weights)):
        if (
            not isinstance(layers, Tensor)
            or layers.ndim != 4
            or min(layers.shape) < 1
            or not layers.is_floating_point()
        ):
            shape = tuple(layers.shape) if isinstance(layers, Tensor) else type(layers).__name__
            raise ValueError(f"{name} must be a non-empty floating-point (N, C, Hp, Wp) tensor, got {shape}")
    if weights.shape != (values.shape[0], 1, *values.shape[-2:]):
        raise ValueError(
            f"weights must be (N, 1, Hp, Wp) = {(values.shape[0], 1, *values.shape[-2:])}, got {tuple(weights.shape)}"
        )
    if valid is None:
        valid = weights > 0
    elif not isinstance(valid, Tensor) or valid.shape != weights.shape:
        raise ValueError(f"valid must be (N, 1, Hp, Wp) = {tuple(weights.shape)} like weights, got {_describe(valid)}")
    accumulator = MultibandAccumulator(values.shape[1], tuple(values.shape[-2:]), levels, values.device, values.dtype)
    for index in range(values.shape[0]):
        part = slice(index, index + 1)
        accumulator.add(values[part], weights[part], valid[part])
    return accumulator.result()[0]


def _describe(value: object) -> str:
    return f"{tuple(value.shape)} {value.dtype}" if isinstance(value, Tensor) else type(value).__name__
