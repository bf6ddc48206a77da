"""The CNN pyramids' 2x2 max pooling: the strided inference path against ``max_pool2d``."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import kornia_lk.pyramids.vgg as vgg_module
from kornia_lk.pyramids import VGG16Pyramid
from kornia_lk.pyramids.pooling import max_pool_2x2


@pytest.mark.parametrize("shape", [(1, 3, 8, 8), (2, 5, 9, 7), (1, 64, 28, 30), (3, 1, 2, 3)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_inference_path_equals_max_pool2d(shape, dtype) -> None:
    """Bit for bit, odd sides cropped as ``max_pool2d`` crops them, with NaN and infinities in some windows."""
    generator = torch.Generator().manual_seed(sum(shape))
    x = torch.randn(*shape, generator=generator).to(dtype)
    x.view(-1)[:: max(1, x.numel() // 7)] = float("nan")
    x.view(-1)[1 :: max(1, x.numel() // 5)] = float("-inf")
    x.view(-1)[2 :: max(1, x.numel() // 3)] = float("inf")
    with torch.no_grad():
        expected = F.max_pool2d(x, kernel_size=2, stride=2)
        pooled = max_pool_2x2(x)
    assert pooled.shape == expected.shape and pooled.dtype == dtype
    assert torch.equal(pooled.isnan(), expected.isnan()) and bool(pooled.isnan().any())
    assert torch.equal(pooled.nan_to_num(0.0), expected.nan_to_num(0.0))


def test_graph_channels_last_and_small_maps_use_max_pool2d() -> None:
    """With a graph to build the gradient is ``max_pool2d``'s (one maximum per window); channels-last features
    keep their layout; a map narrower than the window is refused as ``max_pool2d`` refuses it."""
    x = torch.randn(2, 3, 6, 6, dtype=torch.float64, requires_grad=True)
    reference = x.detach().clone().requires_grad_(True)
    max_pool_2x2(x).sum().backward()
    F.max_pool2d(reference, kernel_size=2, stride=2).sum().backward()
    assert torch.equal(x.grad, reference.grad) and float(x.grad.sum()) == 2 * 3 * 9
    last = torch.randn(1, 8, 6, 6).contiguous(memory_format=torch.channels_last)
    pooled = max_pool_2x2(last)
    assert pooled.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(pooled, F.max_pool2d(last, kernel_size=2, stride=2))
    with pytest.raises(RuntimeError):
        max_pool_2x2(torch.zeros(1, 1, 1, 4))


def test_vgg16_levels_are_those_of_max_pool2d(monkeypatch) -> None:
    """The VGG-16 pyramid (fp32, NCHW) gives the levels it gave with ``max_pool2d``, digit for digit."""
    pyramid = VGG16Pyramid(weights=None, precision="fp32").eval()
    images = torch.rand(2, 3, 37, 45, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        fast = pyramid(images)
        monkeypatch.setattr(vgg_module, "max_pool_2x2", lambda x: F.max_pool2d(x, kernel_size=2, stride=2))
        plain = pyramid(images)
    assert len(fast) == len(plain) == len(pyramid.levels)
    for a, b in zip(fast, plain, strict=True):
        assert torch.equal(a.features, b.features) and a.stride == b.stride
