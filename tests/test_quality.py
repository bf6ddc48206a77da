"""Alignment quality: the gradient NCC of template and warped reference on real images, against a NumPy/OpenCV
reference, its invariances, batches, sizes and masks, and ``AlignmentResult.quality`` from the LK layer."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import bundled_image, bundled_matrix, perturbed_corners

import kornia_lk
from kornia_lk.mosaic import warped_gradient_ncc as mosaic_ncc
from kornia_lk.pyramids import PyramidLevel
from kornia_lk.quality import (
    GOOD_QUALITY,
    QUALITY_MAX_SIZE,
    image_quality,
    quality_level,
    warped_gradient_ncc,
    with_quality,
)
from kornia_lk.result import AlignmentResult

pytestmark = pytest.mark.usefixtures("one_thread")


def shifted(x: float, y: float = 0.0) -> torch.Tensor:
    return torch.tensor([[[1.0, 0.0, x], [0.0, 1.0, y], [0.0, 0.0, 1.0]]])


class TestImageQuality:
    def test_ranks_the_true_warp_above_wrong_ones(self, graf):
        template, reference, truth = graf
        right = float(image_quality(template, reference, truth[None]))
        assert right > 0.8
        h, w = template.shape[-2:]
        off = torch.cat([perturbed_corners(truth[None], h, w, pixels, seed=0) for pixels in (2.0, 8.0)])
        two, eight = image_quality(template, reference, off).tolist()
        assert right > two > eight and eight < GOOD_QUALITY < right
        other = bundled_image("leuven1.jpg")
        other = F.interpolate(other, size=(h, w), mode="bilinear", antialias=True).clamp(0, 1)
        assert abs(float(image_quality(template, other, torch.eye(3)[None]))) < 0.1

    def test_matches_a_numpy_opencv_reference(self, graf):
        """Identity warp, one gray channel at its own size: 3x3 Sobel gradients (replicated border), zero-mean over
        the image, NCC over both directions."""
        cv2 = pytest.importorskip("cv2")
        template, reference, _ = graf
        a, b = template.mean(1, keepdim=True), reference.mean(1, keepdim=True)
        score = float(image_quality(a.double(), b.double(), torch.eye(3, dtype=torch.float64)[None], max_size=None))

        def gradients(image: torch.Tensor) -> np.ndarray:
            array = image[0, 0].double().numpy()
            gx = cv2.Sobel(array, cv2.CV_64F, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
            gy = cv2.Sobel(array, cv2.CV_64F, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
            stacked = np.stack([gx, gy]).reshape(2, -1)
            return stacked - stacked.mean(axis=1, keepdims=True)

        ga, gb = gradients(a), gradients(b)
        expected = (ga * gb).sum() / np.sqrt((ga * ga).sum() * (gb * gb).sum())
        assert score == pytest.approx(float(expected), abs=1e-9)

    def test_flat_images_score_zero(self, graf):
        template = graf[0]
        flat = torch.full_like(template, 0.4)
        assert float(image_quality(flat, template, torch.eye(3)[None])) == 0.0
        assert float(image_quality(template, flat, torch.eye(3)[None])) == 0.0

    def test_gain_bias_and_sign_of_the_matrix(self, graf):
        template, reference, truth = graf
        right = image_quality(template, reference, truth[None])
        dimmed = image_quality(template, 0.5 * reference + 0.1, truth[None])
        negative = image_quality(template, reference, -3.0 * truth[None])  # one warp, another scale
        torch.testing.assert_close(dimmed, right, atol=1e-5, rtol=0)
        torch.testing.assert_close(negative, right, atol=1e-6, rtol=0)

    def test_batch_equals_one_at_a_time(self, graf):
        template, reference, truth = graf
        matrices = torch.stack([truth, truth @ shifted(3.0)[0], shifted(1e4)[0]])
        batch = image_quality(template, reference, matrices)
        single = torch.cat([image_quality(template, reference, m[None]) for m in matrices])
        assert batch.shape == (3,) and float(batch[2]) == 0.0  # warped out of the reference
        torch.testing.assert_close(batch, single, atol=1e-6, rtol=0)
        pairs = image_quality(template.expand(3, -1, -1, -1), reference.expand(3, -1, -1, -1), matrices)
        torch.testing.assert_close(pairs, batch, atol=1e-6, rtol=0)

    def test_reference_of_another_size(self, graf):
        """A crop of the reference as template: the crop's offset is the warp, whatever the sizes."""
        _, reference, _ = graf
        crop = reference[..., 40:168, 60:252]  # 192 x 128
        score = float(image_quality(crop, reference, shifted(60.0, 40.0)))
        assert score > 0.99
        assert float(image_quality(crop, reference, shifted(63.0, 40.0))) < 0.6

    def test_template_mask(self, graf):
        """Half the template replaced by noise: masking that half out restores the score."""
        template, reference, truth = graf
        noisy = template.clone()
        noisy[..., :, 160:] = torch.rand(1, 3, 256, 160, generator=torch.Generator().manual_seed(0))
        mask = torch.zeros(1, 1, 256, 320, dtype=torch.bool)
        mask[..., :, :150] = True
        plain = float(image_quality(template, reference, truth[None], mask=mask))
        unmasked = float(image_quality(noisy, reference, truth[None]))
        masked = float(image_quality(noisy, reference, truth[None], mask=mask))
        assert unmasked < 0.5 < masked and masked == pytest.approx(plain, abs=0.02)
        with pytest.raises(ValueError, match="mask must be"):
            warped_gradient_ncc(quality_level(template), quality_level(reference), truth[None], mask=mask[..., :100])

    def test_level_size_and_bad_inputs(self):
        level = quality_level(torch.rand(2, 3, 480, 960))
        assert tuple(level.features.shape) == (2, 1, 160, QUALITY_MAX_SIZE) and level.stride == (3.0, 3.0)
        with pytest.raises(ValueError, match=r"matrix must be a \(B, 3, 3\)"):
            image_quality(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8), torch.eye(3))
        with pytest.raises(ValueError, match="reference must be"):
            image_quality(torch.rand(1, 3, 8, 8), torch.rand(2, 3, 8, 8), torch.eye(3).expand(3, 3, 3))


class TestResultQuality:
    def test_forward_and_align_fill_it_align_levels_does_not(self, graf):
        truth = graf[2]
        small = [F.interpolate(image, scale_factor=0.5, mode="bilinear", antialias=True) for image in graf[:2]]
        lk = kornia_lk.LucasKanade("homography", pyramid="gray", iterations=20).eval()
        half = torch.diag(torch.tensor([0.5, 0.5, 1.0]))
        start = half @ truth @ torch.linalg.inv(half)
        result = lk(*small, init=start[None])
        assert result.quality.shape == (1,) and float(result.quality) > 0.8
        torch.testing.assert_close(result.quality, image_quality(*small, result.matrix))
        assert lk.align_levels(lk.levels(small[0]), lk.levels(small[1])).quality is None
        functional = kornia_lk.align(*small, warp="homography", pyramid="gray", init=start[None], iterations=20)
        torch.testing.assert_close(functional.quality, result.quality)
        assert not functional.quality.requires_grad

    def test_converged_but_wrong_scores_low(self, graf):
        """A start far off on the lighting pair: gray LK runs away; the quality says so whatever converged says."""
        template, reference = bundled_image("leuven1.jpg"), bundled_image("leuven4.jpg")
        truth = bundled_matrix("leuven_H1to4.txt")
        h, w = template.shape[-2:]
        start = perturbed_corners(truth[None], h, w, 9.0, seed=0)
        result = kornia_lk.align(template, reference, pyramid="gray", init=start, max_size=160, iterations=20)
        assert float(result.error(truth, h, w)) > 20.0 and float(result.quality) < 0.2

    def test_positional_results_keep_working(self):
        warp = kornia_lk.Translation()
        params = torch.zeros(1, 2)
        fields = (warp.matrix(params), params, torch.zeros(1), torch.zeros(1, 1), torch.zeros(1, 1), torch.ones(1))
        result = AlignmentResult(*fields, torch.ones(1, dtype=torch.long), warp)
        assert result.quality is None and dataclasses.fields(AlignmentResult)[-1].name == "quality"
        image = F.avg_pool2d(torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(1)), 3, 1, 1)
        assert float(with_quality(result, image, image).quality) == pytest.approx(1.0, abs=1e-5)

    def test_mosaic_uses_the_same_function(self):
        assert mosaic_ncc is warped_gradient_ncc
        level = PyramidLevel(torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(2)))
        assert float(warped_gradient_ncc(level, level, torch.eye(3)[None])[0]) == pytest.approx(1.0, abs=1e-5)
