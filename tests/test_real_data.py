"""Extended tests on ../shared/data: Oxford pairs with ground truth, synthetic warps of other real images.

They skip, naming the missing folder, where the shared data folder is absent.
"""

from __future__ import annotations

import pytest
import torch
from helpers import perturbed_corners, render, shared_path

import kornia_lk as kl
from kornia_lk.geometry import corner_error
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import resize_images
from kornia_lk.warps import intrinsics_from_fov

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(("scene", "ext"), [("graf", "ppm"), ("boat", "pgm"), ("leuven", "ppm")])
def test_oxford_pair_from_perturbed_ground_truth(scene, ext):
    folder = shared_path("oxford", scene)
    template, reference = load_image(folder / f"img1.{ext}"), load_image(folder / f"img2.{ext}")
    truth = load_matrix(folder / "H1to2p").float()[None]
    height, width = template.shape[-2:]
    init = perturbed_corners(truth, height, width, pixels=4.0, seed=0)
    assert corner_error(init, truth, height, width).item() > 1.5
    result = kl.align(template, reference, warp="homography", pyramid="rgb", init=init)
    error = corner_error(result.matrix, truth, height, width).item()
    assert error < 1.5, f"{scene}: {error:.2f} px"


def _webcam_frame() -> torch.Tensor:
    folder = shared_path("webcam", "mexico")
    first = sorted(folder.glob("*.png"))[0]
    return resize_images(load_image(first), (224, 224)).clamp(0, 1)


def test_synthetic_homographies_on_hpatches():
    folder = shared_path("hpatches", "v_churchill")
    image = load_image(sorted(folder.glob("1.*"))[0])
    image = resize_images(image, (image.shape[-2] // 2, image.shape[-1] // 2)).clamp(0, 1)
    height, width = image.shape[-2:]
    truth = perturbed_corners(torch.eye(3)[None].expand(4, 3, 3), height, width, pixels=0.04 * width, seed=3)
    result = kl.align(image, render(image, truth), warp="homography")
    error = corner_error(result.matrix, truth, height, width)
    assert error.max() < 0.05, error


def test_synthetic_rotations_on_webcam_frame():
    image = _webcam_frame()
    height, width = image.shape[-2:]
    warp = kl.Rotation(intrinsics_from_fov(60.0, height, width))
    generator = torch.Generator().manual_seed(0)
    truth = (torch.rand(4, 3, generator=generator) * 2 - 1) * 0.04
    result = kl.align(image, render(image, warp.matrix(truth)), warp=warp)
    assert warp.error(result.params, truth).max() < 1e-3
