"""The command line's shared options: ``--max-size N|HxW``, level names, intrinsics, ``--normalize std``, help."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from kornia_lk.cli import main
from kornia_lk.cli.common import max_size
from kornia_lk.pyramids import VGG16_LEVEL_NAMES

DATA = Path(__file__).resolve().parents[1] / "data"
GRAF1, GRAF2 = str(DATA / "graf1.jpg"), str(DATA / "graf2.jpg")


@pytest.mark.parametrize(("text", "value"), [("480", 480), ("224x224", (224, 224)), ("48X64", (48, 64))])
def test_max_size_values(text, value):
    assert max_size(8)(text) == value


@pytest.mark.parametrize("text", ["7", "8x7", "8x", "x8", "a", "8x8x8", "-8"])
def test_max_size_rejects(text):
    with pytest.raises(argparse.ArgumentTypeError):
        max_size(8)(text)


def _error(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("kornia-lk: error: ")
    return lines[0]


def test_vgg16_levels_are_names_and_the_error_lists_them(capsys):
    line = _error(["align", GRAF1, GRAF2, "--pyramid", "vgg16", "--weights", "none", "--levels", "10"], capsys)
    assert "--levels" in line and all(name in line for name in VGG16_LEVEL_NAMES)


def test_normalize_takes_std(capsys):
    assert "--normalize" in _error(["align", GRAF1, GRAF2, "--normalize", "yes"], capsys)


@pytest.mark.parametrize("command", ["align", "mosaic"])
def test_non_positive_focal_length_is_refused(command, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    np.savetxt(tmp_path / "K.txt", np.array([[300.0, 0, 160], [0, -300.0, 128], [0, 0, 1]]))
    argv = ["align", GRAF1, GRAF2, "--warp", "rotation"] if command == "align" else ["mosaic", GRAF1]
    argv += ["--K", "K.txt"] + (["--out", "pano.png"] if command == "mosaic" else [])
    assert "focal" in _error(argv, capsys)


def test_basin_frames_of_different_sizes_need_hxw(tmp_path, capsys):
    argv = ["basin", GRAF1, str(DATA / "leuven1.jpg"), "--max-size", "64", "--out", str(tmp_path / "out")]
    assert "HxW" in _error(argv, capsys)


@pytest.mark.parametrize(
    ("command", "default"), [("align", "(default: homography)"), ("basin", "224x224"), ("mosaic", "(default: 30)")]
)
def test_help_shows_defaults(command, default, capsys):
    assert main([command, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--max-size N|HxW" in text and default in text
