"""Exposure gains and multi-band blending of panoramas (kornia_lk.mosaic.exposure, kornia_lk.mosaic.blending)."""

from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F
from helpers import bundled_image

from kornia_lk.mosaic import pan_tilt_rotation, render_panorama
from kornia_lk.mosaic.blending import MultibandAccumulator, default_levels, fill_outside, multiband_composite
from kornia_lk.mosaic.exposure import estimate_gains, overlap_statistics, solve_gains
from kornia_lk.mosaic.projection import footprint_extent, panorama_size
from kornia_lk.mosaic.synthetic import render_rotation_sequence
from kornia_lk.warps import intrinsics_from_fov

DAY = "webcam_courbevoie_20140405_112704.jpg"
SIZE = (64, 80)


@pytest.fixture(scope="module")
def texture() -> torch.Tensor:
    """A real image, ``(1, 3, 96, 128)``."""
    return F.interpolate(bundled_image(DAY), size=(96, 128), mode="bilinear", antialias=True, align_corners=False)


@pytest.fixture(scope="module")
def frames() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three frames panning by 8 degrees (a 40 degree field of view: about 80% overlap), with their rotations."""
    torch.set_num_threads(1)
    source = bundled_image(DAY)
    K_source = intrinsics_from_fov(60.0, *source.shape[-2:])
    K = intrinsics_from_fov(40.0, *SIZE)
    rotations = pan_tilt_rotation(torch.deg2rad(torch.tensor([-8.0, 0.0, 8.0])))
    images, _ = render_rotation_sequence(source, K_source, K, rotations, SIZE)
    return images, rotations, K


def _cost(gains: torch.Tensor, counts: torch.Tensor, means: torch.Tensor, sigma_e: float, sigma_g: float):
    """The module's cost written term by term (pairs in both orders)."""
    total = gains.new_zeros(())
    n = counts.shape[0]
    for i in range(n):
        for j in range(n):
            if i != j:
                difference = gains[i] * means[i, j] - gains[j] * means[j, i]
                total = total + counts[i, j] * (difference**2 / sigma_e**2 + (1 - gains[i]) ** 2 / sigma_g**2)
    return total


class TestExposure:
    def test_overlap_statistics_by_hand(self):
        generator = torch.Generator().manual_seed(0)
        values = torch.rand(3, 2, 50, generator=generator)
        valid = torch.rand(3, 1, 50, generator=generator) > 0.4
        counts, means = overlap_statistics(values, valid)
        for i in range(3):
            for j in range(3):
                both = valid[i, 0] & valid[j, 0]
                assert counts[i, j] == both.sum()
                for c in range(2):
                    assert means[c, i, j] == pytest.approx(float(values[i, c][both].mean()), abs=1e-6)

    def test_solution_is_the_minimum(self):
        generator = torch.Generator().manual_seed(1)
        counts = torch.rand(4, 4, generator=generator, dtype=torch.float64) * 100
        counts = counts + counts.T
        counts[0, 3] = counts[3, 0] = 0.0
        means = 0.3 + 0.5 * torch.rand(1, 4, 4, generator=generator, dtype=torch.float64)
        gains = solve_gains(counts, means, 0.05, 0.3)[0].requires_grad_(True)
        (gradient,) = torch.autograd.grad(_cost(gains, counts, means[0], 0.05, 0.3), gains)
        assert gradient.abs().max() < 1e-6

    def test_isolated_image_keeps_gain_one(self):
        counts = torch.tensor([[10.0, 5.0, 0.0], [5.0, 10.0, 0.0], [0.0, 0.0, 10.0]])
        means = torch.full((1, 3, 3), 0.5)
        assert solve_gains(counts, means)[0, 2] == pytest.approx(1.0)

    @pytest.mark.parametrize("per_channel", [False, True])
    def test_recovers_known_exposure_factors(self, frames, per_channel):
        images, rotations, K = frames
        if per_channel:
            factors = torch.tensor([[1.0, 0.9, 1.1], [1.3, 1.2, 1.25], [0.8, 0.85, 0.75]])
        else:
            factors = torch.tensor([1.0, 1.3, 0.8])[:, None].expand(3, 3)
        exposed = images * factors[:, :, None, None]
        extent = footprint_extent(rotations, K, SIZE)
        size = panorama_size(extent, K)
        gains = estimate_gains(exposed, rotations, K, extent, size, per_channel=per_channel)
        corrected = gains * factors  # the same for every image when the factors are undone
        relative = corrected / corrected.mean(0, keepdim=True)
        assert (relative - 1).abs().max() < 0.01
        assert corrected.mean() == pytest.approx(1.0, abs=0.2)  # the prior keeps the common scale near 1

    def test_render_applies_gains(self, frames):
        images, rotations, K = frames
        exposed = images * torch.tensor([1.0, 1.4, 1.0])[:, None, None, None]
        plain = render_panorama(exposed, rotations, K)
        fixed = render_panorama(exposed, rotations, K, exposure="gain")
        assert plain.gains is None and fixed.gains.shape == (3, 3)
        truth = render_panorama(images, rotations, K)
        covered = truth.weight[0] > 0.05
        scale = (fixed.image[:, covered].sum() / truth.image[:, covered].sum()).item()
        error_fixed = (fixed.image / scale - truth.image)[:, covered].abs().mean()
        error_plain = (plain.image - truth.image)[:, covered].abs().mean()
        assert error_fixed < 0.2 * error_plain


class TestMultiband:
    def test_identical_frames_reproduce_the_image(self, texture):
        _, _, height, width = texture.shape
        columns = torch.arange(width)
        spans = [(0, 80), (30, 110), (60, 128)]  # 50 px overlaps, seams 25 px from the frames' borders
        valid = torch.stack([((columns >= a) & (columns < b)).expand(1, height, width) for a, b in spans])
        values = texture * valid
        # seam masks: each column to the frame whose centre is nearest
        centres = torch.tensor([(a + b - 1) / 2 for a, b in spans])
        owner = (columns[None].float() - centres[:, None]).abs().argmin(0)
        seams = torch.stack([(owner == k).expand(1, height, width) for k in range(3)]).float()
        blended = multiband_composite(values, seams, levels=3, valid=valid)
        assert (blended - texture[0]).abs().max() < 1e-3

    def test_render_of_identical_content_matches_feather(self, frames):
        images, rotations, K = frames
        feather = render_panorama(images, rotations, K)
        multiband = render_panorama(images, rotations, K, blend="multiband")
        assert multiband.blend == "multiband" and multiband.image.shape == feather.image.shape
        inner = F.max_pool2d((feather.weight <= 0.05).float()[None], 9, 1, 4)[0, 0] == 0
        difference = (multiband.image - feather.image)[:, inner].abs()
        assert difference.mean() < 0.01  # the frames differ only by resampling
        assert bool((multiband.image[:, feather.weight[0] == 0] == 0).all())

    def test_exposure_step_is_smoothed(self):
        height, width = 32, 128
        columns = torch.arange(width)
        left = (columns < 80).expand(1, 1, height, width)
        right = (columns >= 48).expand(1, 1, height, width)
        values = torch.cat([0.4 * left, 0.6 * right]).float()
        seam_left = (columns < 64).expand(1, 1, height, width).float()
        weights = torch.cat([seam_left, (1 - seam_left) * right])
        valid = torch.cat([left, right])
        hard = multiband_composite(values, weights, levels=0, valid=valid)  # no blending: a step of 0.2 at column 64
        smooth = multiband_composite(values, weights, levels=4, valid=valid)
        step_hard = hard[0, :, 1:] - hard[0, :, :-1]
        step_smooth = smooth[0, :, 1:] - smooth[0, :, :-1]
        assert step_hard.abs().max() == pytest.approx(0.2, abs=1e-6)
        assert step_smooth.abs().max() < 0.2 / 4
        assert smooth[0, :, 0] == pytest.approx(torch.full((height,), 0.4), abs=1e-5)
        assert smooth[0, :, -1] == pytest.approx(torch.full((height,), 0.6), abs=1e-5)

    def test_window_matches_the_whole_canvas(self, texture, monkeypatch):
        canvas = torch.zeros(2, 3, 160, 256)
        valid = torch.zeros(2, 1, 160, 256, dtype=torch.bool)
        valid[0, :, 20:116, 10:138] = True
        valid[1, :, 50:146, 90:218] = True
        canvas[0, :, 20:116, 10:138] = texture[0]
        canvas[1, :, 50:146, 90:218] = texture[0] * 1.2
        seams = torch.stack([valid[0] & ~valid[1], valid[1]]).float()
        windowed = multiband_composite(canvas, seams, levels=3, valid=valid)
        monkeypatch.setattr(MultibandAccumulator, "_window", lambda self, _: (slice(0, 160), slice(0, 256)))
        whole = multiband_composite(canvas, seams, levels=3, valid=valid)
        assert (windowed - whole).abs().max() < 1e-5

    def test_fill_outside_keeps_valid_pixels(self, texture):
        valid = torch.zeros(1, 1, 96, 128, dtype=torch.bool)
        valid[..., 20:70, 30:90] = True
        filled = fill_outside(texture * valid, valid, 4)
        assert torch.equal(filled[valid.expand_as(filled)], texture[valid.expand_as(texture)])
        assert torch.isfinite(filled).all() and filled[..., 0, 0].abs().sum() > 0  # extended to the corners

    def test_shapes_and_memory(self):
        accumulator = MultibandAccumulator(3, (37, 53), levels=3)
        assert accumulator.padded == (40, 56)
        assert [tuple(s.shape) for s in accumulator.sums] == [(3, 40, 56), (3, 20, 28), (3, 10, 14), (3, 5, 7)]
        stored = sum(s.numel() + w.numel() for s, w in zip(accumulator.sums, accumulator.weights, strict=True))
        assert stored < 4 / 3 * 4 * 40 * 56 + 1
        accumulator.add(torch.rand(2, 3, 37, 53), torch.ones(2, 1, 37, 53), torch.ones(2, 1, 37, 53, dtype=torch.bool))
        image, covered = accumulator.result()
        assert image.shape == (3, 37, 53) and covered.shape == (1, 37, 53) and bool(covered.all())
        assert default_levels((37, 53)) == 3 and default_levels((4, 1000)) == 0 and default_levels((999, 999)) == 5

    def test_float64(self, frames):
        images, rotations, K = frames
        pano = render_panorama(images.double(), rotations.double(), K.double(), blend="multiband", exposure="gain")
        assert pano.image.dtype == torch.float64 and pano.gains.dtype == torch.float64


class TestBadInput:
    def test_render_options(self, frames):
        images, rotations, K = frames
        with pytest.raises(ValueError, match="exposure"):
            render_panorama(images, rotations, K, exposure="auto")
        with pytest.raises(ValueError, match="blend"):
            render_panorama(images, rotations, K, blend="laplace")
        with pytest.raises(ValueError, match="levels"):
            render_panorama(images, rotations, K, blend="multiband", levels=-1)

    def test_functions(self):
        with pytest.raises(ValueError, match="values"):
            overlap_statistics(torch.ones(3, 4), torch.ones(3, 1, 4, dtype=torch.bool))
        with pytest.raises(ValueError, match="valid"):
            overlap_statistics(torch.ones(3, 1, 4), torch.ones(3, 1, 5, dtype=torch.bool))
        with pytest.raises(ValueError, match="counts"):
            solve_gains(torch.ones(2, 3), torch.ones(1, 2, 2))
        with pytest.raises(ValueError, match="means"):
            solve_gains(torch.ones(2, 2), torch.ones(1, 3, 3))
        with pytest.raises(ValueError, match="gain_sigma"):
            solve_gains(torch.ones(2, 2), torch.ones(1, 2, 2), gain_sigma=0.0)
        with pytest.raises(ValueError, match="weights"):
            multiband_composite(torch.ones(2, 3, 8, 8), torch.ones(2, 3, 8, 8))
        with pytest.raises(ValueError, match="images"):
            estimate_gains(torch.ones(2, 8, 8), torch.eye(3).expand(2, 3, 3), torch.eye(3), (0, 1, 0, 1), (8, 8))
        with pytest.raises(ValueError, match="max_pixels"):
            estimate_gains(
                torch.ones(2, 3, 8, 8), torch.eye(3).expand(2, 3, 3), torch.eye(3), (0, 1, 0, 1), (8, 8), max_pixels=0
            )
        accumulator = MultibandAccumulator(1, (8, 8), levels=1)
        with pytest.raises(ValueError, match="valid"):
            accumulator.add(torch.ones(1, 1, 8, 8), torch.ones(1, 1, 8, 8), torch.ones(1, 1, 4, 4, dtype=torch.bool))
        assert math.isfinite(float(accumulator.result()[0].sum()))


class TestCommandLine:
    def test_options_reach_the_poses(self, tmp_path, capsys):
        from kornia_lk.cli import main
        from kornia_lk.io import save_image

        source = bundled_image(DAY)
        K_source = intrinsics_from_fov(60.0, *source.shape[-2:])
        rotations = pan_tilt_rotation(torch.deg2rad(torch.tensor([-3.0, 0.0, 3.0])))
        images, _ = render_rotation_sequence(source, K_source, intrinsics_from_fov(40.0, 96, 96), rotations, (96, 96))
        exposed = (images * torch.tensor([1.0, 0.75, 1.0])[:, None, None, None]).clamp(0, 1)
        paths = []
        for index, image in enumerate(exposed):
            paths.append(str(tmp_path / f"frame_{index}.png"))
            save_image(paths[-1], image)
        for exposure, blend in (("gain", "multiband"), ("none", "feather")):
            poses = tmp_path / f"{exposure}.json"
            argv = ["mosaic", *paths, "--fov", "40", "--keyframe-overlap", "0.95", "--out", str(tmp_path / "p.png")]
            argv += ["--poses", str(poses), "--exposure", exposure, "--blend", blend, "--no-refine"]
            assert main(argv) == 0
            record = json.loads(poses.read_text())["panorama"]
            assert record["exposure"] == exposure and record["blend"] == blend
            if exposure == "gain":
                gains = record["gains"]
                assert len(gains) == 3 and gains[1] / gains[0] == pytest.approx(1 / 0.75, rel=0.03), gains
            else:
                assert record["gains"] is None
        capsys.readouterr()
        try:
            assert main(["mosaic", "--help"]) == 0
        except SystemExit as exit_:
            assert exit_.code == 0
        text = " ".join(capsys.readouterr().out.split())
        assert "--exposure {none,gain}" in text and "(default: gain)" in text and "(default: feather)" in text
