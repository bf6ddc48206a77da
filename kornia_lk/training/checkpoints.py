"""What a training checkpoint says about its pyramid, and loading a fine-tuned pyramid back from one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from kornia_lk.checkpoint_weights import METADATA_KEY
from kornia_lk.pyramids import VGG16_LEVEL_NAMES, VGG16Pyramid
from kornia_lk.weights import read_checkpoint

__all__ = ["CHECKPOINT_FORMAT", "checkpoint_metadata", "load_pyramid", "read_metadata"]

#: Version of the ``"kornia_lk"`` entry written into checkpoints.
CHECKPOINT_FORMAT = 1


def checkpoint_metadata(pyramid: nn.Module, hparams: Any) -> dict[str, Any]:
    """The plain-data ``checkpoint["kornia_lk"]`` entry: enough to rebuild a VGG-16 pyramid without the module.

    Only str, int, float, None and lists of them, so that ``torch.load(weights_only=True)`` reads it.
    """
    meta: dict[str, Any] = {"format": CHECKPOINT_FORMAT, "warp": str(hparams.warp)}
    if isinstance(pyramid, VGG16Pyramid):
        weights = pyramid.weights_name
        meta.update(
            pyramid="vgg16",
            weights=weights if weights in ("hed", "imagenet") else None,
            preprocessing=pyramid.preprocessing,
            levels=[VGG16_LEVEL_NAMES[index] for index in pyramid.levels],
            normalize=pyramid.normalize,
        )
    else:
        meta.update(pyramid=type(pyramid).__name__)
    return meta


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``"kornia_lk"`` entry of a checkpoint file (``{}`` when it has none).

    Raises:
        ValueError: the file is missing or is not a readable checkpoint (:func:`~kornia_lk.weights.read_checkpoint`).
    """
    return _metadata(read_checkpoint(path))


def _metadata(checkpoint: dict[str, Any]) -> dict[str, Any]:
    meta = checkpoint.get(METADATA_KEY, {})
    return dict(meta) if isinstance(meta, dict) else {}


def load_pyramid(path: str | Path, pyramid: nn.Module | None = None, **kwargs: Any) -> nn.Module:
    """The fine-tuned pyramid of a training checkpoint, in eval mode, on the CPU.

    A VGG-16 checkpoint gives a :class:`~kornia_lk.pyramids.VGG16Pyramid` of all 13 levels (``kwargs`` are its
    constructor arguments, e.g. ``levels=``, ``precision=``): the trained convolutions from the file, the deeper
    ones the training did not reach from the weights it started from. For any other pyramid pass the module
    (built as for training): its state is loaded from the checkpoint's ``pyramid.`` entries.

    Raises:
        ValueError: the file is not a checkpoint of :class:`~kornia_lk.training.AlignmentModule`, or holds another
            pyramid than the one passed.
    """
    checkpoint = read_checkpoint(path)
    meta = _metadata(checkpoint)
    if pyramid is None:
        if meta.get("pyramid") != "vgg16":
            kind = meta.get("pyramid", "no kornia_lk entry")
            raise ValueError(f"checkpoint {str(path)!r} holds a {kind} pyramid: pass the module as pyramid=")
        return VGG16Pyramid(weights=str(path), **kwargs).eval()
    state = {
        key[len("pyramid.") :]: value for key, value in checkpoint["state_dict"].items() if key.startswith("pyramid.")
    }
    missing, unexpected = pyramid.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"checkpoint {str(path)!r} does not match the pyramid passed: missing {missing[:4]}, "
            f"unexpected {unexpected[:4]}"
        )
    return pyramid.eval()
