"""Dense SIFT pyramid: kornia's ``DenseSIFTDescriptor`` on every level of a Gaussian pyramid of gray images."""

from __future__ import annotations

from kornia.feature import DenseSIFTDescriptor
from torch import Tensor, nn

from kornia_lk.checks import check_count, check_images
from kornia_lk.pyramids.base import PyramidLevel, compose_geometry
from kornia_lk.pyramids.image import ImagePyramid

__all__ = ["DenseSIFTPyramid", "dense_sift_geometry"]


def dense_sift_geometry(
    num_spatial_bins: int, spatial_bin_size: int, stride: int = 1, padding: int = 0
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Where :class:`kornia.feature.DenseSIFTDescriptor` centres its descriptors, in pixels of the image it reads.

    Descriptor pixel ``j`` describes the square of ``num_spatial_bins * spatial_bin_size`` pixels centred on
    image pixel ``x = stride * j + offset`` with
    ``offset = (num_spatial_bins - 1) * spatial_bin_size / 2 - padding - e / 2``, ``e`` being 1 for an even
    ``spatial_bin_size`` and 0 for an odd one (the even bin-pooling kernel is centred half a pixel before its
    output pixel). Pixel centres are at integer coordinates; the same holds for ``y``.

    Args:
        num_spatial_bins: cells per side of a descriptor.
        spatial_bin_size: cell spacing (and pooling window) in pixels.
        stride: descriptor spacing in pixels.
        padding: zero padding of the pooled bin maps, per side.

    Returns:
        ``((sx, sy), (ox, oy))``, to be composed with the image level's own geometry.

    Example:
        >>> dense_sift_geometry(4, 4)
        ((1.0, 1.0), (5.5, 5.5))
    """
    even = 1 if spatial_bin_size % 2 == 0 else 0
    offset = (num_spatial_bins - 1) * spatial_bin_size / 2 - padding - even / 2
    return (float(stride), float(stride)), (float(offset), float(offset))


class DenseSIFTPyramid(nn.Module):
    """Dense SIFT descriptors on each level of a Gaussian pyramid of gray images.

    The input is converted to gray and reduced by :class:`~kornia_lk.pyramids.ImagePyramid` (5x5 Gaussian
    blur and 2x downsampling per level); :class:`kornia.feature.DenseSIFTDescriptor` then describes every
    ``stride``-th pixel of each image level with a ``num_ang_bins * num_spatial_bins ** 2``-channel descriptor
    of a ``num_spatial_bins * spatial_bin_size`` pixel square (RootSIFT by default, as in kornia).

    Geometry: the descriptor map is smaller than its image level (``padding=0`` by default, so no descriptor
    reads outside the image) and its pixels are spaced ``stride`` level pixels apart, starting at the level
    pixel given by :func:`dense_sift_geometry`. Each returned level's ``stride`` and ``offset`` compose that map
    with the image level's own geometry, so a descriptor pixel ``u`` is centred on input pixel
    ``x = stride_l * u + offset_l``. With the defaults (4x4 cells of 2 pixels, descriptor stride 1) level ``l``
    (0-based, named ``dsift{l}``) of a ``2^k``-sided input has ``stride_l = 2^l`` and
    ``offset_l = 2.5 * 2^l + (2^l - 1) / 2``.

    Args:
        num_levels: number of pyramid levels, at least 1 (the paper's baseline uses 5).
        num_ang_bins: orientation bins per cell.
        num_spatial_bins: cells per descriptor side.
        spatial_bin_size: cell spacing and pooling window in pixels; small cells (the default 2) keep the
            descriptors local and the alignment precise, larger ones widen the basin of convergence.
        stride: descriptor spacing in level pixels (1: one descriptor per pixel, as dense alignment wants).
        min_size: smallest side of a descriptor map at ``stride=1``; coarser levels are dropped (so the
            pyramid may have fewer than ``num_levels`` levels on small images).
        padding: zero padding of the pooled bin maps per side (0: every descriptor lies inside the image).
        rootsift: compute RootSIFT (kornia's default) rather than plain clipped SIFT.

    Shape:
        - Input: ``(B, 3, H, W)`` RGB or ``(B, 1, H, W)`` gray images in ``[0, 1]``.
        - Output: list of :class:`PyramidLevel`, finest first, features ``(B, D, H'_l, W'_l)`` with
          ``D = num_ang_bins * num_spatial_bins ** 2`` (128 by default) and
          ``H'_l = (H_l + e + 2 * padding - (num_spatial_bins - 1) * spatial_bin_size - 1) // stride + 1``
          for an image level of height ``H_l`` (``e`` 1 for an even ``spatial_bin_size``, else 0); ``W'_l`` likewise.

    Example:
        >>> levels = DenseSIFTPyramid(num_levels=2, min_size=8)(torch.rand(1, 3, 32, 48))
        >>> [tuple(level.features.shape[1:]) for level in levels]
        [(128, 27, 43), (128, 11, 19)]
        >>> levels[0].stride, levels[0].offset, levels[1].stride, levels[1].offset
        ((1.0, 1.0), (2.5, 2.5), (2.0, 2.0), (5.5, 5.5))
        >>> [level.name for level in levels]
        ['dsift0', 'dsift1']
    """

    def __init__(
        self,
        num_levels: int = 5,
        num_ang_bins: int = 8,
        num_spatial_bins: int = 4,
        spatial_bin_size: int = 2,
        stride: int = 1,
        min_size: int = 16,
        padding: int = 0,
        rootsift: bool = True,
    ) -> None:
        super().__init__()
        for name, value, lowest in (
            ("num_levels", num_levels, 1),
            ("num_ang_bins", num_ang_bins, 1),
            ("num_spatial_bins", num_spatial_bins, 1),
            ("spatial_bin_size", spatial_bin_size, 1),
            ("stride", stride, 1),
            ("min_size", min_size, 1),
            ("padding", padding, 0),
        ):
            check_count(value, name, lowest)
        self.num_levels = num_levels
        self.min_size = min_size
        even = 1 if spatial_bin_size % 2 == 0 else 0
        # Image pixels a descriptor map loses against its image level at stride 1.
        self.footprint = (num_spatial_bins - 1) * spatial_bin_size + 1 - even - 2 * padding
        self.images = ImagePyramid(num_levels, mode="gray", min_size=max(min_size + self.footprint, 1))
        self.descriptor = DenseSIFTDescriptor(
            num_ang_bins=num_ang_bins,
            num_spatial_bins=num_spatial_bins,
            spatial_bin_size=spatial_bin_size,
            rootsift=rootsift,
            stride=stride,
            padding=padding,
        )
        self.geometry = dense_sift_geometry(num_spatial_bins, spatial_bin_size, stride, padding)

    @property
    def num_channels(self) -> int:
        """Descriptor channels ``D`` of every level."""
        return self.descriptor.num_ang_bins * self.descriptor.num_spatial_bins**2

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        if not isinstance(images, Tensor) or images.ndim != 4 or images.shape[1] not in (1, 3):
            shape = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"images must be (B, 3, H, W) or (B, 1, H, W), got {shape}")
        check_images(images, min_side=1)
        if min(images.shape[-2:]) < self.footprint + 1:
            raise ValueError(
                f"images must be at least {self.footprint + 1} pixels on each side for this descriptor, got "
                f"{tuple(images.shape[-2:])}"
            )
        levels = []
        for index, level in enumerate(self.images(images)):
            features = self.descriptor(level.features)
            stride, offset = compose_geometry((level.stride, level.offset), self.geometry)
            levels.append(PyramidLevel(features, stride, offset, name=f"dsift{index}"))
        return levels

    def extra_repr(self) -> str:
        d = self.descriptor
        return (
            f"num_levels={self.num_levels}, num_ang_bins={d.num_ang_bins}, num_spatial_bins={d.num_spatial_bins}, "
            f"spatial_bin_size={d.spatial_bin_size}, stride={d.stride}, min_size={self.min_size}, padding={d.pad}, "
            f"rootsift={d.rootsift}"
        )
