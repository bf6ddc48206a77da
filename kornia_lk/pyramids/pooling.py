"""2x2 max pooling for the CNN pyramids, with a faster inference path for contiguous (NCHW) CPU features.

ATen's CPU max pooling of NCHW features runs about ten times slower than the same pooling of channels-last features
(one 64x224x224 VGG-16 map: 19 ms against 1.1 ms on an AVX2 CPU, one thread). Two elementwise maxima over strided
views, rows first, give the same values in NCHW in about 1.6 ms; without a graph to build the pyramids use them:
:class:`~kornia_lk.pyramids.VGG16Pyramid` directly, :class:`~kornia_lk.pyramids.TorchvisionPyramid` through its
traced graph (:func:`strided_pools`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, fx, nn

__all__ = ["max_pool_2x2", "strided_pools"]


def max_pool_2x2(x: Tensor) -> Tensor:
    """``F.max_pool2d(x, kernel_size=2, stride=2)`` of ``(B, C, H, W)`` features: ``(B, C, H // 2, W // 2)``.

    Contiguous CPU features outside autograd take the maximum of row pairs, then of column pairs (the same values,
    NaN included: a window holding a NaN gives NaN); channels-last features, other devices and a graph that
    reaches ``x`` use ``max_pool2d`` itself (its gradient goes to one maximum of a window).

    Example:
        >>> x = torch.arange(16.0).view(1, 1, 4, 4)
        >>> max_pool_2x2(x)[0, 0].tolist()
        [[5.0, 7.0], [13.0, 15.0]]
    """
    tracked = torch.is_grad_enabled() and x.requires_grad
    small = x.ndim != 4 or min(x.shape[-2:]) < 2  # max_pool2d's own error for a window larger than the map
    if tracked or small or x.device.type != "cpu" or not x.is_contiguous():
        return F.max_pool2d(x, kernel_size=2, stride=2)
    height, width = (x.shape[-2] // 2) * 2, (x.shape[-1] // 2) * 2
    x = x[..., :height, :width]
    rows = torch.maximum(x[..., 0::2, :], x[..., 1::2, :])
    return torch.maximum(rows[..., 0::2], rows[..., 1::2])


def strided_pools(graph_module: fx.GraphModule) -> int:
    """Call :func:`max_pool_2x2` where the traced ``graph_module`` calls an ``nn.MaxPool2d`` of a 2x2 window at
    stride 2 (no padding, dilation or ``ceil_mode``, no indices returned), in place; returns how many calls it
    replaced. Only the graph changes: the modules, shared with the model that was traced, are not touched."""
    replaced = 0
    for node in graph_module.graph.nodes:
        if node.op == "call_module" and _is_2x2_pool(graph_module.get_submodule(node.target)):
            node.op, node.target = "call_function", max_pool_2x2
            replaced += 1
    if replaced:
        graph_module.graph.lint()
        graph_module.recompile()
    return replaced


def _is_2x2_pool(module: nn.Module) -> bool:
    """Whether ``module`` is an ``nn.MaxPool2d`` computing what :func:`max_pool_2x2` computes."""
    if type(module) is not nn.MaxPool2d:
        return False
    pairs = [module.kernel_size, module.stride, module.padding, module.dilation]
    kernel, stride, padding, dilation = (tuple(v) if isinstance(v, (tuple, list)) else (v, v) for v in pairs)
    plain = not module.ceil_mode and not module.return_indices
    return plain and kernel == (2, 2) and stride == (2, 2) and padding == (0, 0) and dilation == (1, 1)
