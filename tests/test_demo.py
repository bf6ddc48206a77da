"""The demo script on a reduced setting: it runs end to end and writes a complete report and the figure."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[1] / "examples" / "demo_align.py"


@pytest.fixture(scope="module")
def demo():
    spec = importlib.util.spec_from_file_location("demo_align", DEMO)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


RESULT_KEYS = {
    "initial_error",
    "final_error",
    "error_unit",
    "converged",
    "levels",
    "error_per_level",
    "iterations",
    "status",
    "seconds",
    "feature_seconds",
    "align_seconds",
    "matrix",
}


def test_demo_reduced_run(demo, tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["--out", str(out), "--pyramids", "rgb", "--rotation-pyramids", "rgb,vgg16", "--max-size", "96"]
    argv += ["--vgg-levels", "relu1_2,relu2_2", "--vgg-weights", "none"]
    assert demo.main(argv) == 0
    assert str(out.resolve()) in capsys.readouterr().out
    assert (out / "demo.png").stat().st_size > 0
    report = json.loads((out / "report.json").read_text())
    assert set(report) == {"settings", "pairs"}
    assert set(report["pairs"]) == {"graf", "leuven", "courbevoie"}
    webcam = report["pairs"]["courbevoie"]
    assert webcam["warp"] == "rotation" and webcam["fov_degrees"] == 60.0
    assert webcam["initial_error"] == pytest.approx(0.1, rel=1e-6)
    assert set(webcam["pyramids"]) == {"rgb", "vgg16"}
    assert webcam["pyramids"]["vgg16"]["levels"] == ["relu2_2", "relu1_2"]
    for name, entry in report["pairs"].items():
        expected_unit = "rad" if name == "courbevoie" else "px"
        assert entry["error_unit"] == expected_unit
        for result in entry["pyramids"].values():
            assert RESULT_KEYS <= set(result)
            assert len(result["levels"]) == len(result["error_per_level"])  # the levels that ran
            assert len(result["status"]) == len(result["iterations"]) >= len(result["levels"])  # every level
            ran = [n for n in result["iterations"] if n > 0]
            assert len(ran) <= len(result["levels"])
            assert result["final_error"] == result["error_per_level"][-1]
            assert result["seconds"] >= 0
            assert len(result["matrix"]) == 3


def test_demo_rejects_unknown_pyramid(demo):
    with pytest.raises(SystemExit):
        demo.main(["--pyramids", "nope"])


def test_demo_max_size_option(demo):
    assert demo._max_size("96") == 96
    assert demo._max_size("64x80") == (64, 80)
    for bad in ("4", "64x4", "x", "big"):
        with pytest.raises(argparse.ArgumentTypeError):
            demo._max_size(bad)
