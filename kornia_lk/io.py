"""Reading images and matrices from disk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from torch import Tensor

__all__ = ["load_image", "load_matrix", "save_matrix"]


def load_image(path: str | Path, gray: bool = False) -> Tensor:
    """Read an image file as a float tensor in ``[0, 1]``.

    Args:
        path: any format Pillow reads (PNG, JPEG, PPM/PGM, ...).
        gray: return one luminance channel instead of RGB.

    Returns:
        ``(1, 3, H, W)`` (or ``(1, 1, H, W)``) float32 tensor.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable image.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image file not found: {path}")
    try:
        with Image.open(path) as image:
            array = np.asarray(image.convert("L" if gray else "RGB"), dtype=np.float32) / 255.0
    except (UnidentifiedImageError, OSError) as error:
        raise ValueError(f"cannot read image {path}: {error}") from error
    tensor = torch.from_numpy(array.copy())
    return tensor[None, None] if gray else tensor.permute(2, 0, 1)[None]


def load_matrix(path: str | Path, shapes: tuple[tuple[int, ...], ...] = ((3, 3),)) -> Tensor:
    """Read a whitespace-separated text matrix (e.g. an Oxford ``H1to2p`` file) as a float64 tensor.

    Args:
        path: text file.
        shapes: accepted shapes; a flat file of the right size is reshaped to the first that fits.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: it is not numeric, not finite, or has none of the accepted shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"matrix file not found: {path}")
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as error:
        raise ValueError(f"cannot read a numeric matrix from {path}: {error}") from error
    for shape in shapes:
        if values.size == int(np.prod(shape)):
            values = values.reshape(shape)
            break
    else:
        expected = " or ".join("x".join(map(str, s)) for s in shapes)
        raise ValueError(f"{path} holds {values.size} numbers, expected a {expected} matrix")
    if not np.isfinite(values).all():
        raise ValueError(f"{path} holds non-finite values")
    return torch.from_numpy(values)


def save_matrix(path: str | Path, matrix: Tensor) -> None:
    """Write a matrix as whitespace-separated text, one row per line."""
    np.savetxt(Path(path), matrix.detach().cpu().double().numpy().reshape(matrix.shape[-2], -1), fmt="%.10e")
