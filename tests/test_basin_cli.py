"""The basin study and its command: JSON layout, atomic writes, interruption, a full basin on identical frames."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import kornia_lk.evaluation.study as study
from kornia_lk.cli import main

DATA = Path(__file__).resolve().parents[1] / "data"
DAY = DATA / "webcam_courbevoie_20140405_112704.jpg"


@pytest.fixture
def twin_frames(tmp_path):
    first, second = tmp_path / "first.jpg", tmp_path / "second.jpg"
    shutil.copy(DAY, first)
    shutil.copy(DAY, second)
    return [str(first), str(second)]


def _basin_argv(frames, out, *extra):
    return [
        "basin",
        *frames,
        "--pyramids",
        "rgb",
        "--max-size",
        "48x48",
        "--grid",
        "3",
        "--range",
        "0.03",
        "--out",
        str(out),
        "--iterations",
        "30",
        *extra,
    ]


def test_identical_frames_have_a_full_basin(twin_frames, tmp_path, capsys):
    out = tmp_path / "study"
    assert main(_basin_argv(twin_frames, out, "--threshold", "0.01")) == 0
    document = json.loads((out / "basins.json").read_text())
    assert set(document["pairs"]) == {"first->second", "second->first", "first->first", "second->second"}
    record = document["pairs"]["first->second"]["rgb"]
    assert [entry["name"] for entry in record["levels"]] == [f"level{i}" for i in range(len(record["levels"]))]
    for entry in record["levels"]:
        assert {"name", "stride", "area", "success"} <= set(entry)
        assert len(entry["success"]) == 3 and all(len(row) == 3 for row in entry["success"])
    assert record["whole"]["area"] == 1.0
    assert all(entry["area"] == 1.0 for entry in record["levels"])
    assert (out / "basins.png").stat().st_size > 0
    assert "whole: 1.00" in capsys.readouterr().out


def test_interrupted_study_keeps_finished_pairs_and_no_partial_file(twin_frames, tmp_path, monkeypatch):
    calls = []
    real = study.convergence_basin

    def interrupt_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(study, "convergence_basin", interrupt_second)
    out = tmp_path / "study"
    assert main(_basin_argv(twin_frames, out)) == 130
    document = json.loads((out / "basins.json").read_text())
    assert list(document["pairs"]) == ["first->first"]
    assert not [path for path in out.iterdir() if path.name.endswith(".tmp")]


@pytest.mark.parametrize(
    ("argv", "word"),
    [
        (["basin", str(DAY), "--out", "x"], "FRAMES"),
        (["basin", str(DAY), str(DAY), "--out", "x", "--pyramids", "hog"], "--pyramids"),
        (["basin", str(DAY), "missing.jpg", "--out", "x"], "missing.jpg"),
        (["basin", str(DAY), str(DAY), "--out", "x", "--crop", "-1"], "--crop"),
        (["basin", str(DAY), str(DAY), "--out", "x", "--pyramids", "rgb", "--precision", "bf16"], "--precision"),
        (["basin", str(DAY), str(DAY), "--out", "x", "--precision", "fp16"], "--precision"),
    ],
)
def test_bad_input(argv, word, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0]


def test_distinct_pairs_and_blur_experiment(twin_frames, tmp_path):
    out = tmp_path / "distinct"
    assert main(_basin_argv(twin_frames, out, "--pairs", "distinct", "--stall", "none")) == 0
    assert set(json.loads((out / "basins.json").read_text())["pairs"]) == {"first->second", "second->first"}
    out = tmp_path / "blur"
    assert main(_basin_argv(twin_frames[:1], out, "--blur", "2")) == 0
    document = json.loads((out / "basins.json").read_text())
    assert set(document["pairs"]) == {"first->first_blur2", "first_blur2->first"}
    assert document["settings"]["blur"] == 2.0 and document["settings"]["stall"] == 0.5
    assert document["timing"]["rgb"]["frames"] == 2 and document["timing"]["rgb"]["basins_s"] > 0
    assert document["timing"]["rgb"]["basins_cpu_s"] > 0 and document["timing"]["rgb"]["features_cpu_s"] >= 0


def test_study_pyramids_crop_vgg16_levels():
    import torch

    from kornia_lk.pyramids import CroppedPyramid

    pyramids = study.study_pyramids(["rgb", "vgg16"], weights=None, crop=2)
    assert isinstance(pyramids["vgg16"], CroppedPyramid) and not isinstance(pyramids["rgb"], CroppedPyramid)
    with torch.no_grad():
        levels = pyramids["vgg16"](torch.rand(1, 3, 64, 64))
    sizes = [tuple(level.features.shape[-2:]) for level in levels]
    assert sizes[0] == (60, 60) and sizes[-1] == (4, 4)  # 64 px levels cropped, the 4 px ones kept whole


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_study_pyramids_take_the_feature_precision(precision):
    pyramids = study.study_pyramids(["vgg16", "rgb"], weights=None, precision=precision)
    assert pyramids["vgg16"].precision == precision


def test_precision_is_recorded(twin_frames, tmp_path):
    out = tmp_path / "fp32"
    assert main(_basin_argv(twin_frames[:1], out, "--blur", "2", "--precision", "fp32")) == 0
    assert json.loads((out / "basins.json").read_text())["settings"]["precision"] == "fp32"
