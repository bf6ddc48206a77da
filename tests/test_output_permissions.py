"""Files the commands write get the permissions a plain ``open()`` gives them: ``0o666`` minus the umask.

Every output goes through :func:`kornia_lk.io.write_atomic`, whose temporary file is created ``0o600``; these tests
run the real commands under a known umask and read the modes back.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

import kornia_lk.io as kio
from kornia_lk.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"
DAY, NIGHT = DATA / "webcam_courbevoie_20140405_112704.jpg", DATA / "webcam_courbevoie_20140604_025707.jpg"


@pytest.fixture
def umask() -> Iterator[int]:
    """Run the test under umask ``0o027`` (group read, others nothing), restoring the caller's afterwards."""
    old = os.umask(0o027)
    try:
        yield 0o027
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _plain_open_mode(folder: Path) -> int:
    """The mode a plain ``open(..., "w")`` gives a new file here, under the current umask: the reference."""
    probe = folder / "plain.txt"
    with open(probe, "w") as stream:
        stream.write("x")
    mode = _mode(probe)
    probe.unlink()
    return mode


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077, 0o027])
def test_file_mode_reads_the_umask_without_changing_it(mask: int, tmp_path: Path) -> None:
    old = os.umask(mask)
    try:
        assert kio.file_mode() == 0o666 & ~mask == _plain_open_mode(tmp_path)
        assert os.umask(mask) == mask  # reading it left it as it was
    finally:
        os.umask(old)


def test_file_mode_without_proc(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where ``/proc/self/status`` cannot be read, the umask is set and set back."""
    real_open = open

    def no_proc(file, *args, **kwargs):
        if str(file) == "/proc/self/status":
            raise FileNotFoundError(file)
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr("builtins.open", no_proc)
    old = os.umask(0o037)
    try:
        assert kio.file_mode() == 0o640 and os.umask(0o037) == 0o037
    finally:
        os.umask(old)


@pytest.mark.parametrize("mask", [0o002, 0o077])
def test_write_atomic_matches_a_plain_open(mask: int, tmp_path: Path) -> None:
    old = os.umask(mask)
    try:
        kio.write_atomic(tmp_path / "out.txt", "x")
        expected = _plain_open_mode(tmp_path)
    finally:
        os.umask(old)
    assert _mode(tmp_path / "out.txt") == expected == 0o666 & ~mask


def test_align_outputs(umask: int, tmp_path: Path) -> None:
    outputs = {"--json": tmp_path / "result.json", "--warped": tmp_path / "warped.png"}
    argv = ["align", str(DAY), str(NIGHT), "--warp", "translation", "--max-size", "64", "--iterations", "3"]
    assert main(argv + [part for option, path in outputs.items() for part in (option, str(path))]) == 0
    expected = _plain_open_mode(tmp_path)
    assert expected == 0o640
    assert {option: _mode(path) for option, path in outputs.items()} == dict.fromkeys(outputs, expected)


def test_basin_outputs(umask: int, tmp_path: Path) -> None:
    out = tmp_path / "basins"
    argv = ["basin", str(DAY), str(NIGHT), "--pyramids", "gray", "--max-size", "32x32", "--grid", "2"]
    assert main([*argv, "--iterations", "2", "--pairs", "distinct", "--out", str(out)]) == 0
    assert _mode(out / "basins.json") == _mode(out / "basins.png") == _plain_open_mode(tmp_path) == 0o640


def test_select_output(umask: int, tmp_path: Path) -> None:
    out = tmp_path / "selection.json"
    argv = ["select", str(DAY), str(NIGHT), "--pyramid", "gray", "--levels", "2", "--max-size", "32x32"]
    assert main([*argv, "--out", str(out)]) == 0
    assert _mode(out) == _plain_open_mode(tmp_path) == 0o640
