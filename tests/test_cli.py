"""The ``kornia-lk`` command line: real alignments through ``main`` and the installed script, and its errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import kornia
import numpy as np
import pytest
import torch
from PIL import Image

import kornia_lk
from kornia_lk.cli import main
from kornia_lk.geometry import apply_matrix, corner_error, image_corners
from kornia_lk.io import load_image, load_matrix
from kornia_lk.warps import Rotation, intrinsics_from_fov

DATA = Path(__file__).resolve().parents[1] / "data"
GRAF1, GRAF2, GRAF_H = DATA / "graf1.jpg", DATA / "graf2.jpg", DATA / "graf_H1to2.txt"
LEUVEN1 = DATA / "leuven1.jpg"

JSON_KEYS = {"matrix", "params", "converged", "cost", "iterations", "seconds", "status"}
ROTATION_KEYS = {"rotation", "axis_angle", "K"}
STATUS_NAMES = {"MAX_ITERATIONS", "CONVERGED", "DEGENERATE", "LEFT_IMAGE", "NON_FINITE"}


def _save_image(path: Path, image: torch.Tensor) -> Path:
    array = (image[0].permute(1, 2, 0).clamp(0, 1).double().numpy() * 255.0).round().astype(np.uint8)
    Image.fromarray(array).save(path)
    return path


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text())


# -- real alignments ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def graf_init(tmp_path_factory) -> tuple[Path, float]:
    """The graf1 -> graf2 ground truth with its corners moved by about 3 px, written as a 3x3 text file."""
    truth = load_matrix(GRAF_H)
    height, width = load_image(GRAF1).shape[-2:]
    corners = image_corners(height, width, dtype=torch.float64)
    offsets = torch.tensor([[3.0, -2.0], [-2.5, 2.0], [2.0, 3.0], [-3.0, -2.0]], dtype=torch.float64)
    init = kornia.geometry.get_perspective_transform(corners[None], apply_matrix(truth, corners)[None] + offsets)
    path = tmp_path_factory.mktemp("graf") / "init.txt"
    np.savetxt(path, init[0].numpy())
    return path, float(corner_error(init, truth, height, width)[0])


@pytest.mark.slow
def test_homography_graf_from_perturbed_ground_truth(graf_init, tmp_path, capsys):
    init_path, initial_error = graf_init
    assert 2.0 < initial_error < 4.0
    out = tmp_path / "result.json"
    argv = ["align", str(GRAF1), str(GRAF2), "--warp", "homography", "--pyramid", "rgb", "--init", str(init_path)]
    assert main([*argv, "--levels", "3", "--max-size", "160", "--json", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "converged" in stdout and "matrix" in stdout

    report = _read_json(out)
    assert JSON_KEYS <= report.keys() and not ROTATION_KEYS & report.keys()
    assert len(report["iterations"]) == len(report["status"]) == 3
    assert set(report["status"]) <= STATUS_NAMES
    assert isinstance(report["converged"], bool) and report["seconds"] > 0
    matrix = torch.tensor(report["matrix"], dtype=torch.float64)
    assert matrix.shape == (3, 3) and len(report["params"]) == 8
    height, width = load_image(GRAF1).shape[-2:]
    error = float(corner_error(matrix[None], load_matrix(GRAF_H), height, width)[0])
    assert error < 1.5, f"mean corner error {error:.2f} px (started at {initial_error:.2f} px)"


@pytest.fixture(scope="module")
def rotation_pair(tmp_path_factory) -> dict:
    """A pure-rotation pair rendered from graf1 with known intrinsics (fov 60 degrees) and rotation.

    The reference is rendered on the full image and both images are then cropped by the same margin, so that the
    pair has no empty borders; in crop pixels the pair is ``x_r ~ K R K^-1 x_t`` with ``K`` centred on the crop.
    """
    source = load_image(GRAF1).double()
    margin = 24
    height, width = source.shape[-2] - 2 * margin, source.shape[-1] - 2 * margin
    K = intrinsics_from_fov(60.0, height, width, dtype=torch.float64)
    K_source = K.clone()
    K_source[:2, 2] += margin
    truth = torch.tensor([[0.012, -0.018, 0.025]], dtype=torch.float64)
    rotation = Rotation(K_source).rotation_matrix(truth)[0]
    matrix = K_source @ rotation @ torch.linalg.inv(K_source)
    # warp_perspective maps source pixel x to destination pixel M x: reference(M x) = template(x).
    rendered = kornia.geometry.warp_perspective(source, matrix[None], tuple(source.shape[-2:]), align_corners=True)
    crop = (..., slice(margin, -margin), slice(margin, -margin))
    folder = tmp_path_factory.mktemp("rotation")
    np.savetxt(folder / "K.txt", K.numpy())
    init = truth + torch.tensor([[0.01, 0.008, -0.01]], dtype=torch.float64)
    np.savetxt(folder / "init_vector.txt", init[0].numpy())
    np.savetxt(folder / "init_matrix.txt", Rotation(K).rotation_matrix(init)[0].numpy())
    return {
        "template": _save_image(folder / "template.png", source[crop]),
        "reference": _save_image(folder / "reference.png", rendered[crop]),
        "folder": folder,
        "K": K,
        "truth": truth,
        "initial_error": float(Rotation(K).error(init, truth)[0]),
    }


def _rotation_error(report: dict, pair: dict) -> float:
    estimate = torch.tensor([report["axis_angle"]], dtype=torch.float64)
    return float(Rotation(pair["K"]).error(estimate, pair["truth"])[0])


def test_rotation_with_intrinsics_file_and_axis_angle_init(rotation_pair, tmp_path):
    pair, out = rotation_pair, tmp_path / "rotation.json"
    argv = ["align", str(pair["template"]), str(pair["reference"]), "--warp", "rotation"]
    argv += ["--K", str(pair["folder"] / "K.txt"), "--init", str(pair["folder"] / "init_vector.txt")]
    assert main([*argv, "--levels", "3", "--json", str(out)]) == 0

    report = _read_json(out)
    assert (JSON_KEYS | ROTATION_KEYS) <= report.keys()
    assert report["converged"] is True
    assert pair["initial_error"] > 0.01
    assert _rotation_error(report, pair) < 2e-3
    rotation = torch.tensor(report["rotation"], dtype=torch.float64)
    assert torch.allclose(rotation.T @ rotation, torch.eye(3, dtype=torch.float64), atol=1e-5)
    assert torch.allclose(torch.tensor(report["K"], dtype=torch.float64), pair["K"])
    assert report["axis_angle"] == report["params"]


def test_rotation_with_fov_and_rotation_matrix_init(rotation_pair, tmp_path):
    pair, out = rotation_pair, tmp_path / "rotation.json"
    argv = ["align", str(pair["template"]), str(pair["reference"]), "--warp", "rotation", "--fov", "60"]
    argv += ["--init", str(pair["folder"] / "init_matrix.txt"), "--max-size", "160", "--pyramid", "gray"]
    assert main([*argv, "--levels", "3", "--robust", "huber", "--json", str(out)]) == 0

    report = _read_json(out)
    assert _rotation_error(report, pair) < 2e-3
    assert torch.allclose(torch.tensor(report["K"], dtype=torch.float64), pair["K"].double(), atol=1e-4)


@pytest.mark.parametrize("warp", ["translation", "affine"])
def test_identical_images_give_identity(warp, tmp_path):
    out = tmp_path / "result.json"
    argv = ["align", str(LEUVEN1), str(LEUVEN1), "--warp", warp, "--max-size", "96", "--levels", "2"]
    assert main([*argv, "--iterations", "10", "--damping", "1e-3", "--json", str(out)]) == 0
    report = _read_json(out)
    assert report["converged"] is True and report["status"][0] == "CONVERGED"
    assert np.allclose(report["matrix"], np.eye(3), atol=1e-3)


def test_region_and_mask_inside_a_reference_of_another_size(tmp_path, capsys):
    """A 96x128 region of graf1 (with a masked block) aligned inside a 200x280 crop of a shifted rendering: the
    matrix maps full template pixels to the crop's pixels; the JSON says what was run."""
    template = load_image(GRAF1)
    shift = torch.tensor([[[1.0, 0.0, 3.3], [0.0, 1.0, -2.6], [0.0, 0.0, 1.0]]])
    rendered = kornia.geometry.warp_perspective(template, shift, tuple(template.shape[-2:]), align_corners=True)
    reference = _save_image(tmp_path / "reference.png", rendered[..., 10:210, 20:300])
    mask = np.full(tuple(template.shape[-2:]), 255, dtype=np.uint8)
    mask[100:130, 120:160] = 0
    Image.fromarray(mask).save(tmp_path / "mask.png")
    np.savetxt(tmp_path / "init.txt", np.array([[1.0, 0.0, -17.0], [0.0, 1.0, -13.0], [0.0, 0.0, 1.0]]))
    out = tmp_path / "result.json"
    argv = ["align", str(GRAF1), str(reference), "--warp", "translation", "--pyramid", "gray", "--levels", "3"]
    argv += ["--roi", "100,80,128,96", "--mask", str(tmp_path / "mask.png"), "--init", str(tmp_path / "init.txt")]
    assert main([*argv, "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    report = _read_json(out)

    truth = torch.tensor([[1.0, 0.0, 3.3 - 20.0], [0.0, 1.0, -2.6 - 10.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert np.allclose(report["matrix"], truth.numpy(), atol=0.05), report["matrix"]
    assert report["version"] == kornia_lk.__version__
    assert report["inputs"]["template"] == str(GRAF1) and report["inputs"]["reference"] == str(reference)
    assert report["inputs"]["mask"] == str(tmp_path / "mask.png") and report["inputs"]["init"].endswith("init.txt")
    assert report["sizes"] == {"template": {"height": 256, "width": 320}, "reference": {"height": 200, "width": 280}}
    assert report["roi"] == [100, 80, 128, 96] and report["warp"] == "translation"
    assert report["mask_fraction"] == pytest.approx(1.0 - 30 * 40 / (256 * 320))
    assert report["pyramid"] == {"name": "gray", "levels": 3, "weights": None, "normalize": None, "precision": None}
    assert report["options"]["roi"] == [100, 80, 128, 96] and report["options"]["device"] == "cpu"
    assert report["options"]["iterations"] is None and report["options"]["max_size"] is None
    # The printed summary names the statuses as the JSON does.
    assert f"status per level (finest first): {' '.join(report['status'])}" in printed
    assert f"final status: {report['final_status']}" in printed
    assert "template 320x256 px, reference 280x200 px" in printed and "region 100,80,128,96" in printed


def test_mask_without_a_pixel_to_align_is_refused(tmp_path, capsys):
    mask = np.zeros((256, 320), dtype=np.uint8)
    mask[:10] = 255  # nonzero only above the region
    Image.fromarray(mask).save(tmp_path / "mask.png")
    argv = ["align", str(GRAF1), str(GRAF2), "--roi", "100,80,128,96", "--mask", str(tmp_path / "mask.png")]
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert "--mask" in error and "no pixel to align inside --roi 100,80,128,96" in error


@pytest.mark.parametrize(
    "extra",
    [
        ["--pyramid", "sift", "--levels", "2", "--max-size", "128"],
        ["--pyramid", "vgg16", "--weights", "none", "--levels", "relu1_2,relu2_2", "--max-size", "64"],
    ],
)
def test_feature_pyramids(extra, tmp_path):
    out = tmp_path / "result.json"
    argv = ["align", str(LEUVEN1), str(LEUVEN1), "--warp", "translation", *extra]
    assert main([*argv, "--iterations", "5", "--json", str(out)]) == 0
    report = _read_json(out)
    assert len(report["iterations"]) == 2
    assert np.allclose(report["matrix"], np.eye(3), atol=1e-3)


def test_help_and_version(capsys):
    assert main(["--help"]) == 0
    assert "align" in capsys.readouterr().out
    assert main(["align", "--help"]) == 0
    assert "--max-size" in capsys.readouterr().out
    assert main(["--version"]) == 0
    assert "kornia-lk" in capsys.readouterr().out


# -- user errors --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bad")
    files = {
        "four_numbers": "1 2 3 4\n",
        "not_numeric": "1 2 three\n4 5 6\n7 8 9\n",
        "empty": "",
        "singular": "1 2 3\n2 4 6\n0 0 1\n",
        "zeros": "0 0 0\n0 0 0\n0 0 0\n",
        "pixel_matrix": "0.9 0.3 -15\n-0.2 0.9 61\n0.0005 0 1\n",
        "bad_intrinsics": "300 0 160\n0 300 120\n1 0 1\n",
        "not_an_image": "this is text\n",
    }
    paths = {}
    for name, text in files.items():
        paths[name] = folder / (f"{name}.png" if name == "not_an_image" else name)
        paths[name].write_text(text)
    paths["missing"] = folder / "missing.txt"
    return paths


G1, G2 = str(GRAF1), str(GRAF2)

#: Bad command lines (``{name}`` stands for a file of the ``bad_files`` fixture) and a word the error must name.
BAD_CASES = [
    (["align", "{missing}", G2], "missing.txt"),
    (["align", G1, "{not_an_image}"], "not_an_image"),
    (["align", G1, G2, "--mask", str(LEUVEN1)], "template's size"),
    (["align", G1, G2, "--mask", "{missing}"], "missing.txt"),
    (["align", G1, G2, "--roi", "300,0,64,64"], "--roi"),
    (["align", G1, G2, "--roi", "1,2,3"], "--roi"),
    (["align", G1, G2, "--roi", "0,0,1,64"], "--roi"),
    (["align", G1, G2, "--init", "{missing}"], "missing.txt"),
    (["align", G1, G2, "--init", "{four_numbers}"], "four_numbers"),
    (["align", G1, G2, "--init", "{not_numeric}"], "not_numeric"),
    (["align", G1, G2, "--init", "{empty}"], "empty"),
    (["align", G1, G2, "--init", "{singular}"], "singular"),
    (["align", G1, G2, "--warp", "affine", "--init", "{zeros}"], "zeros"),
    (["align", G1, G2, "--warp", "rotation", "--fov", "60", "--init", "{pixel_matrix}"], "rotation matrix"),
    (["align", G1, G2, "--warp", "rotation", "--K", "{four_numbers}"], "--K"),
    (["align", G1, G2, "--warp", "rotation", "--K", "{bad_intrinsics}"], "--K"),
    (["align", G1, G2, "--warp", "rotation"], "--fov"),
    (["align", G1, G2, "--warp", "rotation", "--fov", "0"], "--fov"),
    (["align", G1, G2, "--warp", "rotation", "--fov", "180"], "--fov"),
    (["align", G1, G2, "--warp", "rotation", "--fov", "60", "--K", "{four_numbers}"], "--fov"),
    (["align", G1, G2, "--fov", "60"], "--fov"),
    (["align", G1, G2, "--iterations", "-1"], "--iterations"),
    (["align", G1, G2, "--iterations", "many"], "--iterations"),
    (["align", G1, G2, "--max-size", "3"], "--max-size"),
    (["align", G1, G2, "--levels", "0"], "--levels"),
    (["align", G1, G2, "--levels", "relu3_3"], "--levels"),
    (["align", G1, G2, "--pyramid", "vgg16", "--levels", "relu9_9"], "levels"),
    (["align", G1, G2, "--pyramid", "vgg16", "--weights", "nowhere.pt"], "--weights"),
    (["align", G1, G2, "--pyramid", "vgg16", "--normalize", "std"], "--normalize"),
    (["align", G1, G2, "--damping", "-1"], "--damping"),
    (["align", G1, G2, "--damping", "nan"], "--damping"),
    (["align", G1, G2, "--warp", "perspective"], "--warp"),
    (["align", G1, G2, "--pyramid", "vgg"], "--pyramid"),
    (["align", G1, G2, "--robust", "l1"], "--robust"),
    (["align", G1, G2, "--device", "tpu"], "--device"),
    (["align", G1, G2, "--json", "{missing}/out.json"], "missing.txt"),
    (["align", G1], "REFERENCE"),
    ([], "COMMAND"),
    (["frobnicate"], "frobnicate"),
]


@pytest.mark.parametrize(("argv", "word"), BAD_CASES, ids=[f"{i:02d}-{word}" for i, (_, word) in enumerate(BAD_CASES)])
def test_user_errors_are_one_line_and_exit_2(argv, word, bad_files, capsys):
    names = {name: str(path) for name, path in bad_files.items()}
    assert main([arg.format(**names) for arg in argv]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("kornia-lk: error: ")
    assert word in lines[0]
    assert captured.out == ""


def test_unavailable_cuda_is_a_user_error(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["align", str(GRAF1), str(GRAF2), "--device", "cuda"]) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and "cuda" in lines[0].lower()


# -- the installed program ----------------------------------------------------------------------------------------
def _run(command: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.run(command, capture_output=True, text=True, timeout=120, env=env, check=False)


def test_console_script_aligns_and_writes_json(tmp_path):
    script = Path(sys.executable).with_name("kornia-lk")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "kornia_lk"]
    out = tmp_path / "result.json"
    argv = ["align", str(LEUVEN1), str(LEUVEN1), "--warp", "translation", "--max-size", "64", "--levels", "2"]
    completed = _run([*command, *argv, "--json", str(out)])
    assert completed.returncode == 0, completed.stderr
    assert "converged: yes" in completed.stdout
    assert JSON_KEYS <= _read_json(out).keys()


def test_module_entry_point_reports_errors_without_traceback(tmp_path):
    completed = _run([sys.executable, "-m", "kornia_lk", "align", str(tmp_path / "absent.png"), str(GRAF2)])
    assert completed.returncode == 2
    lines = completed.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("kornia-lk: error: TEMPLATE: image file not found")
    assert "absent.png" in lines[0] and completed.stdout == ""


def test_torchvision_backbone_by_name(graf_init, tmp_path):
    """``--pyramid resnet18 --weights none``: a named torchvision backbone (random weights, nothing downloaded)
    aligns graf from the perturbed truth, and its weights cannot be given to an image pyramid."""
    init_path, initial_error = graf_init
    out = tmp_path / "result.json"
    argv = ["align", str(GRAF1), str(GRAF2), "--init", str(init_path), "--max-size", "160"]
    torch.manual_seed(0)
    assert main([*argv, "--pyramid", "resnet18", "--weights", "none", "--json", str(out)]) == 0
    report = _read_json(out)
    assert report["pyramid"]["levels"] == ["relu", "layer1", "layer2", "layer3", "layer4"]
    truth = load_matrix(GRAF_H)
    height, width = load_image(GRAF1).shape[-2:]
    error = corner_error(torch.tensor(report["matrix"], dtype=torch.float64)[None], truth, height, width)
    assert float(error) < initial_error
    assert main([*argv, "--pyramid", "gray", "--weights", "IMAGENET1K_V1"]) == 2
    assert main([*argv, "--pyramid", "resnet18", "--normalize", "std"]) == 2
