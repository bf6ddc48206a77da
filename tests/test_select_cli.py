"""``kornia-lk select`` (scoring channels on time-lapses, the selection file) and ``--channels`` on ``align``,
``basin`` and ``mosaic``, through ``main``, at tiny sizes."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import pytest
import torch

import kornia_lk.cli.align as align_cli
from kornia_lk.cli import main
from kornia_lk.selection import ChannelSelection

DATA = Path(__file__).resolve().parents[1] / "data"
DAY = str(DATA / "webcam_courbevoie_20140405_112704.jpg")
NIGHT = str(DATA / "webcam_courbevoie_20140604_025707.jpg")
GRAF = str(DATA / "graf1.jpg")

#: Tiny frames: the hed VGG-16 scores them in well under a second.
TINY = ["--max-size", "32x32"]


def _error(argv: list[str], capsys) -> str:
    """The one line a user error prints (exit status 2)."""
    assert main(argv) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("kornia-lk: error: "), lines
    return lines[0]


def _temporaries(folder: Path) -> list[Path]:
    return [path for path in folder.iterdir() if path.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def vgg_selection(tmp_path_factory) -> Path:
    """A selection of the hed VGG-16's channels scored on the webcam pair (one sequence), a quarter per level."""
    out = tmp_path_factory.mktemp("selection") / "vgg16.json"
    assert main(["select", DAY, NIGHT, *TINY, "--fraction", "0.25", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def rgb_selection(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("selection") / "rgb.json"
    assert main(["select", DAY, NIGHT, *TINY, "--pyramid", "rgb", "--count", "2", "--out", str(out)]) == 0
    return out


# -- select ---------------------------------------------------------------------------------------------------------
def test_select_writes_the_asked_fraction(vgg_selection, capsys):
    selection = ChannelSelection.load(vgg_selection)
    assert selection.pyramid == "vgg16" and selection.weights == "hed" and len(selection.level_names) == 13
    assert selection.rule == {"criterion": "combined", "fraction": 0.25}
    assert selection.frames == [[DAY, NIGHT]]
    for total, alive, chosen in zip(selection.level_channels, selection.alive, selection.channels, strict=True):
        assert chosen.numel() == min(max(1, round(0.25 * total)), int(alive.sum()))
        assert bool(alive[chosen].all())
    assert not _temporaries(vgg_selection.parent)


def test_select_summary_and_count(tmp_path, capsys):
    out = tmp_path / "sel.json"
    argv = ["select", DAY, NIGHT, *TINY, "--levels", "relu1_2,relu3_3", "--count", "3", "--criterion", "stability"]
    assert main([*argv, "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "relu1_2" in stdout and "relu3_3" in stdout and "kept / alive / channels" in stdout
    assert f"wrote {out}" in stdout
    selection = ChannelSelection.load(out)
    assert selection.level_names == ["relu1_2", "relu3_3"] and selection.rule == {"criterion": "stability", "count": 3}
    assert [c.numel() for c in selection.channels] == [3, 3]


def test_select_replaces_an_old_file_only_with_a_whole_one(tmp_path, monkeypatch, capsys):
    out = tmp_path / "sel.json"
    out.write_text("old")

    def full_disk(descriptor):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full_disk)
    assert main(["select", DAY, NIGHT, *TINY, "--pyramid", "rgb", "--out", str(out)]) == 2
    line = capsys.readouterr().err.splitlines()[-1]  # after the progress bar
    assert "--out" in line and "No space left" in line
    assert out.read_text() == "old" and not _temporaries(tmp_path)
    monkeypatch.undo()
    assert main(["select", DAY, NIGHT, *TINY, "--pyramid", "rgb", "--out", str(out)]) == 0
    assert ChannelSelection.load(out).pyramid == "rgb" and not _temporaries(tmp_path)


def test_folders_loose_files_and_sequences_are_sequences(tmp_path, capsys):
    first, second = tmp_path / "first", tmp_path / "second"
    first.mkdir()
    second.mkdir()
    shutil.copy(NIGHT, first / "b.jpg")
    shutil.copy(DAY, first / "a.jpg")
    (first / "notes.txt").write_text("not a frame")
    shutil.copy(DAY, first / ".hidden.jpg")
    shutil.copy(DAY, second / "only.jpg")
    out = tmp_path / "sel.json"
    argv = ["select", str(first), DAY, str(second), NIGHT, "--sequence", NIGHT, DAY, "--sequence", DAY, NIGHT]
    assert main([*argv, *TINY, "--pyramid", "rgb", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert [line for line in stdout.splitlines() if line.startswith("note:")] == [
        f"note: folder {second} has one frame ({second / 'only.jpg'}): its stability is not scored"
    ]
    assert ChannelSelection.load(out).frames == [
        [str(first / "a.jpg"), str(first / "b.jpg")],
        [str(second / "only.jpg")],
        [DAY, NIGHT],
        [NIGHT, DAY],
        [DAY, NIGHT],
    ]


def test_one_frame_scores_texturedness_only(tmp_path, capsys):
    out = tmp_path / "sel.json"
    assert main(["select", DAY, *TINY, "--pyramid", "rgb", "--out", str(out)]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")]
    assert len(notes) == 2 and "stability is not scored" in notes[0] and "texturedness alone" in notes[1]
    assert torch.isnan(ChannelSelection.load(out).instability[0]).all()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        ([], "FRAMES: give image files or folders"),
        (["missing.jpg"], "not found: missing.jpg"),
        (["unreadable.png"], "cannot read image unreadable.png"),
        (["empty"], "folder empty holds no image files"),
        (["--sequence", "empty"], "--sequence empty: is a folder"),
        ([DAY, GRAF, "--max-size", "32"], "give --max-size HxW"),
        ([DAY, "--fraction", "0"], "argument --fraction: must be in (0, 1], got 0"),
        ([DAY, "--fraction", "1.5"], "argument --fraction: must be in (0, 1], got 1.5"),
        ([DAY, "--count", "0"], "argument --count: must be >= 1, got 0"),
        ([DAY, "--fraction", "0.5", "--count", "2"], "not allowed with argument --fraction"),
        ([DAY, "--criterion", "best"], "argument --criterion: invalid choice"),
    ],
)
def test_select_errors(argv, expected, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    Path("empty").mkdir()
    Path("empty/notes.txt").write_text("no frames here")
    Path("unreadable.png").write_text("not an image")
    assert expected in _error(["select", *argv, "--pyramid", "rgb", "--out", "sel.json"], capsys)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["empty", "unreadable.png"]


def test_levels_without_a_live_channel_are_an_error(tmp_path, capsys):
    assert main(["select", DAY, NIGHT, "--max-size", "16x16", "--out", str(tmp_path / "sel.json")]) == 2
    line = capsys.readouterr().err.splitlines()[-1]  # after the progress bar
    assert line.startswith("kornia-lk: error: no channel of level ") and "relu5_3" in line and "--max-size" in line
    assert not list(tmp_path.iterdir())


def test_select_out_must_be_writable_and_not_an_input(tmp_path, capsys):
    frame = tmp_path / "frame.jpg"
    shutil.copy(DAY, frame)
    line = _error(["select", str(frame), "--out", str(tmp_path / "missing" / "sel.json")], capsys)
    assert "--out" in line and "does not exist" in line
    line = _error(["select", str(tmp_path), "--out", str(frame)], capsys)
    assert f"--out {frame}: is the input FRAMES" in line
    assert "--out -" in _error(["select", str(frame), "--out", "-"], capsys)


# -- --channels -----------------------------------------------------------------------------------------------------
def test_align_on_a_selection(vgg_selection, tmp_path, capsys):
    report = tmp_path / "align.json"
    argv = ["align", DAY, NIGHT, "--pyramid", "vgg16", *TINY, "--iterations", "3", "--warp", "translation"]
    assert main([*argv, "--channels", str(vgg_selection), "--json", str(report)]) == 0
    assert f"channels: combined, fraction 0.25 per level from {vgg_selection}" in capsys.readouterr().out
    record = json.loads(report.read_text())["channels"]
    selection = ChannelSelection.load(vgg_selection)
    assert record["file"] == str(vgg_selection) and record["rule"] == selection.rule
    assert record["kept"] == {name: int(c.numel()) for name, c in selection.subsets().items()}


def test_align_refuses_a_selection_of_another_pyramid_before_aligning(rgb_selection, monkeypatch, capsys):
    monkeypatch.setattr(align_cli, "align", lambda *args, **kwargs: pytest.fail("aligned despite the mismatch"))
    argv = ["align", DAY, NIGHT, "--pyramid", "vgg16", "--weights", "none", "--channels", str(rgb_selection)]
    line = _error(argv, capsys)
    assert f"--channels {rgb_selection}" in line and "'rgb'" in line and "'vgg16'" in line


def test_align_refuses_other_weights(vgg_selection, capsys):
    argv = ["align", DAY, NIGHT, "--pyramid", "vgg16", "--weights", "none", "--channels", str(vgg_selection)]
    line = _error(argv, capsys)
    assert "'hed'" in line and "None" in line


def test_channels_files_that_are_not_selections(vgg_selection, tmp_path, capsys):
    assert "not found" in _error(["align", DAY, NIGHT, "--channels", str(tmp_path / "none.json")], capsys)
    (tmp_path / "other.json").write_text("{}")
    line = _error(["align", DAY, NIGHT, "--channels", str(tmp_path / "other.json")], capsys)
    assert "--channels" in line and "not a channel selection" in line
    scores = ChannelSelection.load(vgg_selection).with_channels([[0]] * 13, {})
    scores.channels = None
    scores.save(tmp_path / "scores.json")
    line = _error(["align", DAY, NIGHT, "--pyramid", "vgg16", "--channels", str(tmp_path / "scores.json")], capsys)
    assert "no chosen channels" in line
    line = _error(["align", DAY, NIGHT, "--channels", str(vgg_selection), "--json", str(vgg_selection)], capsys)
    assert "is the input --channels" in line


def test_mosaic_on_a_selection(vgg_selection, tmp_path, capsys):
    poses = tmp_path / "poses.json"
    argv = ["mosaic", DAY, DAY, "--fov", "60", "--pyramid", "vgg16", "--max-size", "64", "--iterations", "5"]
    argv += ["--channels", str(vgg_selection), "--out", str(tmp_path / "pano.png"), "--poses", str(poses)]
    assert main(argv) == 0
    assert "channels: combined, fraction 0.25" in capsys.readouterr().out
    document = json.loads(poses.read_text())
    assert document["channels"]["file"] == str(vgg_selection)
    assert set(document["channels"]["kept"]) == set(ChannelSelection.load(vgg_selection).level_names)
    assert all(frame["tracked"] for frame in document["frames"])


def test_mosaic_refuses_a_selection_of_another_pyramid(vgg_selection, tmp_path, capsys):
    argv = ["mosaic", DAY, DAY, "--fov", "60", "--channels", str(vgg_selection), "--out", str(tmp_path / "p.png")]
    line = _error(argv, capsys)
    assert f"--channels {vgg_selection}" in line and "'vgg16'" in line and "'rgb'" in line


def _basin(frames: list[str], out: Path, *extra: str) -> list[str]:
    tiny = ["--max-size", "32x32", "--grid", "1", "--range", "0.02", "--iterations", "5", "--pairs", "distinct"]
    return ["basin", *frames, *tiny, "--out", str(out), *extra]


def test_basin_applies_the_selection_to_its_pyramid(vgg_selection, tmp_path, capsys):
    out = tmp_path / "study"
    assert main(_basin([DAY, NIGHT], out, "--pyramids", "rgb,vgg16", "--channels", str(vgg_selection))) == 0
    document = json.loads((out / "basins.json").read_text())
    assert document["settings"]["channels"] == str(vgg_selection)
    assert document["settings"]["channels_rule"] == "combined, fraction 0.25 per level"
    assert set(document["pairs"][f"{Path(DAY).stem}->{Path(NIGHT).stem}"]) == {"rgb", "vgg16"}


def test_basin_needs_a_pyramid_of_the_selection(vgg_selection, rgb_selection, tmp_path, capsys):
    line = _error(
        _basin([DAY, NIGHT], tmp_path / "a", "--pyramids", "rgb,sift", "--channels", str(vgg_selection)), capsys
    )
    assert f"--channels {vgg_selection}" in line and "'vgg16'" in line and "rgb,sift" in line
    # The basin's rgb pyramid goes down to 8 pixels, the select command's to 20: the levels differ.
    line = _error(_basin([DAY, NIGHT], tmp_path / "b", "--pyramids", "rgb", "--channels", str(rgb_selection)), capsys)
    assert "--pyramids rgb" in line and "level1" in line
    assert not (tmp_path / "b" / "basins.json").exists()
