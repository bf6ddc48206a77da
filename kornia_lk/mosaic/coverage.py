"""How many frames cover each pixel of a panorama: a picture of it and its summary figures.

A panorama's ``coverage`` (:class:`~kornia_lk.mosaic.Panorama`) counts, per pixel, the images whose footprint
contains it (:func:`~kornia_lk.mosaic.project_to_panorama`'s ``valid``). It shows what the blend hides: holes
between the frames (0), the parts seen once, where a misregistration cannot show as doubling but a lost frame
leaves a gap, and the overlaps where seams and ghosts can appear.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["COVERAGE_COLORMAP", "coverage_image", "coverage_record"]

#: The matplotlib colour map of :func:`coverage_image` (perceptually uniform, readable in gray).
COVERAGE_COLORMAP = "viridis"


def _check_coverage(coverage: object) -> Tensor:
    if not isinstance(coverage, Tensor) or coverage.ndim != 3 or coverage.shape[0] != 1 or min(coverage.shape) < 1:
        shape = tuple(coverage.shape) if isinstance(coverage, Tensor) else type(coverage).__name__
        raise ValueError(f"coverage must be a non-empty (1, Hp, Wp) tensor of frame counts, got {shape}")
    if coverage.is_floating_point() or coverage.is_complex() or coverage.dtype == torch.bool:
        raise ValueError(f"coverage must hold integer frame counts, got {coverage.dtype}")
    if bool((coverage < 0).any()):
        raise ValueError("coverage must hold counts >= 0")
    return coverage


def coverage_image(coverage: Tensor, colormap: str = COVERAGE_COLORMAP) -> Tensor:
    """An RGB picture of a coverage map: black where no frame projects, else the colour map's colour of the count,
    from its first colour for one frame to its last for the most frames of any pixel.

    Args:
        coverage: ``(1, Hp, Wp)`` integer frame counts (a :class:`~kornia_lk.mosaic.Panorama`'s ``coverage``).
        colormap: a matplotlib colour map name.

    Returns:
        ``(3, Hp, Wp)`` float32 image in ``[0, 1]`` on ``coverage``'s device.

    Example:
        >>> picture = coverage_image(torch.tensor([[[0, 1, 2]]]))
        >>> picture.shape, picture[:, 0, 0].tolist()
        (torch.Size([3, 1, 3]), [0.0, 0.0, 0.0])
    """
    coverage = _check_coverage(coverage)
    from matplotlib import colormaps

    table = torch.tensor(colormaps[colormap](torch.linspace(0.0, 1.0, 256).tolist())[:, :3], dtype=torch.float32)
    table = table.to(coverage.device)
    most = int(coverage.max())
    step = (coverage.long() - 1).clamp_min(0).float() / max(most - 1, 1)
    index = (step * (table.shape[0] - 1)).round().long()[0]  # (Hp, Wp)
    colours = table[index].permute(2, 0, 1)  # (3, Hp, Wp)
    return torch.where(coverage > 0, colours, torch.zeros_like(colours))


def coverage_record(coverage: Tensor) -> dict[str, float | int]:
    """Summary figures of a coverage map: the fraction of the panorama's pixels covered by at least one frame
    (``covered``) and by at least two (``overlapped``), and the most frames over any pixel (``max_frames``).

    Args:
        coverage: ``(1, Hp, Wp)`` integer frame counts.

    Example:
        >>> coverage_record(torch.tensor([[[0, 1, 2, 2]]]))
        {'covered': 0.75, 'overlapped': 0.5, 'max_frames': 2}
    """
    coverage = _check_coverage(coverage)
    pixels = coverage.numel()
    return {
        "covered": float((coverage > 0).sum()) / pixels,
        "overlapped": float((coverage > 1).sum()) / pixels,
        "max_frames": int(coverage.max()),
    }
