"""Pictures of an alignment: the reference warped back matches the template where the warp is exact; the
comparison images have the right size and content; ``align --warped/--overlay`` writes them."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import bundled_image, render

from kornia_lk.cli import main
from kornia_lk.geometry import normalized_matrix, pixel_matrix
from kornia_lk.io import load_image
from kornia_lk.prewarp import resample_reference
from kornia_lk.visualize import blend, checkerboard, difference, warp_to_template

DATA = Path(__file__).resolve().parents[1] / "data"


def test_warped_back_reference_matches_the_template_where_the_warp_is_exact() -> None:
    template = bundled_image("graf1.jpg")
    truth = torch.tensor([[[0.95, 0.05, 6.0], [-0.03, 1.02, -4.0], [1e-4, -5e-5, 1.0]]])
    reference = render(template, truth)  # reference(M x) = template(x)
    warped = warp_to_template(reference, truth, tuple(template.shape[-2:]))
    inner = (slice(None), slice(None), slice(20, -20), slice(20, -20))
    assert warped.shape == template.shape
    assert (warped[inner] - template[inner]).abs().mean() < 0.03  # two bilinear resamplings
    off = warp_to_template(reference, torch.eye(3), tuple(template.shape[-2:]))
    assert (off[inner] - template[inner]).abs().mean() > 0.05  # a wrong warp does not match


def test_outside_the_reference_is_black_and_sizes_follow_the_template() -> None:
    reference = torch.ones(2, 3, 20, 30)
    shift = torch.tensor([[1.0, 0.0, 25.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    warped = warp_to_template(reference, shift, (10, 12))
    assert warped.shape == (2, 3, 10, 12)
    assert torch.allclose(warped[..., :4], torch.ones(1)) and warped[..., 6:].eq(0).all()


def test_comparisons() -> None:
    a, b = torch.zeros(1, 3, 6, 6), torch.ones(1, 3, 6, 6)
    board = checkerboard(a, b, tile=3)
    assert board[..., :3, :3].eq(0).all() and board[..., :3, 3:].eq(1).all() and board[..., 3:, :3].eq(1).all()
    assert torch.allclose(blend(a, b, 0.25), torch.full_like(a, 0.75))
    assert difference(a, b, gain=2.0).eq(1).all() and difference(b, b).eq(0).all()


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: checkerboard(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 5, 4)), "one channel count and size"),
        (lambda: checkerboard(torch.zeros(1, 3, 4, 4), torch.zeros(1, 3, 4, 4), tile=0), "tile"),
        (lambda: blend(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 2), 1.5), "alpha"),
        (lambda: warp_to_template(torch.zeros(3, 4, 4), torch.eye(3)), "reference must be"),
        (lambda: warp_to_template(torch.zeros(1, 3, 4, 4), torch.eye(2)), "matrix must be"),
    ],
)
def test_bad_inputs(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_align_writes_the_warped_reference_and_the_overlay(tmp_path: Path) -> None:
    warped, overlay = tmp_path / "warped.png", tmp_path / "overlay.png"
    argv = ["align", str(DATA / "graf1.jpg"), str(DATA / "graf2.jpg"), "--init", str(DATA / "graf_H1to2.txt")]
    assert main([*argv, "--warped", str(warped), "--overlay", str(overlay)]) == 0
    template = load_image(DATA / "graf1.jpg")
    for path in (warped, overlay):
        image = load_image(path)
        assert image.shape == template.shape
    inner = (slice(None), slice(None), slice(40, -40), slice(40, -40))
    assert (load_image(warped)[inner] - template[inner]).abs().mean() < 0.12  # the same scene, another view


def test_align_refuses_a_bad_image_output(tmp_path: Path, capsys) -> None:
    argv = ["align", str(DATA / "graf1.jpg"), str(DATA / "graf2.jpg"), "--overlay", str(tmp_path / "x.unknown")]
    assert main(argv) == 2
    assert "--overlay" in capsys.readouterr().err


class TestNormalizedMatrices:
    MATRIX = torch.tensor([[[0.9, 0.1, 3.0], [-0.05, 1.1, -2.0], [1e-4, 2e-4, 1.0]]], dtype=torch.float64)

    def test_equals_kornia_normalize_homography_and_round_trips(self) -> None:
        import kornia

        normalized = normalized_matrix(self.MATRIX, (30, 40), (50, 60))
        expected = kornia.geometry.conversions.normalize_homography(self.MATRIX, (30, 40), (50, 60))
        torch.testing.assert_close(normalized, expected)
        torch.testing.assert_close(pixel_matrix(normalized, (30, 40), (50, 60)), self.MATRIX)

    def test_kornia_homography_warp_with_it_equals_the_pixel_warp(self) -> None:
        from kornia.geometry.transform import homography_warp

        reference = bundled_image("graf1.jpg").double()
        size = (200, 240)
        normalized = normalized_matrix(self.MATRIX, size, tuple(reference.shape[-2:]))
        # homography_warp samples src at H_normalised x for the destination's normalised points: our M, normalised.
        through_kornia = homography_warp(reference, normalized, size, align_corners=True)
        ours = warp_to_template(reference, self.MATRIX, size)
        _, inside = resample_reference(reference, self.MATRIX, size)  # away from the reference's edge
        inside = inside.expand_as(ours)
        assert inside.float().mean() > 0.8
        torch.testing.assert_close(through_kornia[inside], ours[inside], atol=1e-6, rtol=0)
