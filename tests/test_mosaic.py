"""Spherical mosaicing: synthetic sequences, projection, compositing and rotation tracking with loss detection."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from helpers import bundled_image
from kornia.geometry.liegroup import So3

from kornia_lk.mosaic import (
    CNN_BORDER_CROP,
    MOTION_MODELS,
    QUALITY_SOURCES,
    TRACKER_VGG16_LEVELS,
    Keyframe,
    Panorama,
    RotationTracker,
    TrackedFrame,
    TrackerConfig,
    equirectangular_rays,
    feather_composite,
    feather_weights,
    footprint_extent,
    pan_tilt_rotation,
    panorama_size,
    project_to_panorama,
    rays_to_lonlat,
    relight,
    render_panorama,
    render_rotation_sequence,
    view_overlap,
    warped_gradient_ncc,
)
from kornia_lk.mosaic.checks import check_image_batch
from kornia_lk.mosaic.quality import QualityLevel
from kornia_lk.mosaic.recovery import RecoveryPlanner, RecoverySearch, keyframe_order, shift_pixels
from kornia_lk.prepared import PreparedTemplate
from kornia_lk.pyramids import VGG16_LEVEL_NAMES, PyramidLevel, VGG16Pyramid
from kornia_lk.solver import Status
from kornia_lk.warps import intrinsics_from_fov

SIZE = (96, 96)
FOV = 30.0  # degrees: 96 px over 30 degrees, about 0.33 degree per pixel
DAY = "webcam_courbevoie_20140405_112704.jpg"
NIGHT = "webcam_courbevoie_20140604_025707.jpg"


def angle_degrees(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle between ``(..., 3, 3)`` rotations, degrees (float64)."""
    relative = a.double().transpose(-1, -2) @ b.double()
    skew = relative - relative.transpose(-1, -2)
    sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1).norm(dim=-1) / 2
    cos = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.atan2(sin, cos))


@pytest.fixture(scope="module")
def camera() -> dict:
    source = bundled_image(DAY)
    return {
        "sources": torch.cat([source, bundled_image(NIGHT)]),
        "K_source": intrinsics_from_fov(60.0, *source.shape[-2:]),  # the calibration the demo uses
        "K": intrinsics_from_fov(FOV, *SIZE),
    }


@pytest.fixture(scope="module")
def sweep(camera) -> tuple[torch.Tensor, torch.Tensor]:
    """13 frames panning from -12 to +12 degrees (2 degrees a frame) while tilting from -2 to +3 degrees."""
    pan = torch.deg2rad(torch.linspace(-12.0, 12.0, 13))
    tilt = torch.deg2rad(torch.linspace(-2.0, 3.0, 13))
    return render_rotation_sequence(
        camera["sources"][:1], camera["K_source"], camera["K"], pan_tilt_rotation(pan, tilt), SIZE
    )


@pytest.fixture(scope="module")
def tracked_sweep(camera, sweep) -> tuple[RotationTracker, list[TrackedFrame]]:
    torch.set_num_threads(1)
    tracker = RotationTracker(K=camera["K"])
    return tracker, tracker.track_sequence(sweep[0], progress=False)


def other_scene(name: str) -> torch.Tensor:
    """A bundled image of another scene, centre-cropped and resized to the frame size."""
    image = bundled_image(name)
    h, w = image.shape[-2:]
    side = min(h, w)
    image = image[..., (h - side) // 2 : (h - side) // 2 + side, (w - side) // 2 : (w - side) // 2 + side]
    return F.interpolate(image, size=SIZE, mode="bilinear", antialias=True, align_corners=False)


def relative_truth(rotations: torch.Tensor) -> torch.Tensor:
    """Ground truth in the tracker's world (the first frame's camera)."""
    return rotations[0].T @ rotations


# -- synthetic sequences -------------------------------------------------------------------------------------------
class TestRenderRotationSequence:
    def test_identity_reproduces_source(self, camera):
        source = camera["sources"][:1]
        frames, rotations = render_rotation_sequence(
            source, camera["K_source"], camera["K_source"], torch.eye(3)[None], tuple(source.shape[-2:])
        )
        assert frames.shape == source.shape and rotations.shape == (1, 3, 3)
        torch.testing.assert_close(frames, source, atol=1e-4, rtol=0)

    def test_matches_closed_form(self, camera):
        """Frame pixel x shows source pixel K_s R K^-1 x (float64)."""
        source = camera["sources"][:1].double()
        K, K_s = camera["K"].double(), camera["K_source"].double()
        R = pan_tilt_rotation(torch.tensor([0.1], dtype=torch.float64), torch.tensor([-0.05], dtype=torch.float64))
        # A linear image (value = source x coordinate) is interpolated exactly.
        ramp = torch.arange(source.shape[-1], dtype=torch.float64).expand(1, 1, *source.shape[-2:])
        frame, _, valid = render_rotation_sequence(
            ramp.expand(1, 3, -1, -1), K_s, K, R, SIZE, antialias=False, return_valid=True
        )
        pixel = torch.tensor([20.0, 70.0, 1.0], dtype=torch.float64)
        seen = K_s @ R[0] @ torch.linalg.inv(K) @ pixel
        assert bool(valid[0, 0, 70, 20])
        assert float(frame[0, 0, 70, 20]) == pytest.approx(float(seen[0] / seen[2]), abs=1e-9)

    def test_outside_is_zero_and_masked(self, camera):
        R = pan_tilt_rotation(torch.tensor([math.radians(30.0)]))  # half the frame beyond the source's 30 degrees
        frames, _, valid = render_rotation_sequence(
            camera["sources"][:1], camera["K_source"], camera["K"], R, SIZE, return_valid=True
        )
        assert valid.shape == (1, 1, *SIZE)
        assert 0.3 < float(valid.float().mean()) < 0.7
        assert float(frames.masked_select(~valid.expand_as(frames)).abs().max()) == 0.0

    def test_lighting_blends_neighbours(self, camera):
        sources, K_s = camera["sources"], camera["K_source"]
        size = tuple(sources.shape[-2:])
        frames, _ = render_rotation_sequence(
            sources, K_s, K_s, torch.eye(3).expand(3, 3, 3), size, lighting=torch.tensor([0.0, 0.25, 1.0])
        )
        torch.testing.assert_close(frames[0], sources[0], atol=1e-4, rtol=0)
        torch.testing.assert_close(frames[1], 0.75 * sources[0] + 0.25 * sources[1], atol=1e-4, rtol=0)
        torch.testing.assert_close(frames[2], sources[1], atol=1e-4, rtol=0)

    def test_relight(self):
        frames = torch.rand(1, 3, 8, 10, generator=torch.Generator().manual_seed(0)).expand(3, -1, -1, -1)
        relit = relight(frames, torch.tensor([0.0, 0.5, 1.0]))
        assert torch.equal(relit[0], frames[0])
        assert relit.shape == frames.shape and float(relit.min()) >= 0 and float(relit.max()) <= 1
        # Monotone darkening, strongest in the bottom-right corner and in the blue channel.
        assert bool((relit[2] <= relit[1] + 1e-6).all()) and bool((relit[1] <= relit[0] + 1e-6).all())
        flat = relight(torch.full((1, 3, 8, 10), 0.5), 1.0)[0]
        assert float(flat[:, -1, -1].max()) < float(flat[:, 0, 0].min()) + 1e-6
        assert float(flat[2, 0, 0]) == pytest.approx(0.6 * 0.5**2.5)
        with pytest.raises(ValueError, match="amount"):
            relight(frames, torch.tensor([0.0, 2.0, 0.0]))
        with pytest.raises(ValueError, match="amount"):
            relight(frames, torch.zeros(2))
        with pytest.raises(ValueError, match="3, H, W"):
            relight(frames[:, :1], 0.5)

    def test_bad_input(self, camera):
        sources, K_s, K = camera["sources"], camera["K_source"], camera["K"]
        eye = torch.eye(3)[None]
        with pytest.raises(ValueError, match="sources"):
            render_rotation_sequence(sources[0], K_s, K, eye, SIZE)
        with pytest.raises(ValueError, match="rotations"):
            render_rotation_sequence(sources, K_s, K, torch.eye(4)[None], SIZE)
        with pytest.raises(ValueError, match="K_source"):
            render_rotation_sequence(sources, torch.eye(2), K, eye, SIZE)
        with pytest.raises(ValueError, match="lighting"):
            render_rotation_sequence(sources, K_s, K, eye, SIZE, lighting=torch.tensor([1.5]))
        with pytest.raises(ValueError, match="lighting"):
            render_rotation_sequence(sources, K_s, K, eye, SIZE, lighting=torch.zeros(2))
        with pytest.raises(ValueError, match="size"):
            render_rotation_sequence(sources, K_s, K, eye, (0, 96))


# -- projection ------------------------------------------------------------------------------------------------------
class TestProjection:
    def test_pan_tilt_axes(self):
        """Pan right: optical axis at lon = pan; tilt up: lat = -tilt (y down)."""
        pan, tilt = torch.tensor([0.3, -0.7], dtype=torch.float64), torch.tensor([0.2, -0.4], dtype=torch.float64)
        R = pan_tilt_rotation(pan, tilt)
        torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
        lon, lat = rays_to_lonlat(R[:, :, 2])
        torch.testing.assert_close(lon, pan)
        torch.testing.assert_close(lat, -tilt)
        right = pan_tilt_rotation(torch.tensor([0.1]))[0] @ torch.tensor([0.0, 0.0, 1.0])
        assert float(right[0]) > 0  # world x is to the right

    def test_principal_point_lands_at_optical_axis(self):
        """The panorama ray at the lon/lat of R_wc's z axis sees the principal point (float64, closed form)."""
        K = torch.tensor([[80.0, 0.0, 30.0], [0.0, 85.0, 21.0], [0.0, 0.0, 1.0]], dtype=torch.float64)  # off-centre
        R = pan_tilt_rotation(
            torch.tensor([0.4, -2.5], dtype=torch.float64),
            torch.tensor([-0.3, 0.6], dtype=torch.float64),
            torch.tensor([0.2, 0.0], dtype=torch.float64),
        )
        height, width = 48, 64
        ys, xs = torch.meshgrid(
            torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
        )
        coordinates = torch.stack([xs, ys, torch.zeros_like(xs)]).expand(2, 3, height, width)  # value = pixel (x, y)
        for n in range(2):
            lon, lat = rays_to_lonlat(R[n, :, 2])
            d = 1e-3
            extent = (float(lon) - d, float(lon) + d, float(lat) - d, float(lat) + d)  # one pixel centred on the axis
            rays = equirectangular_rays(extent, (1, 1), dtype=torch.float64)
            values, valid = project_to_panorama(coordinates[n : n + 1], R[n : n + 1], K, rays)
            assert bool(valid.all())
            torch.testing.assert_close(values[0, :2, 0, 0], K[:2, 2], atol=1e-9, rtol=0)

    def test_projection_closed_form(self):
        K = intrinsics_from_fov(50.0, 40, 60, dtype=torch.float64)
        R = pan_tilt_rotation(torch.tensor([0.2], dtype=torch.float64), torch.tensor([0.1], dtype=torch.float64))
        ys, xs = torch.meshgrid(
            torch.arange(40.0, dtype=torch.float64), torch.arange(60.0, dtype=torch.float64), indexing="ij"
        )
        image = torch.stack([xs, ys, xs + ys])[None]
        rays = equirectangular_rays((-0.3, 0.7, -0.5, 0.6), (30, 40), dtype=torch.float64)
        values, valid = project_to_panorama(image, R, K, rays)
        seen = rays.reshape(-1, 3) @ R[0] @ K.T  # K R^T d
        pixels = (seen[:, :2] / seen[:, 2:]).view(30, 40, 2)
        inside = (pixels[..., 0] >= 0) & (pixels[..., 0] <= 59) & (pixels[..., 1] >= 0) & (pixels[..., 1] <= 39)
        assert torch.equal(valid[0, 0], inside & (seen[:, 2].view(30, 40) > 0))
        torch.testing.assert_close(values[0, 0][inside], pixels[..., 0][inside], atol=1e-9, rtol=0)
        torch.testing.assert_close(values[0, 1][inside], pixels[..., 1][inside], atol=1e-9, rtol=0)
        assert float(values[0][:, ~inside].abs().max()) == 0.0

    def test_equirectangular_rays(self):
        rays = equirectangular_rays((-math.pi, math.pi, -math.pi / 2, math.pi / 2), (90, 180), dtype=torch.float64)
        assert rays.shape == (90, 180, 3)
        torch.testing.assert_close(rays.norm(dim=-1), torch.ones(90, 180, dtype=torch.float64))
        lon, lat = rays_to_lonlat(rays)
        step = 2 * math.pi / 180
        assert float(lon[0, 0]) == pytest.approx(-math.pi + step / 2)
        assert float(lat[0, 0]) == pytest.approx(-math.pi / 2 + step / 2)  # row 0 is up (lat < 0, y down)
        assert bool((lon[:, 1:] > lon[:, :-1]).all()) and bool((lat[1:] > lat[:-1]).all())

    def test_behind_camera_is_invalid(self):
        K = intrinsics_from_fov(170.0, 20, 20, dtype=torch.float64)
        rays = torch.tensor([[[0.0, 0.0, -1.0]]], dtype=torch.float64)
        values, valid = project_to_panorama(
            torch.ones(1, 3, 20, 20, dtype=torch.float64), torch.eye(3)[None].double(), K, rays
        )
        assert not bool(valid.any()) and float(values.abs().max()) == 0.0

    def test_footprint_extent(self, camera):
        K = camera["K"]
        half = math.radians(FOV / 2)
        extent = footprint_extent(torch.eye(3)[None], K, SIZE, margin=0.0)
        assert extent == pytest.approx((-half, half, -half, half), abs=2e-3)
        # A 40 degree sweep gets a 40 + FOV degree box, not a 360 degree canvas.
        R = pan_tilt_rotation(torch.deg2rad(torch.tensor([-20.0, 0.0, 20.0])))
        lon_min, lon_max, lat_min, lat_max = footprint_extent(R, K, SIZE)
        assert math.degrees(lon_max - lon_min) == pytest.approx(40.0 + FOV + 4.0, abs=0.5)
        assert math.degrees(lat_max - lat_min) == pytest.approx(FOV + 4.0, abs=0.5)
        # A sweep across the back of the sphere stays a narrow box (lon_max beyond pi).
        R = pan_tilt_rotation(torch.deg2rad(torch.tensor([170.0, 190.0])))
        lon_min, lon_max, _, _ = footprint_extent(R, K, SIZE, margin=0.0)
        assert math.degrees(lon_max - lon_min) == pytest.approx(20.0 + FOV, abs=0.5)
        assert lon_min < math.pi < lon_max or lon_min < -math.pi < lon_max
        # A full turn covers the circle; a view of the zenith reaches the pole.
        R = pan_tilt_rotation(torch.deg2rad(torch.arange(0.0, 360.0, 20.0)))
        lon_min, lon_max, _, _ = footprint_extent(R, K, SIZE)
        assert (lon_min, lon_max) == pytest.approx((-math.pi, math.pi))
        R = pan_tilt_rotation(torch.tensor([0.0]), torch.tensor([math.pi / 2]))  # tilted straight up
        lon_min, lon_max, lat_min, _ = footprint_extent(R, K, SIZE)
        assert lat_min == pytest.approx(-math.pi / 2) and (lon_min, lon_max) == pytest.approx((-math.pi, math.pi))

    def test_panorama_size(self, camera):
        K = camera["K"]
        focal = float(K[0, 0])
        assert panorama_size((-0.5, 0.5, -0.25, 0.25), K) == (round(0.5 * focal), round(focal))
        assert panorama_size((-math.pi, math.pi, -math.pi / 2, math.pi / 2), K * 100, max_size=1000) == (500, 1000)

    def test_view_overlap(self, camera):
        K = camera["K"]
        R = pan_tilt_rotation(torch.deg2rad(torch.tensor([0.0, 15.0, 180.0])))
        single = view_overlap(K, torch.eye(3), R, SIZE)
        assert single.shape == (3,)
        assert float(single[0]) == 1.0 and float(single[2]) == 0.0 and 0.4 < float(single[1]) < 0.6
        batched = view_overlap(K, R, R, SIZE)
        assert batched.shape == (3, 3)
        torch.testing.assert_close(batched[0], single)
        torch.testing.assert_close(batched.diagonal(), torch.ones(3))

    def test_bad_input(self, camera):
        K, rays = camera["K"], equirectangular_rays((-0.2, 0.2, -0.2, 0.2), (4, 4))
        images = torch.rand(2, 3, *SIZE)
        with pytest.raises(ValueError, match="rotations"):
            project_to_panorama(images, torch.eye(3)[None], K, rays)  # 1 rotation for 2 images
        with pytest.raises(ValueError, match="images"):
            project_to_panorama(images[0], torch.eye(3)[None], K, rays)
        with pytest.raises(ValueError, match="rays"):
            project_to_panorama(images, torch.eye(3).expand(2, 3, 3), K, rays[0])
        with pytest.raises(ValueError, match="K"):
            project_to_panorama(images, torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3), rays)
        with pytest.raises(ValueError, match="extent"):
            equirectangular_rays((0.2, -0.2, -0.2, 0.2), (4, 4))
        with pytest.raises(ValueError, match="extent"):
            equirectangular_rays((0.0, 1.0, -2.0, 0.2), (4, 4))


# -- compositing -----------------------------------------------------------------------------------------------------
class TestCompositing:
    def test_feather_weights(self):
        weights = feather_weights(9, 13, dtype=torch.float64)
        assert weights.shape == (1, 9, 13)
        assert float(weights[0, 4, 6]) == 1.0 and float(weights.max()) == 1.0
        border = torch.cat([weights[0, 0], weights[0, -1], weights[0, :, 0], weights[0, :, -1]])
        assert float(border.abs().max()) == 0.0
        assert bool((weights[0, 4, 1:7] > weights[0, 4, :6]).all())  # rises towards the centre

    def test_composite_of_identical_images(self):
        image = torch.rand(1, 3, 10, 12)
        weights = torch.stack([feather_weights(10, 12), torch.rand(1, 10, 12)])
        weights[1, :, :, :4] = 0.0
        composite = feather_composite(image.expand(2, -1, -1, -1), weights)
        covered = weights.sum(0) > 0
        torch.testing.assert_close(composite[covered.expand(3, -1, -1)], image[0][covered.expand(3, -1, -1)])
        assert float(composite[~covered.expand(3, -1, -1)].abs().max()) == 0.0

    def test_weighted_mean(self):
        values = torch.stack([torch.zeros(3, 2, 2), torch.ones(3, 2, 2)])
        weights = torch.tensor([1.0, 3.0]).view(2, 1, 1, 1).expand(2, 1, 2, 2)
        torch.testing.assert_close(feather_composite(values, weights), torch.full((3, 2, 2), 0.75))

    def test_bad_input(self):
        with pytest.raises(ValueError, match="weights"):
            feather_composite(torch.rand(2, 3, 4, 4), torch.rand(2, 3, 4, 4))
        with pytest.raises(ValueError, match="values"):
            feather_composite(torch.rand(3, 4, 4), torch.rand(1, 4, 4))
        with pytest.raises(ValueError, match="height"):
            feather_weights(0, 4)


class TestRenderPanorama:
    def test_single_frame_reproduces_frame(self, camera, sweep):
        """Panorama of one frame, viewed again with the same camera: the frame on the covered interior."""
        frames, rotations = sweep
        frame, K = frames[3:4].double(), camera["K"].double()
        for R in (torch.eye(3, dtype=torch.float64)[None], rotations[3:4].double()):
            pano = render_panorama(frame, R, K)
            assert isinstance(pano, Panorama)
            assert pano.image.shape[0] == 3 and pano.weight.shape == (1, *pano.image.shape[-2:])
            view, covered = pano.view(R, K, SIZE)
            interior = covered[0, 0, 2:-2, 2:-2]
            assert float(interior.double().mean()) > 0.99
            error = (view[0, :, 2:-2, 2:-2] - frame[0, :, 2:-2, 2:-2]).abs()[:, interior]
            assert float(error.mean()) < 0.01, float(error.mean())  # two bilinear resamplings

    def test_extent_size_and_weight(self, camera, sweep):
        frames, rotations = sweep
        K = camera["K"]
        pano = render_panorama(frames, rotations, K)
        lon_min, lon_max, _, _ = pano.extent
        assert math.degrees(lon_max - lon_min) == pytest.approx(24.0 + FOV + 4.0, abs=1.0)
        focal = float(K[0, 0])
        assert pano.size[1] == pytest.approx((lon_max - lon_min) * focal, abs=1.0)
        assert float(pano.weight.min()) == 0.0 or pano.weight.gt(0).all()
        centre = pano.weight[0, pano.size[0] // 2, pano.size[1] // 2]
        assert float(centre) > 0.5
        per_image = render_panorama(frames, rotations, K.expand(len(frames), 3, 3))
        torch.testing.assert_close(per_image.image, pano.image)
        # Explicit extent and size are used as given; nothing projects outside the footprints.
        pano = render_panorama(frames, rotations, K, size=(20, 40), extent=(2.0, 3.0, -0.2, 0.2))
        assert pano.size == (20, 40) and float(pano.weight.abs().max()) == 0.0 and float(pano.image.abs().max()) == 0.0

    def test_panorama_of_sequence_reproduces_each_view(self, camera, sweep):
        frames, rotations = sweep
        pano = render_panorama(frames[::4], rotations[::4], camera["K"])
        views, covered = pano.view(rotations[::4], camera["K"], SIZE)
        error = (views - frames[::4]).abs()[:, :, 4:-4, 4:-4]
        mask = covered[:, :, 4:-4, 4:-4].expand_as(error)
        assert float(error[mask].mean()) < 0.015


# -- tracking --------------------------------------------------------------------------------------------------------
class TestRotationTracker:
    def test_sweep_tracked_to_a_tenth_of_a_degree(self, sweep, tracked_sweep):
        _, rotations = sweep
        _, results = tracked_sweep
        estimates = torch.stack([r.rotation for r in results])
        errors = angle_degrees(estimates, relative_truth(rotations))
        assert all(r.tracked for r in results)
        assert float(errors.max()) < 0.1, errors.tolist()
        assert [r.index for r in results] == list(range(13))
        assert all(r.quality > 0.9 for r in results)
        assert all(r.strong for r in results)

    def test_sign_convention(self, camera):
        """Pan to the right by 2 degrees: the tracker reports R_wf = R_y(+2 degrees), optical axis at lon > 0."""
        pan = torch.deg2rad(torch.tensor([0.0, 2.0]))
        frames, rotations = render_rotation_sequence(
            camera["sources"][:1], camera["K_source"], camera["K"], pan_tilt_rotation(pan), SIZE
        )
        tracker = RotationTracker(K=camera["K"])
        tracker.track(frames[0])
        second = tracker.track(frames[1])
        assert second.tracked and second.keyframe_index == 0
        assert float(angle_degrees(second.rotation, rotations[1])) < 0.05
        lon, _ = rays_to_lonlat(second.rotation[:, 2])
        assert math.degrees(float(lon)) == pytest.approx(2.0, abs=0.05)

    def test_keyframes_added_when_the_view_moves_on(self, tracked_sweep):
        tracker, results = tracked_sweep
        keyframes = tracker.keyframes
        assert len(keyframes) >= 2
        assert results[0].keyframe and results[0].keyframe_index == -1
        assert torch.equal(keyframes[0].rotation, torch.eye(3))
        assert [k.frame_index for k in keyframes] == [r.index for r in results if r.keyframe]
        for keyframe in keyframes:
            assert isinstance(keyframe, Keyframe)
            assert keyframe.image.shape == (1, 3, *SIZE) and keyframe.levels[0].features.shape[-2:] == SIZE
            torch.testing.assert_close(keyframe.rotation, results[keyframe.frame_index].rotation)
        # A frame becomes a keyframe exactly when it overlaps every earlier keyframe less than the threshold (the
        # lighting is constant: no keyframe is refreshed).
        for r in results[1:]:
            assert r.keyframe == (r.map_overlap < tracker.config.keyframe_overlap)
            assert r.overlap >= tracker.config.keyframe_overlap or r.keyframe
        for r in results[1:]:  # the nearest keyframe (on this one-way pan the newest), not the first
            assert r.keyframe_index == sum(q.keyframe for q in results[: r.index]) - 1
        assert len(keyframes) >= 3
        assert tracker.keyframe_images.shape == (len(keyframes), 3, *SIZE)
        assert tracker.keyframe_rotations.shape == (len(keyframes), 3, 3)

    def test_no_keyframes_when_the_view_stays(self, camera, sweep):
        frames, _ = sweep
        still = frames[6:7].expand(5, -1, -1, -1) + 0.01 * torch.randn(
            5, 3, *SIZE, generator=torch.Generator().manual_seed(0)
        )
        tracker = RotationTracker(K=camera["K"])
        results = tracker.track_sequence(still.clamp(0, 1), progress=False)
        assert all(r.tracked for r in results)
        assert len(tracker.keyframes) == 1 and [r.keyframe for r in results] == [True, False, False, False, False]
        assert float(angle_degrees(tracker.rotations, torch.eye(3)).max()) < 0.05

    def test_relit_view_refreshes_the_keyframe(self, sweep):
        """A still camera while the light changes (darker, warmer, a shadow growing into a corner): the score
        against the first keyframe fades, so fresh keyframes are taken at the same pose and later frames align to
        the newest; without refresh the map keeps one keyframe and the scores keep falling."""
        frames = relight(sweep[0][6:7].expand(9, -1, -1, -1), torch.linspace(0.0, 1.0, 9))
        options = {"pyramid": "sift", "K": intrinsics_from_fov(FOV, *SIZE), "refresh_ratio": 0.95}
        tracker = RotationTracker(**options)
        results = tracker.track_sequence(frames, progress=False)
        assert all(r.tracked for r in results)
        assert float(angle_degrees(tracker.rotations, torch.eye(3)).max()) < 0.05
        refreshed = [r for r in results[1:] if r.keyframe]
        assert refreshed and all(r.map_overlap >= tracker.config.keyframe_overlap for r in refreshed)
        assert all(r.quality >= tracker.config.keyframe_quality for r in refreshed)
        assert results[refreshed[0].index + 1].keyframe_index == 1  # the newest of the keyframes at this pose
        plain = RotationTracker(**{**options, "refresh_ratio": None})
        plain_results = plain.track_sequence(frames, progress=False)
        assert len(plain.keyframes) == 1
        assert min(r.quality for r in plain_results) < min(r.quality for r in results) - 0.03

    def test_iteration_cap_is_judged_by_the_score(self, camera, sweep):
        """Alignments stopped by the iteration cap are accepted on their score by default, rejected with
        ``require_convergence``."""
        pan = torch.deg2rad(torch.tensor([0.0, 0.5, 1.0]))
        frames, rotations = render_rotation_sequence(
            camera["sources"][:1], camera["K_source"], camera["K"], pan_tilt_rotation(pan), SIZE
        )
        tracker = RotationTracker(K=camera["K"], iterations=2)
        results = tracker.track_sequence(frames, progress=False)
        assert [r.status for r in results[1:]] == [Status.MAX_ITERATIONS] * 2
        assert all(r.tracked for r in results)
        assert float(angle_degrees(tracker.rotations, rotations).max()) < 0.1
        strict = RotationTracker(K=camera["K"], iterations=2, require_convergence=True)
        assert [r.tracked for r in strict.track_sequence(frames, progress=False)] == [True, False, False]

    def test_cached_templates_track_identically(self, camera, sweep):
        frames, _ = sweep
        cached_tracker = RotationTracker(camera["K"])
        plain_tracker = RotationTracker(camera["K"], cache_templates=False)
        cached = cached_tracker.track_sequence(frames[:6], progress=False)
        plain = plain_tracker.track_sequence(frames[:6], progress=False)
        for a, b in zip(cached, plain, strict=True):
            assert torch.equal(a.rotation, b.rotation) and a.keyframe == b.keyframe
        # Keyframes keep their prepared template (one per keyframe, all levels) only with cache_templates.
        for keyframe in cached_tracker.keyframes:
            assert isinstance(keyframe.prepared, PreparedTemplate) and keyframe.prepared.batch_size == 1
            assert len(keyframe.prepared) == len(keyframe.levels)
        assert all(keyframe.prepared is None for keyframe in plain_tracker.keyframes)
        stacked = cached_tracker.map.templates([1, 0])
        assert isinstance(stacked, PreparedTemplate) and stacked.batch_size == 2
        assert torch.equal(stacked.levels[0].features[0], cached_tracker.keyframes[1].prepared.levels[0].features[0])
        batched = plain_tracker.map.templates([1, 0])
        assert isinstance(batched, list) and batched[0].features.shape[0] == 2

    def test_min_view_overlap_rejects_alignments(self, camera, sweep):
        """Consecutive sweep frames overlap by about 93%: a threshold above that rejects every alignment."""
        frames, _ = sweep
        tracker = RotationTracker(camera["K"], min_view_overlap=0.99, search_wide_overlap=None)
        results = tracker.track_sequence(frames[:2], progress=False)
        assert results[0].tracked and not results[1].tracked

    def test_border_crop(self, camera, sweep):
        frames, _ = sweep
        vgg = RotationTracker(pyramid=VGG16Pyramid(levels=["relu1_2", "relu2_2"], weights=None), K=camera["K"])
        assert vgg.border_crop == CNN_BORDER_CROP and RotationTracker(K=camera["K"]).border_crop == 0
        vgg.track(frames[0])
        first, second = vgg.keyframes[0].levels
        assert first.features.shape[-2:] == (SIZE[0] - 4, SIZE[1] - 4) and first.offset == (2.0, 2.0)
        assert second.features.shape[-2:] == (SIZE[0] // 2 - 4, SIZE[1] // 2 - 4) and second.offset == (4.5, 4.5)
        named = RotationTracker(pyramid="vgg16", K=camera["K"], pyramid_options={"weights": None})
        assert [VGG16_LEVEL_NAMES[i] for i in named.pyramid.levels] == list(TRACKER_VGG16_LEVELS)
        assert named.border_crop == CNN_BORDER_CROP
        rgb = RotationTracker(K=camera["K"], border_crop=1)
        rgb.track(frames[0])
        assert rgb.keyframes[0].levels[0].features.shape[-2:] == (SIZE[0] - 2, SIZE[1] - 2)

    @pytest.mark.filterwarnings("ignore:.*bf16.*:UserWarning")  # a CPU without bfloat16 convolutions computes fp32
    def test_bf16_features_through_pyramid_options(self, camera, sweep):
        """pyramid_options reach the named pyramid: VGG-16 bf16 features track the sweep within 0.1 degree of fp32."""
        frames, rotations = sweep
        poses = {}
        for precision in ("fp32", "bf16"):
            torch.manual_seed(0)  # the same random weights for both
            options = {"weights": None, "levels": ["relu1_2", "relu2_2"], "precision": precision}
            tracker = RotationTracker(pyramid="vgg16", K=camera["K"], pyramid_options=options)
            assert tracker.pyramid.precision == precision and tracker.border_crop == CNN_BORDER_CROP
            results = tracker.track_sequence(frames[:5], progress=False)
            assert all(r.tracked for r in results)
            poses[precision] = torch.stack([r.rotation for r in results])
        assert float(angle_degrees(poses["fp32"], relative_truth(rotations)[:5]).max()) < 0.2
        assert float(angle_degrees(poses["bf16"], poses["fp32"]).max()) < 0.1

    @pytest.mark.parametrize("intruder", ["graf1.jpg", "leuven4.jpg"])
    def test_other_scene_is_lost_and_tracking_continues(self, camera, sweep, intruder):
        frames, rotations = sweep
        sequence = [*frames[:4], other_scene(intruder)[0], *frames[4:9]]
        truth = relative_truth(rotations)[:9]
        tracker = RotationTracker(K=camera["K"])
        results = tracker.track_sequence(sequence, progress=False)
        lost = results[4]
        assert not lost.tracked and not lost.keyframe and not lost.strong
        assert lost.quality < tracker.config.min_quality and lost.attempts > 1  # recovery was tried
        assert torch.equal(lost.rotation, results[3].rotation)  # keeps the last good pose
        assert all(k.frame_index != 4 for k in tracker.keyframes)
        assert all(r.tracked for i, r in enumerate(results) if i != 4)
        estimates = torch.stack([r.rotation for i, r in enumerate(results) if i != 4])
        assert float(angle_degrees(estimates, truth).max()) < 0.1

    def test_recovery_after_a_jump(self, camera, sweep):
        """A jump back to the start (22 degrees against the motion) is recovered from another keyframe."""
        frames, rotations = sweep
        tracker = RotationTracker(K=camera["K"])
        tracker.track_sequence(frames, progress=False)
        jumped = tracker.track(frames[1])
        assert jumped.tracked and jumped.keyframe_index == 0 and jumped.attempts > 1
        truth = relative_truth(rotations)[1]
        assert float(angle_degrees(jumped.rotation, truth)) < 0.1

    def test_pose_guess(self, camera, sweep):
        """A guessed pose replaces the prediction: the jump back is tracked by the first alignment; the first
        frame's guess is its keyframe's pose."""
        frames, rotations = sweep
        truth = relative_truth(rotations)
        tracker = RotationTracker(K=camera["K"])
        tracker.track_sequence(frames, progress=False)
        guess = truth[1] @ pan_tilt_rotation(torch.tensor(math.radians(1.0)))[0]  # one degree off
        jumped = tracker.track(frames[1], rotation=guess)
        assert jumped.tracked and jumped.attempts == 1
        assert float(angle_degrees(jumped.rotation, truth[1])) < 0.1
        start = pan_tilt_rotation(torch.tensor(0.3), torch.tensor(-0.1))[0]
        anchored = RotationTracker(K=camera["K"])
        first = anchored.track(frames[0], rotation=start)
        second = anchored.track(frames[1])
        torch.testing.assert_close(first.rotation, start)
        assert float(angle_degrees(second.rotation, start @ truth[1])) < 0.1
        with pytest.raises(ValueError, match="rotation"):
            anchored.track(frames[2], rotation=torch.eye(4))

    def test_recovery_with_two_candidates(self, camera, sweep):
        frames, rotations = sweep
        tracker = RotationTracker(K=camera["K"], recovery_budget=2, recovery_batch=None)
        tracker.track_sequence(frames, progress=False)
        jumped = tracker.track(frames[1])
        assert jumped.tracked and jumped.attempts == 3 and jumped.keyframe_index == 0
        assert float(angle_degrees(jumped.rotation, relative_truth(rotations)[1])) < 0.1

    def test_other_pyramid_and_feature_score(self, camera, sweep):
        frames, rotations = sweep
        tracker = RotationTracker(
            pyramid="gray", K=camera["K"], quality_source="features", motion_model="constant_pose"
        )
        results = tracker.track_sequence([*frames[:3], other_scene("graf2.jpg")[0]], progress=False)
        assert [r.tracked for r in results] == [True, True, True, False]
        assert tracker.keyframes[0].score_level.features.shape[1] == 1  # scored on the gray pyramid's level
        errors = angle_degrees(torch.stack([r.rotation for r in results[:3]]), relative_truth(rotations)[:3])
        assert float(errors.max()) < 0.1

    def test_black_frame_is_lost(self, camera, sweep):
        frames, _ = sweep
        tracker = RotationTracker(K=camera["K"])
        first = tracker.track(torch.zeros(3, *SIZE))  # cannot start a map
        assert not first.tracked and not first.keyframe and len(tracker.keyframes) == 0
        assert torch.equal(first.rotation, torch.eye(3))
        start = tracker.track(frames[0])
        assert start.tracked and start.keyframe and tracker.keyframes[0].frame_index == 1
        tracker.track(frames[1])
        black = tracker.track(torch.zeros(1, 3, *SIZE))
        assert not black.tracked and not black.keyframe
        assert bool(torch.isfinite(black.rotation).all()) and math.isfinite(black.quality)
        nan = tracker.track(torch.full((1, 3, *SIZE), float("nan")))
        assert not nan.tracked and bool(torch.isfinite(nan.rotation).all())
        assert tracker.track(frames[2]).tracked
        assert len(tracker.history) == 6

    def test_fov_and_float64(self, camera, sweep):
        frames, rotations = sweep
        tracker = RotationTracker(fov=FOV, dtype=torch.float64, iterations=[20, 20, 20])
        results = tracker.track_sequence(frames[:3], progress=False)
        torch.testing.assert_close(tracker.K, intrinsics_from_fov(FOV, *SIZE, dtype=torch.float64))
        assert results[2].rotation.dtype == torch.float64
        errors = angle_degrees(torch.stack([r.rotation for r in results]), relative_truth(rotations)[:3])
        assert float(errors.max()) < 0.1

    def test_keyboard_interrupt_keeps_history(self, camera, sweep):
        frames, _ = sweep

        def interrupted():
            yield frames[0]
            yield frames[1]
            raise KeyboardInterrupt

        tracker = RotationTracker(K=camera["K"])
        with pytest.raises(KeyboardInterrupt):
            tracker.track_sequence(interrupted(), progress=True)
        assert len(tracker.history) == 2 and tracker.history[1].tracked

    def test_bad_input(self, camera):
        K = camera["K"]
        with pytest.raises(ValueError, match=r"K=.*fov"):
            RotationTracker()
        with pytest.raises(ValueError, match="one of K and fov"):
            RotationTracker(K=K, fov=30.0)
        with pytest.raises(ValueError, match="K"):
            RotationTracker(K=torch.eye(2))
        with pytest.raises(ValueError, match="keyframe_overlap"):
            RotationTracker(K=K, keyframe_overlap=1.5)
        with pytest.raises(ValueError, match="motion_model"):
            RotationTracker(K=K, motion_model="teleport")
        with pytest.raises(ValueError, match="refresh_ratio"):
            RotationTracker(K=K, refresh_ratio=0.0)
        with pytest.raises(ValueError, match="keyframe_quality"):
            RotationTracker(K=K, min_quality=0.6, keyframe_quality=0.5)
        with pytest.raises(ValueError, match="border_crop"):
            RotationTracker(K=K, border_crop=-1)
        with pytest.raises(ValueError, match="pyramid"):
            RotationTracker(K=K, pyramid="nope")
        tracker = RotationTracker(K=K)
        with pytest.raises(ValueError, match="frame"):
            tracker.track(torch.rand(2, 3, *SIZE))
        with pytest.raises(ValueError, match="frame"):
            tracker.track(torch.randint(0, 255, (1, 3, *SIZE), dtype=torch.uint8))
        tracker.track(torch.rand(1, 3, *SIZE))
        with pytest.raises(ValueError, match="frame must be"):
            tracker.track(torch.rand(1, 3, 64, 64))

    @pytest.mark.parametrize(
        ("guess", "rule"),
        [
            (2 * torch.eye(3), r"rotation must be a rotation matrix \(R\^T R = I within 0.001, det \+1\), got .* 3"),
            (torch.diag(torch.tensor([1.0, 1.0, -1.0])), r"rotation must be a rotation matrix \(det \+1\), got a refl"),
            (torch.tensor([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "rotation must be a rotation matrix"),
            (torch.zeros(3, 3), "rotation must be a rotation matrix"),
            (torch.full((3, 3), float("nan")), "rotation must be finite"),
            (torch.tensor([0.0, float("inf"), 0.0]), "rotation must be finite"),
            (torch.zeros(4), r"rotation must be a \(3, 3\) rotation matrix or a \(3,\) axis-angle .* shape \(4,\)"),
            (torch.zeros(2, 3, 3), r"got shape \(2, 3, 3\)"),
            (torch.eye(3, dtype=torch.long), "rotation must be a floating-point tensor"),
            ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "rotation must be a .* got list"),
        ],
    )
    def test_refuses_a_pose_guess_that_is_not_a_rotation(self, camera, sweep, guess, rule):
        frames, _ = sweep
        tracker = RotationTracker(K=camera["K"])
        with pytest.raises(ValueError, match=rule):
            tracker.track(frames[0], rotation=guess)  # the first frame too: it would be keyframe 0's pose
        tracker.track(frames[0])
        with pytest.raises(ValueError, match=rule):
            tracker.track(frames[1], rotation=guess)
        assert len(tracker.history) == 1 and len(tracker.keyframes) == 1  # a refused call changes nothing

    def test_pose_guess_as_axis_angle_or_nearly_orthonormal(self, camera, sweep):
        """An axis-angle guess is the same guess as its matrix; a matrix rounded to 4 decimals is accepted and used
        as its nearest rotation."""
        frames, rotations = sweep
        truth = relative_truth(rotations)
        start = pan_tilt_rotation(torch.tensor(0.3), torch.tensor(-0.1))[0]
        axis_angle = So3.from_matrix(start[None]).log()[0]
        from_matrix = RotationTracker(K=camera["K"]).track(frames[0], rotation=start)
        from_vector = RotationTracker(K=camera["K"]).track(frames[0], rotation=axis_angle)
        torch.testing.assert_close(from_vector.rotation, from_matrix.rotation, atol=1e-6, rtol=0)
        rounded = torch.round(start * 1e4) / 1e4
        tracker = RotationTracker(K=camera["K"])
        first = tracker.track(frames[0], rotation=rounded)
        torch.testing.assert_close(first.rotation.T @ first.rotation, torch.eye(3), atol=1e-6, rtol=0)
        assert float(angle_degrees(first.rotation, start)) < 0.01
        second = tracker.track(frames[1], rotation=(start @ truth[1]).double())  # any floating dtype
        assert second.tracked and float(angle_degrees(second.rotation, start @ truth[1])) < 0.1

    @pytest.mark.parametrize("scale", [255.0, 1.5])
    def test_refuses_frames_outside_0_1(self, camera, sweep, scale):
        frames, _ = sweep
        tracker = RotationTracker(K=camera["K"])
        with pytest.raises(ValueError, match=r"frame values must lie in \[0, 1\].*divide 8-bit \(0-255\) values"):
            tracker.track(frames[0] * scale)
        assert tracker.history == []
        with pytest.raises(ValueError, match=r"frame values must lie in \[0, 1\]"):
            tracker.track(frames[0] - 0.5)
        tracker.track(frames[0])
        with pytest.raises(ValueError, match="frame values"):
            tracker.track(frames[1] * scale)
        assert len(tracker.history) == 1
        assert not tracker.track(torch.full((1, 3, *SIZE), float("nan"))).tracked  # not finite: lost, not refused


class TestTrackerConfig:
    def test_defaults(self):
        config = TrackerConfig()
        assert (config.iterations, config.keyframe_overlap, config.min_quality, config.min_view_overlap) == (
            30,
            0.8,
            0.5,
            0.3,
        )
        assert config.quality_level == 1 and config.quality_source in QUALITY_SOURCES
        assert config.motion_model in MOTION_MODELS and config.lk_options == {}
        assert (config.search, config.search_starts, config.search_rank) == (True, 4, "correlation")
        assert (config.refine, config.refine_overlap) == (True, 0.3)
        assert (config.search_ratio, config.search_wide_overlap, config.search_wide_roll) == (0.8, 0.15, 20.0)
        assert len(TrackerConfig.field_names()) == 31

    @pytest.mark.parametrize(
        ("field", "value"),
        [
            ("fov", 180.0),
            ("iterations", -1),
            ("iterations", []),
            ("iterations", "30"),
            ("keyframe_overlap", 0.0),
            ("refresh_ratio", 1.5),
            ("keyframe_quality", 0.4),
            ("min_quality", -2.0),
            ("min_view_overlap", 1.0),
            ("quality_level", -1),
            ("quality_source", "depth"),
            ("motion_model", "teleport"),
            ("coast_frames", -1),
            ("recovery_budget", -1),
            ("recovery_budget", 2.0),
            ("recovery_batch", 0),
            ("min_texture", -0.1),
            ("overlap_grid", 0),
            ("tol", -1e-3),
            ("border_crop", -1),
            ("lk_options", ["robust"]),
        ],
    )
    def test_refuses_bad_values_naming_the_field(self, camera, field, value):
        with pytest.raises(ValueError, match=rf"^{field} must"):
            TrackerConfig(**{field: value})
        with pytest.raises(ValueError, match=rf"^{field} must"):
            RotationTracker(camera["K"], **{field: value})

    def test_overrides_and_config_give_the_same_tracker(self, camera):
        settings = {"min_quality": 0.4, "iterations": [20, 20, 20], "min_view_overlap": 0.2, "cache_templates": False}
        config = TrackerConfig(**settings)
        by_config = RotationTracker(camera["K"], config=config)
        by_overrides = RotationTracker(camera["K"], **settings)
        assert by_config.config == by_overrides.config == config
        assert config.iterations == (20, 20, 20)  # a sequence is kept as a tuple
        # Overrides replace fields of a given config; the config itself is not changed.
        mixed = RotationTracker(camera["K"], "rgb", TrackerConfig(min_quality=0.4), min_view_overlap=0.2)
        assert mixed.config == TrackerConfig(min_quality=0.4, min_view_overlap=0.2)
        assert TrackerConfig(min_quality=0.4).min_view_overlap == 0.3
        # Same settings, same poses.
        frames = render_rotation_sequence(
            torch.nn.functional.avg_pool2d(torch.rand(1, 3, 128, 128), 5, 1, 2),
            camera["K"],
            camera["K"],
            pan_tilt_rotation(torch.tensor([0.0, 0.02, 0.04])),
            SIZE,
        )[0]
        for a, b in zip(
            by_config.track_sequence(frames, False), by_overrides.track_sequence(frames, False), strict=True
        ):
            assert torch.equal(a.rotation, b.rotation) and a.status == b.status

    def test_unknown_override_is_a_type_error(self, camera):
        with pytest.raises(TypeError, match="'min_qualty'"):
            RotationTracker(camera["K"], min_qualty=0.4)
        with pytest.raises(TypeError, match=r"'min_overlap'.*min_view_overlap"):
            RotationTracker(camera["K"], min_overlap=0.3)
        with pytest.raises(TypeError, match=r"'robust'.*LucasKanade.*lk_options"):
            TrackerConfig().with_overrides(robust="huber")
        with pytest.raises(TypeError, match="config"):
            RotationTracker(camera["K"], config={"min_quality": 0.4})

    def test_lk_options_reach_the_layer(self, camera, sweep):
        tracker = RotationTracker(camera["K"], lk_options={"robust": "huber", "min_overlap": 0.2})
        tracker.track(sweep[0][0])
        assert tracker.lk.options.min_overlap == 0.2 and type(tracker.lk.options.robust).__name__ == "Huber"
        with pytest.raises(ValueError, match="robust"):
            RotationTracker(camera["K"], lk_options={"robust": "nope"})


class TestTrackerParts:
    def test_keyframe_order_prefers_the_newest_of_a_tie(self):
        assert keyframe_order(torch.tensor([0.9, 0.2, 0.88])) == [2, 0, 1]
        assert keyframe_order(torch.tensor([0.9, 0.2, 0.8])) == [0, 2, 1]

    def test_recovery_batch(self, tracked_sweep):
        tracker, _ = tracked_sweep
        keyframes = tracker.map
        count = len(keyframes)
        prediction = keyframes[0].rotation
        overlaps = keyframes.overlaps(prediction)
        order = keyframe_order(overlaps)
        planner = RecoveryPlanner(budget=3, min_view_overlap=0.3)
        indices, inits = planner.candidates(keyframes, order, overlaps, prediction, last=None)
        assert len(indices) == len(inits) <= 3 and indices[0] == order[0]
        assert torch.equal(inits[0], keyframes[order[0]].rotation)
        far = [j for j in range(count) if float(overlaps[j]) < 0.3]
        assert indices[-1] in far  # at least one slot for the keyframes away from the prediction
        later, _ = planner.candidates(keyframes, order, overlaps, prediction, last=None)
        assert later[-1] != indices[-1] or len(far) == 1  # the far keyframes are taken in turn
        single, _ = RecoveryPlanner(budget=1).candidates(keyframes, order, overlaps, prediction, None)
        assert single == [order[0]]

    def test_recovery_search_order_repeats_and_budget(self, tracked_sweep):
        """Other keyframes from the prediction first (by promise), then restarts; a start that repeats an alignment
        already run is skipped; the last alignment of the budget goes to a keyframe away from the prediction."""
        tracker, _ = tracked_sweep
        keyframes = tracker.map
        prediction = keyframes[0].rotation
        overlaps = keyframes.overlaps(prediction)
        order = keyframe_order(overlaps)
        near = [j for j in order[1:] if float(overlaps[j]) >= 0.3]
        far = [j for j in order[1:] if float(overlaps[j]) < 0.3]
        assert near and far
        focal = float(keyframes.K[0, 0])
        planner = RecoveryPlanner(budget=3, min_view_overlap=0.3, batch=1)
        first_end = prediction @ pan_tilt_rotation(torch.tensor(math.radians(0.5)))[0]
        search = planner.search(keyframes, order, overlaps, prediction, None, first_end, False, batch=1)
        ((j, start),) = search.next_batch()
        promise = {k: float(overlaps[k]) * keyframes[k].last_quality for k in near}
        assert j == max(promise, key=promise.get) and torch.equal(start, prediction)
        no = torch.tensor([False])
        search.record([j], [start], start[None], no, no)
        # The first keyframe from its own pose would repeat the first alignment (it started and ended near it).
        assert float(shift_pixels(keyframes[order[0]].rotation, torch.stack([prediction, first_end]), focal).min()) < 16
        taken = []
        while chosen := search.next_batch():
            taken += chosen
            search.record([c[0] for c in chosen], [c[1] for c in chosen], torch.stack([c[1] for c in chosen]), no, no)
        assert len(taken) == 2 and taken[-1][0] in far  # the budget: 3 alignments, the last one far
        assert all(not (k == order[0] and torch.equal(init, keyframes[order[0]].rotation)) for k, init in taken)

    def test_recovery_search_settles_on_strong_or_agreement(self, tracked_sweep):
        tracker, _ = tracked_sweep
        keyframes = tracker.map
        prediction = keyframes[1].rotation
        overlaps = keyframes.overlaps(prediction)
        order = keyframe_order(overlaps)
        yes, no = torch.tensor([True]), torch.tensor([False])
        planner = RecoveryPlanner(budget=8, min_view_overlap=0.3, batch=1)
        search = planner.search(keyframes, order, overlaps, prediction, None, prediction, True, batch=1)
        ((j, start),) = search.next_batch()
        nudge = pan_tilt_rotation(torch.tensor(0.5 / float(keyframes.K[0, 0])))[0]  # half a pixel
        search.record([j], [start], (prediction @ nudge)[None], yes, no)
        assert search.settled  # an accepted alignment to another keyframe agrees with the first
        search = planner.search(keyframes, order, overlaps, prediction, None, prediction, True, batch=1)
        ((j, start),) = search.next_batch()
        far_off = pan_tilt_rotation(torch.tensor(math.radians(1.0)))[0]
        search.record([j], [start], (prediction @ far_off)[None], yes, no)
        assert not search.settled  # a degree apart: not confirmed
        search.record([j], [start], prediction[None], no, yes)
        assert search.settled  # strong
        assert RecoverySearch([], [], budget=4, batch=2, focal=100.0).next_batch() == []

    def test_budget_bounds_the_cost_of_a_lost_frame(self, camera, sweep):
        """A frame of another scene runs at most 1 + recovery_budget alignments (without the global search; with it,
        search_starts more in each of its two searches); the exhaustive search runs more."""
        frames, _ = sweep
        sequence = [*frames[:8], other_scene("graf2.jpg")[0]]
        counts = {}
        for budget, batch in ((4, 2), (2, 1), (8, None)):
            tracker = RotationTracker(K=camera["K"], recovery_budget=budget, recovery_batch=batch, search=False)
            lost = tracker.track_sequence(sequence, progress=False)[-1]
            assert not lost.tracked and 1 < lost.attempts <= 1 + budget
            counts[budget] = lost.attempts
        assert counts[2] < counts[4] < counts[8]
        off = RotationTracker(K=camera["K"], recovery_budget=0, search=False).track_sequence(sequence, progress=False)
        assert not off[-1].tracked and off[-1].attempts == 1
        searched = RotationTracker(K=camera["K"], search_starts=3).track_sequence(sequence, progress=False)[-1]
        assert searched.found == "lost" and counts[4] < searched.attempts <= 1 + 4 + 2 * 3  # two searches

    def test_budgeted_recovery_keeps_the_exhaustive_poses_on_a_sweep(self, camera, sweep, tracked_sweep):
        """Where every first alignment is strong the poses are those of the exhaustive search, bit for bit; after a
        jump both recover the same pose, the budgeted search with fewer alignments."""
        frames, _ = sweep
        _, budgeted = tracked_sweep
        exhaustive = RotationTracker(K=camera["K"], recovery_budget=8, recovery_batch=None)
        for a, b in zip(budgeted, exhaustive.track_sequence(frames, progress=False), strict=True):
            assert torch.equal(a.rotation, b.rotation) and a.attempts == b.attempts
        tracker = RotationTracker(K=camera["K"])
        tracker.track_sequence(frames, progress=False)
        jumped, jumped_exhaustive = tracker.track(frames[1]), exhaustive.track(frames[1])
        assert jumped.tracked and jumped_exhaustive.tracked
        assert float(angle_degrees(jumped.rotation, jumped_exhaustive.rotation)) < 0.01
        assert jumped.attempts < jumped_exhaustive.attempts

    def test_quality_level_is_zero_based(self):
        frame = torch.rand(1, 3, 32, 32)
        levels = [PyramidLevel(torch.rand(1, 2, 32, 32)), PyramidLevel(torch.rand(1, 2, 16, 16), stride=(2.0, 2.0))]
        assert QualityLevel("image", 0)(frame, levels).features.shape[-2:] == (32, 32)
        assert QualityLevel("image", 1)(frame, levels).features.shape[-2:] == (16, 16)
        assert QualityLevel("features", 1)(frame, levels) is levels[1]
        assert QualityLevel("features", 5)(frame, levels) is levels[1]  # clamped to the pyramid's depth
        with pytest.raises(ValueError, match="quality_level"):
            QualityLevel("image", -1)

    def test_image_batch_check(self):
        images = torch.rand(2, 3, 4, 4)
        assert check_image_batch(images, "images", channels=3) is images
        with pytest.raises(ValueError, match="images must have 3 channels"):
            check_image_batch(images[:, :1], "images", channels=3)
        with pytest.raises(ValueError, match="at least one image"):
            check_image_batch(images[:0], "images")
        with pytest.raises(ValueError, match="2x2"):  # the rule of every image input
            check_image_batch(torch.rand(1, 3, 1, 4), "images")
        with pytest.raises(ValueError, match="floating"):
            check_image_batch(images.to(torch.uint8), "images")


class TestGradientNCC:
    def test_identical_flat_and_unrelated(self):
        generator = torch.Generator().manual_seed(0)
        image = F.avg_pool2d(torch.rand(1, 3, 40, 40, generator=generator), 3, 1, 1, count_include_pad=False)
        level = PyramidLevel(image)
        eye = torch.eye(3).expand(3, 3, 3).clone()
        eye[2, 0, 2] = 100.0  # shifted out of the image
        scores, used = warped_gradient_ncc(level, level, eye)
        assert float(scores[0]) == pytest.approx(1.0, abs=1e-5) and float(used[2]) == 0.0 and float(scores[2]) == 0.0
        flat = PyramidLevel(torch.zeros(1, 3, 40, 40))
        assert float(warped_gradient_ncc(level, flat, eye[:1])[0]) == 0.0
        other = PyramidLevel(
            F.avg_pool2d(torch.rand(1, 3, 40, 40, generator=generator), 3, 1, 1, count_include_pad=False)
        )
        assert abs(float(warped_gradient_ncc(level, other, eye[:1])[0])) < 0.2
        # Invariant to a gain and a bias.
        gained = PyramidLevel(0.5 * image + 0.2)
        assert float(warped_gradient_ncc(level, gained, eye[:1])[0]) == pytest.approx(1.0, abs=1e-5)
