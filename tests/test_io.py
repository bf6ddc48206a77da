"""Tests of kornia_lk.io: the atomic writer, JSON and image output, and the readers."""

from __future__ import annotations

import json
import os
import stat
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import kornia_lk.io as kio
from kornia_lk.io import load_image, load_matrix, save_image, save_matrix, write_atomic, write_json_atomic


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _umask() -> int:
    umask = os.umask(0o022)
    os.umask(umask)
    return umask


class TestWriteAtomic:
    def test_writes_bytes_and_str(self, tmp_path: Path) -> None:
        write_atomic(tmp_path / "a.bin", b"\x00\x01\xff")
        write_atomic(tmp_path / "b.txt", "héllo\n")
        assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01\xff"
        assert (tmp_path / "b.txt").read_bytes() == "héllo\n".encode()
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "b.txt"]

    def test_replaces_an_existing_file(self, tmp_path: Path) -> None:
        path = tmp_path / "out.txt"
        path.write_text("old and longer")
        write_atomic(str(path), "new")
        assert path.read_text() == "new"
        assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]

    def test_permissions_follow_the_umask(self, tmp_path: Path) -> None:
        path = tmp_path / "out.txt"
        write_atomic(path, "x")
        assert _mode(path) == 0o666 & ~_umask()
        assert _mode(path) != 0o600 or _umask() == 0o066

    def test_permissions_under_another_umask(self, tmp_path: Path) -> None:
        old = os.umask(0o027)
        try:
            write_atomic(tmp_path / "out.txt", "x")
        finally:
            os.umask(old)
        assert _mode(tmp_path / "out.txt") == 0o640

    @pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()])
    def test_no_temporary_left_after_an_error(self, tmp_path: Path, monkeypatch, error: BaseException) -> None:
        path = tmp_path / "out.txt"
        path.write_text("old")

        def fail(*args, **kwargs):
            raise error

        monkeypatch.setattr(kio.os, "replace", fail)
        with pytest.raises(type(error)):
            write_atomic(path, "new")
        assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]
        assert path.read_text() == "old"

    def test_interrupt_during_fsync(self, tmp_path: Path, monkeypatch) -> None:
        def interrupt(fd):
            raise KeyboardInterrupt

        monkeypatch.setattr(kio.os, "fsync", interrupt)
        with pytest.raises(KeyboardInterrupt):
            write_atomic(tmp_path / "out.txt", "new")
        assert list(tmp_path.iterdir()) == []

    def test_missing_folder(self, tmp_path: Path) -> None:
        with pytest.raises(OSError):
            write_atomic(tmp_path / "missing" / "out.txt", "x")
        assert list(tmp_path.iterdir()) == []

    def test_bad_data(self, tmp_path: Path) -> None:
        with pytest.raises(TypeError, match="bytes or str"):
            write_atomic(tmp_path / "out.txt", 3)
        assert list(tmp_path.iterdir()) == []

    def test_stdout_free(self, tmp_path: Path, capfd) -> None:
        write_atomic(tmp_path / "a.txt", "x")
        write_json_atomic(tmp_path / "a.json", {"a": 1})
        save_image(tmp_path / "a.png", torch.rand(3, 4, 5))
        save_matrix(tmp_path / "a.txt", torch.eye(3))
        captured = capfd.readouterr()
        assert captured.out == "" and captured.err == ""


class TestWriteJsonAtomic:
    def test_same_text_as_json_dump(self, tmp_path: Path) -> None:
        document = {"pairs": {"a->b": [1.5, float("nan"), None, True]}, "name": "relu4_3"}
        path = tmp_path / "doc.json"
        write_json_atomic(path, document)
        assert path.read_text() == json.dumps(document, indent=1) + "\n"
        loaded = json.loads(path.read_text())
        assert loaded["name"] == "relu4_3" and np.isnan(loaded["pairs"]["a->b"][1])
        assert _mode(path) == 0o666 & ~_umask()

    def test_unserialisable_document_leaves_the_old_file(self, tmp_path: Path) -> None:
        path = tmp_path / "doc.json"
        write_json_atomic(path, {"a": 1})
        with pytest.raises(TypeError):
            write_json_atomic(path, {"a": object()})
        assert json.loads(path.read_text()) == {"a": 1}
        assert [p.name for p in tmp_path.iterdir()] == ["doc.json"]


class TestSaveImage:
    def test_png_round_trip_rgb_and_batched(self, tmp_path: Path) -> None:
        image = torch.rand(3, 12, 17, dtype=torch.float64)
        save_image(tmp_path / "a.png", image)
        save_image(tmp_path / "b.PNG", image[None].float())
        expected = (image.permute(1, 2, 0).numpy() * 255.0).round().astype(np.uint8)
        for name in ("a.png", "b.PNG"):
            with Image.open(tmp_path / name) as read:
                assert read.format == "PNG" and read.mode == "RGB"
                np.testing.assert_array_equal(np.asarray(read), expected)
        assert _mode(tmp_path / "a.png") == 0o666 & ~_umask()

    def test_gray_and_clamped(self, tmp_path: Path) -> None:
        image = torch.linspace(-0.5, 1.5, 20).view(1, 4, 5)
        save_image(tmp_path / "gray.png", image)
        with Image.open(tmp_path / "gray.png") as read:
            assert read.mode == "L"
            array = np.asarray(read)
        assert array.shape == (4, 5) and array.min() == 0 and array.max() == 255
        loaded = load_image(tmp_path / "gray.png", gray=True)
        torch.testing.assert_close(loaded[0], image.clamp(0, 1), atol=0.5 / 255 + 1e-6, rtol=0)

    def test_format_from_extension(self, tmp_path: Path) -> None:
        save_image(tmp_path / "a.jpg", torch.rand(3, 8, 8))
        with Image.open(tmp_path / "a.jpg") as read:
            assert read.format == "JPEG"

    def test_same_bytes_as_pillow_writing_the_file(self, tmp_path: Path) -> None:
        image = torch.rand(3, 9, 11)
        array = (image.permute(1, 2, 0).double().numpy() * 255.0).round().astype(np.uint8)
        for suffix, fmt in ((".png", "PNG"), (".jpg", "JPEG")):
            Image.fromarray(array).save(tmp_path / f"direct{suffix}", format=fmt)
            save_image(tmp_path / f"atomic{suffix}", image)
            assert (tmp_path / f"atomic{suffix}").read_bytes() == (tmp_path / f"direct{suffix}").read_bytes()

    @pytest.mark.parametrize(
        ("image", "match"),
        [
            (torch.rand(2, 8, 8), "C 1 or 3"),
            (torch.rand(2, 3, 8, 8), r"\(2, 3, 8, 8\)"),
            (torch.rand(8, 8), r"\(8, 8\)"),
            (torch.zeros(3, 8, 8, dtype=torch.uint8), "float"),
            (np.zeros((3, 8, 8)), "float"),
        ],
    )
    def test_bad_images(self, tmp_path: Path, image, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            save_image(tmp_path / "a.png", image)
        assert list(tmp_path.iterdir()) == []

    def test_unknown_extension(self, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match="unknown image extension"):
            save_image(tmp_path / "a.nope", torch.rand(3, 8, 8))
        with pytest.raises(ValueError, match="unknown image extension"):
            save_image(tmp_path / "noext", torch.rand(3, 8, 8))
        assert list(tmp_path.iterdir()) == []


class TestMatrices:
    def test_round_trip(self, tmp_path: Path) -> None:
        matrix = torch.randn(3, 3, dtype=torch.float64)
        save_matrix(tmp_path / "H.txt", matrix)
        torch.testing.assert_close(load_matrix(tmp_path / "H.txt"), matrix, rtol=1e-9, atol=0)
        assert [p.name for p in tmp_path.iterdir()] == ["H.txt"]

    def test_load_errors(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError):
            load_matrix(tmp_path / "missing.txt")
        (tmp_path / "short.txt").write_text("1 2 3\n")
        with pytest.raises(ValueError, match="3x3"):
            load_matrix(tmp_path / "short.txt")
        (tmp_path / "bad.png").write_text("not an image")
        with pytest.raises(ValueError, match="cannot read image"):
            load_image(tmp_path / "bad.png")


# -- reading: bit depths, float images, decompression bombs ---------------------------------------------------------
def _png(path: Path, width: int, height: int, depth: int, colour: int, rows: bytes) -> Path:
    """A PNG written chunk by chunk (Pillow cannot write 16-bit colour): ``colour`` 0 gray, 2 RGB, 4 gray+alpha,
    6 RGBA; ``rows`` the filtered scanlines (each prefixed by filter byte 0), compressed here."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b"")
    )
    return path


def png16(path: Path, values: np.ndarray) -> Path:
    """A 16-bit PNG of ``uint16`` values ``(H, W)`` (gray) or ``(H, W, C)`` with ``C`` 2, 3 or 4."""
    channels = 1 if values.ndim == 2 else values.shape[2]
    rows = b"".join(b"\x00" + row.astype(">u2").tobytes() for row in values)
    return _png(path, values.shape[1], values.shape[0], 16, {1: 0, 2: 4, 3: 2, 4: 6}[channels], rows)


#: 16-bit values covering the range, both ends included.
GRAY16 = np.array([[0, 1, 257, 4097], [30000, 50000, 65534, 65535]], dtype=np.uint16)


class TestLoadImageBitDepths:
    @pytest.mark.parametrize("suffix", [".png", ".tif"])
    def test_16_bit_gray_exactly(self, tmp_path: Path, suffix: str) -> None:
        path = tmp_path / f"gray16{suffix}"
        Image.fromarray(GRAY16).save(path)
        expected = torch.from_numpy(GRAY16.astype(np.float32) / 65535.0)
        gray = load_image(path, gray=True)
        assert gray.shape == (1, 1, 2, 4) and gray.dtype == torch.float32
        torch.testing.assert_close(gray[0, 0], expected, rtol=0, atol=0)
        rgb = load_image(path)
        assert rgb.shape == (1, 3, 2, 4)
        torch.testing.assert_close(rgb[0], expected.expand(3, -1, -1), rtol=0, atol=0)

    def test_16_bit_gray_png_is_not_white(self, tmp_path: Path) -> None:
        # Pillow's own convert("RGB") clips 16-bit gray to 255: the whole image read as white.
        path = png16(tmp_path / "dark.png", np.full((8, 8), 1000, dtype=np.uint16))
        assert float(load_image(path).max()) == pytest.approx(1000 / 65535)

    @pytest.mark.parametrize("channels", [3, 4])
    def test_16_bit_colour_at_8_bit_precision(self, tmp_path: Path, channels: int) -> None:
        rng = np.random.default_rng(0)
        values = rng.integers(0, 65536, size=(5, 7, channels), dtype=np.uint16)
        values[0, 0, :3] = (0, 65535, 32768)
        image = load_image(png16(tmp_path / "colour16.png", values))
        expected = torch.from_numpy(values[..., :3].astype(np.float32) / 65535.0).permute(2, 0, 1)
        assert image.shape == (1, 3, 5, 7)
        assert float((image[0] - expected).abs().max()) <= 1.0 / 255.0  # alpha ignored, 8 bits of each channel
        assert image[0, :, 0, 0].tolist()[:2] == [0.0, 1.0]

    def test_16_bit_gray_alpha(self, tmp_path: Path) -> None:
        values = np.stack([GRAY16, np.full_like(GRAY16, 20000)], axis=-1)
        image = load_image(png16(tmp_path / "la16.png", values), gray=True)
        assert float((image[0, 0] - torch.from_numpy(GRAY16 / 65535.0).float()).abs().max()) <= 1.0 / 255.0

    def test_8_bit_unchanged(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(1)
        rgb = rng.integers(0, 256, size=(6, 9, 3), dtype=np.uint8)
        Image.fromarray(rgb).save(tmp_path / "rgb.png")
        Image.fromarray(rgb).convert("P").save(tmp_path / "palette.png")
        for name in ("rgb.png", "palette.png"):
            with Image.open(tmp_path / name) as reference:
                expected = np.asarray(reference.convert("RGB"), dtype=np.float32) / 255.0
                expected_gray = np.asarray(reference.convert("L"), dtype=np.float32) / 255.0
            assert torch.equal(load_image(tmp_path / name)[0], torch.from_numpy(expected).permute(2, 0, 1))
            assert torch.equal(load_image(tmp_path / name, gray=True)[0, 0], torch.from_numpy(expected_gray))

    def test_float_tiff_in_range(self, tmp_path: Path) -> None:
        values = np.array([[0.0, 0.25], [0.5, 1.0]], dtype=np.float32)
        Image.fromarray(values).save(tmp_path / "float.tif")
        torch.testing.assert_close(load_image(tmp_path / "float.tif", gray=True)[0, 0], torch.from_numpy(values))
        Image.fromarray(values + np.float32(5e-4)).save(tmp_path / "rounded.tif")
        assert float(load_image(tmp_path / "rounded.tif").max()) == 1.0  # within the tolerance: clipped

    @pytest.mark.parametrize(("value", "words"), [(3.0, "[0, 1]"), (-0.5, "[0, 1]"), (np.nan, "non-finite")])
    def test_float_tiff_out_of_range_is_refused(self, tmp_path: Path, value: float, words: str) -> None:
        values = np.array([[0.0, value]], dtype=np.float32)
        Image.fromarray(values).save(tmp_path / "float.tif")
        with pytest.raises(ValueError, match="float") as error:
            load_image(tmp_path / "float.tif")
        assert words in str(error.value) and "float.tif" in str(error.value)

    def test_32_bit_integer_is_refused_with_the_accepted_depths(self, tmp_path: Path) -> None:
        Image.fromarray(np.array([[0, 70000]], dtype=np.int32)).save(tmp_path / "int32.tif")
        with pytest.raises(ValueError, match="unsupported pixel format") as error:
            load_image(tmp_path / "int32.tif")
        assert "16-bit" in str(error.value) and "int32.tif" in str(error.value)

    @pytest.mark.parametrize("side", [10_000, 20_000])  # Pillow warns above its limit, raises above twice that
    def test_decompression_bomb_header(self, tmp_path: Path, side: int) -> None:
        path = _png(tmp_path / "bomb.png", side, side, 8, 0, b"")
        for read in (load_image, kio.image_size):
            with pytest.raises(ValueError, match="decompression-bomb") as error:
                read(path)
            assert "bomb.png" in str(error.value)

    def test_image_size_from_the_header(self, tmp_path: Path) -> None:
        Image.fromarray(GRAY16).save(tmp_path / "gray16.png")
        assert kio.image_size(tmp_path / "gray16.png") == (2, 4)
        with pytest.raises(FileNotFoundError):
            kio.image_size(tmp_path / "missing.png")

    def test_a_folder_and_a_truncated_file(self, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match="not a file"):
            load_image(tmp_path)
        Image.fromarray(GRAY16).save(tmp_path / "gray16.png")
        (tmp_path / "cut.png").write_bytes((tmp_path / "gray16.png").read_bytes()[:50])
        with pytest.raises(ValueError, match="cannot read image"):
            load_image(tmp_path / "cut.png")


# -- checking outputs, links ----------------------------------------------------------------------------------------
class TestCheckWritable:
    def test_a_writable_file_leaves_nothing(self, tmp_path: Path) -> None:
        (tmp_path / "old.json").write_text("old")
        kio.check_writable(tmp_path / "new.json")
        kio.check_writable(tmp_path / "old.json")
        assert [p.name for p in tmp_path.iterdir()] == ["old.json"] and (tmp_path / "old.json").read_text() == "old"

    def test_refusals(self, tmp_path: Path) -> None:
        with pytest.raises(IsADirectoryError):
            kio.check_writable(tmp_path)
        with pytest.raises(FileNotFoundError, match="does not exist"):
            kio.check_writable(tmp_path / "missing" / "out.json")

    def test_unwritable_folder(self, tmp_path: Path, monkeypatch) -> None:
        folder = tmp_path / "locked"
        folder.mkdir()
        folder.chmod(0o500)
        try:
            if os.access(folder, os.W_OK):  # root writes anywhere: make the file system say no instead
                real = kio.tempfile.mkstemp

                def refuse(*args, dir=None, **kwargs):
                    if Path(dir) == folder:
                        raise PermissionError(13, "Permission denied")
                    return real(*args, dir=dir, **kwargs)

                monkeypatch.setattr(kio.tempfile, "mkstemp", refuse)
            with pytest.raises(PermissionError, match="locked"):
                kio.check_writable(folder / "out.json")
        finally:
            folder.chmod(0o700)

    @pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes here")
    def test_a_pipe_is_not_replaced(self, tmp_path: Path) -> None:
        os.mkfifo(tmp_path / "pipe")
        for call in (lambda: kio.check_writable(tmp_path / "pipe"), lambda: write_atomic(tmp_path / "pipe", "x")):
            with pytest.raises(OSError, match="not a regular file"):
                call()
        assert stat.S_ISFIFO(os.stat(tmp_path / "pipe").st_mode)

    def test_write_through_a_symbolic_link(self, tmp_path: Path) -> None:
        target = tmp_path / "target.json"
        target.write_text("old")
        (tmp_path / "link.json").symlink_to(target)
        write_json_atomic(tmp_path / "link.json", {"a": 1})
        assert (tmp_path / "link.json").is_symlink() and json.loads(target.read_text()) == {"a": 1}
        assert sorted(p.name for p in tmp_path.iterdir()) == ["link.json", "target.json"]
