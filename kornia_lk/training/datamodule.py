"""The Lightning data module of alignment fine-tuning: synthetic and time-lapse pairs for training and validation.

Every argument is a plain type (strings, numbers, tuples), so that ``LightningCLI`` and YAML configs can set it and
checkpoints record it. Train and validation never share an image or a scene folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import lightning
import torch
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from kornia_lk.checks import check_number
from kornia_lk.training.datasets import (
    SyntheticPairs,
    TimeLapsePairs,
    check_magnitude,
    check_size,
    check_warp,
    image_files,
)

__all__ = ["AlignmentDataModule", "split_scenes"]


def split_scenes(folders: Sequence[str], val_fraction: float = 0.25, seed: int = 0) -> tuple[list[str], list[str]]:
    """Split scene folders into train and validation scenes, at random (seeded), each scene on one side.

    ``round(val_fraction * n)`` scenes go to validation, at least one when ``val_fraction > 0`` and at least one
    stays for training; both lists keep the order of ``folders``.

    Example:
        >>> split_scenes(["a", "b", "c", "d"], val_fraction=0.25, seed=0)
        (['b', 'c', 'd'], ['a'])
    """
    folders = [str(folder) for folder in folders]
    if len(set(folders)) != len(folders):
        raise ValueError(f"folders must name each scene once, got {folders}")
    fraction = check_number(val_fraction, "val_fraction", minimum=0.0, maximum=1.0, below=True)
    if fraction > 0 and len(folders) < 2:
        raise ValueError(f"folders must hold at least 2 scenes to split off validation scenes, got {folders}")
    count = 0 if fraction == 0 else min(max(round(fraction * len(folders)), 1), len(folders) - 1)
    order = torch.randperm(len(folders), generator=torch.Generator().manual_seed(int(seed))).tolist()
    chosen = set(order[:count])
    return (
        [f for i, f in enumerate(folders) if i not in chosen],
        [f for i, f in enumerate(folders) if i in chosen],
    )


def _files(argument: str, entries: Sequence[str]) -> dict[Path, str]:
    """``{resolved image file: the entry naming it}`` of an ``*_images`` or ``*_timelapse`` argument."""
    if isinstance(entries, str):
        raise ValueError(f"{argument} must be a list of paths, got the string {entries!r}")
    found: dict[Path, str] = {}
    for entry in entries:
        path = Path(entry)
        if path.is_dir():
            files = image_files(path)
        elif path.is_file() and not argument.endswith("timelapse"):
            files = [path]
        else:
            expected = "a scene folder" if argument.endswith("timelapse") else "an image file or a folder"
            raise ValueError(f"{argument}: {str(path)!r} is not {expected}")
        if argument.endswith("timelapse") and len(files) < 2:
            raise ValueError(f"{argument}: time-lapse scene {str(path)!r} has {len(files)} frame, needs at least 2")
        found.update((file.resolve(), str(entry)) for file in files)
    return found


class AlignmentDataModule(lightning.LightningDataModule):
    """Training and validation pairs from image folders and time-lapse scenes (:mod:`kornia_lk.training.datasets`).

    The training set is :class:`~kornia_lk.training.datasets.SyntheticPairs` over ``train_images`` followed by
    :class:`~kornia_lk.training.datasets.TimeLapsePairs` over ``train_timelapse`` (either may be empty, not both);
    validation likewise, drawn with ``val_seed`` at ``val_magnitude``, so it is the same set every epoch.

    Args:
        train_images: image folders or files for synthetic training pairs.
        train_timelapse: scene folders (frames of one fixed camera) for time-lapse training pairs.
        val_images: as ``train_images``, for validation.
        val_timelapse: as ``train_timelapse``, for validation.
        size: ``(H, W)`` of the pairs.
        warp: ``"homography"`` or ``"rotation"``, for every pair.
        magnitude: ``(low, high)`` mean corner shift (pixels) or angle (radians); ``None``: the warp's default
            (:data:`~kornia_lk.training.datasets.DEFAULT_MAGNITUDE`).
        val_magnitude: the validation's; ``None``: ``magnitude``.
        pairs_per_image: synthetic pairs per image and epoch.
        pairs_per_scene: time-lapse pairs per scene and epoch.
        photometric: ``"default"`` or ``None``: the photometric change of the synthetic pairs' reference.
        timelapse_photometric: ``"default"`` or ``None``: that of the time-lapse pairs (their lighting change is
            real; ``None`` by default).
        batch_size: pairs per batch.
        num_workers: loader processes (0: in the main process); items do not depend on it.
        seed: the training pairs' seed and the shuffling's.
        val_seed: the validation pairs' seed.
        fov: horizontal field of view of the crops, degrees (the samples' ``K``).

    Raises:
        ValueError: an argument is invalid, both training sources are empty, or a training and a validation
            argument share an image or a scene folder (the message names both arguments and the folder).
    """

    def __init__(
        self,
        train_images: tuple[str, ...] = (),
        train_timelapse: tuple[str, ...] = (),
        val_images: tuple[str, ...] = (),
        val_timelapse: tuple[str, ...] = (),
        size: tuple[int, int] = (224, 224),
        warp: str = "homography",
        magnitude: tuple[float, float] | None = None,
        val_magnitude: tuple[float, float] | None = None,
        pairs_per_image: int = 16,
        pairs_per_scene: int = 64,
        photometric: str | None = "default",
        timelapse_photometric: str | None = None,
        batch_size: int = 4,
        num_workers: int = 0,
        seed: int = 0,
        val_seed: int = 1,
        fov: float = 60.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        check_size(size)
        check_warp(warp)
        check_magnitude(magnitude, warp)
        check_magnitude(val_magnitude, warp, "val_magnitude")
        for name, value in (("photometric", photometric), ("timelapse_photometric", timelapse_photometric)):
            if value not in ("default", None):
                raise ValueError(f"{name} must be 'default' or None, got {value!r}")
        check_number(fov, "fov", minimum=0.0, maximum=180.0, above=True, below=True)
        integers = (
            ("pairs_per_image", pairs_per_image, 1),
            ("pairs_per_scene", pairs_per_scene, 1),
            ("batch_size", batch_size, 1),
            ("num_workers", num_workers, 0),
            ("seed", seed, 0),
            ("val_seed", val_seed, 0),
        )
        for name, value, minimum in integers:
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
        sources = {
            name: _files(name, value)
            for name, value in (
                ("train_images", train_images),
                ("train_timelapse", train_timelapse),
                ("val_images", val_images),
                ("val_timelapse", val_timelapse),
            )
        }
        if not sources["train_images"] and not sources["train_timelapse"]:
            raise ValueError("train_images and train_timelapse are both empty: give at least one image or scene folder")
        for train in ("train_images", "train_timelapse"):
            for val in ("val_images", "val_timelapse"):
                shared = sorted(set(sources[train]) & set(sources[val]))
                if shared:
                    raise ValueError(
                        f"{train} and {val} share {sources[train][shared[0]]!r} (as {sources[val][shared[0]]!r}): "
                        f"train and validation must not share an image or a scene ({len(shared)} shared files, "
                        f"first {str(shared[0])!r})"
                    )
        self.train_set: Dataset | None = None
        self.val_set: Dataset | None = None

    @property
    def has_validation(self) -> bool:
        """Whether validation images or scenes were given."""
        return bool(self.hparams.val_images or self.hparams.val_timelapse)

    def _pairs(self, images: Sequence[str], scenes: Sequence[str], magnitude: object, seed: int) -> Dataset | None:
        h = self.hparams
        common = {"size": tuple(h.size), "warp": h.warp, "magnitude": magnitude, "fov": h.fov, "seed": seed}
        parts: list[Dataset] = []
        if images:
            parts.append(
                SyntheticPairs(list(images), photometric=h.photometric, pairs_per_image=h.pairs_per_image, **common)
            )
        if scenes:
            parts.append(
                TimeLapsePairs(
                    list(scenes), photometric=h.timelapse_photometric, pairs_per_scene=h.pairs_per_scene, **common
                )
            )
        return ConcatDataset(parts) if parts else None

    def setup(self, stage: str | None = None) -> None:
        h = self.hparams
        if self.train_set is None:
            self.train_set = self._pairs(h.train_images, h.train_timelapse, h.magnitude, h.seed)
        if self.val_set is None:
            val_magnitude = h.magnitude if h.val_magnitude is None else h.val_magnitude
            self.val_set = self._pairs(h.val_images, h.val_timelapse, val_magnitude, h.val_seed)

    def _loader(self, dataset: Dataset, train: bool) -> DataLoader:
        h = self.hparams
        return DataLoader(
            dataset,
            batch_size=h.batch_size,
            shuffle=train,
            generator=torch.Generator().manual_seed(h.seed) if train else None,
            num_workers=h.num_workers,
            persistent_workers=h.num_workers > 0,
            drop_last=train,
        )

    def train_dataloader(self) -> DataLoader:
        """Shuffled (seeded with ``seed``), incomplete last batch dropped."""
        self.setup("fit")
        return self._loader(self.train_set, train=True)

    def val_dataloader(self) -> DataLoader | list:
        """In a fixed order; an empty list when there is no validation data."""
        self.setup("validate")
        return [] if self.val_set is None else self._loader(self.val_set, train=False)
