"""Coverage maps of panoramas: frames per pixel from the compositing, and their picture and figures."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from helpers import bundled_image
from matplotlib import colormaps

from kornia_lk.mosaic import pan_tilt_rotation, project_to_panorama, render_frames, render_panorama
from kornia_lk.mosaic.coverage import COVERAGE_COLORMAP, coverage_image, coverage_record
from kornia_lk.mosaic.projection import equirectangular_rays
from kornia_lk.warps import intrinsics_from_fov

SIZE = (48, 64)


@pytest.fixture(scope="module")
def views() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three 48x64 crops of a real image with rotations panning by 22 degrees (40 degree field of view)."""
    image = F.interpolate(bundled_image("graf1.jpg"), size=SIZE, mode="bilinear", antialias=True, align_corners=False)
    images = torch.cat([image, image.flip(-1), image.flip(-2)])
    rotations = pan_tilt_rotation(torch.deg2rad(torch.tensor([-22.0, 0.0, 22.0])), torch.tensor([0.0, 0.1, 0.0]))
    return images, rotations, intrinsics_from_fov(40.0, *SIZE)


def _footprints(images, rotations, K, pano) -> torch.Tensor:
    """Each image's valid projection at the panorama's rays, one image at a time: ``(N, 1, Hp, Wp)`` bool."""
    rays = equirectangular_rays(pano.extent, pano.size)
    return torch.cat([project_to_panorama(images[i : i + 1], rotations[i : i + 1], K, rays)[1] for i in range(3)])


@pytest.mark.parametrize("blend", ["feather", "multiband"])
def test_coverage_counts_the_footprints(views, blend):
    images, rotations, K = views
    pano = render_panorama(images, rotations, K, blend=blend)
    footprints = _footprints(images, rotations, K, pano)
    assert pano.coverage.dtype == torch.int32 and pano.coverage.shape == (1, *pano.size)
    assert torch.equal(pano.coverage, footprints.sum(0, dtype=torch.int32))
    assert int(pano.coverage.max()) == 2, "neighbours overlap, the outer two do not"
    assert bool(((pano.coverage > 0) == (pano.weight > 0)).float().mean() > 0.97), "weight 0 only on footprint rims"


def test_coverage_of_frames_of_different_sizes(views):
    """A landscape and a portrait crop on one canvas: the count is each frame's own footprint, summed."""
    images, rotations, _ = views
    canvas = (64, 64)
    K_canvas = intrinsics_from_fov(40.0, *canvas)
    frames = [images[:1], images[1:2, :, :, 8:56]]  # 48x64 and 48x48
    both = render_frames(frames, rotations[:2], K_canvas, canvas)
    alone = [
        render_frames([f], rotations[i : i + 1], K_canvas, canvas, both.size, both.extent) for i, f in enumerate(frames)
    ]
    assert torch.equal(both.coverage, alone[0].coverage + alone[1].coverage)
    assert int(both.coverage.max()) == 2 and int(alone[1].coverage.max()) == 1


def test_coverage_image_and_record():
    coverage = torch.tensor([[[0, 1, 2, 3], [3, 0, 1, 1]]], dtype=torch.int32)
    picture = coverage_image(coverage)
    assert picture.shape == (3, 2, 4) and picture.dtype == torch.float32
    table = colormaps[COVERAGE_COLORMAP]
    torch.testing.assert_close(picture[:, 0, 0], torch.zeros(3))  # no frame: black
    torch.testing.assert_close(picture[:, 0, 1], torch.tensor(table(0.0)[:3], dtype=torch.float32))  # one frame
    torch.testing.assert_close(picture[:, 0, 3], torch.tensor(table(1.0)[:3], dtype=torch.float32))  # the most
    assert torch.equal(picture[:, 1, 0], picture[:, 0, 3]) and torch.equal(picture[:, 1, 2], picture[:, 0, 1])
    assert coverage_record(coverage) == {"covered": 0.75, "overlapped": 0.375, "max_frames": 3}
    single = coverage_image(torch.ones(1, 2, 2, dtype=torch.int64))  # one frame everywhere: the first colour
    torch.testing.assert_close(single[:, 1, 1], torch.tensor(table(0.0)[:3], dtype=torch.float32))


@pytest.mark.parametrize(
    ("coverage", "word"),
    [
        (torch.zeros(2, 3, 4, dtype=torch.int32), "(1, Hp, Wp)"),
        (torch.zeros(1, 3, 4), "integer"),
        (torch.full((1, 3, 4), -1), ">= 0"),
        ([[0, 1]], "(1, Hp, Wp)"),
    ],
)
def test_bad_coverage_is_refused(coverage, word):
    for function in (coverage_image, coverage_record):
        with pytest.raises(ValueError, match="coverage") as error:
            function(coverage)
        assert word in str(error.value)
