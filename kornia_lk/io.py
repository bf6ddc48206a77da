"""Reading images and matrices from disk, and the one atomic writer every output goes through.

Every file kornia-lk writes (JSON documents, images, matrices) is written by :func:`write_atomic`: to a temporary
file in the target's folder, flushed to disk, then renamed over the target, so that a reader (or an interrupted
run) never sees half a file; the file gets the permissions a plain ``open`` would give it under the user's umask.
:func:`check_writable` tells before any long work whether that write can succeed. :func:`load_image` states the
pixel formats it reads (:data:`ACCEPTED_IMAGES`) and refuses the others.
"""

from __future__ import annotations

import io
import json
import os
import struct
import tempfile
import warnings
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError
from torch import Tensor

__all__ = [
    "ACCEPTED_IMAGES",
    "FLOAT_TOLERANCE",
    "check_writable",
    "file_mode",
    "image_size",
    "load_image",
    "load_matrix",
    "save_image",
    "save_matrix",
    "write_atomic",
    "write_json_atomic",
]


#: Pillow modes of 16-bit gray images (unsigned; ``I;16`` is the native order, ``B``/``L`` big/little-endian).
_GRAY16_MODES = ("I;16", "I;16L", "I;16B", "I;16N")

#: What :func:`load_image` reads, for its errors.
ACCEPTED_IMAGES = (
    "1-, 8- and 16-bit unsigned integer images (gray, gray+alpha, RGB, RGBA, palette; 16-bit colour is read at the "
    "8-bit precision Pillow gives it) and 32-bit float gray images with values in [0, 1]"
)

#: Float images may stray this far outside ``[0, 1]`` (rounding in the tool that wrote them); they are clipped.
FLOAT_TOLERANCE = 1e-3


@contextmanager
def _opened(path: Path) -> Iterator[Image.Image]:
    """``Image.open(path)`` with Pillow's decompression-bomb warning raised as an error and every failure to read
    a header a ``ValueError`` naming ``path``."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            image = Image.open(path)
        except (Image.DecompressionBombError, Image.DecompressionBombWarning) as error:
            raise ValueError(
                f"cannot read image {path}: its header claims more pixels than Pillow's decompression-bomb limit "
                f"({error}); raise PIL.Image.MAX_IMAGE_PIXELS to read images this large"
            ) from None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError) as error:
            raise ValueError(f"cannot read image {path}: {error}") from None
        with image:
            yield image


def _check_file(path: Path) -> None:
    if not path.exists():
        raise FileNotFoundError(f"image file not found: {path}")
    if not path.is_file():
        raise ValueError(f"cannot read image {path}: not a file")


def image_size(path: str | Path) -> tuple[int, int]:
    """``(height, width)`` of an image file, read from its header (no decoding).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable image, or its header claims more pixels than Pillow's
            decompression-bomb limit (``PIL.Image.MAX_IMAGE_PIXELS``).
    """
    path = Path(path)
    _check_file(path)
    with _opened(path) as image:
        width, height = image.size
    return height, width


def _raw_mode(image: Image.Image) -> str:
    """The raw mode of the image's first tile (how the file stores its pixels), ``""`` if unknown."""
    try:
        args = image.tile[0][3]
    except (IndexError, TypeError, AttributeError):
        return ""
    return str(args[0] if isinstance(args, tuple) and args else args)


def _is_gray16(mode: str, raw: str) -> bool:
    """16-bit unsigned gray: Pillow's ``I;16*`` modes, or mode ``I`` read from an ``I;16*`` file (older Pillow)."""
    return mode in _GRAY16_MODES or (mode == "I" and raw.startswith("I;16") and "S" not in raw[4:])


def _pixels(image: Image.Image, path: Path, gray: bool) -> tuple[np.ndarray, str]:
    """The decoded pixels of an opened image and how to scale them: ``"8"`` (already ``[0, 1]`` float32 from
    Pillow's conversion), ``"16"`` (unsigned 16-bit) or ``"float"``; refused formats raise ``ValueError``."""
    mode, raw = image.mode, _raw_mode(image)
    if _is_gray16(mode, raw):
        image.load()
        return np.asarray(image), "16"
    if mode == "F":
        image.load()
        return np.asarray(image, dtype=np.float32), "float"
    if mode.startswith(("I", "F")):
        stored = f", stored as {raw}" if raw and raw != mode else ""
        raise ValueError(
            f"cannot read image {path}: unsupported pixel format (Pillow mode {mode}{stored}); accepted: "
            f"{ACCEPTED_IMAGES}"
        )
    # 1- and 8-bit modes, and 16-bit colour (which Pillow reduces to 8 bits): Pillow's own conversion.
    return np.asarray(image.convert("L" if gray else "RGB"), dtype=np.float32) / 255.0, "8"


def _scaled(values: np.ndarray, kind: str, path: Path, gray: bool) -> np.ndarray:
    """``(H, W)`` (``gray``) or ``(H, W, 3)`` float32 values in ``[0, 1]`` of :func:`_pixels`' output."""
    if kind == "8":
        return values
    if kind == "16":
        values = values.astype(np.float32) / 65535.0
    else:
        if not np.isfinite(values).all():
            raise ValueError(f"cannot read image {path}: a float image with non-finite values (NaN or inf)")
        low, high = float(values.min()), float(values.max())
        if low < -FLOAT_TOLERANCE or high > 1.0 + FLOAT_TOLERANCE:
            raise ValueError(
                f"cannot read image {path}: float pixel values must lie in [0, 1], got [{low:.4g}, {high:.4g}]; "
                "rescale the image"
            )
        values = np.clip(values, 0.0, 1.0)
    return values if gray else np.repeat(values[..., None], 3, axis=-1)


def load_image(path: str | Path, gray: bool = False) -> Tensor:
    """Read an image file as a float tensor in ``[0, 1]``.

    Accepted pixel formats (:data:`ACCEPTED_IMAGES`), each scaled to ``[0, 1]`` by its own range:

    - 1- and 8-bit images, gray, gray+alpha, RGB, RGBA or palette (PNG, JPEG, TIFF, PPM/PGM, ...): ``v / 255``,
      converted to RGB or luminance by Pillow (alpha is ignored).
    - 16-bit gray PNG and TIFF: ``v / 65535`` at full precision. 16-bit RGB(A) PNG and TIFF are read by Pillow
      at 8 bits per channel (the high byte: the scale is right, the precision 8-bit).
    - 32-bit float gray TIFF: the values as they are, which must be finite and lie in ``[0, 1]`` (values up to
      :data:`FLOAT_TOLERANCE` outside are clipped); other float images are refused rather than rescaled by a guess.

    Other formats (32-bit integer, signed 16-bit) are refused. A header claiming more pixels than Pillow's
    decompression-bomb limit (``PIL.Image.MAX_IMAGE_PIXELS``; raise it to read larger images) is refused before
    any decoding.

    Args:
        path: any format Pillow reads (PNG, JPEG, TIFF, PPM/PGM, ...).
        gray: return one luminance channel instead of RGB.

    Returns:
        ``(1, 3, H, W)`` (or ``(1, 1, H, W)``) float32 tensor; a gray image is repeated over the three channels
        unless ``gray``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is not a readable image, has none of the accepted pixel formats, or float values
            outside ``[0, 1]``; the message names the file.

    Example:
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     Image.fromarray(np.array([[0, 65535]], dtype=np.uint16)).save(Path(folder) / "gray16.png")
        ...     load_image(Path(folder) / "gray16.png", gray=True)
        tensor([[[[0., 1.]]]])
    """
    path = Path(path)
    _check_file(path)
    with _opened(path) as image:
        try:
            values, kind = _pixels(image, path, gray)
        except ValueError as error:
            if str(error).startswith("cannot read image"):
                raise
            raise ValueError(f"cannot read image {path}: {error}") from None
        except (OSError, SyntaxError, EOFError, IndexError, zlib.error, struct.error) as error:
            raise ValueError(f"cannot read image {path}: {error}") from None
    tensor = torch.from_numpy(np.ascontiguousarray(_scaled(values, kind, path, gray)))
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


def file_mode() -> int:
    """The mode a plain ``open()`` gives a new file, ``0o666`` minus the umask: for files created another way
    (``mkstemp`` makes them ``0o600``). The umask is read from ``/proc/self/status`` where the system has it, so that
    no other thread ever sees it changed; elsewhere it is set and set back at once."""
    try:
        with open("/proc/self/status") as status:
            umask = next(int(line.split()[1], 8) for line in status if line.startswith("Umask:"))
    except (OSError, ValueError, IndexError, StopIteration):
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def _target(path: str | Path) -> Path:
    """The file a write to ``path`` replaces: symbolic links followed (as a plain ``open`` follows them, so a link
    keeps pointing at the new file); an existing target must be a regular file."""
    target = Path(os.path.realpath(path))
    if target.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a file")
    if target.exists() and not target.is_file():
        raise OSError(f"{path} is not a regular file (a device, pipe or socket); it cannot be replaced atomically")
    return target


def check_writable(path: str | Path) -> None:
    """Check, before any long work, that :func:`write_atomic` can write ``path``.

    ``path`` (symbolic links followed) must not be a folder or another non-regular file, its folder must exist, and
    a file must be creatable there: a temporary file is created and removed at once (so permissions, read-only
    file systems and ACLs are all tested the way the write will meet them). An existing file is left untouched.

    Raises:
        FileNotFoundError: the folder of ``path`` does not exist.
        IsADirectoryError: ``path`` is a folder.
        OSError: ``path`` is not a regular file, or no file can be created in its folder (``PermissionError`` for
            missing permissions); the message names the folder.

    Example:
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     check_writable(Path(folder) / "result.json")
        ...     sorted(Path(folder).iterdir())
        []
    """
    target = _target(path)
    folder = target.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"folder {folder} does not exist")
    try:
        handle, probe = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as error:
        raise type(error)(f"cannot create a file in {folder}: {error.strerror or error}") from None
    os.close(handle)
    Path(probe).unlink(missing_ok=True)


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` so that the file is either the old one or the whole new one, never half of it.

    The data goes to a temporary file ``.NAME.*.tmp`` in the folder of the target, is flushed to disk (``fsync``),
    and the file is renamed over the target (:func:`os.replace`, atomic on one file system). The target is ``path``
    with symbolic links followed, as a plain ``open`` would follow them (the link is kept, the file it points at is
    replaced). The file gets mode ``0o666`` minus the user's umask, as a plain ``open`` would give it (not the
    temporary file's ``0o600``). On any error, ``KeyboardInterrupt`` included, the temporary file is removed and the
    target is left as it was.

    Args:
        path: the file to write; its folder must exist.
        data: ``bytes``, or a ``str`` written as UTF-8.

    Raises:
        OSError: the folder does not exist or cannot be written, or ``path`` is a folder or not a regular file.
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
    target = _target(path)
    temporary = None
    try:
        handle, temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, file_mode())
        os.replace(temporary, target)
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
