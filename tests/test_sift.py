"""The dense SIFT pyramid: shapes, where each descriptor is centred, and alignment on its levels."""

from __future__ import annotations

import pytest
import torch
from helpers import bundled_image, render

import kornia_lk as kl
from kornia_lk.geometry import corner_error
from kornia_lk.pyramids import PyramidLevel
from kornia_lk.pyramids.sift import DenseSIFTPyramid, dense_sift_geometry


@pytest.fixture(scope="module")
def graf() -> torch.Tensor:
    return bundled_image("graf1.jpg")


def expected_side(side: int, num_spatial_bins: int, spatial_bin_size: int, stride: int, padding: int) -> int:
    even = 1 if spatial_bin_size % 2 == 0 else 0
    return (side + even + 2 * padding - (num_spatial_bins - 1) * spatial_bin_size - 1) // stride + 1


class TestShapes:
    @pytest.mark.parametrize(
        ("size", "options"),
        [
            ((64, 96), {}),
            ((67, 93), {}),
            ((65, 64), {"spatial_bin_size": 3}),
            ((67, 93), {"num_spatial_bins": 3, "num_ang_bins": 6, "stride": 2}),
            ((64, 77), {"padding": 2, "stride": 3}),
        ],
    )
    def test_level_shapes(self, size, options):
        pyramid = DenseSIFTPyramid(num_levels=3, min_size=4, **options)
        levels = pyramid(torch.rand(2, 3, *size))
        d = pyramid.descriptor
        height, width = size
        assert len(levels) == 3
        for index, level in enumerate(levels):
            assert isinstance(level, PyramidLevel)
            assert level.features.shape[:2] == (2, pyramid.num_channels)
            assert level.features.shape[-2:] == (
                expected_side(height, d.num_spatial_bins, d.spatial_bin_size, d.stride, d.pad),
                expected_side(width, d.num_spatial_bins, d.spatial_bin_size, d.stride, d.pad),
            )
            assert level.name == f"dsift{index}"
            height, width = height // 2, width // 2
            assert torch.isfinite(level.features).all()

    def test_default_channels_and_gray_input(self):
        levels = DenseSIFTPyramid(min_size=8)(torch.rand(1, 1, 256, 256))
        assert [tuple(level.features.shape[1:]) for level in levels] == [
            (128, 251, 251),
            (128, 123, 123),
            (128, 59, 59),
            (128, 27, 27),
            (128, 11, 11),
        ]

    def test_min_size_drops_coarse_levels(self):
        levels = DenseSIFTPyramid(num_levels=5, min_size=16)(torch.rand(1, 3, 64, 80))
        # 64 -> 32 -> 16 image rows; a 16-row image gives 11 descriptor rows, below min_size.
        assert [level.features.shape[-2] for level in levels] == [59, 27]
        assert min(min(level.features.shape[-2:]) for level in levels) >= 16

    def test_geometry_formula(self):
        assert dense_sift_geometry(4, 2) == ((1.0, 1.0), (2.5, 2.5))
        assert dense_sift_geometry(4, 3, stride=2, padding=1) == ((2.0, 2.0), (3.5, 3.5))
        levels = DenseSIFTPyramid(num_levels=3, min_size=4)(torch.rand(1, 3, 64, 64))
        assert [(level.stride, level.offset) for level in levels] == [
            ((1.0, 1.0), (2.5, 2.5)),
            ((2.0, 2.0), (5.5, 5.5)),
            ((4.0, 4.0), (11.5, 11.5)),
        ]

    def test_bad_input(self):
        with pytest.raises(ValueError, match="num_levels"):
            DenseSIFTPyramid(num_levels=0)
        with pytest.raises(ValueError, match="spatial_bin_size"):
            DenseSIFTPyramid(spatial_bin_size=0)
        with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
            DenseSIFTPyramid()(torch.rand(3, 32, 32))
        with pytest.raises(ValueError, match="at least 7 pixels"):
            DenseSIFTPyramid()(torch.rand(1, 3, 6, 32))


class TestGeometry:
    """Each descriptor pixel is centred where the level's stride and offset say."""

    @pytest.mark.parametrize("options", [{}, {"spatial_bin_size": 3}, {"stride": 2}, {"padding": 1}])
    def test_translation_by_one_stride_shifts_by_one_pixel(self, graf, options):
        pyramid = DenseSIFTPyramid(num_levels=3, min_size=4, **options)
        height, width, margin = 96, 128, 8
        strides = [level.stride for level in pyramid(graf[..., :height, :width])]
        for level in range(3):
            shift = int(strides[level][0])
            assert strides[level] == (shift, shift)
            base = graf[..., 40 : 40 + height, 40 : 40 + width]
            moved_x = graf[..., 40 : 40 + height, 40 + shift : 40 + shift + width]
            moved_y = graf[..., 40 + shift : 40 + shift + height, 40 : 40 + width]
            ref, dx, dy = (pyramid(image)[level].features for image in (base, moved_x, moved_y))
            # moved(x) = base(x + shift): the descriptor at u of moved is that at u + 1 of base.
            inner = (slice(None), slice(None), slice(margin, -margin), slice(margin, -margin))
            torch.testing.assert_close(dx[..., :, :-1][inner], ref[..., :, 1:][inner], atol=1e-5, rtol=0)
            torch.testing.assert_close(dy[..., :-1, :][inner], ref[..., 1:, :][inner], atol=1e-5, rtol=0)

    @pytest.mark.parametrize("options", [{}, {"spatial_bin_size": 3}, {"num_spatial_bins": 3}, {"padding": 2}])
    @pytest.mark.parametrize("rootsift", [True, False])
    def test_offset_is_the_descriptor_centre(self, options, rootsift):
        """A bright square symmetric about an input point: the responding descriptors are symmetric about it."""
        pyramid = DenseSIFTPyramid(num_levels=3, min_size=4, rootsift=rootsift, **options)
        size = 128
        for index in range(3):
            block = 2**index  # one level-l pixel: symmetric about that pixel's centre on every level
            top, left = 15 * 4, 17 * 4
            image = torch.zeros(1, 1, size, size)
            image[..., top : top + block, left : left + block] = 1.0
            level = pyramid(image)[index]
            flat = level.features[..., :1, :1]
            responding = (level.features - flat).abs().amax(dim=1)[0] > 1e-3
            rows = responding.any(dim=1).nonzero()[:, 0].double()
            cols = responding.any(dim=0).nonzero()[:, 0].double()
            centre_u, centre_v = (cols.min() + cols.max()) / 2, (rows.min() + rows.max()) / 2
            x = level.stride[0] * centre_u + level.offset[0]
            y = level.stride[1] * centre_v + level.offset[1]
            assert float(x) == pytest.approx(left + (block - 1) / 2, abs=1e-9)
            assert float(y) == pytest.approx(top + (block - 1) / 2, abs=1e-9)
            assert 0 < cols.min() and cols.max() < responding.shape[1] - 1  # the support is not cut by the border


class _ZeroOffsets(torch.nn.Module):
    """The same features with the offsets dropped: what a pyramid that ignores the descriptor centre would claim."""

    def __init__(self, pyramid: DenseSIFTPyramid) -> None:
        super().__init__()
        self.pyramid = pyramid

    def forward(self, images):
        return [PyramidLevel(level.features, level.stride, (0.0, 0.0)) for level in self.pyramid(images)]


class TestAlignment:
    @pytest.fixture
    def crop(self, graf) -> torch.Tensor:
        return graf[..., 60:188, 80:240].contiguous()

    def test_subpixel_translation(self, crop):
        truth = torch.tensor([[[1.0, 0.0, 1.37], [0.0, 1.0, -0.61], [0.0, 0.0, 1.0]]])
        reference = render(crop, truth)
        lk = kl.LucasKanade("translation", pyramid=DenseSIFTPyramid(num_levels=3), iterations=30)
        result = lk(crop, reference)
        assert result.converged.all()
        assert (result.params - truth[:, :2, 2]).abs().max() < 0.05, result.params

    def test_affine_needs_the_offsets(self, crop):
        """A zoom moves descriptors relative to their claimed centres unless the offsets are right."""
        height, width = crop.shape[-2:]
        angle, scale = torch.tensor(0.02), 1.05
        c, s = scale * torch.cos(angle), scale * torch.sin(angle)
        centre = torch.tensor([(width - 1) / 2, (height - 1) / 2])
        linear = torch.tensor([[c, -s], [s, c]])
        shift = centre - linear @ centre + torch.tensor([0.8, -0.4])
        truth = torch.eye(3)[None].clone()
        truth[0, :2, :2], truth[0, :2, 2] = linear, shift
        reference = render(crop, truth)
        pyramid = DenseSIFTPyramid(num_levels=3)
        right = kl.LucasKanade("affine", pyramid=pyramid, iterations=30)(crop, reference)
        wrong = kl.LucasKanade("affine", pyramid=_ZeroOffsets(pyramid), iterations=30)(crop, reference)
        right_error = corner_error(right.matrix, truth, height, width)
        wrong_error = corner_error(wrong.matrix, truth, height, width)
        assert right_error.max() < 0.05, right_error
        assert wrong_error.min() > 2 * right_error.max(), (right_error, wrong_error)

    def test_gradients_reach_the_images(self, crop):
        template = crop[..., :64, :64].clone().requires_grad_(True)
        truth = torch.tensor([[[1.0, 0.0, 0.4], [0.0, 1.0, 0.3], [0.0, 0.0, 1.0]]])
        reference = render(crop[..., :64, :64], truth)
        result = kl.LucasKanade("translation", pyramid=DenseSIFTPyramid(num_levels=2), iterations=5)(
            template, reference
        )
        result.params.sum().backward()
        assert template.grad is not None and torch.isfinite(template.grad).all()
        assert template.grad.abs().sum() > 0
