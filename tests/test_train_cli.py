"""``kornia-lk train`` (LightningCLI): the configuration, one-line errors, refusals, a tiny fit whose checkpoint the
other commands load with ``--weights``, and the example configuration."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from kornia_lk.cli import main
from kornia_lk.training import read_metadata

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
EXAMPLE = ROOT / "examples" / "train_vgg16.yaml"


def tiny(root: Path) -> list[str]:
    """A 2-step fit of a randomly initialised two-level VGG-16 on the bundled images at 32 x 32."""
    return [
        "--model.levels=[relu1_2, relu2_1]",
        "--model.weights=null",
        "--model.warp=rotation",
        "--model.iterations=2",
        "--model.precision=fp32",
        f"--data.train_images=[{DATA / 'graf1.jpg'}, {DATA / 'leuven1.jpg'}]",
        f"--data.val_images=[{DATA / 'graf2.jpg'}]",
        "--data.size=[32, 32]",
        "--data.warp=rotation",
        "--data.magnitude=[0.0, 0.03]",
        "--data.pairs_per_image=2",
        "--data.batch_size=2",
        "--trainer.max_steps=2",
        "--trainer.log_every_n_steps=1",
        "--trainer.enable_progress_bar=false",
        "--trainer.enable_model_summary=false",
        f"--trainer.default_root_dir={root}",
    ]


def one_line_error(argv: list[str], capsys) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kornia-lk: error: "), lines
    return lines[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train") / "run"
    assert main(["train", *tiny(root)]) == 0
    return root


def test_print_config(capsys) -> None:
    assert main(["train", "--print_config"]) == 0
    config = yaml.safe_load(capsys.readouterr().out)
    assert config["model"]["levels"] == ["relu2_2", "relu3_3"] and config["model"]["warp"] == "homography"
    assert config["trainer"]["default_root_dir"] == "out/train"
    assert "train_timelapse" in config["data"]


def test_example_config_parses(capsys) -> None:
    assert main(["train", "fit", "--config", str(EXAMPLE), "--print_config"]) == 0
    config = yaml.safe_load(capsys.readouterr().out)
    assert config["model"]["warp"] == config["data"]["warp"] == "rotation"
    assert config["trainer"]["max_time"] == "00:00:18:00"
    held_out = {"courbevoie", "leuven", "bikes", "v_churchill"}
    folders = [*config["data"]["train_images"], *config["data"]["train_timelapse"], *config["data"]["val_timelapse"]]
    assert not any(Path(folder).name in held_out for folder in folders)


@pytest.mark.parametrize(
    ("option", "match"),
    [
        ("--model.lr=abc", "model.lr"),
        ("--model.warp=perspective", "warp must be one of"),
        ("--data.batch_size=0", "batch_size"),
        ("--model.unknown=1", "unknown"),
    ],
)
def test_bad_values_are_one_line(option: str, match: str, tmp_path: Path, capsys) -> None:
    line = one_line_error(["train", *tiny(tmp_path / "run"), option], capsys)
    assert match in line
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_a_missing_folder_is_one_line(tmp_path: Path, capsys) -> None:
    line = one_line_error(["train", *tiny(tmp_path / "run"), f"--data.val_images=[{tmp_path / 'absent'}]"], capsys)
    assert "absent" in line


def test_fit_writes_checkpoints_and_metrics(run: Path) -> None:
    assert (run / "checkpoints" / "best.ckpt").is_file() and (run / "checkpoints" / "last.ckpt").is_file()
    assert (run / "config.yaml").is_file()
    header = (run / "metrics.csv").read_text().splitlines()[0]
    assert "val/success" in header and "train/loss" in header
    assert read_metadata(run / "checkpoints" / "best.ckpt")["levels"] == ["relu1_2", "relu2_1"]


def test_a_second_fit_into_the_same_folder_is_refused(run: Path, capsys) -> None:
    before = (run / "checkpoints" / "best.ckpt").stat().st_mtime_ns
    line = one_line_error(["train", *tiny(run)], capsys)
    assert "already holds a run" in line and "--ckpt_path" in line
    assert (run / "checkpoints" / "best.ckpt").stat().st_mtime_ns == before


def test_validate_a_checkpoint_keeps_the_fit_metrics(run: Path) -> None:
    checkpoint = run / "checkpoints" / "best.ckpt"
    fit_metrics = (run / "metrics.csv").read_text()
    assert main(["train", "validate", *tiny(run), f"--ckpt_path={checkpoint}"]) == 0
    assert (run / "metrics.csv").read_text() == fit_metrics
    assert "val/success" in (run / "validate" / "metrics.csv").read_text()


def test_align_with_the_fine_tuned_weights(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    argv = [
        "align",
        str(DATA / "graf1.jpg"),
        str(DATA / "graf2.jpg"),
        "--pyramid",
        "vgg16",
        "--levels",
        "relu1_2,relu2_1",
        "--weights",
        str(run / "checkpoints" / "best.ckpt"),
        "--max-size",
        "64",
        "--iterations",
        "3",
        "--json",
        str(out),
    ]
    assert main(argv) == 0
    assert json.loads(out.read_text())["matrix"]
