"""Training: warp errors and the loss against closed forms, what trains and what does not, a fit on the CPU with a
checkpoint that loads back exactly, batch-norm handling, and DDP over two CPU processes."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import lightning as L
import pytest
import torch
from torch import nn

from kornia_lk.geometry import corner_error
from kornia_lk.pyramids import PyramidLevel, VGG16Pyramid
from kornia_lk.training import (
    AlignmentLoss,
    AlignmentModule,
    SyntheticPairs,
    corner_distance,
    load_pyramid,
    read_metadata,
    rotation_angle,
    warp_errors,
)
from kornia_lk.training.trainable import freeze_parameters
from kornia_lk.training.warps import crop_intrinsics, random_rotation
from kornia_lk.warps import so3

ROOT = Path(__file__).resolve().parents[1]
TINY_LEVELS = ["relu1_2", "relu2_1"]


def rotation_matrix(axis_angle: list[float]) -> torch.Tensor:
    return so3.rotation_matrix(torch.tensor([axis_angle], dtype=torch.float64))[0]


# -- errors and loss ------------------------------------------------------------------------------------------------
class TestWarpErrors:
    def test_corner_distance_is_the_corner_error(self) -> None:
        generator = torch.Generator().manual_seed(0)
        noise = torch.randn(5, 3, 3, generator=generator, dtype=torch.float64)
        estimate = torch.eye(3, dtype=torch.float64) + 0.01 * noise
        truth = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
        torch.testing.assert_close(corner_distance(estimate, truth, 40, 60), corner_error(estimate, truth, 40, 60))

    def test_gradients_are_finite_at_zero_error(self) -> None:
        estimate = torch.eye(3, dtype=torch.float64)[None].requires_grad_()
        corner_distance(estimate, torch.eye(3, dtype=torch.float64)[None], 10, 10).sum().backward()
        assert torch.isfinite(estimate.grad).all()
        K = crop_intrinsics(32, 32, 60.0).double()
        rotation = (K @ torch.eye(3, dtype=torch.float64) @ torch.linalg.inv(K))[None].requires_grad_()
        rotation_angle(rotation, rotation.detach(), K).sum().backward()
        assert torch.isfinite(rotation.grad).all()

    @pytest.mark.parametrize("angle", [1e-3, 0.05, 0.3, 1.2])
    def test_rotation_angle_is_the_closed_form(self, angle: float) -> None:
        K = crop_intrinsics(48, 64, 70.0).double()
        axis = torch.tensor([0.3, -0.8, 0.52], dtype=torch.float64)
        axis = axis / axis.norm()
        R = rotation_matrix((angle * axis).tolist())
        base = rotation_matrix([0.1, 0.2, -0.05])
        estimate = 3.0 * K @ (R @ base) @ torch.linalg.inv(K)  # a scale does not change the rotation
        truth = K @ base @ torch.linalg.inv(K)
        got = rotation_angle(estimate[None], truth[None], K)
        torch.testing.assert_close(got, torch.tensor([angle], dtype=torch.float64), atol=1e-6, rtol=1e-6)

    def test_gradcheck(self) -> None:
        generator = torch.Generator().manual_seed(1)
        noise = torch.randn(2, 3, 3, generator=generator, dtype=torch.float64)
        estimate = torch.eye(3, dtype=torch.float64) + 0.05 * noise
        truth = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
        assert torch.autograd.gradcheck(lambda m: corner_distance(m, truth, 20, 30), estimate.requires_grad_())
        K = crop_intrinsics(20, 30, 60.0).double()
        rotations = torch.stack([rotation_matrix([0.1, 0.0, 0.2]), rotation_matrix([-0.2, 0.1, 0.0])])
        pixel = (K @ rotations @ torch.linalg.inv(K)).requires_grad_()
        assert torch.autograd.gradcheck(lambda m: rotation_angle(m, K.expand(2, 3, 3), K), pixel)

    def test_per_level_shapes(self) -> None:
        estimates = torch.eye(3).expand(4, 2, 3, 3).clone()
        estimates[1, :, 0, 2] = 2.0
        errors = warp_errors(estimates, torch.eye(3).expand(2, 3, 3), 10, 10)
        assert errors.shape == (4, 2)
        torch.testing.assert_close(errors[1], torch.full((2,), 2.0))


class TestAlignmentLoss:
    def test_clamped_samples_do_not_dominate(self) -> None:
        loss = AlignmentLoss(clamp=10.0, gate=float("inf"))
        errors = torch.tensor([[0.5, 1000.0]], requires_grad=True)
        terms = loss(errors)
        terms.total.backward()
        assert terms.total.item() < 10.0
        assert errors.grad[0, 1].abs() < 1e-6 < errors.grad[0, 0]

    def test_coarse_failures_gate_fine_levels(self) -> None:
        terms = AlignmentLoss(clamp=10.0, gate=4.0)(torch.tensor([[0.1, 0.2], [1.0, 9.0]]))
        assert terms.counted.tolist() == [[True, False], [True, True]]
        torch.testing.assert_close(terms.per_level[0], 10.0 * torch.tanh(torch.tensor(0.01)))

    def test_non_finite_errors_count_as_the_clamp(self) -> None:
        terms = AlignmentLoss(clamp=2.0, gate=1.0)(torch.tensor([[float("nan")]]))
        assert terms.total.item() == pytest.approx(2.0)

    @pytest.mark.parametrize("name", ["clamp", "gate"])
    def test_bad_settings(self, name: str) -> None:
        with pytest.raises(ValueError, match=name):
            AlignmentLoss(**{name: -1.0})


# -- what trains -----------------------------------------------------------------------------------------------------
class TestTrainable:
    def test_the_first_vgg_block_is_frozen_by_default(self) -> None:
        module = AlignmentModule(levels=TINY_LEVELS, weights=None)
        frozen = {name for name, p in module.pyramid.named_parameters() if not p.requires_grad}
        assert frozen == {"convs.conv1_1.weight", "convs.conv1_1.bias", "convs.conv1_2.weight", "convs.conv1_2.bias"}
        assert module.trainable_names == ["convs.conv2_1.weight", "convs.conv2_1.bias"]
        parameters = module.configure_optimizers().param_groups[0]["params"]
        assert len(parameters) == 2 and isinstance(module.configure_optimizers(), torch.optim.AdamW)

    def test_bad_freeze_entries(self) -> None:
        with pytest.raises(ValueError, match="matches no parameter"):
            AlignmentModule(levels=TINY_LEVELS, weights=None, freeze=["convs.conv9"])
        with pytest.raises(ValueError, match="nothing to train"):
            AlignmentModule(levels=TINY_LEVELS, weights=None, freeze=["convs."])
        with pytest.raises(ValueError, match="list of parameter-name prefixes"):
            freeze_parameters(nn.Linear(2, 2), "weight")

    @pytest.mark.parametrize(
        ("argument", "value", "match"),
        [("warp", "perspective", "warp must be"), ("pyramid", "rgb", "pyramid must be"), ("lr", 0.0, "lr must")],
    )
    def test_bad_arguments(self, argument: str, value: object, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            AlignmentModule(levels=TINY_LEVELS, weights=None, **{argument: value})


# -- a user pyramid with batch-norm ----------------------------------------------------------------------------------
class NormedPyramid(nn.Module):
    """Two levels with a batch-norm layer, counting its forward calls."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8), nn.ReLU())
        self.down = nn.Conv2d(8, 8, 3, stride=2, padding=1)
        self.calls = 0

    def forward(self, images: torch.Tensor) -> list[PyramidLevel]:
        self.calls += 1
        fine = self.stem(images)
        return [PyramidLevel(fine, name="fine"), PyramidLevel(self.down(fine).relu(), 2.0, 0.5, name="coarse")]


def rotation_batch(count: int, size: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    """Smooth random images and the same images under small known rotations (``K R K^-1``)."""
    generator = torch.Generator().manual_seed(seed)
    base = torch.rand(count, 3, size // 4, size // 4, generator=generator)
    images = torch.nn.functional.interpolate(base, size=(size, size), mode="bicubic", align_corners=False).clamp(0, 1)
    K = crop_intrinsics(size, size, 60.0)
    matrices = torch.stack([random_rotation(K.double(), 0.02, generator).float() for _ in range(count)])
    grid = torch.linalg.inv(matrices)  # reference pixel -> template pixel
    from kornia.geometry.transform import warp_perspective

    references = warp_perspective(images, torch.linalg.inv(grid), (size, size), align_corners=True)
    return {"template": images, "reference": references, "matrix": matrices, "K": K.expand(count, 3, 3)}


class TestBatchNorm:
    def test_one_forward_for_both_sides_and_frozen_statistics(self) -> None:
        pyramid = NormedPyramid()
        module = AlignmentModule(pyramid=pyramid, warp="rotation", iterations=2).train()
        assert not pyramid.stem[1].training and pyramid.down.training  # batch-norm in eval mode while training
        before = pyramid.stem[1].running_mean.clone()
        terms, errors = module.step(rotation_batch(2))
        terms.total.backward()
        assert pyramid.calls == 1 and errors.shape == (2, 2)
        torch.testing.assert_close(pyramid.stem[1].running_mean, before)
        assert pyramid.stem[1].weight.grad is not None

    def test_train_mode_updates_statistics(self) -> None:
        pyramid = NormedPyramid()
        module = AlignmentModule(pyramid=pyramid, warp="rotation", iterations=2, batchnorm="train").train()
        before = pyramid.stem[1].running_mean.clone()
        module.step(rotation_batch(2))
        assert not torch.equal(pyramid.stem[1].running_mean, before)


# -- fit, checkpoint, reload -----------------------------------------------------------------------------------------
def tiny_data(seed: int = 0) -> L.LightningDataModule:
    from kornia_lk.training import AlignmentDataModule

    return AlignmentDataModule(
        train_images=[str(ROOT / "data" / "graf1.jpg"), str(ROOT / "data" / "leuven1.jpg")],
        val_images=[str(ROOT / "data" / "graf2.jpg")],
        size=(32, 32),
        warp="rotation",
        magnitude=(0.0, 0.03),
        pairs_per_image=2,
        batch_size=2,
        seed=seed,
    )


def tiny_trainer(root: Path, **kwargs) -> L.Trainer:
    options = dict(
        default_root_dir=str(root),
        accelerator="cpu",
        devices=1,
        max_steps=2,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    return L.Trainer(**{**options, **kwargs})


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> tuple[AlignmentModule, Path, dict]:
    """A 2-step fit of a small VGG-16 pyramid (random weights, fp32) with gradients recorded."""
    root = tmp_path_factory.mktemp("fit")
    L.seed_everything(0)
    module = AlignmentModule(levels=TINY_LEVELS, weights=None, warp="rotation", iterations=2, precision="fp32")
    initial = {name: p.detach().clone() for name, p in module.pyramid.named_parameters()}
    gradients: dict[str, bool] = {}

    class RecordGradients(L.Callback):
        def on_after_backward(self, trainer: L.Trainer, pl_module: AlignmentModule) -> None:
            for name, parameter in pl_module.pyramid.named_parameters():
                seen = parameter.grad is not None and bool(parameter.grad.abs().sum() > 0)
                gradients[name] = gradients.get(name, False) or seen

    trainer = tiny_trainer(root, callbacks=[RecordGradients()], enable_checkpointing=False)
    trainer.fit(module, datamodule=tiny_data())
    path = root / "fitted.ckpt"
    trainer.save_checkpoint(path)
    return module, path, {"gradients": gradients, "initial": initial, "metrics": dict(trainer.callback_metrics)}


class TestFit:
    def test_loss_finite_and_gradients_reach_only_trainable_layers(self, fitted) -> None:
        module, _, record = fitted
        assert math.isfinite(float(record["metrics"]["train/loss"]))
        assert record["gradients"]["convs.conv2_1.weight"] and not record["gradients"]["convs.conv1_1.weight"]
        current = dict(module.pyramid.named_parameters())
        assert torch.equal(current["convs.conv1_2.weight"], record["initial"]["convs.conv1_2.weight"])
        assert not torch.equal(current["convs.conv2_1.weight"], record["initial"]["convs.conv2_1.weight"])
        assert {"val/success", "val/median_radians", "val/median_radians_relu1_2"} <= set(record["metrics"])

    def test_checkpoint_reproduces_the_features(self, fitted) -> None:
        module, path, _ = fitted
        images = torch.rand(1, 3, 32, 32)
        expected = [level.features for level in module.pyramid.eval()(images)]
        meta = read_metadata(path)
        assert meta["pyramid"] == "vgg16" and meta["levels"] == TINY_LEVELS and meta["preprocessing"] == "imagenet"
        reloaded = AlignmentModule.load_from_checkpoint(path).pyramid.eval()
        direct = VGG16Pyramid(weights=str(path), levels=TINY_LEVELS, precision="fp32")
        for pyramid in (reloaded, direct):
            for want, got in zip(expected, pyramid(images), strict=True):
                assert torch.equal(want, got.features)

    def test_load_pyramid_of_a_user_module(self, tmp_path: Path) -> None:
        pyramid = NormedPyramid()
        module = AlignmentModule(pyramid=pyramid, warp="rotation", iterations=1)
        trainer = tiny_trainer(tmp_path, max_steps=1, enable_checkpointing=False, limit_val_batches=0)
        trainer.fit(module, datamodule=tiny_data())
        trainer.save_checkpoint(tmp_path / "user.ckpt")
        images = torch.rand(1, 3, 32, 32)
        want = pyramid.eval()(images)[1].features
        loaded = load_pyramid(tmp_path / "user.ckpt", pyramid=NormedPyramid())
        assert not loaded.training and torch.equal(loaded(images)[1].features, want)
        with pytest.raises(ValueError, match="pass the module as pyramid="):
            load_pyramid(tmp_path / "user.ckpt")

    def test_validation_success_is_measured(self, tmp_path: Path) -> None:
        """Pretrained-free sanity: on identical frames every sample succeeds, so val/success is 1."""
        images = [torch.rand(3, 24, 24).repeat_interleave(2, 1).repeat_interleave(2, 2) for _ in range(2)]
        dataset = SyntheticPairs(images, size=(32, 32), warp="rotation", magnitude=(0.0, 0.0), photometric=None)
        module = AlignmentModule(levels=TINY_LEVELS, weights=None, warp="rotation", iterations=2, precision="fp32")
        trainer = tiny_trainer(tmp_path)
        trainer.validate(module, torch.utils.data.DataLoader(dataset, batch_size=4), verbose=False)
        assert float(trainer.callback_metrics["val/success"]) == 1.0


# -- DDP -------------------------------------------------------------------------------------------------------------
DDP_SCRIPT = """
import sys
import lightning as L
import torch
import torch.distributed as dist
from kornia_lk.training import AlignmentDataModule, AlignmentModule

root, data = sys.argv[1], sys.argv[2]
torch.set_num_threads(1)
L.seed_everything(0)
module = AlignmentModule(levels=["relu1_2", "relu2_1"], weights=None, warp="rotation", iterations=1, precision="fp32")
datamodule = AlignmentDataModule(
    train_images=[f"{data}/graf1.jpg", f"{data}/leuven1.jpg"], val_images=[f"{data}/graf2.jpg"], size=(32, 32),
    warp="rotation", magnitude=(0.0, 0.03), pairs_per_image=2, batch_size=1,
)
trainer = L.Trainer(
    accelerator="cpu", devices=2, strategy="ddp", max_epochs=1, default_root_dir=root, logger=False,
    enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
)
trainer.fit(module, datamodule=datamodule)
if trainer.is_global_zero:
    print("world", trainer.world_size, "backend", dist.get_backend() if dist.is_initialized() else "none",
          "steps", trainer.global_step, "success", float(trainer.callback_metrics["val/success"]))
"""


@pytest.mark.slow
def test_ddp_on_two_cpu_processes(tmp_path: Path) -> None:
    script = tmp_path / "ddp_fit.py"
    script.write_text(textwrap.dedent(DDP_SCRIPT))
    environment = {**os.environ, "PYTHONWARNINGS": "ignore"}
    environment.pop("LOCAL_RANK", None)
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "run"), str(ROOT / "data")],
        capture_output=True,
        text=True,
        timeout=300,
        env=environment,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    line = next(line for line in done.stdout.splitlines() if line.startswith("world"))
    words = line.split()
    assert words[1] == "2" and words[3] == "gloo"
    assert int(words[5]) == 2  # 4 pairs, batch 1, split over 2 processes: 2 steps each
    assert 0.0 <= float(words[7]) <= 1.0
