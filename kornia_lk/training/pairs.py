"""Cutting one template/reference pair with exact ground truth out of a source image (or two frames of one camera).

The geometry, with ``S`` the (resized) source and ``C`` the translation by the crop's origin ``(ox, oy)``:

- template pixel ``x`` shows source pixel ``C x``: the template is the crop ``S[oy:oy + H, ox:ox + W]`` itself;
- reference pixel ``x_r`` shows source pixel ``C M^-1 x_r`` (bilinear), so that template pixel ``x`` and reference
  pixel ``M x`` see the same source point: ``M`` is the exact template -> reference pixel matrix;
- ``valid`` marks the reference pixels whose source point lies inside ``S`` (the others are 0).

Sources of any size are first resized (antialiased) by :func:`source_size` so that the crop plus the warp's reach
fits, upscaling small or thin ones (a 2469x205 panorama) and downscaling large ones; the crop's origin is then drawn
among the integer positions where the whole region the reference needs lies inside the source.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.geometry import apply_matrix

__all__ = ["cut_pair", "resize_source", "source_size"]

#: Tolerance, in source pixels, of the inside test of ``valid`` (rounding of the mapped coordinates).
_INSIDE_TOLERANCE = 1e-6


def source_size(height: int, width: int, size: tuple[int, int], reach: int) -> tuple[int, int]:
    """The ``(height, width)`` a source is resized to: the aspect ratio kept, just large enough to hold a crop of
    ``size`` with ``reach`` pixels on every side.

    Example:
        >>> source_size(205, 2469, (224, 224), 16)
        (256, 3084)
        >>> source_size(471, 640, (224, 224), 16)
        (256, 348)
    """
    crop_h, crop_w = size
    need_h, need_w = crop_h + 2 * reach, crop_w + 2 * reach
    scale = max(need_h / height, need_w / width)
    return max(math.ceil(height * scale - 1e-9), need_h), max(math.ceil(width * scale - 1e-9), need_w)


def resize_source(image: Tensor, size: tuple[int, int]) -> Tensor:
    """A ``(3, H, W)`` (or ``(1, 3, H, W)``) image resized to ``size`` (bilinear, antialiased when shrinking),
    float32 in ``[0, 1]``.

    Example:
        >>> resize_source(torch.rand(3, 40, 60), (20, 30)).shape
        torch.Size([3, 20, 30])
    """
    image = image.reshape(-1, *image.shape[-3:]).float()
    if tuple(image.shape[-2:]) != tuple(size):
        image = F.interpolate(image, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    return image[0].clamp(0.0, 1.0).contiguous()


def _origin(low: int, high: int, limit: int, generator: torch.Generator) -> int:
    """An integer origin drawn uniformly in ``[low, high]`` (one draw whatever the case); the middle of the range,
    clipped to ``[0, limit]``, when the range is empty."""
    draw = float(torch.rand((), generator=generator, dtype=torch.float64))
    if low > high:
        return min(max((low + high) // 2, 0), limit)
    return low + min(int(draw * (high - low + 1)), high - low)


def cut_pair(
    template_source: Tensor,
    reference_source: Tensor,
    matrix: Tensor,
    size: tuple[int, int],
    generator: torch.Generator,
) -> dict[str, Tensor]:
    """Cut a template and the reference that ``matrix`` maps it to from two sources of one geometry.

    ``template_source`` and ``reference_source`` are the same image for a synthetic pair, or two frames of one fixed
    camera (resized alike) for a time-lapse pair: both use the same crop. The crop's origin is drawn with
    ``generator`` among the positions where the template and the whole source region the reference samples lie
    inside the source; when there is none (the warp reaches further than the source allows), the crop is centred
    in the allowed range and ``valid`` marks what the reference could take.

    Args:
        template_source: ``(3, Hs, Ws)`` float image.
        reference_source: ``(3, Hs, Ws)`` float image.
        matrix: ``(3, 3)`` pixel matrix template -> reference (``x_r ~ M x_t``, pixel centres at integers).
        size: ``(H, W)`` of the crop, at most ``(Hs, Ws)``.
        generator: the CPU generator drawing the crop's origin.

    Returns:
        ``{"template": (3, H, W), "reference": (3, H, W), "valid": (1, H, W), "origin": (2,)}``: float32 images,
        ``valid`` 1 where the reference pixel's source point is inside the source (the reference is 0 elsewhere),
        and the crop's origin ``(ox, oy)`` in source pixels (int64).

    Example:
        >>> source = torch.rand(3, 40, 50)
        >>> pair = cut_pair(source, source, torch.eye(3), (32, 32), torch.Generator().manual_seed(0))
        >>> ox, oy = pair["origin"].tolist()
        >>> crop = source[:, oy : oy + 32, ox : ox + 32]
        >>> torch.allclose(pair["reference"], crop, atol=1e-5), bool(pair["valid"].all())
        (True, True)
    """
    if template_source.shape != reference_source.shape or template_source.ndim != 3:
        raise ValueError(
            "template_source and reference_source must be (3, H, W) images of one size, got "
            f"{tuple(template_source.shape)} and {tuple(reference_source.shape)}"
        )
    height, width = size
    source_h, source_w = template_source.shape[-2:]
    if height > source_h or width > source_w:
        raise ValueError(f"size {tuple(size)} must fit in the source, got a {source_h}x{source_w} source")
    inverse = torch.linalg.inv(matrix.detach().to(device="cpu", dtype=torch.float64))
    corners = torch.tensor(
        [[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]], dtype=torch.float64
    )
    depth = torch.cat([corners, torch.ones(4, 1, dtype=torch.float64)], -1) @ inverse[2]
    limits = (source_w - width, source_h - height)
    if bool((depth > 0).all()):  # the reference's source region is the quadrilateral of its mapped corners
        mapped = apply_matrix(inverse, corners)
        low, high = [], []
        for axis, side, extent in ((0, width, source_w), (1, height, source_h)):
            low.append(-math.floor(min(float(mapped[:, axis].min()), 0.0)))
            high.append(extent - 1 - math.ceil(max(float(mapped[:, axis].max()), side - 1.0)))
    else:
        low, high = [0, 0], list(limits)
    ox, oy = (
        _origin(max(lo, 0), min(hi, limit), limit, generator) for lo, hi, limit in zip(low, high, limits, strict=True)
    )
    template = template_source[:, oy : oy + height, ox : ox + width].float().contiguous()
    reference, valid = _sample(reference_source, inverse, ox, oy, height, width)
    return {
        "template": template,
        "reference": reference,
        "valid": valid,
        "origin": torch.tensor([ox, oy], dtype=torch.long),
    }


def _sample(source: Tensor, inverse: Tensor, ox: int, oy: int, height: int, width: int) -> tuple[Tensor, Tensor]:
    """The reference ``(3, H, W)`` (source sampled bilinearly at ``C M^-1 x_r``) and its ``valid`` mask
    ``(1, H, W)``. Only the source patch the reference needs is sampled, with coordinates relative to that patch,
    so that the float32 sampling stays exact to ~1e-5 px whatever the source's size."""
    source_h, source_w = source.shape[-2:]
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    pixels = torch.stack([xs, ys], dim=-1).reshape(-1, 2)
    depth = torch.cat([pixels, torch.ones_like(pixels[:, :1])], -1) @ inverse[2]
    points = apply_matrix(inverse, pixels) + pixels.new_tensor([ox, oy])
    tol = _INSIDE_TOLERANCE
    inside = (depth > 0) & (points >= -tol).all(-1)
    inside &= (points[:, 0] <= source_w - 1 + tol) & (points[:, 1] <= source_h - 1 + tol)
    reference = source.new_zeros(source.shape[0], height * width, dtype=torch.float32)
    if bool(inside.any()):
        points = points[inside].clamp_min(0.0)
        points = torch.minimum(points, points.new_tensor([source_w - 1.0, source_h - 1.0]))
        x0, y0 = (int(v) for v in points.amin(0).floor().tolist())
        x1, y1 = (int(v) for v in points.amax(0).ceil().tolist())
        x1, y1 = min(max(x1, x0 + 1), source_w - 1), min(max(y1, y0 + 1), source_h - 1)
        x0, y0 = min(x0, x1 - 1), min(y0, y1 - 1)
        patch = source[:, y0 : y1 + 1, x0 : x1 + 1].float()
        local = points - points.new_tensor([x0, y0])
        grid = 2.0 * local / local.new_tensor([x1 - x0, y1 - y0]) - 1.0
        sampled = F.grid_sample(
            patch[None], grid.float()[None, None], mode="bilinear", padding_mode="border", align_corners=True
        )
        reference[:, inside] = sampled[0, :, 0]
    valid = inside.to(torch.float32).reshape(1, height, width)
    return reference.reshape(-1, height, width), valid
