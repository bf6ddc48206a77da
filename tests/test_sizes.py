"""Template and reference of different sizes, regions of interest and template masks, on real bundled images.

Known warps are rendered from the full graf image; a 96x128 region of it (or of the rendering) is aligned inside the
other image, and the recovered matrix is compared with the rendering's in each image's own pixels (closed form:
a region at offset ``O`` of the template maps by ``M O``).
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import bundled_image, perturbed_corners, render

import kornia_lk as kl
from kornia_lk.geometry import corner_error
from kornia_lk.masks import level_weights
from kornia_lk.pyramids import ImagePyramid, PyramidLevel
from kornia_lk.roi import crop_region, region_levels, used_region
from kornia_lk.sizes import pair_scale
from kornia_lk.solver import Status
from kornia_lk.warps import intrinsics_from_fov

ROI = (100, 80, 128, 96)  # x, y, w, h: a 96x128 region of the 256x320 graf image

#: Matrices recorded before different sizes existed (float64, 96x128 graf crop, gray pyramid, default options).
RECORDED = {
    "translation": [[1.0, 0.0, 2.3004331884483094], [0.0, 1.0, -1.5968857403274441], [0.0, 0.0, 1.0]],
    "affine": [
        [1.0200352940756403, 0.029928863104505925, -1.998015924521738],
        [-0.019950046747224802, 0.9901465987595253, 1.4875365214382796],
        [0.0, 0.0, 1.0],
    ],
    "homography": [
        [1.0101466113204514, 0.020058588838302548, 0.9945770652700963],
        [-0.01005889554341785, 1.0001512939043131, -1.1975823473389873],
        [0.00010016886850186458, -4.861985776813059e-05, 1.0],
    ],
    "rotation": [
        [1.0033755208330735, -0.007697680519846086, -0.5122110007738598],
        [0.01251804145978106, 1.0016396122577507, -1.3196550163160765],
        [5.422067696486881e-05, 3.572888987714792e-05, 0.9948339586290136],
    ],
    "max_size": [
        [1.0094758372247357, 0.022093678871468698, 0.922648266133976],
        [-0.011458063628323644, 1.0007576972974779, -1.1301067634301885],
        [8.758271818016763e-05, -3.05851440777097e-05, 1.0],
    ],
}


@pytest.fixture(scope="module")
def full() -> torch.Tensor:
    """The bundled 256x320 graf image."""
    return bundled_image("graf1.jpg")


@pytest.fixture(scope="module")
def offset(full) -> torch.Tensor:
    """``full_from_crop`` of :data:`ROI`."""
    return crop_region(full, ROI)[1]


def _truths(full: torch.Tensor) -> dict[str, tuple[torch.Tensor, object]]:
    height, width = full.shape[-2:]
    rotation = kl.Rotation(intrinsics_from_fov(60.0, height, width))
    return {
        "translation": (kl.Translation().matrix(torch.tensor([[3.3, -2.6]])), "translation"),
        "affine": (torch.tensor([[[1.02, 0.03, -2.0], [-0.02, 0.99, 1.5], [0.0, 0.0, 1.0]]]), "affine"),
        "homography": (torch.tensor([[[1.01, 0.02, 1.0], [-0.01, 1.0, -1.2], [3e-5, -2e-5, 1.0]]]), "homography"),
        "rotation": (rotation.matrix(torch.tensor([[0.004, -0.006, 0.01]])), rotation),
    }


def _region_error(matrix: torch.Tensor, truth: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Mean corner error, in reference pixels, over the region's corners (maps of full template pixels)."""
    return corner_error(matrix @ offset, truth @ offset, ROI[3], ROI[2])


class TestRegionInsideReference:
    @pytest.mark.parametrize("name", ["translation", "affine", "homography", "rotation"])
    def test_roi_recovers_the_warp_in_full_template_pixels(self, full, offset, name):
        truth, warp = _truths(full)[name]
        reference = render(full, truth).clamp(0, 1)
        result = kl.align(full, reference, warp=warp, pyramid="gray", roi=ROI)
        assert result.converged.all(), result.status
        assert _region_error(result.matrix, truth, offset).item() < 0.1  # measured 0.001-0.016 px
        if name == "rotation":  # still K R K^-1 with the full image's K: the angle itself is recovered
            assert warp.error(result.params, torch.tensor([[0.004, -0.006, 0.01]])).item() < 2e-4

    @pytest.mark.parametrize("name", ["translation", "affine", "homography"])
    def test_crop_image_inside_larger_reference(self, full, offset, name):
        truth, warp = _truths(full)[name]
        reference = render(full, truth).clamp(0, 1)
        crop = crop_region(full, ROI)[0]
        result = kl.align(crop, reference, warp=warp, pyramid="gray", init=offset[None], prewarp=False)
        # The crop's matrix is the full image's composed with the crop offset: M O.
        assert corner_error(result.matrix, truth @ offset, ROI[3], ROI[2]).item() < 0.1
        by_roi = kl.align(full, reference, warp=warp, pyramid="gray", roi=ROI)  # the same crop's pyramid
        assert _region_error(result.matrix @ torch.linalg.inv(offset), by_roi.matrix, offset).item() < 0.01

    def test_larger_template_inside_smaller_reference(self, full, offset):
        truth, _ = _truths(full)["homography"]
        reference = crop_region(render(full, truth).clamp(0, 1), ROI)[0]  # 96x128 of a 256x320 template
        inverse = torch.linalg.inv(offset)
        result = kl.align(full, reference, warp="homography", pyramid="gray", init=inverse[None], prewarp=False)
        # Reference pixels are O^-1 of the full rendering's: the truth is O^-1 M.
        assert _region_error(result.matrix, inverse @ truth, offset).item() < 0.1  # measured 0.015 px

    def test_prewarp_of_a_larger_reference_into_the_template(self, full, offset):
        truth, _ = _truths(full)["homography"]
        reference = render(full, truth).clamp(0, 1)
        crop = crop_region(full, ROI)[0]
        start = perturbed_corners(truth @ offset, ROI[3], ROI[2], pixels=2.0, seed=4)
        assert corner_error(start, truth @ offset, ROI[3], ROI[2]).item() > 0.5
        result = kl.align(crop, reference, warp="homography", pyramid="gray", init=start)  # pre-warped
        assert corner_error(result.matrix, truth @ offset, ROI[3], ROI[2]).item() < 0.1

    def test_max_size_resizes_both_by_one_factor(self, full, offset):
        truth, _ = _truths(full)["affine"]
        reference = render(full, truth).clamp(0, 1)
        crop = crop_region(full, ROI)[0]
        seen = []

        def pyramid(images):
            seen.append(tuple(images.shape[-2:]))
            return ImagePyramid(3, mode="gray")(images)

        result = kl.align(
            crop, reference, warp="affine", pyramid=pyramid, init=offset[None], max_size=160, prewarp=False
        )
        assert set(seen) == {(48, 64), (128, 160)}  # the reference's 320 px side to 160: both halved
        assert corner_error(result.matrix, truth @ offset, ROI[3], ROI[2]).item() < 0.15  # measured 0.016 px
        assert pair_scale((96, 128), (256, 320), (48, 64)) == (0.5, 0.5)

    def test_batches_of_references_and_of_starts(self, full, offset):
        truths = torch.cat([_truths(full)["affine"][0], _truths(full)["homography"][0]])
        references = render(full, truths).clamp(0, 1)
        crop = crop_region(full, ROI)[0]
        result = kl.align(crop, references, warp="homography", pyramid="gray", init=offset[None], prewarp=False)
        assert corner_error(result.matrix, truths @ offset, ROI[3], ROI[2]).max().item() < 0.1
        starts = torch.stack([offset, offset @ kl.Translation().matrix(torch.tensor([[1.5, -1.0]]))[0]])
        many = kl.align(crop, references[:1], warp="homography", pyramid="gray", init=starts)
        assert corner_error(many.matrix, truths[:1] @ offset, ROI[3], ROI[2]).max().item() < 0.1


@pytest.fixture(scope="module")
def image() -> torch.Tensor:
    """A 96x128 crop of graf, float64."""
    return bundled_image("graf1.jpg")[..., 60:156, 80:208].double().contiguous()


class TestSameSizeUnchanged:
    """Images of one size give the results of the layer before different sizes existed (:data:`RECORDED`)."""

    def _case(self, image: torch.Tensor, name: str) -> tuple[torch.Tensor, dict]:
        height, width = image.shape[-2:]
        f64 = dict(dtype=torch.float64)
        if name == "translation":
            return kl.Translation().matrix(torch.tensor([[2.3, -1.6]], **f64)), dict(warp="translation")
        if name == "affine":
            truth = torch.tensor([[[1.02, 0.03, -2.0], [-0.02, 0.99, 1.5], [0.0, 0.0, 1.0]]], **f64)
            return truth, dict(warp="affine", pyramid="gray")
        if name == "rotation":
            rotation = kl.Rotation(intrinsics_from_fov(60.0, height, width, **f64))
            return rotation.matrix(torch.tensor([[0.004, -0.006, 0.01]], **f64)), dict(warp=rotation, pyramid="gray")
        truth = torch.tensor([[[1.01, 0.02, 1.0], [-0.01, 1.0, -1.2], [1e-4, -5e-5, 1.0]]], **f64)
        return truth, dict(warp="homography", pyramid="gray")

    @pytest.mark.parametrize("name", ["translation", "affine", "homography", "rotation", "max_size"])
    def test_recorded_results(self, image, name):
        truth, options = self._case(image, "homography" if name == "max_size" else name)
        reference = render(image, truth).clamp(0, 1)
        if name == "max_size":
            options = {**options, "max_size": 64}
        options = {**options, "coarse_tol": None}  # the layer recorded ran ``tol`` on every level
        result = kl.align(image, reference, **options)
        recorded = torch.tensor(RECORDED[name], dtype=torch.float64)
        torch.testing.assert_close(result.matrix[0], recorded, atol=1e-6, rtol=0.0)
        # The coarse levels' looser default tolerance moves the final warp by far less than the finest level's tol.
        default = kl.align(image, reference, **{**options, "coarse_tol": 0.1})
        assert corner_error(default.matrix, recorded[None], *image.shape[-2:]).item() < 1e-3
        if name == "homography":  # a mask of ones and a region that is the whole image change nothing
            ones = torch.ones(1, 1, *image.shape[-2:], dtype=torch.bool)
            whole = (0, 0, image.shape[-1], image.shape[-2])
            again = kl.align(image, reference, mask=ones, roi=whole, **options)
            torch.testing.assert_close(again.matrix[0], recorded, atol=1e-6, rtol=0.0)


class TestAlignLevels:
    def test_levels_of_different_sizes(self, full, offset):
        truth, _ = _truths(full)["homography"]
        reference = render(full, truth).clamp(0, 1)
        lk = kl.LucasKanade("homography", pyramid="gray")
        template_levels = region_levels(lk.levels(crop_region(full, ROI)[0]), ROI)
        reference_levels = lk.levels(reference)[: len(template_levels)]
        assert [tuple(level.features.shape[-2:]) for level in template_levels] == [(96, 128), (48, 64), (24, 32)]
        assert [tuple(level.features.shape[-2:]) for level in reference_levels] == [(256, 320), (128, 160), (64, 80)]
        result = lk.align_levels(template_levels, reference_levels)
        assert _region_error(result.matrix, truth, offset).item() < 0.1
        prepared = lk.prepare(template_levels)
        torch.testing.assert_close(lk.align_levels(prepared, reference_levels).matrix, result.matrix)
        costs = lk.cost_at(template_levels, reference_levels, truth)
        assert costs.cost.shape == (3, 1) and (costs.overlap > 0.99).all()

    def test_mismatched_levels_are_refused_with_what_is_expected(self, full):
        lk = kl.LucasKanade("translation", pyramid="gray")
        template_levels = lk.levels(crop_region(full, ROI)[0])
        reference_levels = lk.levels(full)
        with pytest.raises(ValueError, match=r"same, non-zero number of levels, got 3 and 4 .*different sizes"):
            lk.align_levels(template_levels, reference_levels)
        match = r"level level2: template stride \(4.0, 4.0\) and reference stride \(8.0, 8.0\) differ"
        with pytest.raises(ValueError, match=match):
            lk.align_levels(template_levels, reference_levels[1:4])
        rgb = kl.LucasKanade("translation", pyramid="rgb").levels(full)[:3]
        with pytest.raises(ValueError, match="same number of channels"):
            lk.align_levels(template_levels, rgb)


@pytest.fixture(scope="module")
def occluded() -> dict:
    """A 120x160 graf template whose 60x70 block shows another image (an overlay), a reference rendered from the
    clean image, and the mask of the block."""
    image = bundled_image("graf1.jpg")[..., 40:160, 60:220].contiguous()
    height, width = image.shape[-2:]
    template = image.clone()
    template[..., 20:80, 30:100] = bundled_image("leuven1.jpg")[..., 20:80, 30:100]
    mask = torch.ones(1, 1, height, width, dtype=torch.bool)
    mask[..., 20:80, 30:100] = False
    return {"image": image, "template": template, "mask": mask}


class TestMask:
    @pytest.mark.parametrize("warp", ["translation", "affine", "homography"])
    def test_mask_removes_the_bias_of_an_overlay(self, occluded, warp):
        template, mask = occluded["template"], occluded["mask"]
        height, width = template.shape[-2:]
        truths = {
            "translation": kl.Translation().matrix(torch.tensor([[4.3, -3.1]])),
            "affine": torch.tensor([[[1.03, 0.02, -3.0], [-0.02, 0.98, 2.0], [0.0, 0.0, 1.0]]]),
            "homography": perturbed_corners(torch.eye(3)[None], height, width, 6.0, seed=2),
        }
        truth = truths[warp]
        reference = render(occluded["image"], truth).clamp(0, 1)
        plain = kl.align(template, reference, warp=warp, pyramid="gray")
        masked = kl.align(template, reference, warp=warp, pyramid="gray", mask=mask)
        plain_error = corner_error(plain.matrix, truth, height, width).item()
        masked_error = corner_error(masked.matrix, truth, height, width).item()
        assert masked.converged.all()
        assert masked_error < 0.05, masked_error  # measured 0.002-0.015 px
        assert plain_error > 5 * masked_error, (plain_error, masked_error)  # measured 0.024-0.29 px
        assert masked.quality is not None and float(masked.quality) > float(plain.quality) - 1e-6

    def test_uniform_soft_mask_is_a_plain_weight(self, occluded):
        template = occluded["image"]
        shifted = render(template, kl.Translation().matrix(torch.tensor([[1.7, 0.6]]))).clamp(0, 1)
        half = torch.full((1, 1, *template.shape[-2:]), 0.5)
        plain = kl.align(template, shifted, warp="affine", pyramid="gray")
        weighted = kl.align(template, shifted, warp="affine", pyramid="gray", mask=half)
        torch.testing.assert_close(weighted.matrix, plain.matrix, atol=1e-5, rtol=0.0)
        torch.testing.assert_close(weighted.overlap, plain.overlap, atol=1e-5, rtol=0.0)

    def test_all_zero_mask_is_no_data_with_the_start_kept(self, occluded):
        template = occluded["image"]
        zeros = torch.zeros(1, 1, *template.shape[-2:])
        start = kl.Translation().matrix(torch.tensor([[1.0, 2.0]]))
        result = kl.align(template, template, warp="translation", pyramid="gray", mask=zeros, init=start)
        assert (result.status == Status.NO_DATA).all() and (result.final_status == Status.NO_DATA).all()
        assert torch.isfinite(result.matrix).all() and torch.equal(result.matrix, start)
        assert torch.isnan(result.cost).all() and (result.iterations == 0).all()
        assert float(result.quality) == 0.0

    def test_one_mask_per_alignment(self, occluded):
        template = occluded["image"]
        truth = kl.Translation().matrix(torch.tensor([[2.0, -1.0], [2.0, -1.0]]))
        references = render(template, truth).clamp(0, 1)
        masks = torch.ones(2, 1, *template.shape[-2:])
        masks[1] = 0.0
        result = kl.LucasKanade("translation", pyramid="gray")(template, references, mask=masks)
        assert result.final_status.tolist() == [int(Status.CONVERGED), int(Status.NO_DATA)]
        assert corner_error(result.matrix[:1], truth[:1], *template.shape[-2:]).item() < 0.02

    def test_prepared_template_carries_its_mask(self, occluded):
        lk = kl.LucasKanade("homography", pyramid="gray")
        template_levels = lk.levels(occluded["template"])
        truth = perturbed_corners(torch.eye(3)[None], *occluded["template"].shape[-2:], 4.0, seed=5)
        reference_levels = lk.levels(render(occluded["image"], truth).clamp(0, 1))
        direct = lk.align_levels(template_levels, reference_levels, mask=occluded["mask"])
        prepared = lk.prepare(template_levels, mask=occluded["mask"])
        torch.testing.assert_close(lk.align_levels(prepared, reference_levels).matrix, direct.matrix)
        with pytest.raises(ValueError, match="mask: a prepared template carries its mask"):
            lk.align_levels(prepared, reference_levels, mask=occluded["mask"])

    def test_mask_and_roi_on_the_full_template(self, full, offset):
        truth, _ = _truths(full)["affine"]
        reference = render(full, truth).clamp(0, 1)
        mask = torch.ones(1, 1, *full.shape[-2:])
        mask[..., :, :160] = 0.0  # the region's left half (columns 100-159) is ignored
        result = kl.align(full, reference, warp="affine", pyramid="gray", roi=ROI, mask=mask)
        assert _region_error(result.matrix, truth, offset).item() < 0.1
        assert used_region(full, mask, ROI).sum().item() == 96 * (228 - 160)

    def test_level_weights_against_their_definition(self):
        generator = torch.Generator().manual_seed(3)
        mask = (torch.rand(1, 1, 11, 14, generator=generator) > 0.15).float()
        mask[..., 2, 5] = 0.4  # a soft weight
        levels = [
            PyramidLevel(torch.zeros(1, 1, 11, 14)),
            PyramidLevel(torch.zeros(1, 1, 5, 7), stride=2.0, offset=0.5),
            PyramidLevel(torch.zeros(1, 1, 3, 3), stride=(4.6, 3.7), offset=(1.8, 1.35)),
        ]
        for level, weights in zip(levels, level_weights(mask, levels), strict=True):
            (sx, sy), (ox, oy) = level.stride, level.offset
            for row in range(weights.shape[-2]):
                for col in range(weights.shape[-1]):
                    cx, cy = sx * col + ox, sy * row + oy
                    xs = [x for x in range(14) if abs(x - cx) <= sx + 1e-9]
                    ys = [y for y in range(11) if abs(y - cy) <= sy + 1e-9]
                    window = mask[0, 0][ys][:, xs]
                    expected = 0.0 if bool((window == 0).any()) else float(window.mean())
                    assert math.isclose(float(weights[0, 0, row, col]), expected, abs_tol=1e-6), (level, row, col)


class TestBadInput:
    @pytest.mark.parametrize(
        ("mask", "message"),
        [
            (torch.ones(1, 1, 32, 31), r"mask must be a \(1, 1, 32, 32\) tensor"),
            (torch.ones(1, 32, 32), r"mask must be a \(1, 1, 32, 32\) tensor"),
            (torch.ones(1, 3, 32, 32), r"mask must be a \(1, 1, 32, 32\) tensor"),
            (torch.ones(2, 1, 32, 32), "mask batch must be 1 or the number of alignments"),
            (torch.ones(1, 1, 32, 32, dtype=torch.uint8), "mask must be a bool tensor or floating-point"),
            (torch.full((1, 1, 32, 32), 255.0), r"mask values must lie in \[0, 1\]"),
            (torch.full((1, 1, 32, 32), -0.5), r"mask values must lie in \[0, 1\]"),
            (torch.full((1, 1, 32, 32), math.nan), r"mask values must lie in \[0, 1\]"),
            ([[1.0]], "mask must be a"),
        ],
    )
    def test_bad_mask(self, mask, message):
        image = torch.rand(1, 3, 32, 32)
        with pytest.raises(ValueError, match=message):
            kl.align(image, image, mask=mask)
        with pytest.raises(ValueError, match=message):
            kl.LucasKanade("translation", pyramid="gray")(image, image, mask=mask)

    @pytest.mark.parametrize(
        ("roi", "message"),
        [
            ((20, 0, 20, 20), r"x \+ w = 40 > 32"),
            ((0, 30, 8, 8), r"y \+ h = 38 > 32"),
            ((-1, 0, 8, 8), "x and y must be >= 0"),
            ((0, 0, 1, 8), "at least 2x2"),
            ((0.0, 0, 8, 8), "4 ints"),
            ((0, 0, 8), "4 ints"),
        ],
    )
    def test_bad_roi(self, roi, message):
        image = torch.rand(1, 3, 32, 32)
        with pytest.raises(ValueError, match=f"roi.*{message}"):
            kl.align(image, image, roi=roi)

    def test_different_channels_are_refused(self):
        with pytest.raises(ValueError, match="same number of channels"):
            kl.align(torch.rand(1, 3, 32, 32), torch.rand(1, 1, 40, 48))
