"""Feature precision of the CNN pyramids: bfloat16 convolutions under autocast, features handed over in the input dtype.

``precision="bf16"`` runs a CNN pyramid's network under :func:`torch.autocast` with ``torch.bfloat16`` and
``channels_last`` activations, where the device has bfloat16 convolutions; its levels are then converted back to
the input's dtype as contiguous ``(B, C, H, W)`` maps, so that the solver sees the same kind of tensor as with
``precision="fp32"``. The rules (one place, used by :class:`~kornia_lk.pyramids.VGG16Pyramid` and
:class:`~kornia_lk.pyramids.TorchvisionPyramid`):

- **Which inputs.** bf16 applies to float32 images with a float32 network. float64 images run in float64 (as with
  ``"fp32"``, bit for bit: a float64 caller asks for precision, e.g. ``gradcheck``, and autocast itself leaves
  float64 alone); float16 / bfloat16 images run as they are.
- **Which devices.** Those with native bfloat16 convolutions. CPU: oneDNN available and enabled
  (``torch.backends.mkldnn``) with bfloat16 convolutions (``torch.ops.mkldnn._is_mkldnn_bf16_supported()``), and on
  x86 AVX512-BF16 or AMX (``torch.cpu._is_avx512_bf16_supported()`` / ``_is_amx_tile_supported()``; on a plain
  AVX-512 CPU oneDNN emulates bfloat16, slower than fp32). CUDA: ``torch.cuda.is_bf16_supported()`` without
  emulation (Ampere and later). Elsewhere the pyramid computes in fp32: silently for the default precision (which
  is "bf16 where the device has it"), with a :class:`UserWarning` where ``"bf16"`` was asked for.
- **What comes out.** Level features in the input's dtype. bf16 levels are copied to contiguous NCHW (the solver
  needs that layout); fp32 levels are what the network computes, as before (NCHW for NCHW images).

Gradients flow through autocast as usual (the convolutions' backward runs in bfloat16, the parameters' gradients
come back in float32), so a trainable pyramid can use ``"bf16"`` too.
"""

from __future__ import annotations

import platform
import warnings
import weakref

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "DEFAULT_PRECISION",
    "PRECISIONS",
    "LowPrecisionWeights",
    "bf16_unsupported_reason",
    "check_precision",
    "low_precision",
    "to_contiguous",
]

#: Values of ``precision=`` (and of the command line's ``--precision``).
PRECISIONS = ("fp32", "bf16")

#: :class:`~kornia_lk.pyramids.VGG16Pyramid`'s precision when none is given (and the command line's), chosen by
#: the alignment accuracy against fp32 on the lighting and Oxford benchmarks (the figures: ``docs/lighting.md``).
DEFAULT_PRECISION = "bf16"

#: Elements of one block of :func:`to_contiguous`'s channels-last -> NCHW copy (fits the CPU's L2 cache).
_BLOCK_ELEMENTS = 1 << 17


def check_precision(precision: object) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ``ValueError`` naming ``precision``.

    Example:
        >>> check_precision("bf16")
        'bf16'
    """
    if not isinstance(precision, str) or precision not in PRECISIONS:  # a str subclass must be one of the two
        raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")
    return precision


def bf16_unsupported_reason(device: torch.device) -> str | None:
    """Why ``device`` has no native bfloat16 convolutions (the rule of this module), or ``None`` where it has them."""
    if device.type == "cpu":
        mkldnn = torch.backends.mkldnn
        if not (mkldnn.is_available() and mkldnn.enabled):
            return "oneDNN (torch.backends.mkldnn) is not available or not enabled"
        try:
            supported = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            supported = False
        if not supported:
            return "oneDNN has no bfloat16 convolutions for this CPU"
        if platform.machine().lower() in ("x86_64", "amd64", "i386", "i686") and not _x86_native_bf16():
            return "this CPU has neither AVX512-BF16 nor AMX (oneDNN would emulate bfloat16, slower than fp32)"
        return None
    if device.type == "cuda":
        try:
            supported = torch.cuda.is_bf16_supported(including_emulation=False)
        except TypeError:  # older torch: no emulation argument
            supported = torch.cuda.is_bf16_supported()
        return None if supported else "this CUDA device has no native bfloat16 (Ampere or later needed)"
    return f"bfloat16 autocast is not supported here on {device.type} devices"


def _x86_native_bf16() -> bool:
    """Whether this x86 CPU has AVX512-BF16 or AMX tiles (the instructions oneDNN's fast bf16 kernels use)."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(check()) for check in checks if check is not None)


def low_precision(precision: str, images: Tensor, weight: Tensor | None, warn: bool = True) -> bool:
    """Whether a pyramid of ``precision`` runs its network in bfloat16 on ``images`` (see the module's rules).

    Args:
        precision: ``"fp32"`` or ``"bf16"``.
        images: the pyramid's input.
        weight: a parameter of the network (its dtype decides with the images'), or ``None``.
        warn: warn where ``"bf16"`` falls back to fp32 on this device (``False`` for the default precision, which
            is documented to fall back).
    """
    if precision != "bf16" or images.dtype != torch.float32:
        return False
    if weight is not None and weight.dtype != torch.float32:
        return False
    reason = bf16_unsupported_reason(images.device)
    if reason is not None:
        if warn:
            warnings.warn(f"precision='bf16': {reason}; the features are computed in fp32", UserWarning, stacklevel=2)
        return False
    return True


def to_contiguous(features: Tensor, dtype: torch.dtype) -> Tensor:
    """``features`` as a contiguous ``(B, C, H, W)`` tensor of ``dtype`` (values converted exactly, or rounded once).

    A channels-last CPU tensor is copied a block of rows at a time: the one-piece ``.to(memory_format=...)``
    scatters every read over all ``C`` output planes and runs several times slower on 64-channel maps. The copy is
    the same either way; where autograd records it (a graph is being built) the one-piece copy is used.

    Example:
        >>> x = torch.rand(2, 8, 6, 5).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        >>> y = to_contiguous(x, torch.float32)
        >>> y.dtype, y.is_contiguous(), torch.equal(y, x.float())
        (torch.float32, True, True)
    """
    if features.is_contiguous():
        return features.to(dtype)
    if features.device.type != "cpu" or features.ndim != 4 or (torch.is_grad_enabled() and features.requires_grad):
        return features.to(dtype, memory_format=torch.contiguous_format)
    batch, channels, height, width = features.shape
    out = torch.empty(features.shape, dtype=dtype, device=features.device)
    rows = max(1, _BLOCK_ELEMENTS // max(channels * width, 1))
    for b in range(batch):
        for top in range(0, height, rows):
            out[b, :, top : top + rows].copy_(features[b, :, top : top + rows])
    return out


class LowPrecisionWeights:
    """bfloat16 copies of convolution weights for passes that build no graph, made once and remade when a weight
    changes (an optimiser step or ``load_state_dict`` writes it in place, ``.to()`` moves it).

    Under :func:`torch.autocast` every call casts each float32 weight to bfloat16 again (VGG-16's 14.7 million
    convolution weights: about 3 ms a 224x224 frame on the development CPU); the copies cost half the weights'
    memory once. Where autocast would record a graph for the weights (grad mode on and a weight that requires
    grad), the convolution runs as usual, so training is unchanged. Copies and pickles of a module start with no
    cached weights.
    """

    def __init__(self) -> None:
        self._copies: dict[int, tuple] = {}

    def __deepcopy__(self, memo: dict) -> LowPrecisionWeights:
        return LowPrecisionWeights()

    def __getstate__(self) -> dict:
        return {}

    def __setstate__(self, state: dict) -> None:
        self._copies = {}

    def conv2d(self, conv: nn.Conv2d, x: Tensor) -> Tensor:
        """``conv(x)`` for bfloat16 ``x`` (channels last) under autocast, with the cached bfloat16 weights where no
        graph is built."""
        weight, bias = conv.weight, conv.bias
        if torch.is_grad_enabled() and (weight.requires_grad or (bias is not None and bias.requires_grad)):
            return conv(x)
        stamp = _stamp(weight) + (() if bias is None else _stamp(bias))
        cached = self._copies.get(id(conv))
        if cached is None or cached[0]() is not conv or cached[1] != stamp:
            low_weight = weight.detach().to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
            low_bias = None if bias is None else bias.detach().to(torch.bfloat16)
            cached = self._copies[id(conv)] = (weakref.ref(conv), stamp, low_weight, low_bias)
        return F.conv2d(x, cached[2], cached[3], conv.stride, conv.padding, conv.dilation, conv.groups)


def _stamp(tensor: Tensor) -> tuple:
    """What changes when a parameter's values may have: its object, in-place writes, storage, dtype and device."""
    return (id(tensor), tensor._version, tensor.data_ptr(), tensor.dtype, tensor.device)
