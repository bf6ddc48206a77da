"""Tests of kornia_lk.io: the atomic writer, JSON and image output, and the readers."""

from __future__ import annotations

import json
import os
import stat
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
