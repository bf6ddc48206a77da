"""VGG-16 weights from a Lightning checkpoint (``.ckpt``) of a fine-tuned pyramid.

A checkpoint of kornia-lk's training module (``kornia_lk.training.AlignmentModule``) holds the pyramid's tensors
under ``pyramid.`` in ``checkpoint["state_dict"]`` (``pyramid.convs.conv2_1.weight``, ...) and a plain
``checkpoint["kornia_lk"]`` dict of metadata: ``"pyramid"`` (``"vgg16"``), ``"weights"`` (the weights fine-tuning
started from: ``"hed"``, ``"imagenet"``, ...), ``"preprocessing"`` (``"caffe"`` / ``"imagenet"``), ``"levels"`` and
``"normalize"``. A model trained up to ``relu3_3`` holds ``conv1_1`` ... ``conv3_3`` only;
:meth:`VGG16Checkpoint.features` takes the deeper convolutions from the weights it started from.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import Tensor

from kornia_lk.weights import (
    VGG16_CONV_INDICES,
    VGG16_LAYER_NAMES,
    load_hed_state_dict,
    load_imagenet_state_dict,
    load_state_dict_file,
    read_checkpoint,
    to_features_layout,
)

__all__ = ["CHECKPOINT_SUFFIX", "METADATA_KEY", "VGG16Checkpoint", "is_checkpoint"]

#: Suffix of a Lightning checkpoint file.
CHECKPOINT_SUFFIX = ".ckpt"

#: Key of kornia-lk's metadata dict in a checkpoint.
METADATA_KEY = "kornia_lk"

_PREPROCESSING = ("caffe", "imagenet")
_BASE_FILE_SUFFIXES = (".pt", ".pth", ".safetensors")


def is_checkpoint(weights: object) -> bool:
    """Whether ``weights`` (a ``weights=`` value) names a Lightning checkpoint file, by its ``.ckpt`` suffix."""
    return isinstance(weights, (str, Path)) and Path(weights).suffix == CHECKPOINT_SUFFIX


@dataclass(frozen=True)
class VGG16Checkpoint:
    """The VGG-16 convolutions of a Lightning checkpoint and what its metadata says about them.

    Attributes:
        path: the checkpoint file.
        held: the convolutions the checkpoint holds, in the ``vgg16().features`` layout (``"{i}.weight"``).
        metadata: ``checkpoint["kornia_lk"]``, ``{}`` where absent.

    Example:
        >>> import tempfile
        >>> from kornia_lk.pyramids import VGG16Pyramid
        >>> state = VGG16Pyramid(levels=["relu1_2"], weights=None).state_dict()
        >>> meta = {"pyramid": "vgg16", "weights": "hed", "preprocessing": "caffe"}
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = Path(folder) / "best.ckpt"
        ...     torch.save({"state_dict": {f"pyramid.{k}": v for k, v in state.items()}, "kornia_lk": meta}, path)
        ...     checkpoint = VGG16Checkpoint.read(path)
        >>> checkpoint.layers, checkpoint.preprocessing, checkpoint.base_weights
        (['conv1_1', 'conv1_2'], 'caffe', 'hed')
    """

    path: Path
    held: dict[str, Tensor]
    metadata: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def read(cls, path: str | Path) -> VGG16Checkpoint:
        """Read ``path`` (:func:`~kornia_lk.weights.read_checkpoint`) and check it.

        Raises:
            ValueError: the file is not a readable checkpoint, holds no VGG-16 convolutions, holds a convolution's
                weight without its bias (or the reverse), or its metadata is not a dict, names another pyramid or
                an unknown preprocessing; the message names the file.
        """
        path = Path(path)
        checkpoint = read_checkpoint(path)
        metadata = checkpoint.get(METADATA_KEY, {})
        if not isinstance(metadata, Mapping):
            raise ValueError(
                f"weights file {str(path)!r}: checkpoint[{METADATA_KEY!r}] must be a dict of metadata, got "
                f"{type(metadata).__name__}"
            )
        metadata = dict(metadata)
        pyramid = metadata.get("pyramid")
        if pyramid is not None and pyramid != "vgg16":
            raise ValueError(f"weights file {str(path)!r} holds a {pyramid!r} pyramid, not a VGG-16 one")
        preprocessing = metadata.get("preprocessing")
        if preprocessing is not None and preprocessing not in _PREPROCESSING:
            raise ValueError(
                f"weights file {str(path)!r}: checkpoint[{METADATA_KEY!r}]['preprocessing'] must be 'caffe' or "
                f"'imagenet', got {preprocessing!r}"
            )
        try:
            held = to_features_layout(checkpoint["state_dict"])
        except ValueError as error:
            raise ValueError(f"weights file {str(path)!r}: {error}") from None
        if not held:
            raise ValueError(
                f"weights file {str(path)!r} holds no VGG-16 convolutions: expected state_dict keys such as "
                "'pyramid.convs.conv1_1.weight' (a checkpoint of a VGG-16 pyramid)"
            )
        for name, index in zip(VGG16_LAYER_NAMES, VGG16_CONV_INDICES, strict=True):
            parts = [part for part in ("weight", "bias") if f"{index}.{part}" in held]
            if len(parts) == 1:
                other = "bias" if parts[0] == "weight" else "weight"
                raise ValueError(f"weights file {str(path)!r} holds {name}.{parts[0]} but not {name}.{other}")
        return cls(path, held, metadata)

    @property
    def layers(self) -> list[str]:
        """The convolutions the checkpoint holds (``"conv1_1"``, ...), finest first."""
        return [
            name for name, i in zip(VGG16_LAYER_NAMES, VGG16_CONV_INDICES, strict=True) if f"{i}.weight" in self.held
        ]

    @property
    def base_weights(self) -> str | None:
        """The weights fine-tuning started from (``metadata["weights"]``: ``"hed"``, ``"imagenet"``, a file, or
        ``None``)."""
        base = self.metadata.get("weights")
        return None if base is None else str(base)

    @property
    def preprocessing(self) -> str:
        """The input normalisation the model was trained with: ``metadata["preprocessing"]`` where given, else
        that of its base weights (``"caffe"`` for ``"hed"``), else ``"imagenet"``."""
        given = self.metadata.get("preprocessing")
        if given is not None:
            return str(given)
        return "caffe" if self.base_weights == "hed" else "imagenet"

    def features(self, layers: Sequence[str]) -> dict[str, Tensor]:
        """The convolutions ``layers`` (``"conv1_1"``, ...) in the ``vgg16().features`` layout: the checkpoint's,
        and those it lacks from its base weights (:attr:`base_weights`), loaded only where one is missing.

        Raises:
            ValueError: a layer is missing and the checkpoint names no base weights (or ones that cannot be
                loaded by name: ``"hed"``, ``"imagenet"`` or an existing ``.pt`` / ``.pth`` / ``.safetensors``
                file), or a missing layer lies before one the checkpoint holds (the held one was trained on the
                missing one's fine-tuned output); the message names the layer and the file.
            WeightsUnavailableError: the base weights cannot be had on this machine.
        """
        by_name = dict(zip(VGG16_LAYER_NAMES, VGG16_CONV_INDICES, strict=True))
        held = self.layers
        missing = [name for name in layers if name not in held]
        deeper = [name for name in held if missing and by_name[name] > by_name[missing[0]]]
        if deeper:
            raise ValueError(
                f"weights file {str(self.path)!r} lacks {missing[0]} but holds the deeper {deeper[0]}: not the "
                "convolutions of one VGG-16"
            )
        base = self._base_state(missing[0]) if missing else {}
        out = {}
        for name in layers:
            source = self.held if name in held else base
            for part in ("weight", "bias"):
                key = f"{by_name[name]}.{part}"
                if key not in source:
                    raise ValueError(
                        f"weights file {str(self.path)!r} lacks {name}.{part}, and its base weights "
                        f"{self.base_weights!r} do not hold it either"
                    )
                out[key] = source[key]
        return out

    def _base_state(self, layer: str) -> dict[str, Tensor]:
        """The base weights' state dict, for the missing ``layer`` (named in the error where there is none)."""
        base = self.base_weights
        where = f"weights file {str(self.path)!r} holds {', '.join(self.layers)} but not {layer}"
        if base is None:
            raise ValueError(
                f"{where}, and checkpoint[{METADATA_KEY!r}]['weights'] does not say which weights it was "
                "fine-tuned from; use levels up to the checkpoint's or a checkpoint that records its base weights"
            )
        if base == "hed":
            return load_hed_state_dict()
        if base == "imagenet":
            return load_imagenet_state_dict()
        if Path(base).suffix in _BASE_FILE_SUFFIXES and Path(base).is_file():
            return to_features_layout(load_state_dict_file(base))
        raise ValueError(
            f"{where}, and its base weights {base!r} (checkpoint[{METADATA_KEY!r}]['weights']) are neither 'hed', "
            "'imagenet' nor an existing .pt/.pth/.safetensors file"
        )
