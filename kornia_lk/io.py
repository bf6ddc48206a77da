"""Reading images and matrices from disk, and the one atomic writer every output goes through.

Every file kornia-lk writes (JSON documents, images, matrices) is written by :func:`write_atomic`: to a temporary
file in the target's folder, flushed to disk, then renamed over the target, so that a reader (or an interrupted
run) never sees half a file; the file gets the permissions a plain ``open`` would give it under the user's umask.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from torch import Tensor

__all__ = ["load_image", "load_matrix", "save_image", "save_matrix", "write_atomic", "write_json_atomic"]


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
    """Write a matrix as whitespace-separated text, one row per line (atomically, :func:`write_atomic`)."""
    buffer = io.BytesIO()
    np.savetxt(buffer, matrix.detach().cpu().double().numpy().reshape(matrix.shape[-2], -1), fmt="%.10e")
    write_atomic(path, buffer.getvalue())


def _umask() -> int:
    """The process's umask, read without changing it where the system says it (Linux), else by setting it back."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` so that the file is either the old one or the whole new one, never half of it.

    The data goes to a temporary file ``.NAME.*.tmp`` in the folder of ``path``, is flushed to disk (``fsync``),
    and the file is renamed over ``path`` (:func:`os.replace`, atomic on one file system). The file gets mode
    ``0o666`` minus the user's umask, as a plain ``open`` would give it (not the temporary file's ``0o600``). On
    any error, ``KeyboardInterrupt`` included, the temporary file is removed and ``path`` is left as it was.

    Args:
        path: the file to write; its folder must exist.
        data: ``bytes``, or a ``str`` written as UTF-8.

    Raises:
        OSError: the folder does not exist or cannot be written.
        TypeError: ``data`` is neither ``bytes`` nor ``str``.

    Example:
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     write_atomic(Path(folder) / "note.txt", "hello")
        ...     print((Path(folder) / "note.txt").read_text())
        hello
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be bytes or str, got {type(data).__name__}")
    path = Path(path)
    temporary = None
    try:
        handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    except BaseException:
        if temporary is not None:
            Path(temporary).unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | Path, document: Any) -> None:
    """Write ``document`` as JSON (indent 1, a final newline) through :func:`write_atomic`.

    The document is serialised before anything is written, so one that is not JSON-serialisable raises
    ``TypeError`` and leaves no file.

    Example:
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     write_json_atomic(Path(folder) / "result.json", {"cost": 0.5, "levels": [1, 2]})
        ...     print((Path(folder) / "result.json").read_text(), end="")
        {
         "cost": 0.5,
         "levels": [
          1,
          2
         ]
        }
    """
    write_atomic(path, json.dumps(document, indent=1) + "\n")


def save_image(path: str | Path, image: Tensor) -> None:
    """Write an image through :func:`write_atomic`, in the format of the file's extension (Pillow).

    Values are clamped to ``[0, 1]`` and rounded to 8 bits.

    Args:
        path: the file; its extension (``.png``, ``.jpg``, ...) picks the format.
        image: ``(C, H, W)`` or ``(1, C, H, W)`` float image in ``[0, 1]``, ``C`` 1 (gray) or 3 (RGB).

    Raises:
        ValueError: ``image`` has another shape or is not floating point, or Pillow knows no format for the
            extension.
        OSError: the file cannot be written.

    Example:
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     save_image(Path(folder) / "image.png", torch.rand(3, 16, 24))
        ...     tuple(load_image(Path(folder) / "image.png").shape)
        (1, 3, 16, 24)
    """
    if not isinstance(image, Tensor) or not image.is_floating_point():
        kind = image.dtype if isinstance(image, Tensor) else type(image).__name__
        raise ValueError(f"image must be a float (C, H, W) or (1, C, H, W) tensor in [0, 1], got {kind}")
    if image.ndim == 4 and image.shape[0] == 1:
        image = image[0]
    if image.ndim != 3 or image.shape[0] not in (1, 3):
        raise ValueError(f"image must be (C, H, W) or (1, C, H, W) with C 1 or 3, got {tuple(image.shape)}")
    path = Path(path)
    formats = Image.registered_extensions()
    suffix = path.suffix.lower()
    if suffix not in formats:
        raise ValueError(f"{path}: unknown image extension {suffix or '(none)'!r}; use .png or .jpg")
    array = (image.detach().clamp(0, 1).permute(1, 2, 0).cpu().double().numpy() * 255.0).round().astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(array[..., 0] if array.shape[-1] == 1 else array).save(buffer, format=formats[suffix])
    write_atomic(path, buffer.getvalue())
