"""Pyramids from torchvision models (given as modules or by name, with torchvision's weights) and from the user's own
modules. Nothing here touches the network: torch.hub's download is replaced by one that fails as offline."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest
import torch
import torchvision
import torchvision.transforms.functional as TF
from helpers import bundled_image, fail_downloads, render
from torch import nn
from torchvision.models import (
    MobileNet_V3_Small_Weights,
    ResNet18_Weights,
    ResNet50_Weights,
    list_models,
    mobilenet_v3_small,
    resnet18,
)
from torchvision.models.feature_extraction import create_feature_extractor

import kornia_lk as kl
from kornia_lk.pyramids import (
    BACKBONE_NAMES,
    PyramidLevel,
    VGG16Pyramid,
    as_levels,
    backbone_levels,
    backbone_name,
    backbone_weights,
    make_pyramid,
    torchvision_pyramid,
    weights_cache_path,
)
from kornia_lk.pyramids.backbone import TorchvisionPyramid, imagenet_normalize
from kornia_lk.pyramids.precision import bf16_unsupported_reason
from kornia_lk.weights import WeightsUnavailableError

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


# -- torchvision backbones by name --------------------------------------------------------------------------------
#: Fast representatives of the families (building a backbone costs up to seconds); every name: the slow sweep.
NAMED = ["resnet18", "mobilenet_v3_small", "convnext_tiny"]


@pytest.fixture
def hub(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """An empty torch.hub folder in a temporary TORCH_HOME, and a download that fails as it does offline (the URLs
    asked for are recorded): weights come from files the test puts into the cache, or not at all."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch_home"))
    return fail_downloads(monkeypatch)


def _cache(weights, model: nn.Module) -> Path:
    """Write ``model``'s state dict where torchvision looks for ``weights`` (a random stand-in for the real file)."""
    path = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), path)
    return path


def _seeded_resnet18(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return resnet18(weights=None).eval()


def _reference_levels(model: nn.Module, nodes: list[str], images: torch.Tensor) -> list[torch.Tensor]:
    """The nodes' outputs of ``model`` on ImageNet-normalised images, through torchvision alone."""
    extractor = create_feature_extractor(model.eval(), nodes)
    with torch.no_grad():
        outputs = extractor(TF.normalize(images, [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]))
    return [outputs[node] for node in nodes]


class TestNames:
    @pytest.mark.parametrize(("name", "offset"), [(NAMED[0], 0.0), (NAMED[1], 0.0), (NAMED[2], "half")])
    def test_default_levels_strides_and_sizes(self, name, offset):
        torch.manual_seed(0)
        pyramid = torchvision_pyramid(name, weights=None)
        levels = pyramid(torch.rand(2, 3, 64, 96))
        expected = backbone_levels(name)
        assert [level.name for level in levels] == list(expected)
        for level, stride in zip(levels, expected.values(), strict=True):
            assert level.stride == (stride, stride), level.name
            assert tuple(level.features.shape[-2:]) == (64 // stride, 96 // stride), level.name  # stride from sizes
            # centred stride-2 layers keep u at s u; ConvNeXt's s x s patchify and 2x2 downsampling: (s - 1) / 2
            both = (stride - 1) / 2 if offset == "half" else offset
            assert level.offset == (both, both), level.name
        assert pyramid.backbone == name and pyramid.weights_name is None

    def test_documented_defaults(self):
        assert backbone_levels("resnet50") == {"relu": 2, "layer1": 4, "layer2": 8, "layer3": 16, "layer4": 32}
        assert backbone_levels("convnext_tiny") == {
            "features.1": 4,
            "features.3": 8,
            "features.5": 16,
            "features.7": 32,
        }
        assert list(backbone_levels("vgg16").values()) == [1, 2, 4, 8, 16]
        assert list(backbone_levels("vgg19_bn")) == [f"features.{i}" for i in (5, 12, 25, 38, 51)]
        left_out = set(list_models(module=torchvision.models)) - set(BACKBONE_NAMES)
        assert set(BACKBONE_NAMES) <= set(list_models(module=torchvision.models))
        unsupported = (
            "alexnet",
            "googlenet",
            "inception",
            "maxvit",
            "mnasnet",
            "shufflenet",
            "squeezenet",
            "swin",
            "vit",
        )
        assert left_out and all(name.startswith(unsupported) for name in left_out), sorted(left_out)

    @pytest.mark.parametrize(
        ("name", "nodes"),
        [
            ("resnet18", ["relu", "layer1", "layer2"]),
            ("densenet121", ["features.relu0", "features.transition1.relu", "features.transition2.relu"]),
        ],
    )
    def test_offsets_are_the_receptive_field_centres(self, name, nodes):
        """With constant positive kernels, average pools for max-pools and a constant image, every map is linear in
        the input with symmetric windows: the centroid of |d feature[u] / d image| is where level pixel u lies."""
        pyramid = torchvision_pyramid(name, weights=None, return_nodes=nodes)
        for parent in list(pyramid.extractor.modules()):
            for child_name, child in list(parent.named_children()):
                if isinstance(child, nn.MaxPool2d):
                    pool = nn.AvgPool2d(child.kernel_size, child.stride, child.padding, count_include_pad=False)
                    setattr(parent, child_name, pool)
        for module in pyramid.extractor.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.constant_(module.weight, 1.0 / module.weight[0].numel())
        pyramid.double()
        image = torch.ones(1, 3, 64, 64, dtype=torch.float64, requires_grad=True)
        ys, xs = torch.meshgrid(*(torch.arange(64, dtype=torch.float64),) * 2, indexing="ij")
        for level in pyramid(image):
            v, u = (side // 2 for side in level.features.shape[-2:])
            (grad,) = torch.autograd.grad(level.features[0, :, v, u].sum(), image, retain_graph=True)
            weight = grad.abs().sum((0, 1))
            centre = float((weight * xs).sum() / weight.sum()), float((weight * ys).sum() / weight.sum())
            expected = level.stride[0] * u + level.offset[0], level.stride[1] * v + level.offset[1]
            assert centre == pytest.approx(expected, abs=0.05), level.name  # < 0.04: the zero padding

    def test_regnet(self):
        torch.manual_seed(0)
        levels = torchvision_pyramid("regnet_x_400mf", weights=None)(torch.rand(1, 3, 64, 96))
        assert [(level.name, level.stride[0]) for level in levels] == list(backbone_levels("regnet_x_400mf").items())
        assert [tuple(level.features.shape[1:]) for level in levels][:2] == [(32, 32, 48), (32, 16, 24)]

    def test_return_nodes_and_kwargs(self):
        torch.manual_seed(0)
        pyramid = torchvision_pyramid("resnet18", None, {"layer2": "c", "maxpool": "p"}, probe_size=(128, 128))
        levels = pyramid(torch.rand(1, 3, 64, 64))
        assert [(level.name, level.stride, level.offset) for level in levels] == [
            ("p", (4.0, 4.0), (0.0, 0.0)),
            ("c", (8.0, 8.0), (0.0, 0.0)),
        ]
        assert pyramid.probe_size == (128, 128)
        with pytest.raises(ValueError, match="return_nodes: node: 'nope' is not present"):
            torchvision_pyramid("resnet18", weights=None, return_nodes=["nope"])

    def test_make_pyramid_names(self):
        assert isinstance(make_pyramid("vgg16", weights=None, levels=["relu1_1"]), VGG16Pyramid)  # the project's
        torch.manual_seed(0)
        pyramid = make_pyramid("mobilenet_v3_small", weights=None, precision=None)
        assert isinstance(pyramid, TorchvisionPyramid) and pyramid.backbone == "mobilenet_v3_small"
        assert pyramid.precision == "fp32"
        with torch.device("meta"):  # torchvision's VGG-16 (138M parameters): built without memory or init
            tv = make_pyramid("torchvision:vgg16", weights=None)
        assert tv.backbone == "vgg16" and tv.names == list(backbone_levels("vgg16"))
        assert (backbone_name("resnet50"), backbone_name("vgg16"), backbone_name("gray")) == ("resnet50", None, None)

    @pytest.mark.parametrize("name", ["resnet19", "torchvision:resnet19", "Resnet18"])
    def test_bad_names_list_the_valid_ones(self, name):
        with pytest.raises(ValueError) as error:
            make_pyramid(name)
        message = str(error.value)
        assert "resnet18" in message and "convnext_tiny" in message and "efficientnet_v2_s" in message
        assert "did you mean resnet18" in message or "(did you mean resnet18" in message
        with pytest.raises(ValueError, match="densenet121"):
            torchvision_pyramid(name.removeprefix("torchvision:"))

    def test_unsupported_torchvision_model(self):
        with pytest.raises(ValueError, match=r"'vit_b_16' is a torchvision classification model outside") as error:
            make_pyramid("vit_b_16")
        assert "TorchvisionPyramid(model, return_nodes)" in str(error.value) and "rgb" in str(error.value)

    @pytest.mark.slow
    def test_every_name(self):
        """Every name's default levels exist and have the documented strides: built on the meta device (no memory,
        no initialisation), except RegNet, whose builder computes its widths from tensors (its x/y 400mf run on
        the CPU above and in test_regnet; all RegNets share the node names)."""
        for name in BACKBONE_NAMES:
            if name.startswith("regnet_"):
                continue
            with torch.device("meta"):
                levels = torchvision_pyramid(name, weights=None)(torch.empty(1, 3, 64, 96))
            expected = backbone_levels(name)
            assert [level.name for level in levels] == list(expected), name
            for level, stride in zip(levels, expected.values(), strict=True):
                assert level.stride == (stride, stride), (name, level.name)
                assert tuple(level.features.shape[-2:]) == (64 // stride, 96 // stride), (name, level.name)


class TestWeights:
    def test_parsing(self, tmp_path):
        v1 = ResNet18_Weights.IMAGENET1K_V1
        assert backbone_weights("resnet18", v1) is v1
        for text in ("IMAGENET1K_V1", "DEFAULT", "ResNet18_Weights.IMAGENET1K_V1", "ResNet18_Weights.DEFAULT"):
            assert backbone_weights("resnet18", text) is v1, text
        assert backbone_weights("resnet50", "DEFAULT") is ResNet50_Weights.IMAGENET1K_V2
        assert backbone_weights("resnet18", None) is None
        path = tmp_path / "w.pth"
        path.write_bytes(b"")
        assert backbone_weights("resnet18", path) == path
        assert backbone_weights("resnet18", str(path)) == path

    @pytest.mark.parametrize(
        ("weights", "match"),
        [
            (ResNet50_Weights.IMAGENET1K_V1, r"ResNet50_Weights.IMAGENET1K_V1 are not weights of resnet18"),
            ("ResNet50_Weights.IMAGENET1K_V1", r"are not weights of resnet18; expected IMAGENET1K_V1 or DEFAULT"),
            ("ResNet18_Weights.IMAGENET1K_V9", r"expected IMAGENET1K_V1 or DEFAULT \(= IMAGENET1K_V1\)"),
            ("imagenet1k_v1", r"neither IMAGENET1K_V1 or DEFAULT .* nor an existing state-dict file"),
            ("missing/w.pth", r"'missing/w.pth' of resnet18: neither"),
            (3, r"weights of resnet18 must be IMAGENET1K_V1 or DEFAULT .*, a file path or None, got int"),
        ],
    )
    def test_bad_weights(self, weights, match):
        with pytest.raises(ValueError, match=match):
            backbone_weights("resnet18", weights)

    def test_offline_from_the_cache(self, hub, capsys):
        model = _seeded_resnet18(1)
        path = _cache(ResNet18_Weights.IMAGENET1K_V1, model)
        assert path == Path(os.environ["TORCH_HOME"]) / "hub" / "checkpoints" / "resnet18-f37072fd.pth"
        assert weights_cache_path(ResNet18_Weights.IMAGENET1K_V1) == path
        images = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(0))
        expected = _reference_levels(model, list(backbone_levels("resnet18")), images)
        for weights in (ResNet18_Weights.IMAGENET1K_V1, "DEFAULT"):  # the other spellings: test_parsing
            pyramid = torchvision_pyramid("resnet18", weights=weights)
            with torch.no_grad():
                levels = pyramid(images)
            for level, reference in zip(levels, expected, strict=True):
                assert torch.equal(level.features, reference), (weights, level.name)
            assert pyramid.weights_name == "ResNet18_Weights.IMAGENET1K_V1"
            assert "weights='ResNet18_Weights.IMAGENET1K_V1'" in repr(pyramid)
        assert not hub  # nothing was downloaded
        assert capsys.readouterr().out == ""

    def test_absent_offline_says_where_to_put_the_file(self, hub, capsys):
        with pytest.raises(WeightsUnavailableError) as error:
            torchvision_pyramid("mobilenet_v3_small")
        message = str(error.value)
        weights = MobileNet_V3_Small_Weights.IMAGENET1K_V1
        assert hub == [weights.url] and weights.url in message and "Temporary failure" in message
        assert str(weights_cache_path(weights)) in message and "mobilenet_v3_small-047dcff4.pth" in message
        assert "$TORCH_HOME" in message and "MobileNet_V3_Small_Weights.IMAGENET1K_V1" in message
        assert capsys.readouterr().out == ""  # torch.hub's notice goes to stderr, never into a command's JSON

    def test_a_corrupt_cached_file_is_named(self, hub):
        path = weights_cache_path(ResNet18_Weights.IMAGENET1K_V1)
        path.parent.mkdir(parents=True)
        path.write_bytes(os.urandom(256))
        with pytest.raises(ValueError, match=r"resnet18-f37072fd.pth cannot be read .*delete the file"):
            torchvision_pyramid("resnet18", weights="IMAGENET1K_V1")
        assert not hub

    def test_local_file_under_any_prefix_without_the_head(self, tmp_path):
        model = _seeded_resnet18(2)
        state = {f"module.{key}": value for key, value in model.state_dict().items() if not key.startswith("fc.")}
        path = tmp_path / "backbone.pth"
        torch.save(state, path)
        torch.manual_seed(5)  # the random initialisation the file overwrites is another one
        pyramid = torchvision_pyramid("resnet18", weights=path, return_nodes=["layer1", "layer3"])
        images = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            levels = pyramid(images)
        for level, reference in zip(levels, _reference_levels(model, ["layer1", "layer3"], images), strict=True):
            assert torch.equal(level.features, reference), level.name
        assert pyramid.weights_name == str(path) and not pyramid.training

    def test_local_file_errors(self, tmp_path):
        state = _seeded_resnet18(0).state_dict()
        path = tmp_path / "partial.pth"
        torch.save({key: value for key, value in state.items() if not key.startswith("layer2.")}, path)
        with pytest.raises(ValueError, match=r"partial.pth' lacks 25 of the 100 tensors of resnet18 .*layer2\.0"):
            torchvision_pyramid("resnet18", weights=path)
        torchvision_pyramid("resnet18", weights=path, return_nodes=["layer1"])  # layer2 is not used
        wrong = tmp_path / "wrong.pth"
        torch.save({**state, "conv1.weight": torch.zeros(8, 3, 7, 7)}, wrong)
        with pytest.raises(ValueError, match=r"wrong.pth' does not fit resnet18: .*conv1.weight"):
            torchvision_pyramid("resnet18", weights=wrong)
        twice = tmp_path / "twice.pth"
        torch.save({**{f"a.{k}": v for k, v in state.items()}, **{f"b.{k}": v for k, v in state.items()}}, twice)
        with pytest.raises(ValueError, match=r"holds the model twice, under \['a.', 'b.'\]"):
            torchvision_pyramid("resnet18", weights=twice)

    def test_normalisation_is_the_weights_own(self, hub):
        _cache(ResNet18_Weights.IMAGENET1K_V1, _seeded_resnet18(0))
        transforms = ResNet18_Weights.IMAGENET1K_V1.transforms()
        for pyramid in (torchvision_pyramid("resnet18"), torchvision_pyramid("resnet18", weights=None)):
            normalize = pyramid.input_transform
            assert normalize.mean.tolist() == pytest.approx(transforms.mean)
            assert normalize.std.tolist() == pytest.approx(transforms.std)
            images = torch.rand(2, 3, 40, 56)
            torch.testing.assert_close(normalize(images), TF.normalize(images, transforms.mean, transforms.std))
        # no resize, no crop: the levels follow the input's own size (transforms() would crop to 224x224)
        assert transforms.crop_size == [224]
        assert tuple(pyramid(torch.rand(1, 3, 40, 56))[1].features.shape[-2:]) == (10, 14)

    def test_eval_mode_for_inference(self, hub, graf):
        _cache(ResNet18_Weights.IMAGENET1K_V1, _seeded_resnet18(0))
        pyramid = make_pyramid("resnet18")
        assert not any(module.training for module in pyramid.modules())
        template = graf[0][..., 80:144, 100:196].contiguous()
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no training-mode warning: batch-norm uses its running statistics
            kl.align(template, template, warp="translation", pyramid=pyramid, iterations=1)


class TestNamedAlignment:
    def test_translation_by_name(self, hub):
        """A random (seeded) ResNet-18 standing in for its ImageNet file: align and LucasKanade take it by name and
        recover a sub-pixel translation of a real image (with layer1 and layer2 only, strides 4 and 8, the error
        is 0.3-0.6 px on this crop; the stride-2 level brings it under 0.1 px)."""
        _cache(ResNet18_Weights.IMAGENET1K_V1, _seeded_resnet18(0))
        template = bundled_image("graf1.jpg")[..., 80:144, 100:196].contiguous()  # 64x96
        truth = torch.tensor([[2.6, -1.7]])
        matrix = torch.eye(3)[None].clone()
        matrix[:, :2, 2] = truth
        reference = render(template, matrix)
        result = kl.align(template, reference, warp="translation", pyramid="resnet18")
        assert (result.params - truth).abs().max() < 0.1
        assert result.status.shape == (1, 5)  # the stride-32 level (2x3) has no pixel inside the border: NO_DATA
        assert int(result.status[0, -1]) == kl.Status.NO_DATA
        lk = kl.LucasKanade("translation", pyramid="resnet18").eval()
        with torch.no_grad():
            again = lk(template, reference)
        torch.testing.assert_close(again.params, result.params)
        assert not hub


class TestNamedPrecision:
    def test_bf16_option(self):
        torch.manual_seed(0)
        assert torchvision_pyramid("mobilenet_v3_small", weights=None, precision="bf16").precision == "bf16"
        with pytest.raises(ValueError, match="precision must be one of"):
            make_pyramid("mobilenet_v3_small", weights=None, precision="fp16")

    @needs_bf16
    def test_bf16_levels_close_to_fp32(self):
        pyramids = []
        for precision in ("fp32", "bf16"):
            torch.manual_seed(0)
            pyramids.append(torchvision_pyramid("mobilenet_v3_small", weights=None, precision=precision))
        fp32, bf16 = pyramids
        images = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            for a, b in zip(fp32(images), bf16(images), strict=True):
                assert b.features.dtype == torch.float32 and b.features.is_contiguous(), b.name
                assert (a.name, a.stride, a.offset) == (b.name, b.stride, b.offset)
                assert 0 < float((b.features - a.features).norm() / a.features.norm()) < 0.05, b.name
