"""Feature pyramids from any torchvision model's intermediate layers.

The module is called ``backbone`` rather than ``torchvision`` so that it can never shadow the ``torchvision``
package (e.g. when this folder is on ``sys.path``, as it is when a file in it is run as a script).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, Sequence

import torch
from torch import Tensor, nn
from torchvision.models.feature_extraction import create_feature_extractor

from kornia_lk.pyramids.base import PyramidLevel
from kornia_lk.pyramids.pooling import strided_pools
from kornia_lk.pyramids.precision import check_precision, low_precision, to_contiguous

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "TorchvisionPyramid", "imagenet_normalize"]

#: ImageNet channel statistics (RGB) of torchvision's pretrained weights.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Geometry = tuple[tuple[float, float], tuple[float, float]]


def imagenet_normalize(images: Tensor) -> Tensor:
    """``(images - mean) / std`` with the ImageNet RGB statistics, for ``(B, 3, H, W)`` images in ``[0, 1]``."""
    mean = images.new_tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = images.new_tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (images - mean) / std


def _pair(value: float | Sequence[float], what: str) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    if isinstance(value, Sequence) and len(value) == 2 and all(isinstance(v, (int, float)) for v in value):
        return float(value[0]), float(value[1])
    raise ValueError(f"{what} must be a number or an (x, y) pair, got {value!r}")


class TorchvisionPyramid(nn.Module):
    """The outputs of chosen layers of a torchvision model, as pyramid levels with their geometry.

    The model is wrapped with :func:`torchvision.models.feature_extraction.create_feature_extractor`, which shares
    its parameters (so training the pyramid trains the model) and follows its ``train()`` / ``eval()`` mode.

    Geometry: the stride of each level is measured once, lazily, by a probe forward pass (without gradients, in
    eval mode so that batch-norm statistics are untouched) on a dummy ``probe_size`` image, as
    ``probe side / output side`` per axis, and cached per probe size. A power-of-two probe (the default 256x256)
    gives the nominal strides of the usual backbones exactly (4, 8, 16, 32 for ResNet ``layer1..layer4``),
    whatever the size of the images later aligned, whose outputs may be a pixel larger through padding.

    The offset (where level pixel 0 lies in the input, ``x = stride * u + offset``) comes from ``offset_rule``, a
    function of the stride along one axis; the default ``(stride - 1) / 2`` is exact where every downsampling
    averages a ``s x s`` window at stride ``s`` (VGG's 2x2 max-pools, ConvNeXt's patchify and downsampling
    convolutions, ``align_corners=False`` resizing). Layers centred on their window (an odd kernel ``k`` with
    padding ``(k - 1) / 2`` at stride 2, as in ResNet, RegNet, MobileNet and EfficientNet) keep output pixel
    ``u`` at input pixel ``2u``: offset 0 at every level, so pass ``offset_rule=lambda stride: 0.0`` for those
    (the named backbones of :func:`~kornia_lk.pyramids.torchvision_pyramid` carry their family's rule). A wrong
    offset shifts the level's frame: translations are unaffected, affine maps and homographies are conjugated
    by that shift. ``geometry`` overrides single levels.

    Args:
        model: any ``nn.Module`` that ``torch.fx`` can trace (all torchvision classification backbones).
        return_nodes: node names to return (see
            :func:`torchvision.models.feature_extraction.get_graph_node_names`), as a list, or a dict
            ``{node: level_name}``; levels are named by the node (list) or by ``level_name`` (dict).
        input_transform: callable applied to the ``[0, 1]`` RGB images before the model; ``None`` is ImageNet
            mean/std normalisation (:func:`imagenet_normalize`), pass ``lambda x: x`` for none.
        geometry: optional ``{level_name: (stride, offset)}`` overrides, each a number or an ``(x, y)`` pair in
            input pixels; levels not named keep the probed stride and the offset of ``offset_rule``.
        offset_rule: the offset of a level, in input pixels, from its stride along an axis; ``None`` is
            ``(stride - 1) / 2``.
        probe_size: ``(height, width)`` of the probe image.
        precision: ``"fp32"`` (default) runs the model as it is; ``"bf16"`` runs it under
            ``torch.autocast(device, torch.bfloat16)`` with a ``channels_last`` input (the model's own parameters
            are left as they are). Either way the levels come back in the input's dtype, contiguous. bf16 applies to
            float32 images and a float32 model on a device with native bfloat16 convolutions; float64 runs in
            float64, and elsewhere fp32 is used with a warning (:mod:`kornia_lk.pyramids.precision`). The default
            stays fp32 here, unlike :class:`~kornia_lk.pyramids.VGG16Pyramid`'s: bf16's accuracy was measured for
            VGG-16, not for every model this class wraps. The probe pass that measures the strides runs in fp32.

    Shape:
        - Input: ``(B, 3, H, W)`` RGB images in ``[0, 1]`` (a ``(B, 1, H, W)`` gray batch is repeated to 3 channels).
        - Output: list of :class:`PyramidLevel`, finest first (sorted by stride, ties in the given order),
          features ``(B, C_l, H_l, W_l)`` as the model computes them (converted to the input's dtype with bf16).

    Example:
        >>> from torchvision.models import resnet18
        >>> nodes = {"layer2": "l2", "layer1": "l1"}
        >>> pyramid = TorchvisionPyramid(resnet18(weights=None), nodes, offset_rule=lambda stride: 0.0)
        >>> levels = pyramid(torch.rand(1, 3, 64, 96))
        >>> [(level.name, tuple(level.features.shape[1:]), level.stride, level.offset) for level in levels]
        [('l1', (64, 16, 24), (4.0, 4.0), (0.0, 0.0)), ('l2', (128, 8, 12), (8.0, 8.0), (0.0, 0.0))]

    Your own network:
        Any module returning a list of feature maps, finest first, is already a pyramid for
        :class:`~kornia_lk.LucasKanade`: return :class:`PyramidLevel` objects where you know each level's stride
        and offset, or plain ``(B, C, H, W)`` tensors, which :func:`~kornia_lk.pyramids.as_levels` turns into
        levels of stride ``input size / map size`` and offset ``(stride - 1) / 2``:

        >>> from kornia_lk.pyramids import as_levels
        >>> class TwoScales(nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.conv1 = nn.Conv2d(3, 8, 3, padding=1)
        ...         self.conv2 = nn.Conv2d(8, 16, 3, stride=2, padding=1)
        ...     def forward(self, images):
        ...         x1 = self.conv1(images).relu()
        ...         x2 = self.conv2(x1).relu()
        ...         return [x1, PyramidLevel(x2, stride=2.0, offset=0.5, name="half")]
        >>> levels = as_levels(TwoScales()(torch.rand(1, 3, 32, 32)), 32, 32)
        >>> [level.stride + level.offset for level in levels]  # (sx, sy, ox, oy)
        [(1.0, 1.0, 0.0, 0.0), (2.0, 2.0, 0.5, 0.5)]

        ``kornia_lk.LucasKanade("affine", pyramid=TwoScales())`` then aligns on those features. To use some
        layers of a model you cannot trace, return them from its ``forward`` that way.
    """

    def __init__(
        self,
        model: nn.Module,
        return_nodes: Sequence[str] | Mapping[str, str],
        input_transform: Callable[[Tensor], Tensor] | None = None,
        geometry: Mapping[str, tuple[float | Sequence[float], float | Sequence[float]]] | None = None,
        probe_size: tuple[int, int] = (256, 256),
        precision: str = "fp32",
        offset_rule: Callable[[float], float] | None = None,
    ) -> None:
        super().__init__()
        self.precision = check_precision(precision)
        if not isinstance(model, nn.Module):
            raise ValueError(f"model must be an nn.Module, got {type(model).__name__}")
        nodes = _check_return_nodes(return_nodes)
        self.model_name = type(model).__name__.lower()  # e.g. "resnet" (what a channel selection records)
        self.backbone: str | None = None  # the named backbones' torchvision name and weights (torchvision_pyramid)
        self.weights_name: str | None = None
        if offset_rule is not None and not callable(offset_rule):
            raise ValueError(f"offset_rule must be a function of the stride or None, got {offset_rule!r}")
        self.offset_rule = offset_rule if offset_rule is not None else _half_offset
        try:
            self.extractor = create_feature_extractor(model, return_nodes=dict(nodes))
        except (ValueError, KeyError) as error:
            raise ValueError(f"return_nodes: {error}") from error
        strided_pools(self.extractor)
        self.names = [name for _, name in nodes]
        self.input_transform = input_transform if input_transform is not None else imagenet_normalize
        if not (isinstance(probe_size, Sequence) and len(probe_size) == 2 and all(int(s) > 0 for s in probe_size)):
            raise ValueError(f"probe_size must be a (height, width) pair of positive ints, got {probe_size!r}")
        self.probe_size = (int(probe_size[0]), int(probe_size[1]))
        self.geometry: dict[str, Geometry] = {}
        for name, value in (geometry or {}).items():
            if name not in self.names:
                raise ValueError(f"geometry names unknown level {name!r}; the levels are {self.names}")
            if not isinstance(value, Sequence) or len(value) != 2:
                raise ValueError(f"geometry[{name!r}] must be a (stride, offset) pair, got {value!r}")
            self.geometry[name] = (_pair(value[0], f"geometry[{name!r}] stride"), _pair(value[1], "offset"))
        self._strides: dict[tuple[int, int], dict[str, tuple[float, float]]] = {}

    def strides(self, size: tuple[int, int] | None = None) -> dict[str, tuple[float, float]]:
        """``{level_name: (sx, sy)}`` measured by a probe pass on a ``size`` (default ``probe_size``) image.

        The probe runs once per size and is cached; it uses the dtype and device of the model's first
        parameter or buffer (float32 on the CPU for a model with neither).
        """
        height, width = size if size is not None else self.probe_size
        key = (int(height), int(width))
        if key not in self._strides:
            self._strides[key] = self._probe(*key)
        return self._strides[key]

    def _probe(self, height: int, width: int) -> dict[str, tuple[float, float]]:
        reference = next(iter(self.extractor.parameters()), None)
        if reference is None:
            reference = next(iter(self.extractor.buffers()), None)
        dtype = reference.dtype if reference is not None and reference.is_floating_point() else torch.float32
        device = reference.device if reference is not None else torch.device("cpu")
        probe = torch.full((1, 3, height, width), 0.5, dtype=dtype, device=device)
        was_training = self.extractor.training
        self.extractor.eval()
        try:
            with torch.no_grad():
                outputs = self.extractor(self.input_transform(probe))
        finally:
            self.extractor.train(was_training)
        strides = {}
        for name in self.names:
            output = outputs[name]
            if not isinstance(output, Tensor) or output.ndim != 4:
                shape = tuple(output.shape) if isinstance(output, Tensor) else type(output).__name__
                raise ValueError(f"return_nodes: node for level {name!r} gives {shape}, not a (B, C, H, W) map")
            strides[name] = (width / output.shape[-1], height / output.shape[-2])
        return strides

    def level_geometry(self) -> dict[str, Geometry]:
        """``{level_name: ((sx, sy), (ox, oy))}`` of every level, overrides included."""
        result = {}
        for name, (sx, sy) in self.strides().items():
            offset = (float(self.offset_rule(sx)), float(self.offset_rule(sy)))
            result[name] = self.geometry.get(name, ((sx, sy), offset))
        return result

    def forward(self, images: Tensor) -> list[PyramidLevel]:
        if not isinstance(images, Tensor) or images.ndim != 4 or images.shape[1] not in (1, 3):
            shape = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"images must be (B, 3, H, W) RGB images in [0, 1], got {shape}")
        if images.shape[1] == 1:
            images = images.expand(-1, 3, -1, -1)
        geometry = self.level_geometry()
        low = low_precision(self.precision, images, next(self.extractor.parameters(), None))
        x = self.input_transform(images)
        if low:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(images.device.type, dtype=torch.bfloat16) if low else contextlib.nullcontext():
            outputs = self.extractor(x)
        order = sorted(range(len(self.names)), key=lambda i: (_stride_area(geometry[self.names[i]][0]), i))
        levels = []
        for i in order:
            features = outputs[self.names[i]]
            if low:
                features = to_contiguous(features, images.dtype)
            levels.append(PyramidLevel(features, *geometry[self.names[i]], name=self.names[i]))
        return levels

    def extra_repr(self) -> str:
        named = f"backbone={self.backbone!r}, weights={self.weights_name!r}, " if self.backbone is not None else ""
        return f"{named}levels={self.names}, probe_size={self.probe_size}, precision={self.precision!r}"


def _half_offset(stride: float) -> float:
    """The default offset rule: ``(stride - 1) / 2``, the centre of an ``s x s`` window at stride ``s``."""
    return (stride - 1) / 2


def _stride_area(stride: tuple[float, float]) -> float:
    """Sort key of a level: its stride area ``sx * sy``."""
    return stride[0] * stride[1]


def _check_return_nodes(return_nodes: Sequence[str] | Mapping[str, str]) -> list[tuple[str, str]]:
    """``[(node, level_name)]`` from a list or dict, with a ``ValueError`` naming ``return_nodes`` otherwise."""
    if isinstance(return_nodes, Mapping):
        pairs = list(return_nodes.items())
    elif isinstance(return_nodes, Sequence) and not isinstance(return_nodes, str):
        pairs = [(node, node) for node in return_nodes]
    else:
        raise ValueError(f"return_nodes must be a list of node names or a dict {{node: name}}, got {return_nodes!r}")
    if not pairs:
        raise ValueError("return_nodes must name at least one node")
    for node, name in pairs:
        if not isinstance(node, str) or not isinstance(name, str) or not node or not name:
            raise ValueError(f"return_nodes must hold non-empty strings, got {node!r}: {name!r}")
    names = [name for _, name in pairs]
    if len(set(names)) != len(names) or len({node for node, _ in pairs}) != len(pairs):
        raise ValueError(f"return_nodes must not repeat a node or a level name, got {return_nodes!r}")
    return pairs
