"""Torchvision classification backbones by name: default levels with their geometry, torchvision's weights and the
weights' own input normalisation.

:func:`torchvision_pyramid` builds ``torchvision.models.<name>`` (random, with one of its ``*_Weights``, or from a
local state-dict file), wraps it in a :class:`~kornia_lk.pyramids.TorchvisionPyramid` at the family's default
levels (:func:`backbone_levels`: the last node at each resolution, strides 2 to 32), normalises its input with the
mean and standard deviation of the weights' ``transforms()`` (never their resize or crop: alignment needs the
images' own geometry) and returns it in eval mode. :func:`~kornia_lk.pyramids.make_pyramid` takes the same names.

Where torchvision keeps its downloads: ``torch.hub.get_dir() / "checkpoints" / <the file name of the weights'
url>``, i.e. ``$TORCH_HOME/hub/checkpoints/resnet18-f37072fd.pth`` (``$TORCH_HOME`` defaults to ``~/.cache/torch``).
A file found there is loaded as it is; torchvision checks the hash in its name only when it downloads it.
"""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch
import torchvision
from kornia.enhance import Normalize
from torch import nn
from torchvision.models import WeightsEnum, get_model_builder, get_model_weights, list_models

from kornia_lk.pyramids.backbone import TorchvisionPyramid
from kornia_lk.weights import hub_cache_path, hub_download, load_state_dict_file

__all__ = [
    "BACKBONE_NAMES",
    "backbone_levels",
    "backbone_weights",
    "torchvision_pyramid",
    "unsupported_backbone",
    "weights_cache_path",
]


def _centred(stride: float) -> float:
    """Every downsampling is an odd kernel ``k`` with padding ``(k - 1) / 2``: level pixel ``u`` is input ``s u``."""
    return 0.0


def _window(stride: float) -> float:
    """Every downsampling averages an ``s x s`` window at stride ``s`` (2x2 pools, patchify): ``(s - 1) / 2``."""
    return (stride - 1) / 2


def _dense(stride: float) -> float:
    """DenseNet: centred down to stride 4, then 2x2 average pools in the transitions: ``max(0, (s - 4) / 2)``."""
    return max(0.0, (stride - 4) / 2)


def _family(names: Sequence[str], nodes: Sequence[str], strides: Sequence[int], rule: Callable) -> dict:
    return {name: (tuple(zip(nodes, strides, strict=True)), rule) for name in names}


_STRIDES = (2, 4, 8, 16, 32)
_RESNETS = ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
_RESNEXTS = ("resnext50_32x4d", "resnext101_32x8d", "resnext101_64x4d", "wide_resnet50_2", "wide_resnet101_2")
_REGNETS = tuple(
    f"regnet_{kind}_{size}"
    for kind, sizes in (("x", ()), ("y", ("128gf",)))
    for size in ("400mf", "800mf", "1_6gf", "3_2gf", "8gf", "16gf", "32gf", *sizes)
)
# The ReLU before each max-pool of torchvision's vgg*.features: strides 1, 2, 4, 8, 16.
_VGG_NODES = {
    "vgg11": (1, 4, 9, 14, 19),
    "vgg11_bn": (2, 6, 13, 20, 27),
    "vgg13": (3, 8, 13, 18, 23),
    "vgg13_bn": (5, 12, 19, 26, 33),
    "vgg16": (3, 8, 15, 22, 29),
    "vgg16_bn": (5, 12, 22, 32, 42),
    "vgg19": (3, 8, 17, 26, 35),
    "vgg19_bn": (5, 12, 25, 38, 51),
}
# The last block of each resolution in .features (the 1x1 head convolutions, 576-2560 channels, are left out).
_FEATURE_NODES = {
    "mobilenet_v2": (1, 3, 6, 13, 17),
    "mobilenet_v3_large": (1, 3, 6, 12, 15),
    "mobilenet_v3_small": (0, 1, 3, 8, 11),
    **{f"efficientnet_b{i}": (1, 2, 3, 5, 7) for i in range(8)},
    "efficientnet_v2_s": (1, 2, 3, 5, 6),
    "efficientnet_v2_m": (1, 2, 3, 5, 7),
    "efficientnet_v2_l": (1, 2, 3, 5, 7),
}

#: ``{name: ((node, nominal stride), ...), offset rule}`` of every named backbone.
_BACKBONES: dict[str, tuple[tuple[tuple[str, int], ...], Callable[[float], float]]] = {
    **_family((*_RESNETS, *_RESNEXTS), ("relu", "layer1", "layer2", "layer3", "layer4"), _STRIDES, _centred),
    **_family(_REGNETS, ("stem", *(f"trunk_output.block{i}" for i in range(1, 5))), _STRIDES, _centred),
    **{
        name: (tuple((f"features.{i}", s) for i, s in zip(nodes, (1, 2, 4, 8, 16), strict=True)), _window)
        for name, nodes in _VGG_NODES.items()
    },
    **{
        name: (tuple((f"features.{i}", s) for i, s in zip(nodes, _STRIDES, strict=True)), _centred)
        for name, nodes in _FEATURE_NODES.items()
    },
    **_family(
        ("convnext_tiny", "convnext_small", "convnext_base", "convnext_large"),
        ("features.1", "features.3", "features.5", "features.7"),
        (4, 8, 16, 32),
        _window,
    ),
    **_family(
        ("densenet121", "densenet161", "densenet169", "densenet201"),
        ("features.relu0", *(f"features.transition{i}.relu" for i in (1, 2, 3)), "relu"),
        _STRIDES,
        _dense,
    ),
}

#: The torchvision classification models :func:`torchvision_pyramid` builds by name, sorted. ``"vgg16"`` among
#: them is torchvision's; :func:`~kornia_lk.pyramids.make_pyramid` keeps that name for the project's
#: :class:`~kornia_lk.pyramids.VGG16Pyramid` (``hed`` weights) and takes ``"torchvision:vgg16"`` for this one.
BACKBONE_NAMES = tuple(sorted(_BACKBONES))

_ENUM_NAME = re.compile(r"[A-Za-z][A-Za-z0-9]*_Weights\.[A-Za-z0-9_]+")


def unsupported_backbone(name: object) -> str | None:
    """Why a torchvision classification model has no named levels (a sentence for an error), ``None`` for any
    other name."""
    if isinstance(name, str) and name not in _BACKBONES and name in list_models(module=torchvision.models):
        return (
            f"{name!r} is a torchvision classification model outside the families with default levels here "
            "(ResNet, ResNeXt, Wide ResNet, RegNet, VGG, MobileNet V2/V3, EfficientNet, ConvNeXt, DenseNet); build it "
            "and pass TorchvisionPyramid(model, return_nodes) (ViT and Swin give no (B, C, H, W) maps)"
        )
    return None


def _check_name(name: object) -> str:
    if isinstance(name, str) and name in _BACKBONES:
        return name
    reason = unsupported_backbone(name)
    if reason is not None:
        raise ValueError(f"{reason}, or use one of: {', '.join(BACKBONE_NAMES)}")
    close = difflib.get_close_matches(str(name), BACKBONE_NAMES, n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    raise ValueError(f"backbone must be one of {', '.join(BACKBONE_NAMES)}; got {name!r}{hint}")


def backbone_levels(name: str) -> dict[str, int]:
    """``{node: nominal stride}`` of a named backbone's default levels, finest first (the levels are named by
    their torchvision node, as :func:`torchvision.models.feature_extraction.get_graph_node_names` lists them).

    Example:
        >>> backbone_levels("resnet18")
        {'relu': 2, 'layer1': 4, 'layer2': 8, 'layer3': 16, 'layer4': 32}
    """
    return dict(_BACKBONES[_check_name(name)][0])


def _choices(enum: type[WeightsEnum]) -> str:
    return f"{', '.join(member.name for member in enum)} or DEFAULT (= {enum.DEFAULT.name}) of {enum.__name__}"


def backbone_weights(name: str, weights: WeightsEnum | str | os.PathLike | None) -> WeightsEnum | Path | None:
    """The weights a ``weights=`` value names for backbone ``name``: a member of its torchvision enum, a local file,
    or ``None`` (random initialisation).

    Args:
        name: one of :data:`BACKBONE_NAMES`.
        weights: an enum member (``ResNet18_Weights.IMAGENET1K_V1``), its name (``"IMAGENET1K_V1"``, ``"DEFAULT"``)
            or full name (``"ResNet18_Weights.IMAGENET1K_V1"``), the path of a state-dict file (``.pt``, ``.pth``,
            ``.safetensors`` or a Lightning ``.ckpt``, see :func:`torchvision_pyramid`), or ``None``.

    Raises:
        ValueError: weights of another model, a name the enum does not have, or a path that is not a file; the
            message lists the valid names.

    Example:
        >>> backbone_weights("resnet50", "DEFAULT")
        ResNet50_Weights.IMAGENET1K_V2
    """
    enum = get_model_weights(_check_name(name))
    if weights is None:
        return None
    if isinstance(weights, WeightsEnum):
        if not isinstance(weights, enum):
            raise ValueError(f"weights {weights!r} are not weights of {name}; expected {_choices(enum)}")
        return weights
    if isinstance(weights, str) and (weights in enum.__members__ or _ENUM_NAME.fullmatch(weights)):
        prefix, _, member = weights.rpartition(".")
        if prefix not in ("", enum.__name__) or member not in enum.__members__:
            raise ValueError(f"weights {weights!r} are not weights of {name}; expected {_choices(enum)}")
        return enum[member]
    if isinstance(weights, (str, os.PathLike)):
        path = Path(weights).expanduser()
        if path.is_file():
            return path
        raise ValueError(
            f"weights {str(weights)!r} of {name}: neither {_choices(enum)}, nor an existing state-dict file"
        )
    raise ValueError(f"weights of {name} must be {_choices(enum)}, a file path or None, got {type(weights).__name__}")


def weights_cache_path(weights: WeightsEnum) -> Path:
    """Where torchvision (through torch.hub) keeps ``weights``: ``torch.hub.get_dir()/checkpoints/<file name>``, the
    file name being the last part of ``weights.url``. Put a downloaded file there to use it offline.

    Example:
        >>> from torchvision.models import ResNet18_Weights
        >>> weights_cache_path(ResNet18_Weights.IMAGENET1K_V1).name
        'resnet18-f37072fd.pth'
    """
    return hub_cache_path(weights.url)


def _pretrained(name: str, weights: WeightsEnum, progress: bool) -> nn.Module:
    """``torchvision.models.<name>(weights=weights)``: torchvision's own loading (download once, then the cache),
    with its failures turned into errors that say which file to put where (:func:`~kornia_lk.weights.hub_download`)."""

    def load() -> nn.Module:
        return get_model_builder(name)(weights=weights, progress=progress)

    return hub_download(load, weights.url, f"{name} weights {weights!r}")


def _load_file(pyramid: TorchvisionPyramid, path: Path) -> None:
    """Load the tensors the pyramid's levels use from a state-dict file with the model's keys, under any prefix
    (``"module."``, ``"model."``, a Lightning checkpoint's ``"pyramid.extractor."``); other entries are ignored."""
    state = load_state_dict_file(path)
    wanted = [key for key in pyramid.extractor.state_dict() if not key.endswith("num_batches_tracked")]
    first = wanted[0]
    prefixes = sorted({key[: len(key) - len(first)] for key in state if key == first or key.endswith("." + first)})
    matching = [prefix for prefix in prefixes if all(prefix + key in state for key in wanted)]
    if len(matching) > 1:
        raise ValueError(f"weights file {str(path)!r} holds the model twice, under {matching}; pass one model's")
    if not matching:
        prefix = prefixes[0] if prefixes else ""
        missing = [key for key in wanted if prefix + key not in state]
        raise ValueError(
            f"weights file {str(path)!r} lacks {len(missing)} of the {len(wanted)} tensors of {pyramid.backbone} "
            f"that the levels use, e.g. {missing[:3]} (expected the keys of torchvision's {pyramid.backbone}(), "
            "under any prefix)"
        )
    prefix = matching[0]
    own = {key: state[prefix + key] for key in pyramid.extractor.state_dict() if prefix + key in state}
    try:
        pyramid.extractor.load_state_dict(own, strict=False)
    except RuntimeError as error:  # shape mismatches
        detail = " ".join(str(error).split())
        raise ValueError(f"weights file {str(path)!r} does not fit {pyramid.backbone}: {detail}") from None


def torchvision_pyramid(
    name: str,
    weights: WeightsEnum | str | os.PathLike | None = "DEFAULT",
    return_nodes: Sequence[str] | Mapping[str, str] | None = None,
    precision: str | None = None,
    progress: bool = False,
    **kwargs,
) -> TorchvisionPyramid:
    """A torchvision classification backbone by name, as a pyramid in eval mode.

    Args:
        name: one of :data:`BACKBONE_NAMES` (ResNet, ResNeXt, Wide ResNet, RegNet, VGG with or without
            batch-norm, MobileNet V2 / V3, EfficientNet B0-B7 / V2, ConvNeXt, DenseNet).
        weights: ``"DEFAULT"`` (default: the enum's best ImageNet weights, downloaded once into torch.hub's cache,
            see :func:`weights_cache_path`), another member of the model's ``*_Weights`` enum or its name
            (``"IMAGENET1K_V1"``, ``"ResNet18_Weights.IMAGENET1K_V1"``), ``None`` for torchvision's random
            initialisation (seed it with :func:`torch.manual_seed`; not warned about: it is asked for by name), or
            the path of a ``.pt`` / ``.pth`` / ``.safetensors`` state dict or Lightning ``.ckpt`` with the keys of
            ``torchvision.models.<name>()`` under any prefix (only the tensors the levels use are needed).
        return_nodes: the levels, as node names or ``{node: level_name}`` (see :class:`TorchvisionPyramid`);
            ``None`` for :func:`backbone_levels`.
        precision: ``"fp32"`` (or ``None``, the default) or ``"bf16"`` (:class:`TorchvisionPyramid`).
        progress: show torch.hub's download progress bar (on standard error).
        **kwargs: further :class:`TorchvisionPyramid` arguments: ``input_transform`` (replaces the weights'
            normalisation), ``geometry``, ``probe_size``, ``offset_rule`` (default: the family's, exact for its
            downsampling layers).

    Returns:
        A :class:`TorchvisionPyramid` in eval mode (batch-norm uses its running statistics: call ``.train()`` to
        fine-tune), with ``backbone`` and ``weights_name`` set. Its ``input_transform`` is a
        :class:`kornia.enhance.Normalize` with the mean and standard deviation of the weights' ``transforms()``
        (of the ``DEFAULT`` weights for random or file weights; ImageNet's for every model here).

    Raises:
        ValueError: an unknown name (the message lists the names) or weights value (:func:`backbone_weights`), a
            file that does not hold the model's tensors, a cached file that cannot be read.
        WeightsUnavailableError: named weights that are not in the cache and cannot be downloaded; the message
            gives the URL and the path (and file name) to put the file at.

    Shape:
        - Input: ``(B, 3, H, W)`` RGB images in ``[0, 1]`` (``(B, 1, H, W)`` is repeated to 3 channels).
        - Output: the levels, finest first, each ``(B, C_l, ~H / s_l, ~W / s_l)``.

    Example:
        >>> pyramid = torchvision_pyramid("resnet18", weights=None, return_nodes=["layer1", "layer2"])
        >>> [(level.name, level.stride, level.offset) for level in pyramid(torch.rand(1, 3, 64, 96))]
        [('layer1', (4.0, 4.0), (0.0, 0.0)), ('layer2', (8.0, 8.0), (0.0, 0.0))]
    """
    name = _check_name(name)
    resolved = backbone_weights(name, weights)
    nodes, rule = _BACKBONES[name]
    if isinstance(resolved, WeightsEnum):
        model, transforms = _pretrained(name, resolved, progress), resolved.transforms()
    else:
        model, transforms = get_model_builder(name)(weights=None), get_model_weights(name).DEFAULT.transforms()
    if "input_transform" not in kwargs:
        mean, std = getattr(transforms, "mean", None), getattr(transforms, "std", None)
        if mean is None or std is None:
            raise ValueError(f"the transforms of {name}'s weights give no mean and std: pass input_transform")
        kwargs["input_transform"] = Normalize(torch.tensor(mean), torch.tensor(std))
    kwargs.setdefault("offset_rule", rule)
    kwargs.setdefault("probe_size", (64, 64))  # twice the largest stride: the nominal strides, exactly
    pyramid = TorchvisionPyramid(
        model,
        [node for node, _ in nodes] if return_nodes is None else return_nodes,
        precision="fp32" if precision is None else precision,
        **kwargs,
    )
    pyramid.model_name = pyramid.backbone = name
    if resolved is not None:
        pyramid.weights_name = repr(resolved) if isinstance(resolved, WeightsEnum) else str(resolved)
    if isinstance(resolved, Path):
        _load_file(pyramid, resolved)
    return pyramid.eval()
