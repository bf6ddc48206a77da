"""VGG-16 weights from a Lightning checkpoint (``.ckpt``): the convolutions it holds, the ones it lacks from its
base weights, its preprocessing, its errors; ``--weights FILE.ckpt`` on the command line; the pyramids the command
line builds in eval mode; and the warning for batch-norm or dropout in training mode at inference."""

from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path

import pytest
import torch
from torchvision.models import resnet18

from kornia_lk import LucasKanade, align
from kornia_lk import weights as kw
from kornia_lk.checkpoint_weights import VGG16Checkpoint, is_checkpoint
from kornia_lk.checks import training_mode_layers
from kornia_lk.cli import main
from kornia_lk.cli.features import make_pyramid as cli_pyramid
from kornia_lk.evaluation import study_pyramids
from kornia_lk.pyramids import TorchvisionPyramid, VGG16Pyramid

DATA = Path(__file__).resolve().parents[1] / "data"
GRAF1 = str(DATA / "graf1.jpg")
UP_TO_RELU3_3 = ["relu1_1", "relu1_2", "relu2_1", "relu2_2", "relu3_1", "relu3_2", "relu3_3"]
METADATA = {
    "format": 1,
    "pyramid": "vgg16",
    "weights": "hed",
    "preprocessing": "caffe",
    "levels": ["relu2_2", "relu3_3"],
    "normalize": None,
}


def _trained(seed: int = 0) -> VGG16Pyramid:
    """A pyramid up to relu3_3, random weights perturbed as a fine-tuning would, fed as a hed model is (caffe)."""
    torch.manual_seed(seed)
    pyramid = VGG16Pyramid(levels=UP_TO_RELU3_3, weights=None, preprocessing="caffe", precision="fp32")
    with torch.no_grad():
        for parameter in pyramid.parameters():
            parameter.add_(0.01 * torch.randn_like(parameter))
    return pyramid


def _write_checkpoint(path: Path, pyramid: torch.nn.Module, metadata: dict | None = METADATA, **extra) -> Path:
    """A checkpoint as Lightning writes one: the module's tensors under ``pyramid.``, loop and optimizer state."""
    checkpoint = {
        "epoch": 3,
        "global_step": 120,
        "pytorch-lightning_version": "2.6.6",
        "state_dict": {f"pyramid.{key}": value for key, value in pyramid.state_dict().items()},
        "loops": {"fit_loop": {"epoch_progress": {"total": {"completed": 3}}}},
        "optimizer_states": [{"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]}],
        "lr_schedulers": [],
        "hyper_parameters": {"pyramid": "vgg16", "weights": "hed", "lr": 1e-4},
        **extra,
    }
    if metadata is not None:
        checkpoint["kornia_lk"] = metadata
    torch.save(checkpoint, path)
    return path


@pytest.fixture(scope="module")
def trained() -> VGG16Pyramid:
    return _trained()


@pytest.fixture
def ckpt(tmp_path: Path, trained: VGG16Pyramid) -> Path:
    return _write_checkpoint(tmp_path / "best.ckpt", trained)


# -- kornia_lk.weights ----------------------------------------------------------------------------------------------
def test_load_state_dict_file_takes_the_checkpoints_state_dict(ckpt: Path, trained: VGG16Pyramid) -> None:
    state = kw.load_state_dict_file(ckpt)
    assert set(state) == {f"pyramid.{key}" for key in trained.state_dict()}
    assert is_checkpoint(ckpt) and is_checkpoint(str(ckpt)) and not is_checkpoint("weights.pt")
    assert not is_checkpoint("hed") and not is_checkpoint(None)


@pytest.mark.parametrize("prefix", ["", "convs.", "pyramid.convs.", "model.pyramid.convs.", "module.lk.convs."])
def test_to_features_layout_takes_any_module_prefix_before_convs(prefix: str) -> None:
    state = {f"{prefix}conv2_1.weight": torch.ones(128, 64, 3, 3), f"{prefix}conv2_1.bias": torch.ones(128)}
    state[f"{prefix}conv2_1.running_mean"] = torch.zeros(128)  # not a convolution's tensor: ignored
    assert sorted(kw.to_features_layout(state)) == ["5.bias", "5.weight"]


def test_to_features_layout_keeps_the_torchvision_layouts() -> None:
    state = {"features.0.weight": torch.ones(1), "module.features.2.bias": torch.ones(1), "classifier.0.weight": 0}
    assert sorted(kw.to_features_layout(state)) == ["0.weight", "2.bias"]
    assert sorted(kw.to_features_layout({"28.bias": torch.ones(1), "3.weight": torch.ones(1)})) == ["28.bias"]


def test_to_features_layout_refuses_two_models_in_one_state_dict() -> None:
    state = {"student.convs.conv1_1.weight": torch.ones(1), "teacher.convs.conv1_1.weight": torch.ones(1)}
    with pytest.raises(ValueError, match=r"student\.convs\.conv1_1\.weight.*teacher\.convs\.conv1_1\.weight"):
        kw.to_features_layout(state)


# -- VGG16Pyramid(weights="....ckpt") ------------------------------------------------------------------------------
def test_a_checkpoint_reproduces_the_trained_pyramid_exactly(ckpt: Path, trained: VGG16Pyramid) -> None:
    loaded = VGG16Pyramid(levels=UP_TO_RELU3_3, weights=ckpt, precision="fp32")
    images = torch.rand(2, 3, 32, 40, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ours, theirs = loaded(images), trained(images)
    assert [level.name for level in ours] == UP_TO_RELU3_3
    for mine, reference in zip(ours, theirs, strict=True):
        assert torch.equal(mine.features, reference.features), mine.name
    assert loaded.preprocessing == "caffe" == trained.preprocessing  # the metadata's, not "imagenet"
    assert loaded.weights_name == str(ckpt) and f"weights={str(ckpt)!r}" in repr(loaded)


def test_the_convolutions_a_checkpoint_lacks_come_from_its_base_weights(ckpt: Path, trained: VGG16Pyramid) -> None:
    loaded = VGG16Pyramid(weights=str(ckpt))  # all 13 levels: conv4_1 ... conv5_3 are not in the checkpoint
    hed = VGG16Pyramid(weights="hed")
    for name in ("conv4_1", "conv4_3", "conv5_3"):
        assert torch.equal(loaded.convs[name].weight, hed.convs[name].weight), name
        assert torch.equal(loaded.convs[name].bias, hed.convs[name].bias), name
    for name in ("conv1_1", "conv3_3"):
        assert torch.equal(loaded.convs[name].weight, trained.convs[name].weight), name
        assert not torch.equal(loaded.convs[name].weight, hed.convs[name].weight), name


def test_preprocessing_from_the_metadata_else_imagenet(tmp_path: Path, trained: VGG16Pyramid) -> None:
    levels = ["relu2_2"]
    imagenet = _write_checkpoint(tmp_path / "imagenet.ckpt", trained, {**METADATA, "preprocessing": "imagenet"})
    assert VGG16Pyramid(levels=levels, weights=imagenet).preprocessing == "imagenet"
    assert VGG16Pyramid(levels=levels, weights=imagenet, preprocessing="caffe").preprocessing == "caffe"  # given
    bare = _write_checkpoint(tmp_path / "bare.ckpt", trained, metadata=None)
    assert VGG16Pyramid(levels=levels, weights=bare).preprocessing == "imagenet"
    unsaid = _write_checkpoint(tmp_path / "unsaid.ckpt", trained, {"weights": "hed"})
    assert VGG16Checkpoint.read(unsaid).preprocessing == "caffe"  # what the hed base was trained with


def test_levels_within_the_checkpoint_need_no_base_weights(tmp_path: Path, trained: VGG16Pyramid) -> None:
    path = _write_checkpoint(tmp_path / "scratch.ckpt", trained, {**METADATA, "weights": None})
    assert VGG16Pyramid(levels=["relu3_3"], weights=path).convs.conv3_3.weight.shape == (256, 256, 3, 3)
    with pytest.raises(ValueError, match="conv4_1") as error:
        VGG16Pyramid(levels=["relu4_1"], weights=path)
    assert "scratch.ckpt" in str(error.value)
    unknown = _write_checkpoint(tmp_path / "unknown.ckpt", trained, {**METADATA, "weights": "nowhere.pt"})
    with pytest.raises(ValueError, match=r"conv4_1.*nowhere\.pt"):
        VGG16Pyramid(levels=["relu4_1"], weights=unknown)


def test_a_base_weights_file_fills_the_missing_convolutions(tmp_path: Path, trained: VGG16Pyramid) -> None:
    base = VGG16Pyramid(levels=["relu4_1"], weights=None)
    torch.save(base.state_dict(), tmp_path / "base.pt")
    path = _write_checkpoint(tmp_path / "tuned.ckpt", trained, {**METADATA, "weights": str(tmp_path / "base.pt")})
    loaded = VGG16Pyramid(levels=["relu4_1"], weights=path)
    assert torch.equal(loaded.convs.conv4_1.weight, base.convs.conv4_1.weight)
    assert torch.equal(loaded.convs.conv3_3.weight, trained.convs.conv3_3.weight)


def test_a_checkpoint_without_convolutions_is_named(tmp_path: Path) -> None:
    path = _write_checkpoint(tmp_path / "other.ckpt", torch.nn.Linear(2, 3))
    with pytest.raises(ValueError, match="holds no VGG-16 convolutions") as error:
        VGG16Pyramid(levels=["relu1_1"], weights=path)
    assert "other.ckpt" in str(error.value)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ({"state_dict": {"pyramid.convs.conv1_1.weight": torch.zeros(64, 3, 3, 3)}}, "conv1_1.bias"),
        ({"epoch": 1}, "no|'state_dict'"),
        ([1, 2], "'state_dict'"),
        ({"state_dict": {}, "hyper_parameters": argparse.Namespace(lr=1.0)}, r"argparse\.Namespace.*weights_only"),
        ({"state_dict": {"convs.conv1_1.weight": torch.zeros(1)}, "kornia_lk": {"pyramid": "resnet18"}}, "resnet18"),
        ({"state_dict": {}, "kornia_lk": {"preprocessing": "bgr"}}, "preprocessing"),
        ({"state_dict": {}, "kornia_lk": ["vgg16"]}, "metadata"),
    ],
    ids=["weight-without-bias", "no-state-dict", "not-a-dict", "pickled-object", "other-pyramid", "bad-prep", "meta"],
)
def test_checkpoints_that_are_not_vgg16_weights(tmp_path: Path, content: object, match: str) -> None:
    path = tmp_path / "run.ckpt"
    torch.save(content, path)
    with pytest.raises(ValueError, match=match) as error:
        VGG16Pyramid(levels=["relu1_1"], weights=path)
    assert "run.ckpt" in str(error.value) and "weights_only=False" not in str(error.value)


def test_a_checkpoint_that_skips_a_convolution(tmp_path: Path, trained: VGG16Pyramid) -> None:
    state = {key: value for key, value in trained.state_dict().items() if not key.startswith("convs.conv2_1.")}
    torch.save({"state_dict": state, "kornia_lk": METADATA}, tmp_path / "gap.ckpt")
    with pytest.raises(ValueError, match="lacks conv2_1 but holds the deeper conv2_2"):
        VGG16Pyramid(levels=["relu3_3"], weights=tmp_path / "gap.ckpt")


def test_garbage_and_missing_checkpoint_files(tmp_path: Path) -> None:
    path = tmp_path / "garbage.ckpt"
    path.write_bytes(os.urandom(300))
    with pytest.raises(ValueError, match=r"garbage\.ckpt.*Lightning checkpoint"):
        kw.load_state_dict_file(path)
    with pytest.raises(ValueError, match=r"missing\.ckpt.*not found"):
        VGG16Pyramid(weights=tmp_path / "missing.ckpt")


# -- the command line -----------------------------------------------------------------------------------------------
def test_align_with_a_checkpoint_on_the_command_line(tmp_path: Path, capsys) -> None:
    hed = VGG16Pyramid(levels=["relu3_3"], weights="hed")
    path = _write_checkpoint(tmp_path / "tuned.ckpt", hed)
    out = tmp_path / "result.json"
    argv = ["align", GRAF1, GRAF1, "--pyramid", "vgg16", "--weights", str(path), "--levels", "relu2_2,relu3_3"]
    assert main([*argv, "--warp", "translation", "--max-size", "64", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["converged"] and torch.allclose(torch.tensor(report["matrix"]), torch.eye(3), atol=0.05)
    capsys.readouterr()
    assert main(["align", GRAF1, GRAF1, "--pyramid", "vgg16", "--weights", str(tmp_path / "nowhere.ckpt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere.ckpt" in err[0] and "Lightning checkpoint" in err[0]


@pytest.mark.parametrize("command", ["align", "basin", "mosaic", "select"])
def test_weights_help_names_checkpoints(command: str, capsys) -> None:
    assert main([command, "--help"]) == 0
    assert "Lightning checkpoint" in " ".join(capsys.readouterr().out.split())


def test_the_command_line_builds_pyramids_in_eval_mode() -> None:
    options = {"levels": "relu1_2", "normalize": None, "precision": None}
    assert not cli_pyramid(argparse.Namespace(pyramid="vgg16", weights="none", **options)).training
    for name in ("rgb", "sift"):
        assert not cli_pyramid(argparse.Namespace(pyramid=name, **{**options, "levels": "3", "weights": None})).training
    pyramids = study_pyramids(["rgb", "vgg16"], weights=None, crop=2)
    assert not any(module.training for pyramid in pyramids.values() for module in pyramid.modules())


# -- batch-norm / dropout in training mode at inference ----------------------------------------------------------
@pytest.fixture(scope="module")
def resnet_pyramid() -> TorchvisionPyramid:
    torch.manual_seed(0)
    return TorchvisionPyramid(resnet18(), ["layer1", "layer2"])


class _DropoutPyramid(torch.nn.Module):
    """One level: a convolution followed by dropout."""

    def __init__(self) -> None:
        super().__init__()
        self.body = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3, padding=1), torch.nn.Dropout2d(0.1))

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        return [self.body(images)]


def _warnings(function) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        function()
    return [str(w.message) for w in caught if "training mode" in str(w.message)]


def test_align_warns_for_batch_norm_in_training_mode(resnet_pyramid: TorchvisionPyramid) -> None:
    image = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    resnet_pyramid.train()
    assert training_mode_layers(resnet_pyramid)[0] == "extractor.bn1"
    with pytest.warns(UserWarning, match=r"batch-norm/dropout.*training mode.*pyramid\.eval\(\)") as record:
        align(image, image, warp="translation", pyramid=resnet_pyramid, iterations=2)
    assert [Path(w.filename).name for w in record if "training mode" in str(w.message)] == [Path(__file__).name]
    assert len(_warnings(lambda: align(image, image, warp="translation", pyramid=resnet_pyramid))) == 1  # once
    resnet_pyramid.eval()
    assert training_mode_layers(resnet_pyramid) == []
    assert _warnings(lambda: align(image, image, warp="translation", pyramid=resnet_pyramid, iterations=2)) == []


def test_lucas_kanade_warns_only_without_a_graph(resnet_pyramid: TorchvisionPyramid) -> None:
    image = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    lk = LucasKanade("translation", pyramid=resnet_pyramid, iterations=2).train()
    assert _warnings(lambda: lk(image, image)) == []  # training: a graph through the pyramid, batch-norm intended
    with torch.no_grad():
        assert len(_warnings(lambda: lk(image, image))) == 1
    dropout = _DropoutPyramid()
    assert len(_warnings(lambda: align(image, image, warp="translation", pyramid=dropout, iterations=2))) == 1
    lk.eval()
    assert _warnings(lambda: lk(image, image)) == []


def test_no_warning_for_vgg16_and_image_pyramids() -> None:
    image = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(4))
    vgg = VGG16Pyramid(levels=["relu1_2"], weights=None)
    assert vgg.training and training_mode_layers(vgg) == []
    for pyramid in (vgg, "rgb", "gray"):
        assert _warnings(lambda p=pyramid: align(image, image, warp="translation", pyramid=p, iterations=2)) == []
