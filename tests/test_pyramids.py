"""Pyramid wrappers and conventions: fit_size, resize_images, ResizedPyramid, CroppedPyramid, ImagePyramid options,
and every pyramid on float32 / float64, CPU / CUDA."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from kornia_lk.pyramids import (
    CroppedPyramid,
    DenseSIFTPyramid,
    ImagePyramid,
    PyramidLevel,
    ResizedPyramid,
    VGG16Pyramid,
    as_levels,
    compose_geometry,
    fit_size,
    make_pyramid,
    resize_geometry,
    resize_images,
)

DEVICES = [
    "cpu",
    pytest.param(
        "cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none here)")
    ),
]
DTYPES = [torch.float32, torch.float64]


def _images(*shape: int, seed: int = 0, dtype=torch.float32, device="cpu") -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(*shape, generator=generator, dtype=torch.float64).to(device=device, dtype=dtype)


# -- fit_size -------------------------------------------------------------------------------------------------------
class TestFitSize:
    @pytest.mark.parametrize(
        ("size", "max_size", "expected"),
        [
            ((750, 1333), 480, (270, 480)),
            ((1333, 750), 480, (480, 270)),
            ((480, 640), 640, (480, 640)),  # already fits: unchanged
            ((150, 225), 480, (150, 225)),  # never up
            ((100, 100), 37, (37, 37)),
            ((3, 1000), 100, (2, 100)),  # sides at least 2
            ((1, 1000), 100, (1, 100)),  # ... but never up
            ((750, 1333), (224, 224), (224, 224)),  # a pair: exactly that, even up
            ((20, 30), [64, 48], (64, 48)),
            ((750, 1333), None, (750, 1333)),
        ],
    )
    def test_sizes(self, size: tuple[int, int], max_size, expected: tuple[int, int]) -> None:
        assert fit_size(*size, max_size) == expected

    def test_numpy_ints(self) -> None:
        assert fit_size(np.int64(750), np.int32(1333), np.int64(480)) == (270, 480)
        assert all(type(side) is int for side in fit_size(np.int64(750), np.int64(1333), (np.int64(20), 30)))

    def test_same_rule_as_before(self) -> None:
        """align(max_size=) and the mosaic's frame_size rounded ``side * max_size / longer``, sides >= 2."""
        for height in range(2, 70, 3):
            for width in range(2, 90, 7):
                for max_size in (2, 5, 16, 33, 64):
                    scale = min(1.0, max_size / max(height, width))
                    expected = (max(2, round(height * scale)), max(2, round(width * scale)))
                    assert fit_size(height, width, max_size) == expected, (height, width, max_size)

    @pytest.mark.parametrize("max_size", [1, 0, -5, 2.5, "480", True, (224,), (224, 0), (224.0, 224), (1, 2, 3)])
    def test_bad_max_size(self, max_size) -> None:
        with pytest.raises(ValueError, match="max_size"):
            fit_size(100, 100, max_size)

    @pytest.mark.parametrize("size", [(0, 10), (10, -1), (10.0, 10)])
    def test_bad_image_size(self, size) -> None:
        with pytest.raises(ValueError, match="image size"):
            fit_size(*size, 10)


# -- resize_images and the resize map -------------------------------------------------------------------------------
class TestResizeImages:
    def test_same_as_interpolate(self) -> None:
        images = _images(2, 3, 50, 70)
        expected = F.interpolate(images, size=(20, 31), mode="bilinear", align_corners=False, antialias=True)
        assert torch.equal(resize_images(images, (20, 31)), expected)

    def test_same_size_is_the_input(self) -> None:
        images = _images(1, 3, 20, 30)
        assert resize_images(images, (20, 30)) is images

    def test_not_clamped(self) -> None:
        resized = resize_images(torch.full((1, 1, 8, 8), -1.5), (3, 5))
        torch.testing.assert_close(resized, torch.full((1, 1, 3, 5), -1.5))

    def test_bad_images(self) -> None:
        with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
            resize_images(torch.rand(3, 8, 8), (4, 4))

    def test_the_resize_map(self) -> None:
        """A linear ramp ``x`` resized keeps ``x = s u + (s - 1) / 2`` at its pixel centres (away from the border
        where the antialiasing filter is truncated)."""
        width, small = 64, 16
        ramp = torch.arange(width, dtype=torch.float64).expand(1, 1, 8, width)
        resized = resize_images(ramp, (2, small))
        (sx, _), (ox, _) = resize_geometry((8, width), (2, small))
        u = torch.arange(small, dtype=torch.float64)
        torch.testing.assert_close(resized[0, 0, 0, 2:-2], (sx * u + ox)[2:-2])


# -- ResizedPyramid -------------------------------------------------------------------------------------------------
def _old_align_levels(pyramid, images: torch.Tensor, max_size: int) -> list[PyramidLevel]:
    """What align(max_size=) computed before ResizedPyramid: the reference for unchanged numbers."""
    height, width = images.shape[-2:]
    scale = min(1.0, max_size / max(height, width))
    size = (max(2, round(height * scale)), max(2, round(width * scale)))
    sx, sy = width / size[1], height / size[0]
    outer = ((sx, sy), ((sx - 1) / 2, (sy - 1) / 2))
    resized = images
    if tuple(images.shape[-2:]) != size:
        resized = F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)
    levels = as_levels(pyramid(resized), *size)
    return [PyramidLevel(lv.features, *compose_geometry(outer, (lv.stride, lv.offset)), lv.name) for lv in levels]


class TestResizedPyramid:
    @pytest.mark.parametrize(("size", "max_size"), [((96, 128), 64), ((101, 37), 50), ((64, 80), 100), ((90, 91), 31)])
    def test_same_numbers_as_align_did(self, size: tuple[int, int], max_size: int) -> None:
        images = _images(2, 3, *size)
        pyramid = ImagePyramid(3, min_size=4)
        got = ResizedPyramid(pyramid, max_size)(images)
        expected = _old_align_levels(pyramid, images, max_size)
        assert len(got) == len(expected)
        for a, b in zip(got, expected, strict=True):
            assert torch.equal(a.features, b.features)
            assert (a.stride, a.offset, a.name) == (b.stride, b.offset, b.name)

    def test_geometry_in_original_pixels(self) -> None:
        levels = ResizedPyramid(ImagePyramid(2, min_size=4), (30, 40))(_images(1, 3, 60, 120))
        assert [tuple(level.features.shape[-2:]) for level in levels] == [(30, 40), (15, 20)]
        assert levels[0].stride == (3.0, 2.0) and levels[0].offset == (1.0, 0.5)
        assert levels[1].stride == (6.0, 4.0) and levels[1].offset == (2.5, 1.5)

    def test_plain_tensor_levels(self) -> None:
        def pyramid(images: torch.Tensor) -> list[torch.Tensor]:
            return [images, F.avg_pool2d(images, 2)]

        levels = ResizedPyramid(pyramid, 32)(_images(1, 1, 64, 64))
        assert [(level.stride, level.offset) for level in levels] == [
            ((2.0, 2.0), (0.5, 0.5)),
            ((4.0, 4.0), (1.5, 1.5)),
        ]

    def test_no_resize(self) -> None:
        images = _images(1, 3, 40, 40)
        plain = ImagePyramid(2, min_size=4)(images)
        for max_size in (None, 40, 100, (40, 40)):
            levels = ResizedPyramid(ImagePyramid(2, min_size=4), max_size)(images)
            assert all(torch.equal(a.features, b.features) for a, b in zip(levels, plain, strict=True))
            assert [(a.stride, a.offset) for a in levels] == [(b.stride, b.offset) for b in plain]

    def test_a_module_with_its_pyramid(self) -> None:
        pyramid = ResizedPyramid(ImagePyramid(2), 64)
        assert isinstance(pyramid.pyramid, ImagePyramid) and "max_size=64" in repr(pyramid)
        assert make_pyramid(pyramid) is pyramid

    def test_bad_arguments(self) -> None:
        with pytest.raises(ValueError, match="max_size"):
            ResizedPyramid(ImagePyramid(), 0)
        with pytest.raises(ValueError, match="pyramid"):
            ResizedPyramid("rgb", 64)
        with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
            ResizedPyramid(ImagePyramid(), 64)(torch.rand(3, 32, 32))


# -- CroppedPyramid -------------------------------------------------------------------------------------------------
class TestCroppedPyramid:
    def test_crops_and_keeps_geometry(self) -> None:
        images = _images(1, 3, 64, 64)
        plain = ImagePyramid(3, min_size=4)(images)
        cropped = CroppedPyramid(ImagePyramid(3, min_size=4), 2, min_size=16)(images)
        assert [tuple(level.features.shape[-2:]) for level in cropped] == [(60, 60), (28, 28), (12, 12)]
        for a, b in zip(cropped, plain, strict=True):
            if a.features.shape == b.features.shape:  # below min_size: whole
                assert a.offset == b.offset
                continue
            assert a.stride == b.stride
            assert a.offset == (b.offset[0] + 2 * b.stride[0], b.offset[1] + 2 * b.stride[1])
            assert torch.equal(a.features, b.features[..., 2:-2, 2:-2])

    def test_bad_arguments(self) -> None:
        with pytest.raises(ValueError, match="margin"):
            CroppedPyramid(ImagePyramid(), -1)
        with pytest.raises(ValueError, match="min_size"):
            CroppedPyramid(ImagePyramid(), 1, min_size=0)


# -- ImagePyramid conventions ---------------------------------------------------------------------------------------
class TestImagePyramidOptions:
    def test_names_are_0_based(self) -> None:
        levels = ImagePyramid(3, min_size=4)(_images(1, 3, 32, 32))
        assert [level.name for level in levels] == ["level0", "level1", "level2"]
        sift = DenseSIFTPyramid(num_levels=2, min_size=4)(_images(1, 3, 48, 48))
        assert [level.name for level in sift] == ["dsift0", "dsift1"]

    def test_normalize_std(self) -> None:
        images = _images(2, 3, 32, 32)
        levels = ImagePyramid(2, min_size=4, normalize="std")(images * 0.5 + 0.2)
        raw = ImagePyramid(2, min_size=4)(images)
        zeros, ones = torch.zeros(2, 3, dtype=torch.float64), torch.ones(2, 3, dtype=torch.float64)
        for level, plain in zip(levels, raw, strict=True):
            features = level.features.double()
            torch.testing.assert_close(features.mean(dim=(-2, -1)), zeros, atol=1e-6, rtol=0)
            torch.testing.assert_close(features.std(dim=(-2, -1)), ones, atol=1e-5, rtol=0)
            mean = plain.features.mean(dim=(-2, -1), keepdim=True)
            std = plain.features.std(dim=(-2, -1), keepdim=True)
            torch.testing.assert_close(level.features, (plain.features - mean) / std, atol=1e-5, rtol=1e-5)
        assert "normalize='std'" in repr(ImagePyramid(normalize="std"))

    @pytest.mark.parametrize("normalize", [True, False, "l2", 1])
    def test_normalize_must_be_std_or_none(self, normalize) -> None:
        with pytest.raises(ValueError, match="normalize must be 'std' or None"):
            ImagePyramid(normalize=normalize)

    def test_old_bool_gets_a_hint(self) -> None:
        with pytest.raises(ValueError, match="normalize='std'"):
            ImagePyramid(normalize=True)


# -- boundaries -----------------------------------------------------------------------------------------------------
class TestBoundaries:
    """Bad settings and inputs give a ValueError (or TypeError) naming the argument, not an error inside torch."""

    @pytest.mark.parametrize(
        ("make", "error", "words"),
        [
            (lambda: ImagePyramid(min_size=0), ValueError, "min_size"),
            (lambda: ImagePyramid(min_size=-4), ValueError, "min_size"),
            (lambda: ImagePyramid(min_size=2.5), TypeError, "min_size"),
            (lambda: ImagePyramid(num_levels=2.0), TypeError, "num_levels"),
            (lambda: ImagePyramid(num_levels=True), TypeError, "num_levels"),
            (lambda: DenseSIFTPyramid(min_size=0), ValueError, "min_size"),
            (lambda: DenseSIFTPyramid(num_levels=True), TypeError, "num_levels"),
            (lambda: CroppedPyramid(ImagePyramid(), 2.5), TypeError, "margin"),
            (lambda: CroppedPyramid(ImagePyramid(), 2, min_size=0), ValueError, "min_size"),
            (lambda: CroppedPyramid("rgb", 2), ValueError, "pyramid"),
            (lambda: PyramidLevel(torch.zeros(1, 1, 4, 4), stride=0.0), ValueError, "stride"),
            (lambda: PyramidLevel(torch.zeros(1, 1, 4, 4), stride=float("nan")), ValueError, "stride"),
            (lambda: PyramidLevel(torch.zeros(1, 1, 4, 4), offset=float("inf")), ValueError, "offset"),
            (lambda: PyramidLevel(np.zeros((1, 1, 4, 4))), ValueError, "features"),
            (lambda: PyramidLevel(torch.zeros(1, 1, 40, 40)).cropped(1.5), TypeError, "margin"),
        ],
    )
    def test_settings(self, make, error, words) -> None:
        with pytest.raises(error, match=words):
            make()

    @pytest.mark.parametrize(
        "pyramid", [ImagePyramid(2, min_size=4), DenseSIFTPyramid(2, min_size=4), ResizedPyramid(ImagePyramid(2), 16)]
    )
    @pytest.mark.parametrize(
        ("images", "words"),
        [
            (torch.zeros(0, 3, 32, 32), "at least one image"),
            (torch.zeros(1, 0, 32, 32), r"at least one image|channels|\(B, 3, H, W\)"),
            (torch.zeros(1, 3, 32, 32, dtype=torch.uint8), "floating-point"),
            (torch.zeros(3, 32, 32), r"\(B, "),
        ],
    )
    def test_images(self, pyramid, images, words) -> None:
        with pytest.raises(ValueError, match=words):
            pyramid(images)

    @pytest.mark.parametrize("size", [(0, 8), (8, 8.5), (8,), "8x8", None])
    def test_resize_size(self, size) -> None:
        with pytest.raises(ValueError, match="size"):
            resize_images(torch.rand(1, 3, 16, 16), size)


# -- dtype and device -----------------------------------------------------------------------------------------------
def _image_pyramid() -> ImagePyramid:
    return ImagePyramid(3, min_size=4)


def _sift_pyramid() -> DenseSIFTPyramid:
    return DenseSIFTPyramid(num_levels=2, min_size=4)


def _cropped_pyramid() -> CroppedPyramid:
    return CroppedPyramid(ImagePyramid(3, min_size=4), 2, min_size=8)


def _resized_pyramid() -> ResizedPyramid:
    return ResizedPyramid(DenseSIFTPyramid(num_levels=2, min_size=4), 40)


def _vgg_pyramid() -> VGG16Pyramid:
    return VGG16Pyramid(levels=["relu1_2", "relu2_2"], weights=None, normalize="std", precision="fp32")


PYRAMIDS = {
    "image": _image_pyramid,
    "image-std": lambda: ImagePyramid(3, mode="gray", min_size=4, normalize="std"),
    "sift": _sift_pyramid,
    "cropped": _cropped_pyramid,
    "resized": _resized_pyramid,
    "vgg16": _vgg_pyramid,
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
@pytest.mark.parametrize("name", sorted(PYRAMIDS))
def test_dtype_and_device_follow_the_input(name: str, dtype: torch.dtype, device: str) -> None:
    """Features come out in the input's dtype and on its device; the geometry is the same numbers everywhere, and
    the features agree with the float64 CPU ones to the dtype's precision."""
    torch.manual_seed(0)
    pyramid = PYRAMIDS[name]()
    images = _images(2, 3, 56, 64, dtype=torch.float64)
    with torch.no_grad():
        if name == "vgg16":  # its weights are parameters: they move with the module, the others hold none
            reference = pyramid.double()(images)
            pyramid = pyramid.to(device=device, dtype=dtype)
        else:
            reference = pyramid(images)
        levels = pyramid(images.to(device=device, dtype=dtype))
    assert len(levels) == len(reference) > 1
    tolerance = {torch.float32: 1e-4, torch.float64: 1e-10}[dtype]
    for level, expected in zip(levels, reference, strict=True):
        assert level.features.dtype == dtype
        assert level.features.device.type == device
        assert level.features.shape == expected.features.shape
        assert (level.stride, level.offset, level.name) == (expected.stride, expected.offset, expected.name)
        assert all(isinstance(v, float) for v in (*level.stride, *level.offset))
        scale = float(expected.features.abs().max()) or 1.0
        torch.testing.assert_close(
            level.features.double().cpu(), expected.features, rtol=tolerance, atol=tolerance * scale
        )
        matrix = level.input_from_level()
        assert matrix.dtype == dtype and matrix.device.type == device


# -- the pyramid's step down by slices ------------------------------------------------------------------------------
class TestPyramidDown:
    @pytest.mark.parametrize("shape", [(1, 1, 224, 224), (2, 3, 57, 64), (1, 2, 3, 9), (1, 1, 17, 4), (1, 3, 2, 8)])
    @pytest.mark.parametrize("dtype", DTYPES, ids=["float32", "float64"])
    def test_equals_kornia_pyrdown(self, shape: tuple[int, ...], dtype: torch.dtype) -> None:
        from kornia.geometry.transform import pyrdown

        from kornia_lk.pyramids.binomial import pyramid_down

        images = _images(*shape, dtype=dtype)
        tolerance = {torch.float32: 1e-6, torch.float64: 1e-14}[dtype]
        torch.testing.assert_close(pyramid_down(images), pyrdown(images), rtol=0, atol=tolerance)

    def test_blur_is_the_binomial_convolution_and_differentiable(self) -> None:
        from kornia_lk.pyramids.binomial import binomial_blur

        images = _images(1, 2, 7, 9, dtype=torch.float64)
        taps = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0], dtype=torch.float64)
        kernel = (taps[:, None] * taps[None, :] / 256.0).expand(2, 1, 5, 5)
        expected = F.conv2d(F.pad(images, (2, 2, 2, 2), mode="reflect"), kernel, groups=2)
        torch.testing.assert_close(binomial_blur(images), expected, rtol=0, atol=1e-14)
        assert torch.autograd.gradcheck(binomial_blur, (images.clone().requires_grad_(),))

    def test_all_finite(self) -> None:
        from kornia_lk.checks import all_finite

        values = torch.rand(3, 4)
        assert all_finite(values)
        for bad in (float("nan"), float("inf"), -float("inf")):
            spoiled = values.clone()
            spoiled[1, 2] = bad
            assert not all_finite(spoiled)
        assert all_finite(torch.full((4,), 3e38))  # a sum that overflows: every entry is still finite
