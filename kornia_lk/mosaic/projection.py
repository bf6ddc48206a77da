"""Spherical geometry of a camera rotating in place: rays, panorama extents, equirectangular projection.

Conventions used by :mod:`kornia_lk.mosaic`:

- Camera axes are OpenCV's: ``x`` right, ``y`` down, ``z`` forward. A pixel ``x = (u, v, 1)`` (pixel centres at
  integers) sees the camera ray ``K^-1 x``.
- The world frame is that of the first camera of a sequence (identity rotation): world ``x`` right, ``y`` down,
  ``z`` forward.
- A rotation ``R_wc`` is **world-from-camera**: it takes camera rays to world rays, ``d = R_wc K^-1 x``.
- Longitude and latitude of a unit world ray ``d``: ``lon = atan2(d_x, d_z)`` (0 straight ahead, positive to the
  right), ``lat = asin(d_y)`` (0 on the horizon, positive **down**, so that panorama rows grow with latitude
  like image rows). :func:`pan_tilt_rotation` builds ``R_wc`` from pan (the optical axis' longitude) and tilt.
- An equirectangular panorama of ``extent = (lon_min, lon_max, lat_min, lat_max)`` (radians) and size
  ``(Hp, Wp)`` has longitude along its width and latitude along its height; the extent is the canvas' outer edge,
  so pixel ``(row i, column j)`` is centred on ``lon = lon_min + (j + 0.5) (lon_max - lon_min) / Wp`` and
  ``lat = lat_min + (i + 0.5) (lat_max - lat_min) / Hp``. ``lon_max`` may exceed ``pi`` (a canvas across the
  back of the sphere) as long as ``0 < lon_max - lon_min <= 2 pi``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.mosaic.checks import (
    Extent,
    check_extent,
    check_image_batch,
    check_intrinsics,
    check_rotations,
    check_size,
)

__all__ = [
    "camera_rays",
    "equirectangular_rays",
    "footprint_extent",
    "lonlat_to_rays",
    "pan_tilt_rotation",
    "panorama_size",
    "pixel_coordinates",
    "pixels_inside",
    "project_to_panorama",
    "rays_to_lonlat",
    "sample_panorama",
]


# -- rotations and rays --------------------------------------------------------------------------------------------
def pan_tilt_rotation(pan: Tensor | float, tilt: Tensor | float = 0.0, roll: Tensor | float = 0.0) -> Tensor:
    """World-from-camera rotations ``R_wc = R_y(pan) R_x(tilt) R_z(roll)`` of a camera panning and tilting.

    With the axes of this module (``x`` right, ``y`` down, ``z`` forward) a positive ``pan`` turns the camera to
    the right (its optical axis has longitude ``pan``), a positive ``tilt`` raises it (the optical axis has
    latitude ``-tilt``) and a positive ``roll`` turns the image clockwise about the optical axis as seen by the
    camera.

    Args:
        pan: angles in radians, a float or a ``(T,)`` tensor.
        tilt: angles in radians, broadcast against ``pan``.
        roll: angles in radians, broadcast against ``pan``.

    Returns:
        ``(T, 3, 3)`` rotations (``T = 1`` for scalars), dtype of the tensor inputs (float32 for floats).

    Example:
        >>> R = pan_tilt_rotation(torch.tensor([0.0, math.pi / 2]))
        >>> (R[1] @ torch.tensor([0.0, 0.0, 1.0])).round(decimals=6).abs()  # the optical axis now points right
        tensor([1., 0., 0.])
    """
    tensors = [v for v in (pan, tilt, roll) if isinstance(v, Tensor)]
    like = tensors[0] if tensors else torch.zeros(())
    if not like.is_floating_point():
        like = like.float()
    pan, tilt, roll = (torch.as_tensor(v, dtype=like.dtype, device=like.device).reshape(-1) for v in (pan, tilt, roll))
    pan, tilt, roll = torch.broadcast_tensors(pan, tilt, roll)
    zero, one = torch.zeros_like(pan), torch.ones_like(pan)

    def matrix(rows: list[list[Tensor]]) -> Tensor:
        return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)

    cp, sp, ct, st, cr, sr = pan.cos(), pan.sin(), tilt.cos(), tilt.sin(), roll.cos(), roll.sin()
    r_pan = matrix([[cp, zero, sp], [zero, one, zero], [-sp, zero, cp]])
    r_tilt = matrix([[one, zero, zero], [zero, ct, -st], [zero, st, ct]])
    r_roll = matrix([[cr, -sr, zero], [sr, cr, zero], [zero, zero, one]])
    return r_pan @ r_tilt @ r_roll


def rays_to_lonlat(rays: Tensor) -> tuple[Tensor, Tensor]:
    """Longitude and latitude (radians) of rays ``(..., 3)`` (any length; see the module conventions).

    Example:
        >>> lon, lat = rays_to_lonlat(torch.tensor([[1.0, 0.0, 1.0], [0.0, -1.0, 0.0]]))
        >>> torch.rad2deg(lon).tolist(), torch.rad2deg(lat).tolist()
        ([45.0, 0.0], [0.0, -90.0])
    """
    unit = rays / rays.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(rays.dtype).tiny)
    return torch.atan2(unit[..., 0], unit[..., 2]), torch.asin(unit[..., 1].clamp(-1.0, 1.0))


def lonlat_to_rays(lon: Tensor, lat: Tensor) -> Tensor:
    """Unit world rays ``(..., 3)`` of longitudes and latitudes (radians), inverse of :func:`rays_to_lonlat`."""
    return torch.stack([lat.cos() * lon.sin(), lat.sin(), lat.cos() * lon.cos()], dim=-1)


def equirectangular_rays(
    extent: Extent, size: tuple[int, int], device: torch.device | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Unit world rays through the pixel centres of an equirectangular panorama.

    Args:
        extent: ``(lon_min, lon_max, lat_min, lat_max)`` in radians, the canvas' outer edges.
        size: ``(Hp, Wp)``.

    Shape:
        - Output: ``(Hp, Wp, 3)``; row ``i`` has latitude ``lat_min + (i + 0.5) dlat``, column ``j`` longitude
          ``lon_min + (j + 0.5) dlon``.

    Example:
        >>> rays = equirectangular_rays((-math.pi, math.pi, -math.pi / 2, math.pi / 2), (2, 4))
        >>> rays.shape, rays[1, 2].round(decimals=4)  # lon = pi/4, lat = pi/4
        (torch.Size([2, 4, 3]), tensor([0.5000, 0.7071, 0.5000]))
    """
    lon_min, lon_max, lat_min, lat_max = check_extent(extent)
    height, width = check_size(size)
    dtype = dtype or torch.get_default_dtype()
    lon = lon_min + (torch.arange(width, device=device, dtype=dtype) + 0.5) * ((lon_max - lon_min) / width)
    lat = lat_min + (torch.arange(height, device=device, dtype=dtype) + 0.5) * ((lat_max - lat_min) / height)
    grid_lat, grid_lon = torch.meshgrid(lat, lon, indexing="ij")
    return lonlat_to_rays(grid_lon, grid_lat)


def camera_rays(
    K: Tensor, size: tuple[int, int], grid: tuple[int, int] | None = None, corners: bool = False
) -> tuple[Tensor, Tensor]:
    """Pixels of an image and their camera rays ``K^-1 x``.

    Args:
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics.
        size: ``(H, W)`` of the image.
        grid: ``None`` for every pixel centre, or ``(gh, gw)`` for an even coarse grid of ``gh x gw`` points whose
            cells tile the image (point ``(i, j)`` at ``x = (j + 0.5) W / gw - 0.5``).
        corners: with ``grid``, place the grid on the image's outer border instead (its first and last rows and
            columns at ``-0.5`` and ``W - 0.5``).

    Returns:
        pixels ``(P, 2)`` and rays ``(1|N, P, 3)`` (last coordinate 1).
    """
    K = check_intrinsics(K)
    height, width = check_size(size)
    like = dict(device=K.device, dtype=K.dtype)
    if grid is None:
        ys, xs = torch.arange(height, **like), torch.arange(width, **like)
    elif corners:
        ys = torch.linspace(-0.5, height - 0.5, grid[0], **like)
        xs = torch.linspace(-0.5, width - 0.5, grid[1], **like)
    else:
        ys = (torch.arange(grid[0], **like) + 0.5) * (height / grid[0]) - 0.5
        xs = (torch.arange(grid[1], **like) + 0.5) * (width / grid[1]) - 0.5
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    pixels = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)
    homogeneous = torch.cat([pixels, torch.ones_like(pixels[:, :1])], dim=-1)
    return pixels, homogeneous @ torch.linalg.inv(K).transpose(-1, -2)


def pixel_coordinates(rays: Tensor, K: Tensor, eps: float = 1e-9) -> tuple[Tensor, Tensor]:
    """Project camera rays ``(N, P, 3)`` with ``K`` ``(1|N, 3, 3)``: pixels ``(N, P, 2)`` and ``in_front (N, P)``.

    Rays with ``z <= eps`` are behind the camera; their pixels are set far outside any image (``-1e6``).
    """
    projected = rays @ K.to(rays).transpose(-1, -2)
    z = projected[..., 2]
    in_front = rays[..., 2] > eps
    safe = torch.where(in_front, z, torch.ones_like(z))
    pixels = projected[..., :2] / safe[..., None]
    pixels = torch.where(in_front[..., None], pixels, torch.full_like(pixels, -1e6))
    return pixels, in_front


def pixels_inside(pixels: Tensor, height: int, width: int, margin: float) -> Tensor:
    """Whether pixels ``(..., 2)`` lie in ``[-margin, W - 1 + margin] x [-margin, H - 1 + margin]`` (pixel centres
    at integers): ``(...)`` bool."""
    x, y = pixels[..., 0], pixels[..., 1]
    return (x >= -margin) & (x <= width - 1 + margin) & (y >= -margin) & (y <= height - 1 + margin)


# -- panorama extent and size --------------------------------------------------------------------------------------
def footprint_extent(
    rotations: Tensor, K: Tensor, size: tuple[int, int], margin: float = math.radians(2.0), samples: int = 33
) -> Extent:
    """Bounding box ``(lon_min, lon_max, lat_min, lat_max)`` of the images' footprints on the sphere.

    The border of every image is sampled (``samples`` points per side) and cast to the sphere; the longitude range
    is the circle minus the widest longitude gap between footprints, so a sweep across ``lon = +-pi`` gets an
    extent with ``lon_max > pi`` instead of the full circle. A footprint that contains a pole, or footprints that
    leave no gap wider than ``2 * margin``, give the full longitude range (and, for a pole, latitude up to it).
    ``margin`` radians are added on every side.

    Args:
        rotations: ``(N, 3, 3)`` world-from-camera rotations.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics.
        size: ``(H, W)`` of the images.
        margin: radians added around the box.
        samples: points per image side.

    Example:
        >>> K = torch.tensor([[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]])
        >>> [round(math.degrees(v), 1) for v in footprint_extent(torch.eye(3)[None], K, (64, 64), margin=0.0)]
        [-32.6, 32.6, -32.6, 32.6]
    """
    rotations = check_rotations(rotations, "rotations")
    K = check_intrinsics(K, batch=rotations.shape[0])
    height, width = check_size(size)
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    # A few hundred points per image: computed on the CPU in float64 whatever the inputs' device.
    dtype = torch.float64
    rotations = rotations.detach().to("cpu", dtype)
    K = K.detach().to("cpu", dtype)
    _, rays = camera_rays(K, (height, width), grid=(samples, samples), corners=True)  # (1|N, P, 3)
    row = torch.arange(samples * samples).view(samples, samples)
    border = torch.cat([row[0], row[-1], row[:, 0], row[:, -1]])
    world = rays[:, border] @ rotations.transpose(-1, -2)  # (N, 4 samples, 3)
    lon, lat = rays_to_lonlat(world.reshape(-1, 3))
    lat_min, lat_max = float(lat.min()), float(lat.max())
    # A pole inside a footprint: its direction projects inside that image.
    poles = torch.tensor([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype)
    local = torch.einsum("pi,nij->npj", poles, rotations)  # (N, 2, 3): R^T pole
    pixels, in_front = pixel_coordinates(local, K)
    pole_in = (in_front & pixels_inside(pixels, height, width, 0.5)).any(0)
    if bool(pole_in[0]):
        lat_min = -math.pi / 2
    if bool(pole_in[1]):
        lat_max = math.pi / 2
    lon_sorted = torch.sort(lon).values
    gaps = torch.cat([lon_sorted[1:] - lon_sorted[:-1], (lon_sorted[:1] + 2 * math.pi) - lon_sorted[-1:]])
    widest = int(gaps.argmax())
    full = bool(pole_in.any()) or float(gaps[widest]) <= 2 * margin + 1e-6
    if full:
        lon_min, lon_max = -math.pi, math.pi
    else:
        start = float(lon_sorted[(widest + 1) % lon_sorted.numel()])
        end = float(lon_sorted[widest])
        if end < start:
            end += 2 * math.pi
        lon_min, lon_max = start - margin, end + margin
        centre = (lon_min + lon_max) / 2
        if centre > math.pi:  # the box's centre in [-pi, pi]
            lon_min, lon_max = lon_min - 2 * math.pi, lon_max - 2 * math.pi
    lat_min = max(-math.pi / 2, lat_min - margin)
    lat_max = min(math.pi / 2, lat_max + margin)
    return lon_min, lon_max, lat_min, lat_max


def panorama_size(extent: Extent, K: Tensor, max_size: int = 4096) -> tuple[int, int]:
    """``(Hp, Wp)`` with the cameras' angular resolution: ``f`` pixels per radian, ``f`` the largest mean focal
    length of ``K`` ``(3, 3)`` or ``(N, 3, 3)``; both sides are scaled down together if the longer exceeds
    ``max_size``.

    Example:
        >>> K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 50.0], [0.0, 0.0, 1.0]])
        >>> panorama_size((-0.5, 0.5, -0.25, 0.25), K)
        (50, 100)
    """
    lon_min, lon_max, lat_min, lat_max = check_extent(extent)
    K = check_intrinsics(K)
    if max_size < 1:
        raise ValueError(f"max_size must be >= 1, got {max_size}")
    focal = float(((K[:, 0, 0].abs() + K[:, 1, 1].abs()) / 2).max())
    width, height = (lon_max - lon_min) * focal, (lat_max - lat_min) * focal
    scale = min(1.0, max_size / max(width, height))
    return max(1, round(height * scale)), max(1, round(width * scale))


# -- sampling ------------------------------------------------------------------------------------------------------
def _normalised_grid(pixels: Tensor, height: int, width: int) -> Tensor:
    """Pixel coordinates to ``grid_sample`` coordinates with ``align_corners=True``."""
    scale = pixels.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return pixels * scale - 1.0


def project_to_panorama(images: Tensor, rotations: Tensor, K: Tensor, rays: Tensor) -> tuple[Tensor, Tensor]:
    """Sample images at the world rays of a panorama (one batched ``grid_sample``).

    Each world ray ``d`` is seen by camera ``n`` at pixel ``K_n R_n^T d``; the image is sampled there bilinearly.
    A sample is valid where the ray lies in front of the camera and the pixel inside the hull of the image's
    pixel centres, ``[0, W - 1] x [0, H - 1]``; invalid samples are 0.

    Args:
        images: ``(N, C, H, W)`` images (any channels, e.g. colour plus a weight map).
        rotations: ``(N, 3, 3)`` world-from-camera rotations.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics in pixels of ``images``.
        rays: ``(Hp, Wp, 3)`` world rays, e.g. from :func:`equirectangular_rays`.

    Returns:
        values ``(N, C, Hp, Wp)`` and valid ``(N, 1, Hp, Wp)`` (bool).

    Example:
        >>> K = torch.tensor([[10.0, 0.0, 4.5], [0.0, 10.0, 4.5], [0.0, 0.0, 1.0]])
        >>> rays = equirectangular_rays((-0.3, 0.3, -0.3, 0.3), (6, 6))
        >>> values, valid = project_to_panorama(torch.ones(2, 3, 10, 10), pan_tilt_rotation(torch.zeros(2)), K, rays)
        >>> values.shape, bool(valid.all())
        (torch.Size([2, 3, 6, 6]), True)
    """
    images = check_image_batch(images, "images")
    count, _, height, width = images.shape
    rotations = check_rotations(rotations, "rotations", batch=count)
    K = check_intrinsics(K, batch=count)
    if not isinstance(rays, Tensor) or rays.ndim != 3 or rays.shape[-1] != 3:
        shape = tuple(rays.shape) if isinstance(rays, Tensor) else type(rays).__name__
        raise ValueError(f"rays must be a (Hp, Wp, 3) tensor of world rays, got {shape}")
    pano_h, pano_w = rays.shape[:2]
    dtype = images.dtype
    local = rays.reshape(1, -1, 3).to(images.device, dtype) @ rotations.to(images.device, dtype)  # (N, P, 3): R^T d
    pixels, in_front = pixel_coordinates(local, K.to(images.device, dtype))
    valid = in_front & pixels_inside(pixels, height, width, 0.0)
    grid = _normalised_grid(pixels, height, width).masked_fill(~valid[..., None], -2.0)
    values = F.grid_sample(
        images, grid.view(count, pano_h, pano_w, 2), mode="bilinear", padding_mode="zeros", align_corners=True
    )
    valid = valid.view(count, 1, pano_h, pano_w)
    return values * valid.to(dtype), valid


def sample_panorama(
    panorama: Tensor, extent: Extent, rotations: Tensor, K: Tensor, size: tuple[int, int]
) -> tuple[Tensor, Tensor]:
    """Render pinhole views of an equirectangular panorama (the inverse of :func:`project_to_panorama`).

    Args:
        panorama: ``(C, Hp, Wp)`` panorama image over ``extent``.
        extent: its ``(lon_min, lon_max, lat_min, lat_max)`` in radians.
        rotations: ``(N, 3, 3)`` world-from-camera rotations of the views.
        K: ``(3, 3)`` or ``(N, 3, 3)`` intrinsics of the views.
        size: ``(H, W)`` of the views.

    Returns:
        views ``(N, C, H, W)`` and valid ``(N, 1, H, W)`` (bool: the ray falls inside the canvas, between its
        outermost pixel centres; a full-circle canvas wraps around in longitude).
    """
    if not isinstance(panorama, Tensor) or panorama.ndim != 3 or not panorama.is_floating_point():
        shape = tuple(panorama.shape) if isinstance(panorama, Tensor) else type(panorama).__name__
        raise ValueError(f"panorama must be a floating (C, Hp, Wp) tensor, got {shape}")
    lon_min, lon_max, lat_min, lat_max = check_extent(extent)
    rotations = check_rotations(rotations, "rotations")
    count = rotations.shape[0]
    K = check_intrinsics(K, batch=count)
    height, width = check_size(size)
    pano_h, pano_w = panorama.shape[-2:]
    dtype, device = panorama.dtype, panorama.device
    _, rays = camera_rays(K.to(device, dtype), (height, width))  # (1|N, P, 3)
    world = rays @ rotations.to(device, dtype).transpose(-1, -2)  # (N, P, 3)
    lon, lat = rays_to_lonlat(world)
    lon = lon_min + torch.remainder(lon - lon_min, 2 * math.pi)
    x = (lon - lon_min) / (lon_max - lon_min) * pano_w - 0.5
    y = (lat - lat_min) / (lat_max - lat_min) * pano_h - 0.5
    source = panorama
    wraps = lon_max - lon_min >= 2 * math.pi - 1e-6
    if wraps:  # one column of the opposite side on each edge, so that the seam interpolates
        source = torch.cat([panorama[..., -1:], panorama, panorama[..., :1]], dim=-1)
        x = x + 1.0
    src_w = source.shape[-1]
    valid = (x >= 0) & (x <= src_w - 1) & (y >= 0) & (y <= pano_h - 1)
    pixels = torch.stack([x, y], dim=-1)
    grid = _normalised_grid(pixels, pano_h, src_w).masked_fill(~valid[..., None], -2.0)
    views = F.grid_sample(
        source[None].expand(count, -1, -1, -1),
        grid.view(count, height, width, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )
    valid = valid.view(count, 1, height, width)
    return views * valid.to(dtype), valid
