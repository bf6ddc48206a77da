"""The commands never destroy data: an output that is an input (by any spelling of its path) or another output is
refused before any work and the input stays byte for byte; outputs are checked writable before the long work and
written whole or not at all; ``--json -`` and ``--poses -`` go to standard output."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import kornia_lk.cli.basin as basin_cli
import kornia_lk.cli.mosaic as mosaic_cli
import kornia_lk.cli.mosaic_render as mosaic_render
import kornia_lk.io as kio
import kornia_lk.mosaic as mosaic
from kornia_lk.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"
DAY = DATA / "webcam_courbevoie_20140405_112704.jpg"


def _error_line(capsys, after_work: bool = False) -> str:
    """The one error line on stderr (after the progress bars of the work done, with ``after_work``)."""
    err = capsys.readouterr().err.strip().splitlines()
    if after_work:
        err = [line for line in err if not line.startswith("tracking:")]
    assert len(err) == 1 and err[0].startswith("kornia-lk: error: ") and "Traceback" not in err[0], err
    return err[0]


@pytest.fixture
def files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """A working folder (the current one) with two small PNG images, an init matrix and intrinsics, and a
    snapshot of each file's bytes."""
    monkeypatch.chdir(tmp_path)
    image = Image.open(DATA / "graf1.jpg").convert("RGB").resize((64, 48))
    image.save(tmp_path / "a.png")
    image.transpose(Image.Transpose.FLIP_LEFT_RIGHT).save(tmp_path / "b.png")
    np.savetxt(tmp_path / "init.txt", np.eye(3))
    np.savetxt(tmp_path / "K.txt", np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]))
    return {path.name: path for path in tmp_path.iterdir()}


def _snapshot(files: dict[str, Path]) -> dict[str, bytes]:
    return {name: path.read_bytes() for name, path in files.items()}


def _spellings(tmp_path: Path, name: str) -> list[str]:
    """Ways of naming ``tmp_path / name`` (the current folder): as given, ``./``, absolute, ``sub/..``, a symbolic
    link and a hard link."""
    (tmp_path / "sub").mkdir(exist_ok=True)
    link, hard = tmp_path / f"link_{name}", tmp_path / f"hard_{name}"
    if not link.exists():
        link.symlink_to(tmp_path / name)
        os.link(tmp_path / name, hard)
    return [name, f"./{name}", str(tmp_path / name), f"sub/../{name}", link.name, hard.name]


# -- an output that is an input ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("index", range(6), ids=["same", "dot", "absolute", "dotdot", "symlink", "hardlink"])
@pytest.mark.parametrize("target", ["a.png", "b.png", "init.txt"])
def test_align_json_over_an_input(files, tmp_path, capsys, index, target):
    before = _snapshot(files)
    spelling = _spellings(tmp_path, target)[index]
    argv = ["align", "a.png", "b.png", "--init", "init.txt", "--iterations", "2", "--json", spelling]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "--json" in line and "input" in line and ("TEMPLATE" in line or "REFERENCE" in line or "--init" in line)
    assert _snapshot(files) == before


def test_align_json_over_the_intrinsics(files, capsys):
    before = _snapshot(files)
    assert main(["align", "a.png", "b.png", "--warp", "rotation", "--K", "K.txt", "--json", "K.txt"]) == 2
    assert "--K" in _error_line(capsys) and _snapshot(files) == before


@pytest.mark.parametrize("index", range(6), ids=["same", "dot", "absolute", "dotdot", "symlink", "hardlink"])
def test_mosaic_out_and_poses_over_a_frame(files, tmp_path, capsys, index):
    before = _snapshot(files)
    spelling = _spellings(tmp_path, "b.png")[index]
    assert main(["mosaic", "a.png", "b.png", "--fov", "60", "--out", spelling]) == 2
    assert "--out" in _error_line(capsys)
    assert main(["mosaic", "a.png", "b.png", "--fov", "60", "--out", "pano.png", "--poses", spelling]) == 2
    assert "--poses" in _error_line(capsys)
    assert _snapshot(files) == before and not (tmp_path / "pano.png").exists()


def test_mosaic_poses_equal_to_out(files, tmp_path, capsys):
    for poses in ("pano.png", "./pano.png", str(tmp_path / "pano.png")):
        assert main(["mosaic", "a.png", "--fov", "60", "--out", "pano.png", "--poses", poses]) == 2
        line = _error_line(capsys)
        assert "--poses" in line and "--out" in line
    assert not (tmp_path / "pano.png").exists()


def test_mosaic_out_over_the_intrinsics_and_weights(files, tmp_path, capsys):
    before = _snapshot(files)
    assert main(["mosaic", "a.png", "--K", "K.txt", "--out", "pano.png", "--poses", "K.txt"]) == 2
    assert "--K" in _error_line(capsys)
    shutil.copy(files["a.png"], tmp_path / "w.png")
    argv = ["mosaic", "a.png", "--fov", "60", "--pyramid", "vgg16", "--weights", "w.png", "--out", "./w.png"]
    assert main(argv) == 2
    assert "--weights" in _error_line(capsys)
    assert _snapshot(files) == before


@pytest.mark.parametrize("name", ["basins.json", "basins.png"])
@pytest.mark.parametrize("spelling", ["out/{name}", "./out/../out/{name}", "link"])
def test_basin_outputs_over_a_frame(files, tmp_path, capsys, name, spelling):
    (tmp_path / "out").mkdir()
    shutil.copy(files["a.png"], tmp_path / "out" / name)
    (tmp_path / "link").symlink_to(tmp_path / "out" / name)
    before = (tmp_path / "out" / name).read_bytes()
    argv = ["basin", spelling.format(name=name), "b.png", "--pyramids", "rgb", "--max-size", "32x32", "--out", "out"]
    assert main(argv) == 2
    line = _error_line(capsys)
    assert "--out" in line and "FRAMES" in line
    assert (tmp_path / "out" / name).read_bytes() == before


# -- outputs checked before the work ----------------------------------------------------------------------------------
@pytest.fixture
def locked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """A folder no file can be created in: permissions where they apply, else (root) the file system says no."""
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o500)
    real = kio.tempfile.mkstemp

    def refuse(*args, dir=None, **kwargs):
        if dir is not None and Path(dir).resolve() == folder.resolve():
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(kio.tempfile, "mkstemp", refuse)
    yield folder
    folder.chmod(0o700)


def test_mosaic_out_in_an_unwritable_folder_fails_at_once(files, locked, capsys, monkeypatch):
    tracked = []
    monkeypatch.setattr(mosaic.RotationTracker, "track", lambda self, frame: tracked.append(1))
    assert main(["mosaic", "a.png", "b.png", "--fov", "60", "--out", str(locked / "pano.png")]) == 2
    line = _error_line(capsys)
    assert f"--out {locked / 'pano.png'}" in line and "Permission denied" in line and ".tmp" not in line
    assert tracked == []
    assert main(["mosaic", "a.png", "--fov", "60", "--out", "pano.png", "--poses", str(locked / "p.json")]) == 2
    assert "--poses" in _error_line(capsys) and tracked == []


def test_align_json_in_an_unwritable_folder(files, locked, capsys):
    assert main(["align", "a.png", "b.png", "--json", str(locked / "r.json")]) == 2
    assert "--json" in _error_line(capsys)


@pytest.mark.parametrize("where", ["locked", "locked/new/deeper", "a.png", "a.png/below", "-"])
def test_basin_out_that_cannot_be_written(files, locked, capsys, monkeypatch, where):
    read = []
    monkeypatch.setattr(basin_cli, "read_image", lambda *args: read.append(1))
    assert main(["basin", "a.png", "b.png", "--pyramids", "rgb", "--out", where]) == 2
    assert "--out" in _error_line(capsys) and read == []


# -- standard output ---------------------------------------------------------------------------------------------------
def test_align_json_to_standard_output(files, tmp_path, capsys):
    assert main(["align", "a.png", "a.png", "--warp", "translation", "--iterations", "3", "--json", "-"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["matrix"] and "converged" in report
    assert "matrix (template -> reference pixels)" in captured.err  # the summary moved to stderr
    assert not (tmp_path / "-").exists()


def test_mosaic_poses_to_standard_output(files, tmp_path, capsys):
    argv = ["mosaic", "a.png", "a.png", "--fov", "60", "--iterations", "3", "--out", "pano.png", "--poses", "-"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    document = json.loads(captured.out)
    assert len(document["frames"]) == 2 and document["panorama"]["file"] == "pano.png"
    assert "panorama:" in captured.err and not (tmp_path / "-").exists() and (tmp_path / "pano.png").is_file()


def test_mosaic_image_to_standard_output_is_refused(files, capsys):
    assert main(["mosaic", "a.png", "--fov", "60", "--out", "-"]) == 2
    assert "--out" in _error_line(capsys)


# -- sizes and interruptions ---------------------------------------------------------------------------------------
def test_pano_width_is_bounded(files, capsys):
    assert main(["mosaic", "a.png", "--fov", "60", "--out", "pano.png", "--pano-width", "100000"]) == 2
    assert "--pano-width" in _error_line(capsys)


def test_a_panorama_of_tens_of_gigabytes_is_refused(files, tmp_path, capsys, monkeypatch):
    # A footprint a hair wide: the height at the width's resolution would be billions of pixels.
    monkeypatch.setattr(mosaic_render, "footprint_extent", lambda *args: (0.0, 1e-6, -0.5, 0.5))
    argv = ["mosaic", "a.png", "--fov", "60", "--iterations", "2", "--out", "pano.png", "--pano-width", "2000"]
    assert main([*argv, "--poses", "poses.json"]) == 2
    line = _error_line(capsys, after_work=True)
    assert "--pano-width 2000" in line and str(mosaic_cli.MAX_PANORAMA_PIXELS) in line
    assert not (tmp_path / "pano.png").exists() and (tmp_path / "poses.json").is_file()


@pytest.fixture
def basin_frames(tmp_path: Path) -> list[str]:
    first, second = tmp_path / "first.jpg", tmp_path / "second.jpg"
    shutil.copy(DAY, first)
    shutil.copy(DAY, second)
    return [str(first), str(second)]


def _basin(frames: list[str], out: Path) -> list[str]:
    options = "--pyramids rgb --max-size 32x32 --grid 3 --range 0.02 --iterations 10 --pairs distinct".split()
    return ["basin", *frames, *options, "--out", str(out)]


@pytest.mark.parametrize("where", ["savefig", "fsync"])
def test_basin_interrupted_while_plotting(basin_frames, tmp_path, capsys, monkeypatch, where):
    import matplotlib.figure

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    real_fsync, synced = kio.os.fsync, []

    def fsync(fd: int) -> None:  # the two pairs' basins.json go through; basins.png is interrupted while flushed
        synced.append(fd)
        if len(synced) > 2:
            interrupt()
        real_fsync(fd)

    if where == "savefig":
        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", interrupt)
    else:
        monkeypatch.setattr(kio.os, "fsync", fsync)
    out = tmp_path / "study"
    assert main(_basin(basin_frames, out)) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "interrupted while plotting" in err and "basins.png" in err
    assert set(json.loads((out / "basins.json").read_text())["pairs"]) == {"first->second", "second->first"}
    assert sorted(path.name for path in out.iterdir()) == ["basins.json"]  # no basins.png, no temporary file


def test_basin_interrupted_before_any_pair_says_nothing_was_written(basin_frames, tmp_path, capsys, monkeypatch):
    import kornia_lk.evaluation.study as study

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(study, "convergence_basin", interrupt)
    out = tmp_path / "study"
    assert main(_basin(basin_frames, out)) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "nothing was written" in err and "holds the pairs" not in err
    assert not (out / "basins.json").exists()


def test_basin_interrupted_after_one_pair_counts_it(basin_frames, tmp_path, capsys, monkeypatch):
    import kornia_lk.evaluation.study as study

    real, calls = study.convergence_basin, []

    def interrupt_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(study, "convergence_basin", interrupt_second)
    assert main(_basin(basin_frames, tmp_path / "study")) == 130
    assert "holds the 1 basin finished" in capsys.readouterr().err


def test_outputs_are_written_whole(files, tmp_path, monkeypatch):
    """A failure in the final rename leaves the previous --json as it was and no temporary file."""
    (tmp_path / "r.json").write_text("previous")

    def fail(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(kio.os, "replace", fail)
    assert main(["align", "a.png", "a.png", "--warp", "translation", "--iterations", "2", "--json", "r.json"]) == 2
    assert (tmp_path / "r.json").read_text() == "previous"
    assert not [path for path in tmp_path.iterdir() if path.name.endswith(".tmp")]
