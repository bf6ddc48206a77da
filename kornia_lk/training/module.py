"""The Lightning module that fine-tunes a feature pyramid through unrolled Lucas-Kanade."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn

from kornia_lk.checkpoint_weights import METADATA_KEY
from kornia_lk.lk import LucasKanade
from kornia_lk.pyramids import VGG16_LEVEL_NAMES, PyramidLevel, VGG16Pyramid, level_names, pyramid_levels
from kornia_lk.stepwise import align_each_level
from kornia_lk.training.checkpoints import checkpoint_metadata
from kornia_lk.training.loss import AlignmentLoss, warp_errors
from kornia_lk.training.trainable import freeze_parameters, set_batchnorm_mode

__all__ = ["AlignmentModule"]

#: The warps a module trains with: the matrix warps are scored in corner pixels, ``rotation`` in radians.
TRAINING_WARPS = ("translation", "affine", "homography", "rotation")

#: Default ``(clamp, gate)`` of the loss per error unit.
_LOSS_DEFAULTS = {"pixels": (10.0, 4.0), "radians": (0.05, 0.03)}


class AlignmentModule(L.LightningModule):
    """Fine-tune a feature pyramid so that Lucas-Kanade aligns on it: LK runs level by level, coarse to fine, for
    a few iterations each with gradients through every iteration, and the loss is the robust error of the warp
    recovered on every level (:class:`~kornia_lk.training.AlignmentLoss`).

    Batches are the dicts of :mod:`kornia_lk.training.datasets`: ``template`` and ``reference`` ``(B, 3, H, W)``,
    the ground truth ``matrix`` ``(B, 3, 3)`` (template -> reference pixels) and ``K`` ``(B, 3, 3)``. Alignment
    starts from the identity. Template and reference go through the pyramid in one forward call, so batch-norm
    layers (which are kept in eval mode by default, ``batchnorm="frozen"``) never see different statistics on the
    two sides.

    Args:
        pyramid: ``"vgg16"`` (a :class:`~kornia_lk.pyramids.VGG16Pyramid` of ``levels`` with ``weights``) or any
            pyramid module (a :class:`~kornia_lk.pyramids.TorchvisionPyramid`, your own); it is not saved in the
            hyperparameters then: pass it again to ``load_from_checkpoint``.
        weights: VGG-16 weights: ``"hed"``, ``"imagenet"``, ``None`` or a file (as :class:`VGG16Pyramid` takes).
        levels: the VGG-16 levels to align on, finest first (``"relu2_2"`` ...); the network is built up to the
            last.
        freeze: names of parameters (prefixes, as in the pyramid's ``named_parameters()``) kept fixed; ``None`` is
            the first VGG-16 block (``["convs.conv1_"]``) and nothing for other pyramids; ``[]`` trains every
            parameter.
        batchnorm: ``"frozen"`` keeps batch-norm layers in eval mode while training (running statistics fixed);
            ``"train"`` updates them from each batch (template and reference together).
        warp: ``"translation"``, ``"affine"``, ``"homography"`` (errors in mean corner pixels) or ``"rotation"``
            (``K R K^-1`` with each sample's ``K``; errors in radians).
        iterations: LK iterations per level (one int, one per level finest first, or a mapping by level name).
        clamp: saturation of the robust error; ``None``: 10 px or 0.05 rad.
        gate: a finer level's term counts only where the coarser level ended within this; ``None``: 4 px or
            0.03 rad.
        feature_weight: weight of the feature-space loss: the cost at the true warp relative to the cost at the
            start, ``c_true / (c_true + c_start)`` per level (0 turns it off).
        lr: AdamW learning rate (small: the layers are pretrained).
        weight_decay: AdamW weight decay.
        precision: ``"bf16"`` or ``"fp32"`` convolutions of the VGG-16 pyramid (see :class:`VGG16Pyramid`).
        success_pixels: validation success threshold of the matrix warps (mean corner pixels).
        success_radians: validation success threshold of ``warp="rotation"``.
        robust: the LK solver's robust cost (``"l2"``, ``"huber"``, ...).

    Example:
        >>> module = AlignmentModule(levels=["relu1_2", "relu2_1"], weights=None, iterations=2)
        >>> batch = {"template": torch.rand(1, 3, 32, 32), "reference": torch.rand(1, 3, 32, 32),
        ...          "matrix": torch.eye(3)[None], "K": torch.eye(3)[None]}
        >>> terms, errors = module.step(batch)
        >>> errors.shape  # (levels, batch)
        torch.Size([2, 1])
    """

    def __init__(
        self,
        pyramid: str | nn.Module = "vgg16",
        weights: str | None = "hed",
        levels: Sequence[str] = ("relu2_2", "relu3_3"),
        freeze: list[str] | None = None,
        batchnorm: str = "frozen",
        warp: str = "homography",
        iterations: int | list[int] | dict[str, int] = 5,
        clamp: float | None = None,
        gate: float | None = None,
        feature_weight: float = 0.0,
        lr: float = 3e-5,
        weight_decay: float = 1e-4,
        precision: str = "bf16",
        success_pixels: float = 1.0,
        success_radians: float = 0.02,
        robust: str = "l2",
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["pyramid"] if isinstance(pyramid, nn.Module) else None)
        if warp not in TRAINING_WARPS:
            raise ValueError(f"warp must be one of {', '.join(TRAINING_WARPS)}, got {warp!r}")
        if batchnorm not in ("frozen", "train"):
            raise ValueError(f"batchnorm must be 'frozen' or 'train', got {batchnorm!r}")
        for name, value in (("lr", lr), ("success_pixels", success_pixels), ("success_radians", success_radians)):
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"{name} must be a number > 0, got {value!r}")
        if not (isinstance(feature_weight, (int, float)) and feature_weight >= 0):
            raise ValueError(f"feature_weight must be a number >= 0, got {feature_weight!r}")
        if isinstance(pyramid, str):
            if pyramid != "vgg16":
                raise ValueError(
                    f"pyramid must be 'vgg16' or a pyramid module with trainable parameters, got {pyramid!r}"
                )
            pyramid = VGG16Pyramid(levels=list(levels), weights=weights, precision=precision)
            default_freeze = ["convs.conv1_"]
        elif isinstance(pyramid, nn.Module):
            default_freeze = []
        else:
            raise ValueError(f"pyramid must be 'vgg16' or an nn.Module, got {type(pyramid).__name__}")
        self.pyramid = pyramid
        self.trainable_names = freeze_parameters(self.pyramid, default_freeze if freeze is None else freeze)
        self.unit = "radians" if warp == "rotation" else "pixels"
        default_clamp, default_gate = _LOSS_DEFAULTS[self.unit]
        self.loss = AlignmentLoss(default_clamp if clamp is None else clamp, default_gate if gate is None else gate)
        self.success_threshold = success_radians if warp == "rotation" else success_pixels
        self._validation: list[Tensor] = []

    # -- mode ----------------------------------------------------------------------------------------------------
    def train(self, mode: bool = True) -> AlignmentModule:
        """Train mode as usual, with batch-norm layers kept in eval mode under ``batchnorm="frozen"``."""
        super().train(mode)
        if mode and self.hparams.batchnorm == "frozen":
            set_batchnorm_mode(self.pyramid, training=False)
        return self

    # -- alignment -----------------------------------------------------------------------------------------------
    def pyramid_pair(self, template: Tensor, reference: Tensor) -> tuple[list[PyramidLevel], list[PyramidLevel]]:
        """The levels of ``template`` and ``reference`` ``(B, 3, H, W)`` from one forward pass of the pyramid."""
        levels = pyramid_levels(self.pyramid, torch.cat([template, reference]))
        batch = template.shape[0]
        return (
            [level.with_features(level.features[:batch]) for level in levels],
            [level.with_features(level.features[batch:]) for level in levels],
        )

    def _layer(self, iterations: int | list[int] | dict[str, int], K: Tensor) -> LucasKanade:
        """An LK layer of this module's warp and robust cost over precomputed levels, building a graph."""
        hp = self.hparams
        return LucasKanade(
            hp.warp, pyramid=None, iterations=iterations, robust=hp.robust, detach=False, K=_intrinsics(hp, K)
        )

    def align_per_level(
        self, template_levels: Sequence[PyramidLevel], reference_levels: Sequence[PyramidLevel], K: Tensor
    ) -> Tensor:
        """The warps recovered after each level of the coarse-to-fine schedule, starting from the identity.

        Returns:
            ``(L, B, 3, 3)`` pixel matrices (template -> reference), finest level first; entry ``l`` is the warp
            after levels ``L - 1 ... l`` have run.
        """
        layer = self._layer(self.hparams.iterations, K)
        after = dict(align_each_level(layer, template_levels, reference_levels))
        features = reference_levels[0].features
        matrix = torch.eye(3, dtype=features.dtype, device=features.device).expand(features.shape[0], 3, 3)
        estimates = []
        for level in reversed(range(len(template_levels))):
            matrix = after[level].matrix if level in after else matrix  # a skipped level hands on what it got
            estimates.append(matrix)
        return torch.stack(estimates[::-1])

    def step(self, batch: dict[str, Any]) -> tuple[Any, Tensor]:
        """The loss terms and the ``(L, B)`` per-level errors of one batch."""
        template, reference, truth = batch["template"], batch["reference"], batch["matrix"]
        K = batch["K"]
        template_levels, reference_levels = self.pyramid_pair(template, reference)
        estimates = self.align_per_level(template_levels, reference_levels, K)
        height, width = template.shape[-2:]
        errors = warp_errors(estimates, truth, height, width, K if self.unit == "radians" else None)
        terms = self.loss(errors)
        if self.hparams.feature_weight > 0:
            feature = self._feature_loss(template_levels, reference_levels, truth, K)
            terms.total = terms.total + self.hparams.feature_weight * feature
        return terms, errors

    def _feature_loss(
        self, template_levels: list[PyramidLevel], reference_levels: list[PyramidLevel], truth: Tensor, K: Tensor
    ) -> Tensor:
        """Mean over levels and samples of ``c_true / (c_true + c_start)``: the cost at the truth relative to the
        cost at the identity start (scale-free: it cannot be lowered by shrinking the features)."""
        layer = self._layer(0, K)  # cost_at evaluates every level, iterating on none
        start = torch.eye(3, device=truth.device, dtype=truth.dtype).expand_as(truth)
        at_truth = layer.cost_at(template_levels, reference_levels, truth).cost
        at_start = layer.cost_at(template_levels, reference_levels, start).cost
        ratio = at_truth / (at_truth + at_start).clamp_min(1e-12)
        return torch.nan_to_num(ratio, nan=0.5).mean()

    # -- Lightning hooks -----------------------------------------------------------------------------------------
    def forward(self, template: Tensor, reference: Tensor, K: Tensor | None = None) -> Tensor:
        """The ``(B, 3, 3)`` warps (template -> reference pixels) recovered by the whole schedule."""
        if self.unit == "radians" and K is None:
            raise ValueError("warp='rotation' needs K: (3, 3) or (B, 3, 3) intrinsics of the images")
        template_levels, reference_levels = self.pyramid_pair(template, reference)
        return self.align_per_level(template_levels, reference_levels, K)[0]

    def training_step(self, batch: dict[str, Any], batch_index: int) -> Tensor:
        terms, errors = self.step(batch)
        size = errors.shape[1]
        self.log("train/loss", terms.total, prog_bar=True, batch_size=size)
        self.log(f"train/median_{self.unit}", errors[0].detach().median(), prog_bar=True, batch_size=size)
        return terms.total

    def validation_step(self, batch: dict[str, Any], batch_index: int) -> None:
        terms, errors = self.step(batch)
        self.log("val/loss", terms.total, batch_size=errors.shape[1], sync_dist=True)
        self._validation.append(errors.detach())

    def on_validation_epoch_start(self) -> None:
        self._validation = []

    def on_validation_epoch_end(self) -> None:
        if not self._validation:
            return
        errors = self.all_gather(torch.cat(self._validation, dim=1))  # (world, L, N) under DDP
        if errors.ndim == 3:
            errors = errors.permute(1, 0, 2).reshape(errors.shape[1], -1)
        final = errors[0]
        self.log("val/success", (final < self.success_threshold).float().mean(), prog_bar=True, rank_zero_only=True)
        self.log(f"val/median_{self.unit}", final.median(), prog_bar=True, rank_zero_only=True)
        for name, row in zip(self.level_names, errors, strict=True):
            self.log(f"val/median_{self.unit}_{name}", row.median(), rank_zero_only=True)
        self._validation = []

    @property
    def level_names(self) -> list[str]:
        """The names of the pyramid's levels, finest first (from one small probe when not known)."""
        if isinstance(self.pyramid, VGG16Pyramid):
            return [VGG16_LEVEL_NAMES[index] for index in self.pyramid.levels]
        with torch.no_grad():
            probe = torch.zeros(1, 3, 64, 64, device=self.device)
            return level_names(pyramid_levels(self.pyramid, probe))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        parameters = [p for p in self.pyramid.parameters() if p.requires_grad]
        return torch.optim.AdamW(parameters, lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[METADATA_KEY] = checkpoint_metadata(self.pyramid, self.hparams)


def _intrinsics(hparams: Any, K: Tensor) -> Tensor | None:
    return K if hparams.warp == "rotation" else None
