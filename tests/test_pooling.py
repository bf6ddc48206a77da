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


def test_torchvision_pyramid_pools_through_the_traced_graph(monkeypatch) -> None:
    """A torchvision VGG's 2x2 pools become :func:`max_pool_2x2` calls in the pyramid's traced graph (the same
    levels, the model itself untouched); a ResNet's 3x3 pool at stride 2 with padding stays ``nn.MaxPool2d``."""
    import torchvision

    import kornia_lk.pyramids.backbone as backbone_module
    from kornia_lk.pyramids import TorchvisionPyramid
    from kornia_lk.pyramids.pooling import strided_pools

    torch.manual_seed(0)
    model = torchvision.models.vgg11(weights=None).eval()
    nodes = ["features.1", "features.4", "features.9"]
    images = torch.rand(1, 3, 40, 48, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected = model.features[:10]((images - 0.45) / 0.226)  # the model's own forward to features.9
    pyramid = TorchvisionPyramid(model, nodes, input_transform=lambda x: (x - 0.45) / 0.226)
    calls = [node.target for node in pyramid.extractor.graph.nodes if node.op == "call_function"]
    assert calls.count(max_pool_2x2) == 2, "the two pools before features.9"
    assert all(type(model.features[i]) is torch.nn.MaxPool2d for i in (2, 5)), "the model keeps its modules"
    monkeypatch.setattr(backbone_module, "strided_pools", lambda graph_module: 0)
    plain = TorchvisionPyramid(model, nodes, input_transform=lambda x: (x - 0.45) / 0.226)
    with torch.no_grad():
        fast, slow = pyramid(images), plain(images)
    for a, b in zip(fast, slow, strict=True):
        assert torch.equal(a.features, b.features)
    assert torch.equal(fast[-1].features, expected)
    resnet = torchvision.models.resnet18(weights=None).eval()
    traced = TorchvisionPyramid(resnet, ["layer1", "layer2"]).extractor
    assert strided_pools(traced) == 0
    assert [n for n in traced.graph.nodes if n.op == "call_module" and n.target == "maxpool"]
