"""Small pixel-geometry helpers shared by warps, pyramids and the LK solver.

Conventions used throughout kornia-lk:

- Pixel coordinates: ``x`` is the column, ``y`` the row, and the *centre* of pixel ``(row i, column j)`` is at
  ``(x, y) = (j, i)``. This is OpenCV's convention and the one of the Oxford/HPatches ground-truth homographies.
- A 3x3 "pixel matrix" ``M`` maps homogeneous template pixels to reference pixels: ``x_r ~ M x_t``.
- Coordinate maps are named ``a_from_b``, after the frames they connect (as kornia's ``dst_from_src``): a 3x3
  ``input_from_level`` maps the pixels ``u`` of a pyramid level to input-image pixels, ``x_input = F u``;
  ``pixel_from_normalized`` maps the solver's normalised coordinates to pixels. "Frame" alone means a frame of
  a sequence.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import TypeVar

import torch
from torch import Tensor

__all__ = [
    "apply_matrix",
    "corner_error",
    "device_constant",
    "flat_identity",
    "image_corners",
    "input_from_level",
    "map_pixel_grid",
    "normalized_matrix",
    "pixel_from_normalized",
    "pixel_matrix",
    "project_grid",
]


_CONSTANTS: dict[tuple, object] = {}
_T = TypeVar("_T")


def device_constant(name: Hashable, like: Tensor, make: Callable[..., _T]) -> _T:
    """The constant ``make(dtype=..., device=...)`` (a tensor, or a tuple of them) in ``like``'s dtype and device,
    made once per ``name``, dtype and device and shared (never write to it): a hot path uses it instead of building,
    or copying to the device, the same small tensor per call.

    Example:
        >>> a = device_constant("eye3", torch.zeros(1), lambda **options: torch.eye(3, **options))
        >>> a is device_constant("eye3", torch.ones(2), lambda **options: torch.eye(3, **options))
        True
    """
    key = (name, like.dtype, like.device)
    value = _CONSTANTS.get(key)
    if value is None:
        value = _CONSTANTS.setdefault(key, make(dtype=like.dtype, device=like.device))
    return value


def flat_identity(like: Tensor) -> Tensor:
    """The 3x3 identity as ``(9,)`` values in ``like``'s dtype and device (:func:`device_constant`): the warps add
    parameters to it instead of building an identity per call."""
    return device_constant("flat identity", like, lambda **options: torch.eye(3, **options).reshape(9))


def apply_matrix(matrix: Tensor, points: Tensor, eps: float = 1e-12) -> Tensor:
    """Apply 3x3 projective matrices to 2-D points.

    Args:
        matrix: ``(B, 3, 3)`` or ``(3, 3)``.
        points: ``(B, N, 2)`` or ``(N, 2)`` points ``(x, y)``.
        eps: smallest magnitude allowed for the homogeneous coordinate (its sign is kept).

    Returns:
        ``(B, N, 2)`` mapped points (``(N, 2)`` if both inputs are unbatched).

    Example:
        >>> m = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
        >>> apply_matrix(m, torch.tensor([[0.0, 0.0]]))
        tensor([[ 2., -1.]])
    """
    ones = torch.ones_like(points[..., :1])
    homogeneous = torch.cat([points, ones], dim=-1)
    mapped = homogeneous @ matrix.transpose(-1, -2)
    w = mapped[..., 2:]
    w = torch.where(w.abs() < eps, torch.full_like(w, eps) * torch.where(w < 0, -1.0, 1.0), w)
    return mapped[..., :2] / w


def map_pixel_grid(matrix: Tensor, height: int, width: int, min_depth: float) -> tuple[Tensor, Tensor, Tensor]:
    """The pixel centres of a ``height x width`` image mapped by projective matrices, row by row.

    Args:
        matrix: ``(B, 3, 3)`` pixel matrices; the points are made in its dtype and on its device.
        height: rows of the image.
        width: columns of the image.
        min_depth: a point is *ahead* where its homogeneous coordinate exceeds this.

    Returns:
        ``x``, ``y`` ``(B, H * W)`` mapped coordinates (divided by the homogeneous coordinate where ahead, by 1
        elsewhere) and ``ahead`` ``(B, H * W)`` bool.

    Example:
        >>> shift = torch.tensor([[[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> x, y, ahead = map_pixel_grid(shift, 1, 2, 1e-12)
        >>> x.tolist(), y.tolist(), ahead.tolist()
        ([[2.0, 3.0]], [[0.0, 0.0]], [[True, True]])
    """
    like = dict(device=matrix.device, dtype=matrix.dtype)
    mapped = project_grid(matrix, torch.arange(width, **like), torch.arange(height, **like)).flatten(1, 2)
    depth = mapped[..., 2]  # (B, N)
    ahead = depth > min_depth
    safe = torch.where(ahead, depth, torch.ones_like(depth))
    return mapped[..., 0] / safe, mapped[..., 1] / safe, ahead


def project_grid(matrix: Tensor, xs: Tensor, ys: Tensor) -> Tensor:
    """Homogeneous images ``M (x_j, y_i, 1)`` of the points of a grid, ``(B, H, W, 3)``.

    The image of a grid point is a column term plus a row term, ``(M[:, 0] x_j + M[:, 2]) + M[:, 1] y_i``, so the
    whole grid is one broadcast sum of ``(B, 1, W, 3)`` and ``(B, H, 1, 3)`` (a matrix product with an inner size
    of 3 is several times slower on the CPU).

    Args:
        matrix: ``(B, 3, 3)`` projective matrices.
        xs: ``(W,)`` column coordinates.
        ys: ``(H,)`` row coordinates.

    Example:
        >>> shift = torch.tensor([[[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> project_grid(shift, torch.tensor([0.0, 1.0]), torch.tensor([5.0]))[0].tolist()
        [[[2.0, 5.0, 1.0], [3.0, 5.0, 1.0]]]
    """
    by_term = matrix.transpose(1, 2).unsqueeze(2).unsqueeze(2)  # (B, 3, 1, 1, 3): the x, y and constant terms
    columns = torch.addcmul(by_term[:, 2], by_term[:, 0], xs.view(1, 1, -1, 1))  # (B, 1, W, 3)
    return torch.addcmul(columns, by_term[:, 1], ys.view(1, -1, 1, 1))


def image_corners(
    height: int, width: int, device: torch.device | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """The four outer pixel corners ``(-0.5, -0.5) ... (width - 0.5, height - 0.5)`` of an image, ``(4, 2)``."""
    return torch.tensor(
        [[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]],
        device=device,
        dtype=dtype,
    )


def corner_error(estimate: Tensor, target: Tensor, height: int, width: int) -> Tensor:
    """Mean distance, in pixels, between the image corners mapped by two pixel matrices.

    Args:
        estimate: ``(B, 3, 3)`` pixel matrices (template -> reference).
        target: ``(B, 3, 3)`` or ``(3, 3)`` ground-truth pixel matrices.
        height: template height in pixels.
        width: template width in pixels.

    Returns:
        ``(B,)`` mean corner error in reference pixels.
    """
    corners = image_corners(height, width, device=estimate.device, dtype=estimate.dtype)
    a = apply_matrix(estimate, corners)
    b = apply_matrix(target.to(estimate), corners)
    return (a - b).norm(dim=-1).mean(dim=-1)


def input_from_level(stride: tuple[float, float], offset: tuple[float, float], like: Tensor) -> Tensor:
    """The map from a pyramid level's pixels to input pixels: ``x_input = stride * u + offset`` per axis.

    Returns:
        ``(3, 3)`` matrix with the dtype/device of ``like``.
    """
    (sx, sy), (ox, oy) = stride, offset
    return torch.tensor([[sx, 0.0, ox], [0.0, sy, oy], [0.0, 0.0, 1.0]], device=like.device, dtype=like.dtype)


def pixel_from_normalized(height: int, width: int, like: Tensor) -> Tensor:
    """The map from the solver's normalised coordinates to the pixel coordinates of an image.

    The normalised coordinates are those of :func:`torch.nn.functional.grid_sample` with ``align_corners=True``:
    pixel centre ``x = 0`` is ``-1`` and ``x = width - 1`` is ``+1``. Working in them keeps the Gauss-Newton system
    well conditioned whatever the image size.

    Returns:
        ``(3, 3)`` matrix ``N^-1`` with ``x_pixel = N^-1 u_normalised``.
    """
    hx = max(width - 1, 1) / 2.0
    hy = max(height - 1, 1) / 2.0
    return torch.tensor([[hx, 0.0, hx], [0.0, hy, hy], [0.0, 0.0, 1.0]], device=like.device, dtype=like.dtype)


def normalized_matrix(matrix: Tensor, template_size: tuple[int, int], reference_size: tuple[int, int]) -> Tensor:
    """A pixel matrix in kornia's normalised convention: ``[-1, 1]`` coordinates with ``align_corners=True`` (pixel
    centre ``0`` is ``-1``, ``side - 1`` is ``+1``), as :func:`kornia.geometry.conversions.normalize_homography`
    and ``homography_warp(..., align_corners=True)`` use them; :func:`pixel_matrix` is the inverse.

    Args:
        matrix: ``(B, 3, 3)`` or ``(3, 3)`` template -> reference pixel matrix (kornia's ``dst_pix_trans_src_pix``
            with the template as source).
        template_size: ``(H, W)`` of the template.
        reference_size: ``(H, W)`` of the reference.

    Returns:
        The normalised matrix, same shape, dtype and device.

    Example:
        >>> shift = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        >>> normalized_matrix(shift, (5, 5), (5, 5))[0, 2]  # 2 pixels of 4 half-widths: 1.0
        tensor(1.)
    """
    template = pixel_from_normalized(*template_size, matrix)
    reference = pixel_from_normalized(*reference_size, matrix)
    return torch.linalg.inv(reference) @ matrix @ template


def pixel_matrix(normalized: Tensor, template_size: tuple[int, int], reference_size: tuple[int, int]) -> Tensor:
    """The pixel matrix (template -> reference pixels, pixel centres at integers) of a matrix in kornia's
    normalised ``align_corners=True`` convention: the inverse of :func:`normalized_matrix`.

    Shape:
        - normalized: ``(B, 3, 3)`` or ``(3, 3)``.
        - Output: the same shape.
    """
    template = pixel_from_normalized(*template_size, normalized)
    reference = pixel_from_normalized(*reference_size, normalized)
    return reference @ normalized @ torch.linalg.inv(template)
