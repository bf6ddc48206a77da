"""Iteration schedules: one count, one per level, by level name, and the default of each warp model."""

from __future__ import annotations

import pytest
import torch
from helpers import bundled_image, render

import kornia_lk as kl
from kornia_lk.pyramids import ImagePyramid, PyramidLevel
from kornia_lk.schedule import DEFAULT_ITERATIONS, check_schedule, default_schedule, level_schedule
from kornia_lk.stepwise import align_each_level
from kornia_lk.warps import Affine, Homography, Rotation, Translation

VGG_NAMES = ["relu1_1", "relu1_2", "relu2_1", "relu2_2"]


class TestLevelSchedule:
    def test_forms(self) -> None:
        warp = Homography()
        assert level_schedule(7, VGG_NAMES, warp) == [7, 7, 7, 7]
        assert level_schedule((1, 2, 3, 4), VGG_NAMES, warp) == [1, 2, 3, 4]
        assert level_schedule({"relu2_1": 0}, VGG_NAMES, warp) == [50, 50, 0, 50]
        assert level_schedule({"relu2_1": 5, "*": 9}, VGG_NAMES, warp) == [9, 9, 5, 9]
        assert level_schedule({"*": 3}, ["", ""], warp) == [3, 3]  # unnamed levels take the rest's count

    def test_default_per_warp(self) -> None:
        for warp in (Homography(), Affine()):
            assert level_schedule(None, VGG_NAMES, warp) == [0, 50, 50, 50]
        for warp in (Translation(), Rotation(torch.eye(3))):
            assert level_schedule(None, VGG_NAMES, warp) == [DEFAULT_ITERATIONS] * 4
        assert default_schedule(Homography(), ["l0", "l1"]) == [50, 50]  # other pyramids: every level
        assert default_schedule(Homography(), ["relu1_1"]) == [50]  # never every level skipped

    def test_wrong_length_says_how_many_levels(self) -> None:
        with pytest.raises(ValueError, match=r"4 levels at this image size \(finest first: relu1_1, relu1_2"):
            level_schedule([5, 5], VGG_NAMES, Homography())
        with pytest.raises(ValueError, match="level 0, level 1"):
            level_schedule([5], ["", ""], Homography())

    def test_unknown_name(self) -> None:
        with pytest.raises(ValueError, match=r"\['relu9_9'\].*finest first: relu1_1"):
            level_schedule({"relu9_9": 3}, VGG_NAMES, Homography())

    @pytest.mark.parametrize("bad", [-1, 2.5, "10", [3, -2], {"relu1_1": -1}, {3: 4}, True])
    def test_bad_values(self, bad) -> None:
        with pytest.raises((TypeError, ValueError), match="iterations"):
            check_schedule(bad)


class TestLayerSchedule:
    def test_size_independent_forms(self) -> None:
        """A mapping and an int work for any image size; a list of the wrong length names the level count."""
        image = torch.rand(1, 3, 48, 64, generator=torch.Generator().manual_seed(0))
        pyramid = ImagePyramid(5, mode="gray")  # 48 x 64 gives 2 levels (the coarsest side stays >= 20 px)
        result = kl.LucasKanade("affine", pyramid=pyramid, iterations={"*": 3})(image, image)
        assert result.iterations.shape == (1, 2)
        with pytest.raises(ValueError, match="2 levels at this image size"):
            kl.LucasKanade("affine", pyramid=pyramid, iterations=[5, 5, 5, 5, 5])(image, image)

    def test_default_skips_relu1_1_for_homographies_only(self) -> None:
        """Levels named like VGG-16's: the homography default runs no iteration on ``relu1_1``, a translation
        runs every level."""
        generator = torch.Generator().manual_seed(1)
        features = torch.rand(1, 4, 32, 40, generator=generator)
        levels = [PyramidLevel(features, 1.0, 0.0, "relu1_1"), PyramidLevel(features[..., ::2, ::2], 2.0, 0.5, "x")]
        homography = kl.LucasKanade("homography", pyramid=None).align_levels(levels, levels)
        translation = kl.LucasKanade("translation", pyramid=None).align_levels(levels, levels)
        assert homography.iterations[0, 0] == 0 and homography.iterations[0, 1] > 0
        assert (translation.iterations[0] > 0).all()


class TestAlignEachLevel:
    def test_last_step_is_the_single_call(self) -> None:
        """Level by level, with a skipped level and channel subsets, ends where one ``align_levels`` call ends; each
        step reports only its own level's iterations."""
        image = bundled_image("graf1.jpg")[..., :96, :128]
        truth = torch.tensor([[[1.02, 0.01, 1.5], [-0.01, 0.99, -1.0], [0.0, 0.0, 1.0]]])
        levels = ImagePyramid(3, mode="rgb")(image)
        reference = ImagePyramid(3, mode="rgb")(render(image, truth))
        lk = kl.LucasKanade("homography", pyramid=None, iterations=[20, 0, 20], channels=[None, None, [0, 2]])
        whole = lk.align_levels(levels, reference)
        steps = align_each_level(lk, levels, reference)
        assert [level for level, _ in steps] == [2, 0]
        torch.testing.assert_close(steps[-1][1].matrix, whole.matrix, rtol=0, atol=1e-6)
        for level, result in steps:
            assert result.iterations[0, level] > 0 and result.iterations[0].sum() == result.iterations[0, level]
        assert lk.iterations == (20, 0, 20)  # the layer itself is left as it was
