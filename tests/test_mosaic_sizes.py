"""Frames of different sizes in one rotation mosaic (:mod:`kornia_lk.mosaic.canvas`) and the field of view estimated
from the frames (:mod:`kornia_lk.mosaic.focal`), on rendered sequences with known rotations."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import bundled_image

from kornia_lk.mosaic import RotationTracker, pan_tilt_rotation, render_panorama, render_rotation_sequence
from kornia_lk.mosaic.canvas import (
    FrameCanvas,
    canvas_size,
    frame_intrinsics,
    place_on_canvas,
    region_on_canvas,
    render_frames,
)
from kornia_lk.mosaic.focal import estimate_fov
from kornia_lk.pyramids import ImagePyramid, PyramidLevel
from kornia_lk.warps import intrinsics_from_fov

CANVAS = (128, 128)
FRAMES = 12


def angle_degrees(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle between ``(..., 3, 3)`` rotations, degrees (float64, atan2: precise for small angles)."""
    relative = a.double().transpose(-1, -2) @ b.double()
    skew = relative - relative.transpose(-1, -2)
    sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1).norm(dim=-1) / 2
    cos = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.atan2(sin, cos))


def crop(frame: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The centred ``size`` crop of a frame: the same camera (focal length), principal point at the crop's centre."""
    height, width = frame.shape[-2:]
    top, left = (height - size[0]) // 2, (width - size[1]) // 2
    return frame[..., top : top + size[0], left : left + size[1]]


@pytest.fixture(scope="module")
def rendered() -> dict:
    """Frames 128x128 at 40 degrees panning 24 degrees in front of graf1.jpg, and their true rotations."""
    torch.set_num_threads(1)
    source = bundled_image("graf1.jpg")
    K_source = intrinsics_from_fov(100.0, *source.shape[-2:])
    K = intrinsics_from_fov(40.0, *CANVAS)
    steps = torch.linspace(0.0, 1.0, FRAMES)
    rotations = pan_tilt_rotation(math.radians(24.0) * (steps - 0.5), math.radians(3.0) * torch.sin(math.pi * steps))
    frames, rotations = render_rotation_sequence(source, K_source, K, rotations, CANVAS)
    return {"frames": frames, "rotations": rotations, "K": K, "source": source, "K_source": K_source}


def mixed(frames: torch.Tensor, sizes: list[tuple[int, int]]) -> list[torch.Tensor]:
    return [crop(frames[i : i + 1], sizes[i % len(sizes)]) for i in range(len(frames))]


@pytest.mark.parametrize(
    "sizes",
    [[(128, 128), (96, 128), (128, 96)], [(96, 128), (128, 96)], [(128, 96), (100, 128), (128, 128)]],
    ids=["square-landscape-portrait", "landscape-portrait", "portrait-first-odd"],
)
def test_mixed_sizes_tracked_within_a_fifth_of_a_degree(rendered, sizes):
    frames = mixed(rendered["frames"], sizes)
    assert len({tuple(frame.shape[-2:]) for frame in frames}) == len(sizes)
    tracker = RotationTracker(rendered["K"], canvas=canvas_size([tuple(f.shape[-2:]) for f in frames]))
    results = tracker.track_sequence(frames, progress=False)
    assert all(result.tracked for result in results)
    truth = rendered["rotations"][0].T @ rendered["rotations"]
    errors = angle_degrees(tracker.rotations, truth)
    assert float(errors.max()) < 0.2, errors
    # The keyframes keep their own size and where they lie on the canvas.
    for keyframe in tracker.keyframes:
        assert tuple(keyframe.frame.shape[-2:]) == tuple(frames[keyframe.frame_index].shape[-2:])
        assert torch.equal(keyframe.frame, frames[keyframe.frame_index])


def test_mixed_sizes_refused_without_a_canvas_and_beyond_it(rendered):
    frames = mixed(rendered["frames"][:2], [(128, 128), (96, 128)])
    with pytest.raises(ValueError, match="like the first frame"):
        RotationTracker(rendered["K"]).track_sequence(frames, progress=False)
    tracker = RotationTracker(intrinsics_from_fov(40.0, 96, 128), canvas=(96, 128))
    with pytest.raises(ValueError, match="does not fit the canvas"):
        tracker.track(rendered["frames"][:1])


def test_canvas_padding_is_masked_out_of_every_level():
    frame = torch.rand(1, 3, 64, 40)
    placed, region = place_on_canvas(frame, (64, 64))
    assert region == (12, 0, 40, 64)
    assert torch.equal(placed[..., 12:52], frame)
    assert torch.equal(placed[..., :12], frame[..., :1].expand(-1, -1, -1, 12))  # the edge replicated
    levels = [PyramidLevel(level.features, level.stride, level.offset) for level in ImagePyramid(3)(placed)]
    masked = FrameCanvas((64, 64), margin=1).mask(levels, region)
    for level, out in zip(levels, masked, strict=True):
        x = torch.arange(level.features.shape[-1]) * level.stride[0] + level.offset[0]
        reach = (level.stride[0] - 1) / 2 + level.stride[0]
        expected = (x - reach >= 12) & (x + reach <= 51)
        valid = torch.isfinite(out.features[0, 0, 0])
        assert torch.isfinite(out.features[0, 0, :, valid]).all()  # every row: the frame spans the canvas height
        assert torch.equal(valid, expected)
        assert torch.equal(out.features[..., valid], level.features[..., valid])


def test_frame_intrinsics_and_regions():
    assert canvas_size([(96, 128), (128, 96)]) == (128, 128)
    assert region_on_canvas((96, 128), (128, 128)) == (0, 16, 128, 96)
    K = intrinsics_from_fov(40.0, 128, 128)
    # A centred crop's intrinsics: the same focal length, the principal point at the crop's centre.
    K_crop = frame_intrinsics(K, region_on_canvas((96, 128), (128, 128)), (128, 128))
    assert torch.allclose(K_crop, torch.tensor([[K[0, 0], 0.0, 63.5], [0.0, K[1, 1], 47.5], [0.0, 0.0, 1.0]]))


def test_render_frames_matches_one_call_for_one_size_and_blends_mixed(rendered):
    frames, rotations, K = rendered["frames"][:4], rendered["rotations"][:4], rendered["K"]
    one = render_panorama(frames, rotations, K)
    again = render_frames(list(frames), rotations, K, CANVAS)
    assert torch.allclose(one.image, again.image) and one.extent == again.extent
    cropped = mixed(frames, [(128, 128), (96, 128)])
    pano = render_frames(cropped, rotations, K, CANVAS, size=one.size, extent=one.extent)
    covered = (pano.weight[0] > 0) & (one.weight[0] > 0)
    # The crops see the same scene through the same camera: where both cover, the colours agree.
    assert float((pano.image - one.image).abs().amax(0)[covered].median()) < 0.02
    assert float(pano.weight.sum()) < float(one.weight.sum())  # less of the sphere is covered by the crops


def test_render_frames_recovers_known_gains_of_mixed_sizes(rendered):
    """Frames of three sizes, each multiplied by a known exposure factor: the gains fitted over all of them at
    once undo the factors within 1%, in the order of the frames, and the corrected panorama matches the unexposed
    one far better than the uncorrected one."""
    frames, rotations, K = rendered["frames"][:6], rendered["rotations"][:6], rendered["K"]
    cropped = mixed(frames, [(128, 128), (96, 128), (128, 96)])
    factors = torch.tensor([1.0, 1.3, 0.8, 1.15, 0.9, 1.2])
    exposed = [frame * factor for frame, factor in zip(cropped, factors, strict=True)]
    truth = render_frames(cropped, rotations, K, CANVAS)
    plain = render_frames(exposed, rotations, K, CANVAS, truth.size, truth.extent)
    fixed = render_frames(exposed, rotations, K, CANVAS, truth.size, truth.extent, exposure="gain")
    assert plain.gains is None and fixed.gains.shape == (6, 3)
    corrected = fixed.gains[:, 0] * factors  # the same for every frame when the factors are undone
    assert float((corrected / corrected.mean() - 1).abs().max()) < 0.01, corrected
    covered = truth.weight[0] > 0.05
    scale = float(corrected.mean())
    error_fixed = (fixed.image / scale - truth.image)[:, covered].abs().mean()
    error_plain = (plain.image - truth.image)[:, covered].abs().mean()
    assert error_fixed < 0.2 * error_plain, (error_fixed, error_plain)
    # The gains do not depend on how the frames are grouped by size: one size gives what render_panorama gives.
    one = render_frames(list(frames * factors[:, None, None, None]), rotations, K, CANVAS, exposure="gain")
    reference = render_panorama(frames * factors[:, None, None, None], rotations, K, exposure="gain")
    assert torch.allclose(one.gains, reference.gains) and torch.allclose(one.image, reference.image)


def test_render_frames_multiband_of_mixed_sizes(rendered):
    """Multi-band blending of frames of different sizes: the same scene through the same camera, so the blended
    colours agree with the feathered one-size panorama where both cover; seams from every size group."""
    frames, rotations, K = rendered["frames"][:6], rendered["rotations"][:6], rendered["K"]
    cropped = mixed(frames, [(128, 128), (96, 128), (128, 96)])
    reference = render_panorama(frames, rotations, K)
    pano = render_frames(cropped, rotations, K, CANVAS, reference.size, reference.extent, blend="multiband")
    assert pano.blend == "multiband" and pano.image.shape == reference.image.shape
    covered = (pano.weight[0] > 0.05) & (reference.weight[0] > 0.05)
    assert float((pano.image - reference.image).abs().amax(0)[covered].median()) < 0.02
    # Multiband and feathering of the same frames differ little on average (no dark ring at the frames' borders).
    feather = render_frames(cropped, rotations, K, CANVAS, reference.size, reference.extent)
    assert float((pano.image - feather.image).abs()[:, covered].mean()) < 0.02
    with pytest.raises(ValueError, match="blend"):
        render_frames(cropped, rotations, K, CANVAS, blend="laplacian")


@pytest.mark.parametrize("candidates", [(30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0), (35.0, 45.0, 60.0, 75.0)])
def test_estimate_fov_within_five_degrees(rendered, candidates):
    size = (96, 96)
    K = intrinsics_from_fov(50.0, *size)
    steps = torch.linspace(0.0, 1.0, 10)
    rotations = pan_tilt_rotation(math.radians(40.0) * (steps - 0.5), math.radians(4.0) * torch.sin(math.pi * steps))
    frames, _ = render_rotation_sequence(rendered["source"], rendered["K_source"], K, rotations, size)
    estimate = estimate_fov(frames, candidates=candidates, progress=False, max_frames=8)
    assert estimate.frames == 8
    assert abs(estimate.fov - 50.0) <= 5.0, [(trial.fov, trial.score) for trial in estimate.trials]
    assert len(estimate.trials) <= len(candidates) + 4
    scores = [trial.score for trial in estimate.trials]
    assert scores == sorted(scores, reverse=True) and estimate.best.fov == estimate.fov
    far = [trial for trial in estimate.trials if abs(trial.fov - 50.0) >= 25.0]
    assert far and all(trial.score < estimate.best.score for trial in far)


def test_estimate_fov_refuses_bad_arguments(rendered):
    frames = rendered["frames"][:2]
    with pytest.raises(ValueError, match="candidates"):
        estimate_fov(frames, candidates=(0.0,), progress=False)
    with pytest.raises(ValueError, match="refine"):
        estimate_fov(frames, refine=(-1.0,), progress=False)
    with pytest.raises(ValueError, match="max_frames"):
        estimate_fov(frames, max_frames=0, progress=False)
    with pytest.raises(ValueError, match="no K"):
        estimate_fov(frames, K=rendered["K"], progress=False)
