"""OpenCV ECC (``cv2.findTransformECC``, ``MOTION_HOMOGRAPHY``) for the benchmarks: gray images, image pyramids and
single-level or coarse-to-fine alignment, all in pixel matrices that map template pixels to input pixels.

Pixel coordinates follow kornia-lk's convention: the centre of the top-left pixel is ``(0, 0)``. A level ``l`` of a
pyramid halved ``l`` times relates to the finest image by :func:`resize_frame` (``x_fine = S x_level``), exact for
``cv2.resize(..., INTER_AREA)`` by 2 and, up to a quarter pixel, for ``cv2.pyrDown``.
"""

from __future__ import annotations

import cv2
import numpy as np
from torch import Tensor

__all__ = [
    "ECC_EPS",
    "ECC_GAUSS",
    "ECC_ITERATIONS",
    "ECC_MIN_SIDE",
    "ecc_align",
    "ecc_coarse_to_fine",
    "ecc_levels",
    "ecc_pyramid",
    "ecc_refine",
    "gray_numpy",
    "level_frames",
    "resize_frame",
]

#: Default ECC settings of ``bench_align`` (per pyramid level): iteration cap, eps, Gaussian filter size, smallest
#: side of the coarsest level.
ECC_ITERATIONS, ECC_EPS, ECC_GAUSS, ECC_MIN_SIDE = 50, 1e-5, 5, 32


def gray_numpy(image: Tensor) -> np.ndarray:
    """``(1, 3, H, W)`` RGB tensor in [0, 1] -> ``(H, W)`` float32 luminance (ITU-R 601, as OpenCV)."""
    rgb = image[0].detach().cpu().double().numpy()
    return np.ascontiguousarray((0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]).astype(np.float32))


def resize_frame(width_from: int, height_from: int, width_to: int, height_to: int) -> np.ndarray:
    """Matrix mapping pixels of a ``(height_to, width_to)`` resized image to pixels of the original (centres)."""
    sx, sy = width_from / width_to, height_from / height_to
    return np.array([[sx, 0.0, (sx - 1) / 2], [0.0, sy, (sy - 1) / 2], [0.0, 0.0, 1.0]])


def ecc_levels(height: int, width: int, min_side: int = ECC_MIN_SIDE) -> int:
    """Number of pyramid levels: halve while the smaller side stays >= ``min_side``."""
    levels, side = 1, min(height, width)
    while side // 2 >= min_side:
        side //= 2
        levels += 1
    return levels


def ecc_pyramid(image: np.ndarray, levels: int, downsample: str = "pyrdown") -> list[np.ndarray]:
    """``levels`` images, finest (``image`` itself) first, each the previous one halved.

    Args:
        image: ``(H, W)`` float32 gray image.
        levels: number of levels, at least 1.
        downsample: ``"pyrdown"`` (``cv2.pyrDown``: 5x5 Gaussian, then every other pixel) or ``"area"``
            (``cv2.resize(..., INTER_AREA)`` to half the size, rounded down: the mean of each 2x2 block).

    Returns:
        The levels, finest first.
    """
    if downsample not in ("pyrdown", "area"):
        raise ValueError(f"downsample must be 'pyrdown' or 'area', got {downsample!r}")
    pyramid = [image]
    for _ in range(levels - 1):
        last = pyramid[-1]
        if downsample == "pyrdown":
            pyramid.append(cv2.pyrDown(last))
        else:
            size = (last.shape[1] // 2, last.shape[0] // 2)
            pyramid.append(cv2.resize(last, size, interpolation=cv2.INTER_AREA))
    return pyramid


def level_frames(pyramid: list[np.ndarray]) -> list[np.ndarray]:
    """Per level, the matrix ``S`` mapping its pixels to the finest level's (``x_fine = S x_level``).

    A template -> input matrix ``H`` of the finest level is ``S^-1 H S`` on a level.
    """
    height, width = pyramid[0].shape[:2]
    return [resize_frame(width, height, level.shape[1], level.shape[0]) for level in pyramid]


def ecc_refine(
    template: np.ndarray,
    image: np.ndarray,
    init: np.ndarray,
    iterations: int = ECC_ITERATIONS,
    eps: float = ECC_EPS,
    gauss: int = ECC_GAUSS,
) -> np.ndarray:
    """One ``cv2.findTransformECC(template, image, W, MOTION_HOMOGRAPHY)`` call from ``init``.

    ``findTransformECC(template, input, W)`` finds ``W`` with ``input(W x) ~ template(x)``: it maps template pixels
    to input pixels (as ``kornia_lk`` matrices and the Oxford ``H1to2p`` with template = image 1).

    Args:
        template: ``(H, W)`` float32 gray template.
        image: ``(H, W)`` float32 gray input image.
        init: ``(3, 3)`` initial matrix, template -> input pixels.
        iterations: iteration cap (``TERM_CRITERIA_COUNT``).
        eps: stop when the correlation coefficient changes by less (``TERM_CRITERIA_EPS``).
        gauss: ``gaussFiltSize``, the Gaussian blur applied to both images first.

    Returns:
        ``(3, 3)`` float64 matrix, template -> input pixels, ``[2, 2] = 1``.

    Raises:
        cv2.error: when ECC stops without converging (e.g. the correlation would decrease) or meets a NaN.
    """
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps)
    warp = (init / init[2, 2]).astype(np.float32)
    _, warp = cv2.findTransformECC(template, image, warp, cv2.MOTION_HOMOGRAPHY, criteria, None, gauss)
    result = warp.astype(np.float64)
    return result / result[2, 2]


def ecc_coarse_to_fine(
    templates: list[np.ndarray],
    images: list[np.ndarray],
    init: np.ndarray,
    iterations: int = ECC_ITERATIONS,
    eps: float = ECC_EPS,
    gauss: int = ECC_GAUSS,
    skip_failed: bool = False,
) -> tuple[np.ndarray, list[int]]:
    """:func:`ecc_refine` on every level, coarsest first, each started from the previous level's result.

    Args:
        templates: template pyramid, finest first (:func:`ecc_pyramid`).
        images: input pyramid, same sizes.
        init: ``(3, 3)`` initial matrix in the finest level's pixels, template -> input.
        iterations: iteration cap per level.
        eps: ECC ``eps`` per level.
        gauss: ``gaussFiltSize``.
        skip_failed: on a ``cv2.error`` keep the warp the level started from and go on to the next finer level,
            instead of raising.

    Returns:
        The final ``(3, 3)`` matrix in the finest level's pixels and the indices (0 = finest) of the levels where
        ECC raised (always empty when ``skip_failed`` is false).

    Raises:
        cv2.error: when a level fails and ``skip_failed`` is false.
    """
    frames = level_frames(templates)
    warp = init.astype(np.float64)
    failed: list[int] = []
    for level in reversed(range(len(templates))):
        frame = frames[level]
        start = np.linalg.inv(frame) @ warp @ frame
        try:
            refined = ecc_refine(templates[level], images[level], start, iterations, eps, gauss)
        except cv2.error:
            if not skip_failed:
                raise
            failed.append(level)
            continue
        warp = frame @ refined @ np.linalg.inv(frame)
    return warp / warp[2, 2], failed


def ecc_align(template: np.ndarray, image: np.ndarray, init: np.ndarray, levels: int) -> np.ndarray:
    """Coarse-to-fine ECC on ``cv2.pyrDown`` pyramids with the default settings (``ECC_ITERATIONS`` ...).

    ``init`` and the result map template pixels to input pixels (see :func:`ecc_refine`). Raises ``cv2.error``
    when a level does not converge.
    """
    warp, _ = ecc_coarse_to_fine(ecc_pyramid(template, levels), ecc_pyramid(image, levels), init)
    return warp
