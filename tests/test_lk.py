"""The LK layer: recovery of known warps on real images, batching, gradients, degenerate cases, bad input."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import bundled_image, perturbed_corners, render
from torch import nn

import kornia_lk as kl
from kornia_lk.geometry import corner_error
from kornia_lk.pyramids import CroppedPyramid, ImagePyramid, PyramidLevel
from kornia_lk.solver import Status
from kornia_lk.warps import intrinsics_from_fov


@pytest.fixture(scope="module")
def image() -> torch.Tensor:
    """A real 256x320 image (graf), cropped to 200x240 to keep the tests quick."""
    return bundled_image("graf1.jpg")[..., 20:220, 40:280].contiguous()


def crop_margin(image: torch.Tensor, margin: int) -> torch.Tensor:
    return image[..., margin:-margin, margin:-margin]


class TestRecovery:
    """Known warps rendered from a real image are recovered (template = image, reference = rendering)."""

    def test_homography(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(3, 3, 3), height, width, pixels=10.0, seed=1)
        reference = render(image, truth)
        result = kl.align(image, reference, warp="homography", pyramid="rgb")
        error = corner_error(result.matrix, truth, height, width)
        assert result.converged.all()
        assert error.max() < 0.05, error

    def test_affine(self, image):
        height, width = image.shape[-2:]
        truth = torch.tensor([[[1.03, 0.04, -4.0], [-0.03, 0.98, 3.0], [0.0, 0.0, 1.0]]])
        result = kl.align(image, render(image, truth), warp="affine", pyramid="gray")
        assert result.converged.all()
        assert corner_error(result.matrix, truth, height, width).max() < 0.05
        assert result.params.shape == (1, 6)

    def test_translation(self, image):
        height, width = image.shape[-2:]
        shift = torch.tensor([[6.3, -4.7]])
        truth = kl.Translation().matrix(shift)
        result = kl.align(image, render(image, truth), warp="translation", pyramid="rgb")
        assert result.converged.all()
        torch.testing.assert_close(result.params, shift, atol=0.02, rtol=0.0)
        assert corner_error(result.matrix, truth, height, width).max() < 0.05

    def test_rotation(self, image):
        height, width = image.shape[-2:]
        K = intrinsics_from_fov(60.0, height, width)
        warp = kl.Rotation(K)
        truth = torch.tensor([[0.01, -0.03, 0.02], [-0.02, 0.02, -0.01]])
        reference = render(image, warp.matrix(truth))
        result = kl.align(image, reference, warp=warp, pyramid="rgb")
        error = warp.error(result.params, truth)
        assert result.converged.all()
        assert error.max() < 1e-3, error

    def test_rotation_by_fov_and_init_matrix(self, image):
        height, width = image.shape[-2:]
        warp = kl.Rotation.from_fov(50.0, height, width)
        truth = torch.tensor([[0.0, 0.05, 0.0]])
        reference = render(image, warp.matrix(truth))
        init = warp.matrix(torch.tensor([[0.0, 0.04, 0.0]]))
        result = kl.align(image, reference, warp="rotation", fov=50.0, init=init)
        assert warp.error(result.params, truth).item() < 1e-3

    def test_max_size_reports_input_pixels(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=6.0, seed=3)
        reference = render(image, truth)
        result = kl.align(image, reference, warp="homography", max_size=120)
        assert corner_error(result.matrix, truth, height, width).item() < 0.25

    def test_identical_images_converge_immediately(self, image):
        result = kl.align(image, image, warp="homography")
        assert result.converged.all()
        torch.testing.assert_close(result.matrix, torch.eye(3)[None], atol=1e-4, rtol=0)
        assert (result.iterations <= 2).all()


class TestCroppedLevels:
    def test_geometry_is_kept(self, image):
        levels = ImagePyramid(3, mode="rgb")(image)
        for level in levels:
            cropped = level.cropped(3)
            torch.testing.assert_close(cropped.features, level.features[..., 3:-3, 3:-3])
            # Level pixel (u, v) of the crop is pixel (u + 3, v + 3) of the level: the same input-image point.
            point = torch.tensor([5.0, 7.0, 1.0])
            torch.testing.assert_close(
                cropped.input_from_level() @ point, level.input_from_level() @ (point + torch.tensor([3.0, 3.0, 0.0]))
            )
        assert levels[0].cropped(0) is levels[0]
        small = PyramidLevel(torch.zeros(1, 1, 15, 40))
        assert small.cropped(2) is small  # smaller side below min_size
        assert small.cropped(2, min_size=8).features.shape[-2:] == (11, 36)
        assert small.cropped(8, min_size=8) is small  # nothing would be left
        with pytest.raises(ValueError, match="margin"):
            levels[0].cropped(-1)

    def test_cropped_pyramid(self, image):
        pyramid = ImagePyramid(3, mode="rgb")
        wrapped = CroppedPyramid(pyramid, 3)
        for plain, cropped in zip(pyramid(image), wrapped(image), strict=True):
            expected = plain.cropped(3)
            torch.testing.assert_close(cropped.features, expected.features)
            assert (cropped.stride, cropped.offset) == (expected.stride, expected.offset)
        with pytest.raises(ValueError, match="margin"):
            CroppedPyramid(pyramid, -1)

    def test_alignment_on_cropped_levels(self, image):
        """Cropped levels (template and reference alike) still give the input-image warp."""
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=6.0, seed=3)
        pyramid = ImagePyramid(3, mode="rgb")
        template = [level.cropped(4) for level in pyramid(image)]
        reference = [level.cropped(4) for level in pyramid(render(image, truth))]
        lk = kl.LucasKanade("homography", pyramid=None, iterations=50)
        result = lk.align_levels(template, reference)
        assert result.converged.all()
        assert corner_error(result.matrix, truth, height, width).max() < 0.05


class TestPreparedTemplate:
    def test_prepared_template_gives_the_same_alignment(self, image):
        """A template prepared once and passed in gives the alignment computed from scratch, for a batch of
        starts against one template, with a channel subset and with NaN template pixels."""
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(2, 3, 3), height, width, pixels=5.0, seed=4)
        template = image.clone()
        template[..., 10:14, 20:30] = float("nan")
        lk = kl.LucasKanade("homography", pyramid=ImagePyramid(3, mode="rgb"), channels=[[0, 2], None, [1]])
        template_levels, reference_levels = lk.levels(template), lk.levels(render(image, truth))
        prepared = lk.prepare(template_levels)
        assert prepared.levels[0].features.shape == (1, 2, height, width) and prepared.batch_size == 1
        assert prepared.states[0].gradient.shape == (1, 2, 2, height, width) and prepared.states[0].valid is not None
        fresh = lk.align_levels(template_levels, reference_levels)
        reused = lk.align_levels(prepared, reference_levels)
        torch.testing.assert_close(reused.params, fresh.params, rtol=0, atol=0)
        assert torch.equal(reused.iterations, fresh.iterations)
        with pytest.raises(ValueError, match="number of levels"):
            lk.align_levels(prepared, reference_levels[:2])
        other = kl.LucasKanade("homography", pyramid=ImagePyramid(3, mode="rgb"))
        with pytest.raises(ValueError, match="prepared by a LucasKanade with other channels"):
            other.align_levels(prepared, reference_levels)

    def test_stacked_prepared_templates_equal_a_batch(self, image):
        """Prepared templates stacked with ``PreparedTemplate.cat`` align like the batch of their templates."""
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(2, 3, 3), height, width, pixels=4.0, seed=5)
        lk = kl.LucasKanade("homography", pyramid=ImagePyramid(3, mode="gray"))
        templates = torch.cat([image, image.flip(-1)])
        stacked = kl.PreparedTemplate.cat([lk.prepare(lk.levels(t[None])) for t in templates])
        assert stacked.batch_size == 2
        references = lk.levels(render(templates, truth))
        expected = lk.align_levels(lk.levels(templates), references)
        result = lk.align_levels(stacked, references)
        torch.testing.assert_close(result.params, expected.params, rtol=0, atol=0)

    def test_cost_at_is_the_solver_cost_of_each_level(self, image):
        """``cost_at`` returns per level the cost the iterations start from: zero at the truth of an identical
        pair, larger away from it, and the ``cost`` of a zero-iteration finest level."""
        lk = kl.LucasKanade("translation", pyramid=ImagePyramid(3, mode="gray"), border=0.0)
        levels = lk.levels(image)
        params = torch.tensor([[0.0, 0.0], [3.0, -2.0]])
        costs = lk.cost_at(levels, levels, params)
        assert costs.cost.shape == (3, 2) and costs.overlap.shape == (3, 2)
        assert torch.all(costs.cost[:, 0] < 1e-12) and torch.all(costs.cost[:, 1] > 1e-4)
        assert torch.all(costs.overlap[:, 0] > 0.999)
        shifted = lk.cost_at(
            lk.prepare(levels), levels, torch.eye(3)[None] + torch.tensor([[0, 0, 3.0], [0, 0, -2.0], [0, 0, 0]])
        )
        torch.testing.assert_close(shifted.cost[:, 0], costs.cost[:, 1])
        single = kl.LucasKanade("translation", pyramid=ImagePyramid(1, mode="gray"), border=0.0, iterations=1)
        result = single.align_levels(levels[:1], levels[:1], params[1:])
        torch.testing.assert_close(result.cost, costs.cost[0, 1:])


class TestBatching:
    def test_batch_equals_single(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(3, 3, 3), height, width, pixels=8.0, seed=7)
        references = render(image, truth)
        batched = kl.align(image, references, warp="homography")
        for b in range(3):
            single = kl.align(image, references[b : b + 1], warp="homography")
            torch.testing.assert_close(batched.matrix[b : b + 1], single.matrix, atol=2e-4, rtol=1e-4)
            assert torch.equal(batched.iterations[b], single.iterations[0])
            assert torch.equal(batched.status[b], single.status[0])

    def test_per_sample_stopping(self, image):
        height, width = image.shape[-2:]
        truth = torch.cat([torch.eye(3)[None], perturbed_corners(torch.eye(3)[None], height, width, 10.0, seed=2)])
        result = kl.align(image, render(image, truth), warp="homography", iterations=40)
        # The identical pair stops at once on every level; the warped one keeps going.
        assert result.iterations[0].sum() < result.iterations[1].sum()
        assert result.converged.all()

    def test_template_batch_broadcasts(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(2, 3, 3), height, width, pixels=5.0, seed=4)
        references = render(image, truth)
        broadcast = kl.align(image, references, warp="homography")
        repeated = kl.align(image.expand(2, -1, -1, -1), references, warp="homography")
        torch.testing.assert_close(broadcast.matrix, repeated.matrix, atol=1e-5, rtol=1e-5)

    def test_one_reference_for_many_starts(self, image):
        """A reference pyramid of batch 1 with a batch of starts equals the reference repeated per start."""
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=5.0, seed=5)
        starts = perturbed_corners(truth.expand(3, 3, 3), height, width, pixels=3.0, seed=6)
        lk = kl.LucasKanade("homography", pyramid="gray", iterations=30)
        template, reference = lk.levels(image), lk.levels(render(image, truth))
        shared = lk.align_levels(template, reference, starts)
        repeated = [level.with_features(level.features.expand(3, -1, -1, -1)) for level in reference]
        copied = lk.align_levels(template, repeated, starts)
        assert shared.matrix.shape == (3, 3, 3)
        torch.testing.assert_close(shared.matrix, copied.matrix, atol=1e-5, rtol=1e-5)
        assert torch.equal(shared.iterations, copied.iterations)
        with pytest.raises(ValueError, match="batch"):
            lk.align_levels(
                template, [level.with_features(level.features.expand(2, -1, -1, -1)) for level in reference], starts
            )

    def test_batched_intrinsics(self, image):
        height, width = image.shape[-2:]
        K = torch.stack([intrinsics_from_fov(fov, height, width) for fov in (50.0, 70.0)])
        warp = kl.Rotation(K)
        truth = torch.tensor([[0.02, 0.0, 0.0], [0.0, -0.02, 0.01]])
        references = torch.cat([render(image, kl.Rotation(K[b]).matrix(truth[b : b + 1])) for b in range(2)])
        result = kl.align(image, references, warp=warp)
        assert warp.error(result.params, truth).max() < 1e-3


class TestSchedule:
    def test_iterations_per_level_and_skipping(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=4.0, seed=5)
        lk = kl.LucasKanade("homography", pyramid=ImagePyramid(3), iterations=[30, 0, 30])
        result = lk(image, render(image, truth))
        assert result.iterations.shape == (1, 3)
        assert result.iterations[0, 1] == 0
        assert result.iterations[0, 0] > 0 and result.iterations[0, 2] > 0
        assert corner_error(result.matrix, truth, height, width).item() < 0.05

    def test_iteration_cap_is_reported(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=8.0, seed=6)
        result = kl.align(image, render(image, truth), warp="homography", iterations=1, tol=0.0)
        assert (result.iterations == 1).all()
        assert (result.status == Status.MAX_ITERATIONS).all()
        assert not result.converged.any()

    def test_coarse_levels_stop_at_coarse_tol(self, image):
        """Levels before the finest stop at ``coarse_tol``: fewer iterations there, the same final warp."""
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(3, 3, 3), height, width, pixels=10.0, seed=12)
        reference = render(image, truth)
        results = {
            coarse_tol: kl.LucasKanade("homography", pyramid="rgb", coarse_tol=coarse_tol)(image, reference)
            for coarse_tol in (None, 0.1)
        }
        strict, loose = results[None], results[0.1]
        assert (loose.iterations[:, 1:].sum(1) < strict.iterations[:, 1:].sum(1)).all()
        assert (loose.status[:, 0] == Status.CONVERGED).all() and loose.converged.all()
        assert corner_error(loose.matrix, truth, height, width).max() < 0.05
        assert corner_error(loose.matrix, strict.matrix, height, width).max() < 0.01

    def test_level_options(self):
        lk = kl.LucasKanade("homography", pyramid=None, tol=0.02, coarse_tol=0.1)
        assert [lk.level_options([30, 30, 30], level).tol for level in range(3)] == [0.02, 0.1, 0.1]
        # Level 0 skipped: level 1 is the finest that runs.
        assert [lk.level_options([0, 30, 30], level).tol for level in (1, 2)] == [0.02, 0.1]
        for coarse_tol in (None, 0.01):  # off, or below ``tol``: ``tol`` everywhere
            lk = kl.LucasKanade("homography", pyramid=None, tol=0.02, coarse_tol=coarse_tol)
            assert all(lk.level_options([30, 30], level) is lk.options for level in range(2))
        with pytest.raises(ValueError, match="coarse_tol"):
            kl.LucasKanade("homography", pyramid=None, coarse_tol=-0.1)

    def test_levenberg_marquardt(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=8.0, seed=8)
        result = kl.align(image, render(image, truth), warp="homography", damping=1e-3, iterations=100)
        assert result.converged.all()
        assert corner_error(result.matrix, truth, height, width).item() < 0.05

    @pytest.mark.parametrize("iterations", [1, 3, 200])
    def test_heavy_damping_is_not_convergence(self, image, iterations):
        """A heavily damped step is small anywhere: ``converged`` means the undamped step is below ``tol``, so a
        strongly damped run far from the optimum is never reported converged, and one that gets there is."""
        crop = image[..., 40:104, 60:124]
        truth = torch.tensor([[-3.0, -2.0]])
        reference = render(crop, kl.Translation().matrix(truth))
        result = kl.align(crop, reference, warp="translation", pyramid="gray", damping=1e4, iterations=iterations)
        error = (result.params - truth).norm().item()
        if iterations < 200:
            assert not result.converged.any(), f"converged after {iterations} iterations {error:.3f} px away"
        assert error < 0.05 or not result.converged.any()
        if iterations == 200:
            assert result.converged.all() and error < 0.05

    def test_channel_subsets(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=4.0, seed=9)
        channels = [torch.tensor([1]), None, torch.tensor([0, 2])]
        lk = kl.LucasKanade("homography", pyramid=ImagePyramid(3), channels=channels)
        result = lk(image, render(image, truth))
        assert corner_error(result.matrix, truth, height, width).item() < 0.05


class TestPhotometric:
    def test_normalised_pyramid_survives_gain_and_bias(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=5.0, seed=14)
        darker = render(image, truth) * 0.3 + 0.05  # a strong exposure change
        result = kl.align(image, darker, warp="homography", pyramid=ImagePyramid(normalize="std"))
        assert result.converged.all()
        assert corner_error(result.matrix, truth, height, width).item() < 0.05

    def test_normalised_levels_are_standardised(self, image):
        levels = ImagePyramid(3, normalize="std")(image * 0.5)
        for level in levels:
            torch.testing.assert_close(level.features.mean(dim=(-2, -1)), torch.zeros(1, 3), atol=1e-5, rtol=0)
            torch.testing.assert_close(level.features.std(dim=(-2, -1)), torch.ones(1, 3), atol=1e-4, rtol=0)


class TestRobust:
    @pytest.mark.parametrize("robust", ["huber", "cauchy", "tukey"])
    def test_robust_beats_l2_with_outliers(self, image, robust):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=3.0, seed=10)
        reference = render(image, truth).clone()
        generator = torch.Generator().manual_seed(0)
        reference[..., 30:130, 20:110] = torch.rand(1, 3, 100, 90, generator=generator)  # an occluder
        l2 = kl.align(image, reference, warp="homography")
        robust_result = kl.align(image, reference, warp="homography", robust=robust)
        error_l2 = corner_error(l2.matrix, truth, height, width).item()
        error_robust = corner_error(robust_result.matrix, truth, height, width).item()
        assert error_robust < 0.5 * error_l2, (error_robust, error_l2)
        assert error_robust < 0.3


class TestDegenerate:
    def test_no_texture_is_not_converged_and_finite(self):
        flat = torch.full((2, 3, 40, 50), 0.5)
        result = kl.align(flat, flat, warp="homography")
        assert not result.converged.any()
        assert torch.isfinite(result.matrix).all()
        assert (result.status == Status.DEGENERATE).any(dim=1).all()

    def test_texture_in_one_direction_only_is_degenerate_for_translation(self):
        ramp = torch.linspace(0, 1, 50).expand(1, 3, 40, 50).contiguous()  # varies along x only
        result = kl.align(ramp, ramp, warp="translation", pyramid="gray")
        assert not result.converged.any()
        assert torch.isfinite(result.params).all()

    def test_warp_leaving_the_image(self, image):
        _, width = image.shape[-2:]
        init = kl.Translation().matrix(torch.tensor([[3.0 * width, 0.0]]))
        result = kl.align(image, image, warp="translation", init=init)
        assert not result.converged.any()
        assert (result.status[:, -1] == Status.LEFT_IMAGE).all()
        torch.testing.assert_close(result.params, torch.tensor([[3.0 * width, 0.0]]))

    def test_nan_template_pixels_are_ignored(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=4.0, seed=15)
        reference = render(image, truth)
        template = image.clone()
        template[:, 1, 40:60, 70:90] = float("nan")
        template[:, 0, 100:104, 10:14] = float("inf")
        result = kl.align(template, reference, warp="homography")
        assert result.converged.all()
        assert torch.isfinite(result.cost).all()
        assert corner_error(result.matrix, truth, height, width).item() < 0.1

    def test_nan_reference_gives_defined_result(self, image):
        reference = image.clone()
        reference[..., 50:60, 50:60] = float("nan")
        result = kl.align(image, reference, warp="homography")
        assert torch.isfinite(result.matrix).all()
        assert result.converged.all()  # the NaN pixels are ignored
        allnan = torch.full_like(image, float("nan"))
        result = kl.align(image, allnan, warp="homography")
        assert torch.isfinite(result.matrix).all()
        assert not result.converged.any()
        assert (result.final_status == Status.LEFT_IMAGE).all()  # nothing of the reference overlaps
        assert torch.isnan(result.cost).all()  # a mean over no pixel: undefined, not 0

    @pytest.mark.parametrize("side", ["template", "reference"])
    @pytest.mark.parametrize("pyramid", ["rgb", "conv"])
    def test_nan_pixels_reach_no_gradient(self, image, side, pyramid):
        """NaN pixels on either side are ignored and no NaN reaches any gradient: of the images, of the warp or of
        a trainable pyramid's weights."""
        torch.manual_seed(0)
        small = image[..., :64, :80].contiguous()
        height, width = small.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=2.0, seed=21)
        template, reference = small.clone(), render(small, truth)
        target = template if side == "template" else reference
        target[..., 20:26, 30:38] = float("nan")
        template.requires_grad_(True)
        reference.requires_grad_(True)
        conv = nn.Conv2d(3, 4, 3, padding=1)
        model = (
            ImagePyramid(2, mode="rgb", min_size=8)
            if pyramid == "rgb"
            else (lambda x: [conv(x), conv(x)[..., ::2, ::2]])
        )
        result = kl.align(template, reference, warp="homography", pyramid=model, iterations=10)
        assert torch.isfinite(result.matrix).all()
        (result.matrix[:, :2, 2].sum() + result.cost.sum()).backward()
        grads = [template.grad, reference.grad] + ([conv.weight.grad, conv.bias.grad] if pyramid == "conv" else [])
        for grad in grads:
            assert grad is not None and torch.isfinite(grad).all()
        assert template.grad.abs().sum() > 0 and reference.grad.abs().sum() > 0

    def test_no_data_status(self):
        """An all-NaN template or a 2x2 image has no pixel to align: NO_DATA, identity kept, cost NaN."""
        image = torch.rand(1, 3, 32, 32)
        nan = torch.full_like(image, float("nan"))
        for template, reference in [(nan, image), (image[..., :2, :2], image[..., :2, :2])]:
            result = kl.align(template, reference, warp="translation")
            assert (result.final_status == Status.NO_DATA).all() and (result.status == Status.NO_DATA).all()
            assert torch.equal(result.params, torch.zeros(1, 2)) and torch.isnan(result.cost).all()
            assert (result.iterations == 0).all() and not result.converged.any()


def smooth_features(batch: int, channels: int, height: int, width: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    noise = torch.rand(batch, channels, height, width, generator=generator, dtype=torch.float64)
    import kornia

    return kornia.filters.gaussian_blur2d(noise, (7, 7), (1.5, 1.5))


class TestGradients:
    @pytest.mark.parametrize("warp", ["affine", "homography", "rotation"])
    def test_gradcheck_through_iterations(self, warp):
        template = smooth_features(1, 2, 12, 14, seed=0)
        shift = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
        reference = template.roll(1, dims=-1) * 0.9 + 0.05
        template.requires_grad_()
        reference = reference.detach().requires_grad_()
        K = intrinsics_from_fov(60.0, 12, 14, dtype=torch.float64)
        lk = kl.LucasKanade(warp, pyramid=None, iterations=3, tol=0.0, K=K)

        def final_params(t, r):
            return lk.align_levels([PyramidLevel(t)], [PyramidLevel(r)]).params

        assert torch.isfinite(final_params(template, reference)).all()
        assert torch.autograd.gradcheck(final_params, (template, reference), eps=1e-6, atol=1e-5)
        del shift

    def test_gradcheck_two_levels_robust_damped(self):
        template = smooth_features(1, 2, 16, 16, seed=1)
        reference = smooth_features(1, 2, 16, 16, seed=1).roll(1, dims=-2).requires_grad_()
        template.requires_grad_()
        # A fixed robust scale: the automatic (median) scale is a constant for backpropagation.
        lk = kl.LucasKanade(
            "homography", pyramid=None, iterations=2, tol=0.0, robust="huber", robust_scale=0.05, damping=1e-2
        )

        def final_matrix(t, r):
            fine = [PyramidLevel(t), PyramidLevel(r)]
            coarse = [PyramidLevel(torch.nn.functional.avg_pool2d(x, 2), 2.0, 0.5) for x in (t, r)]
            return lk.align_levels([fine[0], coarse[0]], [fine[1], coarse[1]]).matrix

        assert torch.autograd.gradcheck(final_matrix, (template, reference), eps=1e-6, atol=1e-5)

    def test_gradients_reach_a_trainable_pyramid(self, image):
        class ConvPyramid(nn.Module):
            def __init__(self):
                super().__init__()
                self.conv = nn.Conv2d(3, 4, 3, padding=1)

            def forward(self, x):
                features = torch.relu(self.conv(x))
                return [features, nn.functional.avg_pool2d(features, 2)]

        pyramid = ConvPyramid()
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=4.0, seed=11)
        lk = kl.LucasKanade("homography", pyramid=pyramid, iterations=5)
        result = lk(image, render(image, truth))
        loss = corner_error(result.matrix, truth, height, width).sum()
        loss.backward()
        grad = pyramid.conv.weight.grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0

    def test_detach_builds_no_graph(self, image):
        pyramid = nn.Conv2d(3, 2, 3, padding=1)
        lk = kl.LucasKanade("translation", pyramid=lambda x: [pyramid(x)], iterations=3, detach=True)
        result = lk(image, image)
        assert not result.matrix.requires_grad


class ConvPyramid(nn.Module):
    """A small trainable two-level pyramid (as a pretrained CNN would be: parameters that require grad)."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, padding=1)

    def forward(self, images):
        features = torch.relu(self.conv(images))
        return [features, nn.functional.avg_pool2d(features, 2)]


def saved_for_backward(call) -> int:
    """The number of tensors autograd saves for a backward pass while ``call()`` runs (0: no graph is kept)."""
    count = 0

    def pack(tensor):
        nonlocal count
        count += 1
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        call()
    return count


class TestAutogradGraphRule:
    """A graph is built only where it can be used, so inference with a trainable pyramid keeps none and its memory
    does not grow with the number of iterations."""

    def _pair(self, image):
        small = image[..., :64, :80].contiguous()
        truth = perturbed_corners(torch.eye(3)[None], 64, 80, pixels=3.0, seed=30)
        return small, render(small, truth)

    def test_align_with_a_trainable_pyramid_keeps_no_graph(self, image):
        template, reference = self._pair(image)
        pyramid = ConvPyramid()
        for iterations in (2, 40):
            saved = saved_for_backward(
                lambda n=iterations: kl.align(template, reference, warp="homography", pyramid=pyramid, iterations=n)
            )
            assert saved == 0, f"{saved} tensors kept for backward with {iterations} iterations"
        result = kl.align(template, reference, warp="homography", pyramid=pyramid)
        assert not result.matrix.requires_grad and pyramid.training  # the user's module flag is left as it is

    def test_eval_mode_layer_keeps_no_graph_and_train_mode_builds_one(self, image):
        template, reference = self._pair(image)
        lk = kl.LucasKanade("homography", pyramid=ConvPyramid(), iterations=[3, 3])
        assert saved_for_backward(lambda: lk(template, reference)) > 0  # a new module trains: a graph
        lk.eval()
        assert saved_for_backward(lambda: lk(template, reference)) == 0
        assert not lk(template, reference).matrix.requires_grad

    def test_graph_where_an_input_asks_for_it(self, image):
        template, reference = self._pair(image)
        few = saved_for_backward(
            lambda: kl.align(template.requires_grad_(True), reference, warp="homography", iterations=2)
        )
        many = saved_for_backward(lambda: kl.align(template, reference, warp="homography", iterations=8, tol=0.0))
        assert 0 < few < many  # the graph runs through the iterations, so it grows with them
        template.requires_grad_(False)
        pyramid = ConvPyramid()
        result = kl.align(template, reference, warp="homography", pyramid=pyramid, detach=False)
        result.matrix.sum().backward()
        assert pyramid.conv.weight.grad is not None and torch.isfinite(pyramid.conv.weight.grad).all()


DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")),
]


class TestDtypeDevice:
    """Every warp model on every device and float dtype: results follow the inputs' device and dtype and recover
    the warp; the generic (accelerator) code path gives the CPU path's alignment."""

    @pytest.mark.parametrize("device", DEVICES)
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("warp", ["translation", "affine", "homography", "rotation"])
    def test_warps_on_devices_and_dtypes(self, image, warp, dtype, device):
        small = image[..., :96, :128].to(device=device, dtype=dtype)
        height, width = small.shape[-2:]
        K = intrinsics_from_fov(60.0, height, width, dtype=dtype).to(device)
        model = kl.LucasKanade(warp, pyramid=ImagePyramid(3, mode="gray"), K=K if warp == "rotation" else None).warp
        truth_params = {
            "translation": [1.5, -1.0],
            "affine": [0.01, 0.0, 1.0, 0.0, -0.01, -0.5],
            "homography": [0.01, 0.0, 1.0, 0.0, -0.01, -0.5, 1e-5, 0.0],
            "rotation": [0.004, -0.006, 0.002],
        }[warp]
        truth = model.to(device=device, dtype=dtype).matrix(torch.tensor([truth_params], device=device, dtype=dtype))
        result = kl.align(small, render(small, truth), warp=model, pyramid="gray")
        assert result.matrix.dtype == dtype and result.matrix.device.type == device
        assert result.params.dtype == dtype and result.final_status.device.type == device
        error = corner_error(result.matrix, truth, height, width).item()
        assert error < 0.05, f"{warp} {dtype} {device}: corner error {error:.4f} px"

    def test_float64(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=5.0, seed=12).double()
        result = kl.align(image.double(), render(image.double(), truth), warp="homography")
        assert result.matrix.dtype == torch.float64
        assert corner_error(result.matrix, truth, height, width).item() < 0.05

    @pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
    def test_half_and_bfloat16_features_align_in_float32(self, image, dtype):
        """Half or bfloat16 features (a CNN run under autocast) are aligned in float32 and converge."""
        small = image[..., :96, :128]
        height, width = small.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=3.0, seed=31)
        pyramid = ImagePyramid(3, mode="rgb")
        low = [lv.with_features(lv.features.to(dtype)) for lv in pyramid(small)]
        reference = [lv.with_features(lv.features.to(dtype)) for lv in pyramid(render(small, truth))]
        lk = kl.LucasKanade("homography", pyramid=None)
        result = lk.align_levels(lk.prepare(low), reference)
        assert result.matrix.dtype == torch.float32 and result.converged.all()
        assert corner_error(result.matrix, truth, height, width).item() < 0.1
        images = lk.cost_at(low, reference, torch.eye(3)[None])
        assert images.cost.dtype == torch.float32 and torch.isfinite(images.cost).all()
        whole = kl.align(small.to(dtype), render(small, truth).to(dtype), warp="homography")
        assert whole.converged.all() and corner_error(whole.matrix, truth, height, width).item() < 0.2

    @pytest.mark.parametrize("channels", [3, 40])
    def test_generic_path_equals_cpu_path(self, image, monkeypatch, channels):
        """With the CPU tiling switched off (the code an accelerator runs), alignments equal the CPU path's: with
        few channels (sampled planes) and with many (gathered channels-last rows, from ``GATHER_MIN_CHANNELS``)."""
        import kornia_lk.solver.cost as cost_module

        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None].expand(3, 3, 3), height, width, pixels=6.0, seed=14).double()
        template, references = image.double(), render(image.double(), truth)
        mixing = torch.randn(channels, 3, 1, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
        rgb = ImagePyramid(mode="rgb")

        def pyramid(images):
            return [level.with_features(F.conv2d(level.features, mixing)) for level in rgb(images)]

        cpu = kl.align(template, references, warp="homography", pyramid=pyramid)
        original = cost_module.LevelCost.__init__
        made = []

        def generic(self, *args, **kwargs):
            original(self, *args, **kwargs)
            made.append(self.gathered is not None)
            self.cpu_tiling, self.gathered = False, None

        monkeypatch.setattr(cost_module.LevelCost, "__init__", generic)
        accelerator = kl.align(template, references, warp="homography", pyramid=pyramid)
        assert made and all(made) == (channels >= 32)
        torch.testing.assert_close(accelerator.params, cpu.params, rtol=1e-9, atol=1e-9)
        assert torch.equal(accelerator.iterations, cpu.iterations)

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    def test_cuda(self, image):
        height, width = image.shape[-2:]
        truth = perturbed_corners(torch.eye(3)[None], height, width, pixels=5.0, seed=13)
        reference = render(image, truth)
        result = kl.align(image.cuda(), reference.cuda(), warp="homography")
        assert result.matrix.device.type == "cuda"
        assert corner_error(result.matrix.cpu(), truth, height, width).item() < 0.05


class TestBadInput:
    def test_not_four_dimensional(self, image):
        with pytest.raises(ValueError, match=r"template must be a \(B, C, H, W\) tensor"):
            kl.align(image[0], image)

    def test_integer_images(self, image):
        with pytest.raises(ValueError, match="reference must be a floating-point"):
            kl.align(image, (image * 255).to(torch.uint8))

    def test_range(self, image):
        with pytest.raises(ValueError, match=r"template values must lie in \[0, 1\]"):
            kl.align(image * 255, image)

    def test_channel_mismatch(self, image):
        with pytest.raises(ValueError, match="same number of channels"):
            kl.align(image, image[:, :1, :-1])  # sizes may differ (tests/test_sizes.py), channels may not

    def test_batch_mismatch(self, image):
        with pytest.raises(ValueError, match="batch size"):
            kl.LucasKanade("translation")(image.expand(2, -1, -1, -1), image.expand(3, -1, -1, -1))

    def test_init_shape(self, image):
        with pytest.raises(ValueError, match=r"init must be \(B, 8\) parameters or \(B, 3, 3\)"):
            kl.align(image, image, init=torch.zeros(1, 6))

    def test_init_not_finite(self, image):
        with pytest.raises(ValueError, match="init parameters must be finite"):
            kl.align(image, image, warp="translation", init=torch.tensor([[math.nan, 0.0]]))
        with pytest.raises(ValueError, match="init: matrix 0 is not finite"):
            kl.align(image, image, init=torch.full((1, 3, 3), math.inf))

    def test_singular_init_is_refused_and_a_far_one_is_not(self, image):
        with pytest.raises(ValueError, match="init: matrix 1 is singular"):
            kl.align(image, image, init=torch.stack([torch.eye(3), torch.zeros(3, 3)]))
        with pytest.raises(ValueError, match="init parameters: matrix 0 is singular"):
            kl.align(image, image, warp="affine", init=torch.tensor([[-1.0, 0.0, 0.0, 0.0, -1.0, 0.0]]))
        far = kl.align(image, image, warp="translation", init=torch.tensor([[1e30, 0.0]]))
        assert (far.final_status == Status.LEFT_IMAGE).all() and torch.isnan(far.cost).all()

    @pytest.mark.parametrize(
        "options, error, message",
        [
            (dict(tol=math.inf), ValueError, "tol must be a finite number >= 0"),
            (dict(tol=math.nan), ValueError, "tol must be"),
            (dict(damping=math.inf), ValueError, "damping"),
            (dict(iterations=True), TypeError, "iterations"),
            (dict(iterations=2.5), TypeError, "iterations"),
            (dict(iterations=[3, -1, 2, 2]), ValueError, r"iterations\[1\]"),
            (dict(border=-1.0), ValueError, "border"),
            (dict(min_overlap=1.0), ValueError, "min_overlap"),
            (dict(robust="huber", robust_scale=0.0), ValueError, "robust scale"),
            (dict(check_every=0), ValueError, "check_every"),
            (dict(stall_window=2.0), TypeError, "stall_window"),
            (dict(detach="yes"), TypeError, "detach"),
            (dict(warp="homography", fov=60.0), ValueError, "fov applies to warp='rotation' only"),
            (dict(warp="rotation", fov=60.0, K=torch.eye(3)), ValueError, "pass K or fov, not both"),
            (dict(warp="rotation", fov=200.0), ValueError, "fov must be"),
        ],
    )
    def test_options_refused_at_the_boundary(self, image, options, error, message):
        options = {"warp": "homography", **options}
        with pytest.raises(error, match=message):
            kl.align(image, image, **options)

    def test_schedule_length(self, image):
        with pytest.raises(ValueError, match="iterations has 2 entries"):
            kl.LucasKanade("translation", pyramid=ImagePyramid(3), iterations=[1, 2])(image, image)

    def test_channel_index_out_of_range(self, image):
        lk = kl.LucasKanade("translation", pyramid=ImagePyramid(1), channels=[torch.tensor([5])])
        with pytest.raises(ValueError, match=r"channels\[0\]"):
            lk(image, image)

    def test_rotation_without_intrinsics(self, image):
        with pytest.raises(ValueError, match="needs intrinsics"):
            kl.align(image, image, warp="rotation")

    @pytest.mark.parametrize(
        ("option", "value", "message"),
        [("tol", -1.0, "tol"), ("damping", 0.0, "damping"), ("border", -1.0, "border"), ("robust", "l1", "robust")],
    )
    def test_bad_options(self, image, option, value, message):
        with pytest.raises(ValueError, match=message):
            kl.align(image, image, **{option: value})

    def test_unknown_pyramid(self, image):
        with pytest.raises(ValueError, match="pyramid must be one of"):
            kl.align(image, image, pyramid="hog")
