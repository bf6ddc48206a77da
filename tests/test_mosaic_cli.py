"""The ``kornia-lk mosaic`` command: a rendered sequence with known rotations through ``main``, and its errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import bundled_image
from PIL import Image

import kornia_lk.mosaic as mosaic
from kornia_lk.cli import main
from kornia_lk.mosaic import pan_tilt_rotation, render_rotation_sequence
from kornia_lk.warps import intrinsics_from_fov

#: The sequence: frames of this size and field of view, panning and tilting in front of graf1.jpg.
SIZE, FOV, FRAMES = (96, 96), 40.0, 12
PAN, TILT = math.radians(24.0), math.radians(2.0)
FRAME_KEYS = {
    "file",
    "index",
    "rotation",
    "keyframe",
    "tracked",
    "found",
    "cost",
    "keyframe_index",
    "overlap",
    "quality",
    "strong",
}


def _save(path: Path, image: torch.Tensor) -> str:
    array = (image.clamp(0, 1).permute(1, 2, 0).double().numpy() * 255.0).round().astype(np.uint8)
    Image.fromarray(array).save(path)
    return str(path)


def _angle_degrees(a: torch.Tensor, b: torch.Tensor) -> float:
    """Angle of the rotation between ``a`` and ``b`` (3, 3), by atan2: precise for small angles."""
    relative = a.T @ b
    skew = relative - relative.T
    sin = float(torch.stack([skew[2, 1], skew[0, 2], skew[1, 0]]).norm()) / 2.0
    return math.degrees(math.atan2(sin, (float(relative.trace()) - 1.0) / 2.0))


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> dict:
    """Frames of a camera turning in front of graf1.jpg, saved as PNG, and their true rotations (first = world)."""
    source = bundled_image("graf1.jpg")
    K_source = intrinsics_from_fov(100.0, *source.shape[-2:])
    K = intrinsics_from_fov(FOV, *SIZE)
    steps = torch.linspace(0.0, 1.0, FRAMES)
    rotations = pan_tilt_rotation(PAN * (steps - 0.5), TILT * torch.sin(math.pi * steps))
    frames, rotations, valid = render_rotation_sequence(source, K_source, K, rotations, SIZE, return_valid=True)
    assert bool(valid.all()), "every frame must see the source image only"
    folder = tmp_path_factory.mktemp("frames")
    paths = [_save(folder / f"frame_{t:02d}.png", frame) for t, frame in enumerate(frames)]
    truth = rotations[0].T.double() @ rotations.double()  # world = the first camera
    return {"paths": paths, "truth": truth, "K": K.double(), "folder": folder}


def test_mosaic_writes_panorama_and_poses(sequence, tmp_path, capsys):
    pano, poses = tmp_path / "pano.png", tmp_path / "poses.json"
    argv = ["mosaic", *sequence["paths"], "--fov", str(FOV), "--out", str(pano), "--poses", str(poses)]
    assert main(argv) == 0
    stdout = capsys.readouterr().out
    assert f"frames: {FRAMES}" in stdout and "lost: 0" in stdout and "frames/s" in stdout

    width, height = Image.open(pano).size
    assert SIZE[1] + 10 < width < 3 * SIZE[1] and SIZE[0] <= height < 2 * SIZE[0]
    document = json.loads(poses.read_text())
    assert torch.allclose(torch.tensor(document["K"], dtype=torch.float64), sequence["K"])
    assert document["size"] == list(SIZE) and document["panorama"]["size"] == [height, width]
    frames = document["frames"]
    assert [entry["file"] for entry in frames] == sequence["paths"]
    assert all(FRAME_KEYS <= set(entry) for entry in frames)
    assert all(entry["tracked"] for entry in frames) and frames[0]["keyframe"]
    assert {entry["found"] for entry in frames} <= {"tracked", "searched", "relocalised"}
    expected = {"starts": 4, "spacing": 2.0, "roll": 0.0, "ratio": 0.8, "wide_overlap": 0.15, "wide_roll": 20.0}
    assert document["search"] == expected
    refined = document["refinement"]  # on by default: keyframe pairs aligned, edge angles before and after
    assert refined["pairs_accepted"] >= len(document["keyframes"]) - 1 and "refinement:" in stdout
    assert refined["mean_edge_degrees_after"] <= refined["mean_edge_degrees_before"] + 1e-9
    assert len(document["keyframes"]) >= 2, "the pan must add keyframes"
    assert document["keyframes"] == [entry["index"] for entry in frames if entry["keyframe"]]
    errors = [
        _angle_degrees(torch.tensor(entry["rotation"], dtype=torch.float64), truth)
        for entry, truth in zip(frames, sequence["truth"], strict=True)
    ]
    assert max(errors) < 0.2, f"rotation errors (degrees): {[round(e, 3) for e in errors]}"
    assert not list(tmp_path.glob(".*.tmp"))


def test_coverage_map_and_its_figures(sequence, tmp_path, capsys):
    """--coverage writes the frames-per-pixel picture of the panorama (black where no frame projects), and the
    poses record the fractions covered."""
    pano, coverage, poses = tmp_path / "pano.png", tmp_path / "coverage.png", tmp_path / "poses.json"
    argv = ["mosaic", *sequence["paths"][:3], "--fov", str(FOV), "--out", str(pano), "--poses", str(poses)]
    assert main([*argv, "--coverage", str(coverage)]) == 0
    stdout = capsys.readouterr().out
    record = json.loads(poses.read_text())["panorama"]["coverage"]
    picture = np.asarray(Image.open(coverage).convert("RGB"))
    assert picture.shape[1::-1] == Image.open(pano).size
    seen = picture.any(axis=2)
    assert record["file"] == str(coverage) and record["max_frames"] == 3 and f"coverage: {coverage}" in stdout
    assert record["covered"] == pytest.approx(seen.mean(), abs=1e-12) and 0.5 < record["overlapped"] < record["covered"]
    assert len(np.unique(picture[seen].reshape(-1, 3), axis=0)) == 3, "one colour per count of frames"
    assert not (np.asarray(Image.open(pano).convert("RGB")).any(axis=2) & ~seen).any(), "colour only where covered"


@pytest.mark.parametrize(("name", "word"), [("pano.png", "--out"), ("map.xyz", "extension")])
def test_bad_coverage_path(sequence, name, word, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["mosaic", *sequence["paths"][:2], "--fov", str(FOV), "--out", "pano.png", "--coverage", name]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--coverage" in err[0] and word in err[0], err
    assert not (tmp_path / "pano.png").exists()


def test_intrinsics_file_with_downscaling(sequence, tmp_path):
    K_file = tmp_path / "K.txt"
    np.savetxt(K_file, sequence["K"].numpy())
    pano, poses = tmp_path / "pano.jpg", tmp_path / "poses.json"
    argv = ["mosaic", *sequence["paths"][:4], "--K", str(K_file), "--max-size", "64", "--out", str(pano)]
    assert main([*argv, "--poses", str(poses), "--keyframes-only", "--pano-width", "150"]) == 0
    document = json.loads(poses.read_text())
    assert document["size"] == [64, 64] and document["input_size"] == list(SIZE)
    assert torch.allclose(torch.tensor(document["K"], dtype=torch.float64), intrinsics_from_fov(FOV, 64, 64).double())
    assert Image.open(pano).size[0] == 150
    errors = [
        _angle_degrees(torch.tensor(entry["rotation"], dtype=torch.float64), truth)
        for entry, truth in zip(document["frames"], sequence["truth"], strict=False)
    ]
    assert max(errors) < 0.3, f"rotation errors (degrees) at 64x64: {[round(e, 3) for e in errors]}"


def test_no_refine_keeps_the_tracked_poses(sequence, tmp_path, capsys):
    pano, poses = tmp_path / "pano.png", tmp_path / "poses.json"
    argv = ["mosaic", *sequence["paths"][:6], "--fov", str(FOV), "--out", str(pano), "--poses", str(poses)]
    assert main([*argv, "--no-refine"]) == 0
    assert "refinement:" not in capsys.readouterr().out
    document = json.loads(poses.read_text())
    assert document["refinement"] is None
    tracker = mosaic.RotationTracker(sequence["K"].float())
    for path in sequence["paths"][:6]:
        tracker.track(torch.from_numpy(np.asarray(Image.open(path), dtype=np.float32) / 255.0).permute(2, 0, 1))
    tracked = torch.tensor([entry["rotation"] for entry in document["frames"]], dtype=torch.float64)
    assert torch.allclose(tracked, tracker.rotations.double(), atol=1e-6)  # the poses as tracked


def test_interrupt_keeps_the_frames_tracked(sequence, tmp_path, monkeypatch, capsys):
    real, calls = mosaic.RotationTracker.track, []

    def interrupt_third(self, frame):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(self, frame)

    monkeypatch.setattr(mosaic.RotationTracker, "track", interrupt_third)
    pano, poses = tmp_path / "pano.png", tmp_path / "poses.json"
    argv = ["mosaic", *sequence["paths"], "--fov", str(FOV), "--out", str(pano), "--poses", str(poses)]
    assert main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert f"interrupted after 2 of {FRAMES} frames" in err[-1] and str(poses) in err[-1]
    assert [entry["index"] for entry in json.loads(poses.read_text())["frames"]] == [0, 1]
    assert not pano.exists() and not list(tmp_path.glob(".*.tmp"))


@pytest.fixture(scope="module")
def bad_inputs(sequence) -> dict:
    folder = sequence["folder"]
    np.savetxt(folder / "K_2x2.txt", np.eye(2))
    np.savetxt(folder / "K_row.txt", np.array([[100.0, 0, 47.5], [0, 100.0, 47.5], [0, 1.0, 1.0]]))
    _save(folder / "small.png", torch.rand(3, 48, 64))
    (folder / "text.png").write_text("not an image")
    return {"frame": sequence["paths"][0], "folder": folder}


@pytest.mark.parametrize(
    ("extra", "word"),
    [
        (["{frame}", "missing.png", "--fov", "40"], "missing.png"),
        (["{frame}", "{folder}/text.png", "--fov", "40"], "cannot read image"),
        (["{frame}", "{folder}/small.png", "--fov", "40", "--max-size", "64"], "--max-size"),
        (["{frame}", "{folder}/small.png", "--fov", "auto", "--fov-frames", "1"], "--fov-frames"),
        (["{frame}", "{folder}/small.png", "--fov", "auto", "--fov-candidates", "30,200"], "--fov-candidates"),
        (["{frame}", "--fov", "auto"], "two frames"),
        (["{frame}", "--K", "{folder}/K_2x2.txt"], "3x3"),
        (["{frame}", "--K", "{folder}/K_row.txt"], "last row"),
        (["{frame}", "--K", "missing_K.txt"], "--K"),
        (["{frame}"], "--fov"),
        (["{frame}", "--fov", "200"], "field of view"),
        (["{frame}", "--fov", "40", "--K", "{folder}/K_2x2.txt"], "not allowed"),
        (["--fov", "40"], "FRAMES"),
        (["{frame}", "--fov", "40", "--pyramid", "hog"], "--pyramid"),
        (["{frame}", "--fov", "40", "--keyframe-overlap", "1.5"], "--keyframe-overlap"),
        (["{frame}", "--fov", "40", "--search-starts", "0"], "--search-starts"),
        (["{frame}", "--fov", "40", "--search-roll", "90"], "--search-roll"),
        (["{frame}", "--fov", "40", "--wide-search-roll", "-5"], "--wide-search-roll"),
        (["{frame}", "--fov", "40", "--poses", "no_dir/poses.json"], "--poses"),
        (["{frame}", "--fov", "40", "--pyramid", "vgg16", "--weights", "missing.pt"], "--weights"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(bad_inputs, extra, word, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["mosaic", *(item.format(**bad_inputs) for item in extra), "--out", "pano.png"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0], err
    assert not (tmp_path / "pano.png").exists()


@pytest.mark.parametrize(("out", "word"), [("no_dir/pano.png", "does not exist"), ("pano.xyz", "extension")])
def test_bad_output_path(bad_inputs, out, word, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["mosaic", bad_inputs["frame"], "--fov", "40", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and word in err[0], err


@pytest.fixture(scope="module")
def jump(tmp_path_factory) -> list[str]:
    """Two views of graf1.jpg 23 degrees apart (60 degree field of view): beyond LK's reach from the first pose."""
    source = bundled_image("graf1.jpg")
    rotations = pan_tilt_rotation(torch.deg2rad(torch.tensor([0.0, 20.0])), torch.deg2rad(torch.tensor([0.0, 12.0])))
    size = (120, 160)
    K_source = intrinsics_from_fov(130.0, *source.shape[-2:])
    frames, _ = render_rotation_sequence(source, K_source, intrinsics_from_fov(60.0, *size), rotations, size)
    folder = tmp_path_factory.mktemp("jump")
    return [_save(folder / f"jump_{t}.png", frame) for t, frame in enumerate(frames)]


def test_search_flags_and_found(jump, tmp_path, capsys):
    argv = ["mosaic", *jump, "--fov", "60", "--pyramid", "gray", "--out", str(tmp_path / "pano.png")]
    assert main([*argv, "--poses", str(tmp_path / "on.json"), "--search-starts", "2"]) == 0
    assert "tracked: 2 (searched 1, relocalised 0)   lost: 0" in capsys.readouterr().out
    on = json.loads((tmp_path / "on.json").read_text())
    assert [entry["found"] for entry in on["frames"]] == ["tracked", "searched"]
    assert on["search"]["starts"] == 2 and on["frames"][1]["attempts"] <= 1 + 4 + 2
    assert main([*argv, "--poses", str(tmp_path / "off.json"), "--no-search"]) == 0
    off = json.loads((tmp_path / "off.json").read_text())
    assert [entry["found"] for entry in off["frames"]] == ["tracked", "lost"] and off["search"] is None
    assert main([*argv, "--poses", str(tmp_path / "narrow.json"), "--no-wide-search"]) == 0
    narrow = json.loads((tmp_path / "narrow.json").read_text())
    assert narrow["search"]["wide_overlap"] is None and on["search"]["wide_overlap"] == 0.15
    assert narrow["search"]["wide_roll"] is None and on["search"]["wide_roll"] == 20.0
    assert main([*argv, "--poses", str(tmp_path / "level.json"), "--wide-search-roll", "0"]) == 0
    assert json.loads((tmp_path / "level.json").read_text())["search"]["wide_roll"] == 0.0
    assert [entry["found"] for entry in narrow["frames"]] == ["tracked", "searched"]  # the first search found it


def test_help_states_the_search_defaults(capsys):
    assert main(["mosaic", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--no-search" in text and "(default: search)" in text
    assert "--no-refine" in text and "(default: refine;" in text and mosaic.TrackerConfig().refine
    assert f"(default: {mosaic.TrackerConfig().search_starts})" in text
    assert "--wide-search-roll DEG" in text and f"(default: {mosaic.TrackerConfig().search_wide_roll:g}:" in text


def _crop(frame: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The centred ``size`` crop: the same camera (focal length in pixels), principal point at the crop's centre."""
    top, left = (frame.shape[-2] - size[0]) // 2, (frame.shape[-1] - size[1]) // 2
    return frame[..., top : top + size[0], left : left + size[1]]


def test_frames_of_different_sizes_are_accepted(tmp_path, capsys):
    """Landscape 128x96 and portrait 96x128 crops of 128x128 frames at 40 degrees: tracked within 0.2 degree, and
    composited with exposure gains (the default) and multi-band blending."""
    source = bundled_image("graf1.jpg")
    K_source = intrinsics_from_fov(100.0, *source.shape[-2:])
    canvas = (128, 128)
    steps = torch.linspace(0.0, 1.0, 9)
    rotations = pan_tilt_rotation(PAN * (steps - 0.5), TILT * torch.sin(math.pi * steps))
    frames, rotations = render_rotation_sequence(source, K_source, intrinsics_from_fov(FOV, *canvas), rotations, canvas)
    sizes = [(128, 128), (96, 128), (128, 96)]
    paths = [_save(tmp_path / f"f{t}.png", _crop(frame, sizes[t % 3])) for t, frame in enumerate(frames)]
    pano, poses = tmp_path / "pano.png", tmp_path / "poses.json"
    argv = ["mosaic", *paths, "--fov", str(FOV), "--out", str(pano), "--poses", str(poses), "--blend", "multiband"]
    assert main(argv) == 0
    document = json.loads(poses.read_text())
    assert document["panorama"]["blend"] == "multiband" and document["panorama"]["exposure"] == "gain"
    assert len(document["panorama"]["gains"]) == len(paths)  # the frames were rendered unchanged: gains near 1
    assert max(abs(gain - 1.0) for gain in document["panorama"]["gains"]) < 0.05
    assert document["frame_sizes"] == [list(sizes[t % 3]) for t in range(len(paths))]
    assert document["size"] == list(canvas) and document["fov_search"] is None
    assert torch.allclose(torch.tensor(document["K"]).double(), intrinsics_from_fov(FOV, *canvas).double())
    truth = rotations[0].T.double() @ rotations.double()
    errors = [
        _angle_degrees(torch.tensor(entry["rotation"], dtype=torch.float64), true)
        for entry, true in zip(document["frames"], truth, strict=True)
    ]
    assert all(entry["tracked"] for entry in document["frames"])
    assert max(errors) < 0.2, f"rotation errors (degrees): {[round(e, 3) for e in errors]}"
    width, height = Image.open(pano).size
    assert width > canvas[1] + 10 and height >= 96
    assert main([*argv[:-4], "--out", str(tmp_path / "kf.png"), "--keyframes-only"]) == 0


def test_fov_auto_estimates_the_field_of_view(sequence, tmp_path, capsys):
    poses = tmp_path / "poses.json"
    argv = ["mosaic", *sequence["paths"], "--fov", "auto", "--fov-frames", "8", "--out", str(tmp_path / "p.png")]
    assert main([*argv, "--poses", str(poses), "--no-refine"]) == 0
    err = capsys.readouterr().err
    assert "field of view:" in err and "estimating the field of view on the first 8 frames" in err
    document = json.loads(poses.read_text())
    search = document["fov_search"]
    assert search["frames"] == 8 and search["fov"] == document["fov"]
    assert abs(document["fov"] - FOV) <= 5.0, search["trials"]
    assert torch.allclose(torch.tensor(document["K"]).double(), intrinsics_from_fov(document["fov"], *SIZE).double())
    assert [trial["score"] for trial in search["trials"]] == sorted(
        (t["score"] for t in search["trials"]), reverse=True
    )
