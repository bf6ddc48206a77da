"""Frames of different sizes in one rotation mosaic: each frame is placed, centred, on a common canvas.

A set of photographs taken with one camera may mix portrait and landscape frames or crops of different sizes. They
share the focal length in pixels, and each frame's principal point is at its own centre. Placing every frame so
that its centre falls on the centre of one canvas (the largest height by the largest width) makes their principal
points one point of the canvas: every frame is then a view of the same pinhole camera ``K`` (the canvas'
intrinsics, principal point ``((W - 1) / 2, (H - 1) / 2)``), and the rotation warp ``K R K^-1`` holds between any
two of them, as it does for frames of one size. The keyframe map keeps stacking its templates, measuring overlaps
and searching with one ``K`` and one size.

The canvas around a frame is not image: the frame is padded by replicating its edge (no artificial edge for the
features to see) and every level of its pyramid is set to NaN where the level pixel's footprint (``margin`` level
pixels, the tracker's ``border_crop``) leaves the frame, which the LK solver and the quality score both ignore.

A frame whose width (height) differs from the canvas' by an odd number of pixels cannot be centred exactly with a
whole-pixel offset: its principal point is then taken half a pixel off its centre (``0.5 / f`` radians, 0.03
degrees at ``f = 1000`` pixels).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.mosaic.checks import check_extent, check_image_batch, check_intrinsics, check_rotations, check_size
from kornia_lk.mosaic.compositing import ImageGroup, Panorama, composite_groups
from kornia_lk.mosaic.projection import Extent, footprint_extent, panorama_size
from kornia_lk.pyramids import PyramidLevel

__all__ = [
    "FrameCanvas",
    "Region",
    "canvas_size",
    "frame_intrinsics",
    "place_on_canvas",
    "region_on_canvas",
    "render_frames",
]

#: ``(x, y, w, h)``: a frame's first column and row on the canvas and its width and height, in canvas pixels.
Region = tuple[int, int, int, int]


def canvas_size(sizes: Sequence[tuple[int, int]]) -> tuple[int, int]:
    """The canvas of frames of ``sizes`` ``[(H, W), ...]``: ``(max H, max W)``.

    Example:
        >>> canvas_size([(96, 128), (128, 96), (100, 100)])
        (128, 128)
    """
    if not sizes:
        raise ValueError("sizes must hold at least one (H, W)")
    checked = [check_size(size, "sizes[i]") for size in sizes]
    return max(h for h, _ in checked), max(w for _, w in checked)


def region_on_canvas(size: tuple[int, int], canvas: tuple[int, int]) -> Region:
    """Where a frame of ``size`` ``(H, W)`` lies on ``canvas`` ``(Hc, Wc)``, centred: ``(x, y, W, H)``.

    Example:
        >>> region_on_canvas((96, 128), (128, 128))
        (0, 16, 128, 96)
    """
    height, width = check_size(size)
    canvas_height, canvas_width = check_size(canvas, "canvas")
    if height > canvas_height or width > canvas_width:
        raise ValueError(f"a frame of {(height, width)} (H, W) does not fit the canvas {(canvas_height, canvas_width)}")
    return (canvas_width - width) // 2, (canvas_height - height) // 2, width, height


def place_on_canvas(frame: Tensor, canvas: tuple[int, int]) -> tuple[Tensor, Region]:
    """A ``(B, C, H, W)`` frame centred on a ``canvas`` ``(Hc, Wc)``, its edge replicated around it.

    Returns:
        ``(canvas_frame (B, C, Hc, Wc), region)``; ``frame`` itself when it already has the canvas' size.

    Example:
        >>> placed, region = place_on_canvas(torch.rand(1, 3, 8, 12), (12, 12))
        >>> placed.shape, region
        (torch.Size([1, 3, 12, 12]), (0, 2, 12, 8))
    """
    region = region_on_canvas(tuple(frame.shape[-2:]), canvas)
    x, y, width, height = region
    if (width, height) == (canvas[1], canvas[0]):
        return frame, region
    padding = (x, canvas[1] - width - x, y, canvas[0] - height - y)
    return F.pad(frame, padding, mode="replicate"), region


def frame_intrinsics(K: Tensor, region: Region, canvas: tuple[int, int]) -> Tensor:
    """The intrinsics of a frame itself (its own pixels) from the canvas' ``K`` ``(3, 3)``: the principal point
    moved by the frame's offset on the canvas (for :func:`~kornia_lk.mosaic.render_panorama` of the frame alone).

    Example:
        >>> K = torch.tensor([[100.0, 0.0, 63.5], [0.0, 100.0, 63.5], [0.0, 0.0, 1.0]])
        >>> frame_intrinsics(K, (16, 0, 96, 128), (128, 128))[:2, 2]
        tensor([47.5000, 63.5000])
    """
    shift = torch.eye(3, dtype=K.dtype, device=K.device)
    shift[0, 2], shift[1, 2] = -float(region[0]), -float(region[1])
    return shift @ K


class FrameCanvas:
    """Places frames of any size up to ``canvas`` on it and masks their levels (see the module docstring).

    Args:
        canvas: ``(Hc, Wc)``, or ``None``: frames are used as they are (every frame then has the first one's size).
        margin: level pixels inside the frame's edge that stay valid in every level (the levels' border crop).

    Example:
        >>> canvas = FrameCanvas((16, 16))
        >>> placed, region = canvas.place(torch.rand(1, 3, 16, 8))
        >>> level = PyramidLevel(placed, stride=(1.0, 1.0), offset=(0.0, 0.0))
        >>> canvas.mask([level], region)[0].features[0, 0, 0].isnan().tolist()[3:13]
        [True, False, False, False, False, False, False, False, False, True]
    """

    def __init__(self, canvas: tuple[int, int] | None, margin: int = 0) -> None:
        self.canvas = None if canvas is None else check_size(canvas, "canvas")
        self.margin = int(margin)

    def place(self, frame: Tensor) -> tuple[Tensor, Region | None]:
        """``(1, 3, H, W)`` frame -> its canvas frame and region (``(frame, None)`` without a canvas)."""
        if self.canvas is None:
            return frame, None
        try:
            return place_on_canvas(frame, self.canvas)
        except ValueError as error:
            raise ValueError(f"frame: {error}") from None

    def mask(self, levels: list[PyramidLevel], region: Region | None) -> list[PyramidLevel]:
        """``levels`` with NaN features wherever the level pixel (and ``margin`` pixels around it) is off
        ``region``; the levels themselves when the frame covers the whole canvas."""
        if region is None or self.canvas is None or (region[2], region[3]) == (self.canvas[1], self.canvas[0]):
            return levels
        return [level.with_features(self._masked(level, region)) for level in levels]

    def _masked(self, level: PyramidLevel, region: Region) -> Tensor:
        features = level.features
        height, width = features.shape[-2:]
        like = {"device": features.device, "dtype": features.dtype}
        inside = []
        for axis, count, side in ((0, width, self.canvas[1]), (1, height, self.canvas[0])):
            stride, offset = float(level.stride[axis]), float(level.offset[axis])
            start, length = region[axis], region[axis + 2]
            # The level pixel covers input pixels [x - (stride - 1) / 2, x + (stride - 1) / 2], plus the margin;
            # a side of the frame on the canvas' edge is the image's own border (the levels' crop handles it).
            reach = (stride - 1.0) / 2.0 + self.margin * stride
            x = torch.arange(count, **like) * stride + offset
            low = x - reach >= start - 1e-6 if start > 0 else torch.ones_like(x, dtype=torch.bool)
            high = x + reach <= start + length - 1 + 1e-6 if start + length < side else torch.ones_like(low)
            inside.append(low & high)
        keep = inside[1][:, None] & inside[0][None, :]
        return torch.where(keep, features, torch.full_like(features, float("nan")))

    def fraction(self, region: Region | None) -> float:
        """Fraction of the canvas a frame of ``region`` covers (1 without a canvas)."""
        if region is None or self.canvas is None:
            return 1.0
        return region[2] * region[3] / (self.canvas[0] * self.canvas[1])


def render_frames(
    frames: Sequence[Tensor],
    rotations: Tensor,
    K: Tensor,
    canvas: tuple[int, int],
    size: tuple[int, int] | None = None,
    extent: Extent | None = None,
    *,
    max_size: int = 4096,
    margin: float = math.radians(2.0),
    exposure: str = "none",
    per_channel: bool = False,
    blend: str = "feather",
    levels: int | None = None,
) -> Panorama:
    """:func:`~kornia_lk.mosaic.render_panorama` of frames of different sizes, each in its own pixels.

    Frames of one size are projected together with their own intrinsics (:func:`frame_intrinsics`) and feathered
    from their own edges, and all frames are composited as one :func:`~kornia_lk.mosaic.render_panorama` call over
    frames of one size would be (:func:`~kornia_lk.mosaic.compositing.composite_groups`): the exposure gains are
    fitted over the overlaps of every frame at once, and a multi-band seam goes to the frame of highest feather
    weight, whatever its size.

    Args:
        frames: ``N`` frames ``(1, C, H_i, W_i)`` (or ``(C, H_i, W_i)``), each at most ``canvas``.
        rotations: ``(N, 3, 3)`` world-from-camera rotations.
        K: ``(3, 3)`` intrinsics of the canvas (a tracker's ``K`` with its ``canvas``).
        canvas: ``(Hc, Wc)``.
        size: ``(Hp, Wp)``, or ``None`` for :func:`~kornia_lk.mosaic.panorama_size`.
        extent: ``(lon_min, lon_max, lat_min, lat_max)`` radians, or ``None`` for the canvases' footprints plus
            ``margin`` (the frames' footprints lie inside them).
        max_size: cap on the longer side when ``size`` is ``None``.
        margin: radians around the footprints when ``extent`` is ``None``.
        exposure: ``"none"`` or ``"gain"`` (one gain per frame, or per frame and channel with ``per_channel``).
        per_channel: with ``exposure="gain"``, one gain per frame and colour channel.
        blend: ``"feather"`` or ``"multiband"``.
        levels: multiband pyramid levels below the finest (``None``: the default for the panorama's size).

    Returns:
        :class:`~kornia_lk.mosaic.compositing.Panorama`; its ``gains`` ``(N, C)`` in the order of ``frames``.

    Example:
        >>> K = torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> frames = [torch.rand(1, 3, 48, 32), torch.rand(1, 3, 32, 48)]
        >>> pano = render_frames(frames, pan_tilt_rotation(torch.tensor([0.0, 0.4])), K, (48, 48), exposure="gain")
        >>> pano.image.shape, pano.gains.shape
        (torch.Size([3, 46, 62]), torch.Size([2, 3]))
    """
    frames = [frame if frame.ndim == 4 else frame[None] for frame in frames]
    rotations = check_rotations(rotations, "rotations", batch=len(frames))
    K = check_intrinsics(K)[0]
    canvas = check_size(canvas, "canvas")
    extent = footprint_extent(rotations, K.to(rotations), canvas, margin) if extent is None else check_extent(extent)
    size = panorama_size(extent, K, max_size) if size is None else check_size(size)
    by_size: dict[tuple[int, int], list[int]] = {}
    for index, frame in enumerate(frames):
        by_size.setdefault((int(frame.shape[-2]), int(frame.shape[-1])), []).append(index)
    groups, order = [], []
    for frame_size, indices in by_size.items():
        stack = check_image_batch(torch.cat([frames[i] for i in indices]), "frames")
        K_frame = frame_intrinsics(K, region_on_canvas(frame_size, canvas), canvas).to(stack)
        groups.append(ImageGroup(stack, rotations[indices].to(stack), K_frame[None]))
        order += indices
    panorama = composite_groups(
        groups, extent, size, exposure=exposure, per_channel=per_channel, blend=blend, levels=levels
    )
    if panorama.gains is not None:
        gains = torch.empty_like(panorama.gains)
        gains[order] = panorama.gains
        panorama.gains = gains
    return panorama
