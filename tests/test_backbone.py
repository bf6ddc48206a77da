"""Pyramids from torchvision models and from the user's own modules."""

from __future__ import annotations

import pytest
import torch
from helpers import bundled_image, render
from torch import nn
from torchvision.models import mobilenet_v3_small, resnet18

import kornia_lk as kl
from kornia_lk.pyramids import PyramidLevel, as_levels
from kornia_lk.pyramids.backbone import TorchvisionPyramid, imagenet_normalize
from kornia_lk.pyramids.precision import bf16_unsupported_reason

RESNET_LAYERS = ["layer1", "layer2", "layer3", "layer4"]


@pytest.fixture(scope="module")
def resnet() -> nn.Module:
    torch.manual_seed(0)
    return resnet18(weights=None).eval()


@pytest.fixture(scope="module")
def mobilenet() -> nn.Module:
    torch.manual_seed(0)
    return mobilenet_v3_small(weights=None).eval()


class TestResNet:
    def test_shapes_strides_offsets(self, resnet):
        pyramid = TorchvisionPyramid(resnet, RESNET_LAYERS)
        levels = pyramid(torch.rand(2, 3, 64, 96))
        assert [level.name for level in levels] == RESNET_LAYERS
        assert [tuple(level.features.shape) for level in levels] == [
            (2, 64, 16, 24),
            (2, 128, 8, 12),
            (2, 256, 4, 6),
            (2, 512, 2, 3),
        ]
        assert [level.stride for level in levels] == [(4.0, 4.0), (8.0, 8.0), (16.0, 16.0), (32.0, 32.0)]
        assert [level.offset for level in levels] == [(1.5, 1.5), (3.5, 3.5), (7.5, 7.5), (15.5, 15.5)]

    def test_odd_sizes_keep_the_nominal_strides(self, resnet):
        levels = TorchvisionPyramid(resnet, ["layer1", "layer2"])(torch.rand(1, 3, 70, 90))
        assert [tuple(level.features.shape[-2:]) for level in levels] == [(18, 23), (9, 12)]
        assert [level.stride for level in levels] == [(4.0, 4.0), (8.0, 8.0)]

    def test_finest_first_and_ties_in_given_order(self, resnet):
        pyramid = TorchvisionPyramid(resnet, {"layer3": "c", "layer1": "a", "layer1.0": "a0", "relu": "r"})
        levels = pyramid(torch.rand(1, 3, 64, 64))
        assert [level.name for level in levels] == ["r", "a", "a0", "c"]
        assert [level.stride[0] for level in levels] == [2.0, 4.0, 4.0, 16.0]

    def test_probe_is_cached_and_leaves_the_model_alone(self, monkeypatch):
        torch.manual_seed(0)
        model = resnet18(weights=None).train()
        running_mean = model.bn1.running_mean.clone()
        pyramid = TorchvisionPyramid(model, ["layer1"])
        calls = []
        probe = pyramid._probe
        monkeypatch.setattr(pyramid, "_probe", lambda h, w: calls.append((h, w)) or probe(h, w))
        assert pyramid.strides() == {"layer1": (4.0, 4.0)}
        assert torch.equal(model.bn1.running_mean, running_mean)  # the probe ran in eval mode, without updates
        assert pyramid.training and model.training
        with torch.no_grad():
            pyramid.eval()
            pyramid(torch.rand(1, 3, 32, 32))
            pyramid(torch.rand(1, 3, 48, 40))
        assert calls == [(256, 256)]
        assert pyramid.strides((128, 64)) == {"layer1": (4.0, 4.0)}
        pyramid.strides((128, 64))
        assert calls == [(256, 256), (128, 64)]

    def test_geometry_override(self, resnet):
        pyramid = TorchvisionPyramid(resnet, ["layer1", "layer2"], geometry={"layer2": ((8, 7.5), (3.0, 2.0))})
        levels = pyramid(torch.rand(1, 3, 64, 64))
        assert (levels[0].stride, levels[0].offset) == ((4.0, 4.0), (1.5, 1.5))
        assert (levels[1].stride, levels[1].offset) == ((8.0, 7.5), (3.0, 2.0))
        with pytest.raises(ValueError, match="unknown level 'layer9'"):
            TorchvisionPyramid(resnet, ["layer1"], geometry={"layer9": (4.0, 1.5)})
        with pytest.raises(ValueError, match="stride, offset"):
            TorchvisionPyramid(resnet, ["layer1"], geometry={"layer1": 4.0})

    def test_input_transform(self, resnet):
        seen = []

        def transform(images):
            seen.append(images.shape)
            return imagenet_normalize(images)

        pyramid = TorchvisionPyramid(resnet, ["layer1"], input_transform=transform)
        gray = torch.rand(1, 1, 32, 32)
        levels = pyramid(gray)
        assert seen[-1] == (1, 3, 32, 32) and len(seen) == 2  # the probe and the call
        expected = TorchvisionPyramid(resnet, ["layer1"])(gray.expand(-1, 3, -1, -1))
        torch.testing.assert_close(levels[0].features, expected[0].features)

    @pytest.mark.parametrize(
        ("return_nodes", "match"),
        [
            (["nope"], "return_nodes: node: 'nope' is not present"),
            ([], "return_nodes must name at least one node"),
            ("layer1", "return_nodes must be a list"),
            (["layer1", "layer1"], "return_nodes must not repeat"),
            ({"layer1": "a", "layer2": "a"}, "return_nodes must not repeat"),
            ([3], "return_nodes must hold non-empty strings"),
        ],
    )
    def test_bad_return_nodes(self, resnet, return_nodes, match):
        with pytest.raises(ValueError, match=match):
            TorchvisionPyramid(resnet, return_nodes)

    def test_node_without_a_map(self, resnet):
        pyramid = TorchvisionPyramid(resnet, ["layer1", "fc"])
        with pytest.raises(ValueError, match=r"return_nodes: node for level 'fc' gives \(1, 1000\)"):
            pyramid(torch.rand(1, 3, 64, 64))

    def test_bad_images(self, resnet):
        with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
            TorchvisionPyramid(resnet, ["layer1"])(torch.rand(1, 4, 32, 32))


class TestMobileNet:
    def test_shapes_and_strides(self, mobilenet):
        nodes = {"features.8": "s16", "features.0": "s2", "features.12": "s32", "features.1": "s4", "features.3": "s8"}
        levels = TorchvisionPyramid(mobilenet, nodes)(torch.rand(1, 3, 64, 96))
        assert [level.name for level in levels] == ["s2", "s4", "s8", "s16", "s32"]
        assert [level.stride for level in levels] == [(s, s) for s in (2.0, 4.0, 8.0, 16.0, 32.0)]
        assert [level.offset for level in levels] == [((s - 1) / 2, (s - 1) / 2) for s in (2.0, 4.0, 8.0, 16.0, 32.0)]
        assert [tuple(level.features.shape[1:]) for level in levels] == [
            (16, 32, 48),
            (16, 16, 24),
            (24, 8, 12),
            (48, 4, 6),
            (576, 2, 3),
        ]


class _TwoScales(nn.Module):
    """A user's own network: one plain map and one level with known geometry."""

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 8, 3, padding=1)
        self.conv2 = nn.Conv2d(8, 16, 3, stride=2, padding=1)

    def forward(self, images):
        x1 = self.conv1(images).relu()
        x2 = self.conv2(x1).relu()
        return [x1, PyramidLevel(x2, stride=2.0, offset=0.0, name="half")]


class TestUserModule:
    def test_as_levels(self):
        outputs = _TwoScales()(torch.rand(1, 3, 32, 48))
        levels = as_levels(outputs, 32, 48)
        geometry = [(level.stride, level.offset) for level in levels]
        assert geometry == [((1.0, 1.0), (0.0, 0.0)), ((2.0, 2.0), (0.0, 0.0))]
        assert levels[1].name == "half" and levels[1].features is outputs[1].features
        with pytest.raises(ValueError, match="pyramid level 1"):
            as_levels([outputs[0], torch.rand(8, 16)], 32, 48)

    def test_lucas_kanade_on_a_user_module(self):
        torch.manual_seed(0)
        image = bundled_image("graf1.jpg")[..., 80:144, 100:164].contiguous()
        lk = kl.LucasKanade("translation", pyramid=_TwoScales(), iterations=5)
        result = lk(image, image)
        assert torch.isfinite(result.params).all()


class TestAlignment:
    def test_resnet_features_run_and_train(self):
        torch.manual_seed(0)
        model = resnet18(weights=None).eval()
        image = bundled_image("graf1.jpg")[..., 80:144, 100:164].contiguous()
        truth = torch.tensor([[[1.0, 0.0, 0.6], [0.0, 1.0, -0.4], [0.0, 0.0, 1.0]]])
        reference = render(image, truth)
        lk = kl.LucasKanade("translation", pyramid=TorchvisionPyramid(model, ["relu", "layer1"]), iterations=10)
        result = lk(image, reference)
        assert torch.isfinite(result.params).all() and torch.isfinite(result.matrix).all()
        loss = (result.params - truth[:, :2, 2]).square().sum()
        loss.backward()
        grad = model.conv1.weight.grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


needs_bf16 = pytest.mark.skipif(
    bf16_unsupported_reason(torch.device("cpu")) is not None, reason="no bfloat16 convolutions on this CPU"
)


class TestPrecision:
    @pytest.mark.parametrize("precision", ["fp16", "BF16", None, 16])
    def test_bad_precision(self, resnet, precision):
        with pytest.raises(ValueError, match="precision must be one of 'fp32', 'bf16'"):
            TorchvisionPyramid(resnet, ["layer1"], precision=precision)

    def test_default_and_repr(self, resnet):
        assert TorchvisionPyramid(resnet, ["layer1"]).precision == "fp32"  # any model: bf16 is asked for
        assert "precision='bf16'" in repr(TorchvisionPyramid(resnet, ["layer1"], precision="bf16"))

    @needs_bf16
    def test_bf16_levels_are_fp32_nchw_and_close(self, resnet):
        nodes = ["relu", "layer1", "layer2", "layer3"]
        fp32, bf16 = (TorchvisionPyramid(resnet, nodes, precision=p) for p in ("fp32", "bf16"))
        images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            reference, levels = fp32(images), bf16(images)
        for a, b in zip(reference, levels, strict=True):
            assert b.features.dtype == torch.float32 and b.features.is_contiguous(), b.name
            assert (b.name, b.stride, b.offset, b.features.shape) == (a.name, a.stride, a.offset, a.features.shape)
            assert not torch.equal(a.features, b.features)
            assert float((b.features - a.features).norm() / a.features.norm()) < 0.03, b.name

    def test_float64_stays_float64(self):
        torch.manual_seed(0)
        model = resnet18(weights=None).double().eval()
        fp32, bf16 = (TorchvisionPyramid(model, ["layer1"], precision=p) for p in ("fp32", "bf16"))
        images = torch.rand(1, 3, 32, 32, dtype=torch.float64)
        with torch.no_grad():
            a, b = fp32(images)[0].features, bf16(images)[0].features
        assert b.dtype == torch.float64 and torch.equal(a, b)

    def test_fallback_warns_and_computes_fp32(self, resnet, monkeypatch):
        from kornia_lk.pyramids import precision as module

        monkeypatch.setattr(module, "bf16_unsupported_reason", lambda device: "no bfloat16 here (test)")
        images = torch.rand(1, 3, 32, 32)
        with pytest.warns(UserWarning, match=r"precision='bf16': no bfloat16 here \(test\)"):
            levels = TorchvisionPyramid(resnet, ["layer1"], precision="bf16")(images)
        assert torch.equal(levels[0].features, TorchvisionPyramid(resnet, ["layer1"])(images)[0].features)

    @needs_bf16
    def test_bf16_features_align_and_train(self):
        torch.manual_seed(0)
        model = resnet18(weights=None).eval()
        image = bundled_image("graf1.jpg")[..., 80:144, 100:164].contiguous()
        truth = torch.tensor([[[1.0, 0.0, 0.6], [0.0, 1.0, -0.4], [0.0, 0.0, 1.0]]])
        reference = render(image, truth)
        pyramid = TorchvisionPyramid(model, ["relu", "layer1"], precision="bf16")
        result = kl.LucasKanade("translation", pyramid=pyramid, iterations=10)(image, reference)
        assert torch.isfinite(result.params).all()
        (result.params - truth[:, :2, 2]).square().sum().backward()
        for name in ("conv1", "layer1.0.conv1"):
            grad = model.get_parameter(f"{name}.weight").grad
            assert grad is not None and grad.dtype == torch.float32, name
            assert torch.isfinite(grad).all() and grad.abs().sum() > 0, name
