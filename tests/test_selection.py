"""Channel selection: scores against closed forms and references, the selection object, selected pyramids."""

from __future__ import annotations

import json

import kornia
import pytest
import torch

from kornia_lk import LucasKanade, align
from kornia_lk.pyramids import ImagePyramid, PyramidLevel, VGG16Pyramid
from kornia_lk.selection import (
    ChannelSelection,
    SelectedPyramid,
    channel_energy,
    describe_pyramid,
    instability,
    level_instability,
    score_channels,
    select_levels,
    texturedness,
)
from kornia_lk.warps import Rotation


def _smooth_noise(*shape: int, seed: int = 0) -> torch.Tensor:
    noise = torch.rand(*shape, generator=torch.Generator().manual_seed(seed))
    return torch.nn.functional.avg_pool2d(noise.flatten(0, -3)[:, None], 3, 1, 1).view(shape)


def _selection(channels: int = 6, levels: tuple[str, ...] = ("a", "b"), pyramid: str = "rgb") -> ChannelSelection:
    generator = torch.Generator().manual_seed(1)
    return ChannelSelection(
        pyramid=pyramid,
        weights=None,
        level_names=list(levels),
        level_channels=[channels] * len(levels),
        texturedness=[torch.rand(channels, generator=generator) for _ in levels],
        instability=[torch.rand(channels, generator=generator) for _ in levels],
        alive=[torch.ones(channels, dtype=torch.bool) for _ in levels],
    )


@pytest.fixture(scope="module")
def vgg():
    torch.manual_seed(0)
    return VGG16Pyramid(levels=["relu1_2", "relu2_2", "relu3_1"], weights=None, precision="fp32").eval()


@pytest.fixture(scope="module")
def scene():
    image = _smooth_noise(1, 3, 96, 96, seed=12)
    image = torch.nn.functional.avg_pool2d(image, 5, 1, 2)
    warp = Rotation.from_fov(60.0, 64, 64)
    truth = torch.tensor([[0.0, 0.03, 0.01]])
    template = image[..., 16:80, 16:80]
    K = warp.K
    matrix = K @ kornia.geometry.conversions.axis_angle_to_rotation_matrix(truth) @ torch.linalg.inv(K)
    reference = kornia.geometry.transform.warp_perspective(template, matrix, (64, 64), align_corners=True)
    return template, reference, warp, truth


class TestTexturedness:
    def test_ranks_texture_above_ramp_above_flat(self):
        ramp = torch.arange(32.0).expand(1, 1, 32, 32) / 32
        textured = _smooth_noise(1, 1, 32, 32)
        flat = torch.full_like(ramp, 0.7)
        scores = texturedness([torch.cat([flat, ramp, textured], dim=1)])[0][0]
        assert scores[2] > scores[1] >= scores[0]
        assert scores[1] < 1e-6 * scores[2]  # a ramp has a rank-1 structure tensor
        assert scores[0] == 0

    def test_matches_eigenvalues_of_kornia_structure_tensor(self):
        features = _smooth_noise(2, 3, 20, 24).double()
        ours = texturedness([PyramidLevel(features)])[0]
        grad = kornia.filters.spatial_gradient(features, mode="sobel", normalized=True)  # (B, C, 2, H, W)
        gx, gy = grad[:, :, 0], grad[:, :, 1]
        tensor = torch.stack(
            [
                torch.stack([(gx * gx).mean((-2, -1)), (gx * gy).mean((-2, -1))], -1),
                torch.stack([(gx * gy).mean((-2, -1)), (gy * gy).mean((-2, -1))], -1),
            ],
            -2,
        )
        torch.testing.assert_close(ours, torch.linalg.eigvalsh(tensor)[..., 0])

    def test_is_batched_and_ignores_nan_pixels(self):
        features = _smooth_noise(3, 2, 16, 16)
        rows = texturedness([features])[0]
        assert rows.shape == (3, 2)
        torch.testing.assert_close(rows[1], texturedness([features[1:2]])[0][0])
        holed = features.clone()
        holed[..., 0, 0] = float("nan")
        assert torch.isfinite(texturedness([holed])[0]).all()

    def test_energy_is_rms(self):
        features = torch.full((1, 2, 4, 4), 3.0)
        features[:, 1] = 0
        assert channel_energy([features])[0].tolist() == [[3.0, 0.0]]


class TestInstability:
    def test_zero_for_a_static_sequence_and_grows_with_noise(self):
        frame = _smooth_noise(1, 3, 48, 48)
        pyramid = ImagePyramid(2, min_size=8)
        static = instability(pyramid, frame.expand(4, -1, -1, -1))
        assert all(float(score.abs().max()) < 1e-12 for score in static)
        noise = torch.randn(4, 3, 48, 48, generator=torch.Generator().manual_seed(2))
        weak = instability(pyramid, (frame + 0.02 * noise).clamp(0, 1))
        strong = instability(pyramid, (frame + 0.1 * noise).clamp(0, 1))
        for a, b in zip(weak, strong, strict=True):
            assert (a > 0).all() and (b > a).all()

    def test_true_warps_cancel_the_motion(self):
        image = _smooth_noise(1, 1, 64, 64, seed=3)
        shift = torch.tensor([[1.0, 0, 3], [0, 1, 2], [0, 0, 1]])
        moved = kornia.geometry.transform.warp_perspective(image, shift[None], (64, 64), align_corners=True)
        warps = torch.stack([torch.eye(3), shift])
        first, other = PyramidLevel(image), PyramidLevel(moved)
        assert level_instability(first, other, warps[1:]).item() < 1e-6
        assert level_instability(first, other).item() > 0.05

    def test_does_not_follow_the_channel_energy(self):
        frames = _smooth_noise(2, 1, 32, 32, seed=4)
        scaled = level_instability(PyramidLevel(10 * frames[:1]), PyramidLevel(10 * frames[1:]))
        torch.testing.assert_close(scaled, level_instability(PyramidLevel(frames[:1]), PyramidLevel(frames[1:])))

    def test_zero_channel_is_nan_and_bad_inputs_raise(self):
        frames = torch.zeros(2, 1, 8, 8)
        assert torch.isnan(level_instability(PyramidLevel(frames[:1]), PyramidLevel(frames[1:]))).all()
        with pytest.raises(ValueError, match="N >= 2"):
            instability(ImagePyramid(1), torch.rand(1, 3, 8, 8))
        with pytest.raises(ValueError, match=r"warps must be \(3, 3, 3\)"):
            instability(ImagePyramid(1), torch.rand(3, 3, 8, 8), torch.eye(3))


class TestScoring:
    def test_dead_channels_are_never_selected(self):
        def pyramid(images):  # channel 1 dead, channel 2 a ramp, channel 0 textured
            ramp = torch.linspace(0, 1, images.shape[-1]).expand_as(images[:, :1])
            return [torch.cat([images[:, :1], torch.zeros_like(ramp), ramp], dim=1)]

        selection = score_channels(pyramid, _smooth_noise(3, 3, 24, 24))
        assert selection.alive[0].tolist() == [True, False, False]
        for criterion in ("texturedness", "stability", "combined"):
            assert selection.select(fraction=1.0, criterion=criterion)[0].tolist() == [0]
        assert selection.random(fraction=1.0, generator=torch.Generator().manual_seed(0))[0].tolist() == [0]

    def test_averages_sequences(self):
        pyramid = ImagePyramid(2, min_size=8)
        first, second = _smooth_noise(3, 3, 32, 32, seed=5), _smooth_noise(2, 3, 40, 36, seed=6)
        both = score_channels(pyramid, [first, second], batch_size=2)
        one, two = score_channels(pyramid, [first]), score_channels(pyramid, [second])
        for level in range(2):
            torch.testing.assert_close(
                both.texturedness[level], (one.texturedness[level] + two.texturedness[level]) / 2
            )
            torch.testing.assert_close(both.instability[level], (one.instability[level] + two.instability[level]) / 2)
        assert both.frames == [["s0f0", "s0f1", "s0f2"], ["s1f0", "s1f1"]]
        assert (both.pyramid, both.weights, both.level_names) == ("rgb", None, ["level0", "level1"])

    def test_chunking_does_not_change_scores(self):
        pyramid = ImagePyramid(2, min_size=8)
        frames = _smooth_noise(5, 3, 32, 32, seed=7)
        whole, chunked = score_channels(pyramid, frames, batch_size=5), score_channels(pyramid, frames, batch_size=2)
        for a, b in zip(
            whole.instability + whole.texturedness, chunked.instability + chunked.texturedness, strict=True
        ):
            torch.testing.assert_close(a, b)

    def test_single_frame_sequences_give_texturedness_only(self):
        selection = score_channels(ImagePyramid(1), _smooth_noise(1, 3, 16, 16))
        assert torch.isnan(selection.instability[0]).all()
        assert (
            selection.select(count=1, criterion="combined")[0].tolist()
            == selection.select(count=1, criterion="texturedness")[0].tolist()
        )

    def test_bad_sequences_raise(self):
        with pytest.raises(ValueError, match="sequences"):
            score_channels(ImagePyramid(1), [])
        with pytest.raises(ValueError, match=r"sequences\[0\]"):
            score_channels(ImagePyramid(1), [torch.rand(3, 8, 8)])
        with pytest.raises(ValueError, match=r"warps\[0\]"):
            score_channels(ImagePyramid(1), [torch.rand(2, 3, 8, 8)], warps=[torch.eye(3)])


class TestChannelSelection:
    def test_criteria_rank_by_their_score(self):
        selection = _selection()
        texture, unstable = selection.texturedness[0], selection.instability[0]
        assert selection.select(count=2, criterion="texturedness")[0].tolist() == sorted(
            texture.topk(2).indices.tolist()
        )
        assert selection.select(count=2, criterion="stability")[0].tolist() == sorted(
            (-unstable).topk(2).indices.tolist()
        )
        combined = selection.select(count=3, criterion="combined")[0]
        assert combined.numel() == 3 and combined.tolist() == sorted(combined.tolist())

    def test_counts_follow_fraction(self):
        selection = ChannelSelection(
            "rgb", None, ["a", "b"], [100, 10], [torch.rand(100), torch.rand(10)], [torch.rand(100), torch.rand(10)],
            [torch.ones(100, dtype=torch.bool), torch.arange(10) < 3],
        )  # fmt: skip
        assert selection.counts(fraction=0.1) == [10, 1]
        assert selection.counts(fraction=0.5) == [50, 3]  # at most the alive channels
        assert [c.numel() for c in selection.select(count=5)] == [5, 3]

    @pytest.mark.parametrize(
        ("arguments", "message"),
        [
            ({"fraction": 0.0}, "fraction"),
            ({"fraction": 1.5}, "fraction"),
            ({"count": 0}, "count"),
            ({}, "exactly one"),
            ({"fraction": 0.1, "count": 2}, "exactly one"),
            ({"fraction": 0.1, "criterion": "energy"}, "criterion"),
        ],
    )
    def test_bad_choices_raise(self, arguments, message):
        with pytest.raises(ValueError, match=message):
            _selection().select(**arguments)

    def test_random_is_reproducible_from_a_seed(self):
        selection = _selection(channels=40)
        first = selection.random(0.25, torch.Generator().manual_seed(3))
        again = selection.random(0.25, torch.Generator().manual_seed(3))
        other = selection.random(0.25, torch.Generator().manual_seed(4))
        assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
        assert any(not torch.equal(a, b) for a, b in zip(first, other, strict=True))
        assert [s.numel() for s in first] == [10, 10]

    def test_json_round_trip(self, tmp_path):
        selection = _selection().choose(fraction=0.5, criterion="stability")
        selection.instability[1][2] = float("nan")
        selection.frames = [["x.png", "y.png"]]
        path = tmp_path / "selection.json"
        selection.save(path)
        loaded = ChannelSelection.load(path)
        assert loaded.rule == {"criterion": "stability", "fraction": 0.5} and loaded.frames == [["x.png", "y.png"]]
        for name in ("texturedness", "instability", "alive", "channels"):
            for a, b in zip(getattr(selection, name), getattr(loaded, name), strict=True):
                torch.testing.assert_close(a, b, equal_nan=True, check_dtype=False)
        assert json.loads(path.read_text())["levels"][0]["selected"] == selection.channels[0].tolist()
        assert [p.name for p in tmp_path.iterdir()] == ["selection.json"]  # no temporary file left

    def test_load_errors_name_the_file(self, tmp_path):
        with pytest.raises(ValueError, match="not found"):
            ChannelSelection.load(tmp_path / "missing.json")
        (tmp_path / "bad.json").write_text("{")
        with pytest.raises(ValueError, match=r"bad.json.*not JSON"):
            ChannelSelection.load(tmp_path / "bad.json")
        (tmp_path / "other.json").write_text('{"format": "something else"}')
        with pytest.raises(ValueError, match=r"other.json.*not a channel selection"):
            ChannelSelection.load(tmp_path / "other.json")

    def test_inconsistent_fields_raise(self):
        with pytest.raises(ValueError, match="shape"):
            ChannelSelection("rgb", None, ["a"], [3], [torch.rand(4)], [torch.rand(3)], [torch.ones(3, dtype=bool)])
        with pytest.raises(ValueError, match=r"indices in \[0, 6\)"):
            _selection().with_channels([[0, 9], [1]], {})

    def test_a_mismatched_pyramid_is_rejected(self):
        selection = _selection(levels=("level0", "level1"), pyramid="gray").choose(count=2)
        with pytest.raises(ValueError, match=r"'gray'.*not on 'rgb'"):
            SelectedPyramid(ImagePyramid(2, mode="rgb"), selection)
        vgg_selection = _selection(levels=("relu2_2", "relu3_3"), pyramid="vgg16").choose(count=2)
        with pytest.raises(ValueError, match=r"no channels for level.*relu4_3"):
            SelectedPyramid(VGG16Pyramid(levels=["relu2_2", "relu4_3"], weights=None), vgg_selection)
        vgg_selection.weights = "hed"
        with pytest.raises(ValueError, match=r"weights 'hed'.*weights None"):
            SelectedPyramid(VGG16Pyramid(levels=["relu2_2"], weights=None), vgg_selection)
        with pytest.raises(ValueError, match="no chosen channels"):
            SelectedPyramid(ImagePyramid(2, mode="gray"), _selection(levels=("level0", "level1"), pyramid="gray"))

    def test_a_level_with_other_channel_counts_is_rejected(self):
        selection = _selection(levels=("level0",)).choose(count=2)
        with pytest.raises(ValueError, match=r"level0 has 4 channels.*expects 6 .all. or 2"):
            select_levels([PyramidLevel(torch.rand(1, 4, 8, 8), name="level0")], selection)
        with pytest.raises(ValueError, match="no channels for level 'other'"):
            select_levels([PyramidLevel(torch.rand(1, 6, 8, 8), name="other")], selection)


class TestSelectedPyramid:
    def _vgg_selection(self, vgg, images):
        return score_channels(vgg, [images]).choose(fraction=0.25)

    def test_sliced_last_convolution_equals_the_full_forward(self, vgg):
        images = _smooth_noise(2, 3, 32, 40, seed=8)
        selection = self._vgg_selection(vgg, images)
        assert describe_pyramid(vgg) == ("vgg16", None)
        with torch.no_grad():
            full, selected = vgg(images), SelectedPyramid(vgg, selection)(images)
        for level, part, subset in zip(full, selected, selection.channels, strict=True):
            assert part.name == level.name and (part.stride, part.offset) == (level.stride, level.offset)
            assert torch.equal(part.features, level.features[:, subset])

    def test_sliced_convolution_computes_fewer_outputs(self, vgg):
        images = _smooth_noise(1, 3, 32, 32, seed=9)
        selection = self._vgg_selection(vgg, images)
        seen = []
        handle = torch.nn.modules.module.register_module_forward_hook(lambda m, i, o: seen.append(type(m).__name__))
        try:
            with torch.no_grad():
                SelectedPyramid(vgg, selection)(images)
        finally:
            handle.remove()
        assert seen.count("Conv2d") == len(vgg.convs) - 1  # the last one ran as a sliced functional convolution

    def test_bf16_features_stay_close(self):
        torch.manual_seed(0)
        vgg = VGG16Pyramid(levels=["relu2_1"], weights=None, precision="bf16").eval()
        images = _smooth_noise(1, 3, 32, 32, seed=10)
        selection = score_channels(vgg, [images]).choose(fraction=0.5)
        with torch.no_grad():
            full, part = vgg(images)[0].features, SelectedPyramid(vgg, selection)(images)[0].features
        torch.testing.assert_close(part, full[:, selection.channels[0]], rtol=0.05, atol=0.05 * float(full.abs().max()))

    def test_generic_pyramid_is_sliced(self):
        pyramid = ImagePyramid(2, min_size=8)
        images = _smooth_noise(1, 3, 32, 32, seed=11)
        selection = score_channels(pyramid, [images]).choose(count=2)
        levels = SelectedPyramid(pyramid, selection)(images)
        assert [level.features.shape[1] for level in levels] == [2, 2]
        torch.testing.assert_close(levels[1].features, pyramid(images)[1].features[:, selection.channels[1]])


class TestAlignmentWithSelection:
    def test_selection_equals_the_same_index_lists(self, scene):
        template, reference, warp, _ = scene
        pyramid = ImagePyramid(3, min_size=8)
        selection = score_channels(pyramid, [torch.cat([template, reference])]).choose(count=2)
        by_selection = LucasKanade(warp, pyramid=pyramid, iterations=30, channels=selection)(template, reference)
        by_lists = LucasKanade(warp, pyramid=pyramid, iterations=30, channels=selection.channels)(template, reference)
        torch.testing.assert_close(by_selection.params, by_lists.params)
        functional = align(template, reference, warp=warp, pyramid=pyramid, iterations=30, channels=selection)
        torch.testing.assert_close(functional.params, by_lists.params)

    def test_precomputed_full_and_selected_levels_agree(self, scene):
        template, reference, warp, truth = scene
        pyramid = ImagePyramid(3, min_size=8)
        selection = score_channels(pyramid, [torch.cat([template, reference])]).choose(count=1)
        lk = LucasKanade(warp, pyramid=None, iterations=40, channels=selection)
        full = lk.align_levels(pyramid(template), pyramid(reference))
        selected = SelectedPyramid(pyramid, selection)
        part = lk.align_levels(selected(template), selected(reference))
        torch.testing.assert_close(full.params, part.params)
        assert warp.error(full.params, truth).item() < 2e-3
        prepared = lk.prepare(pyramid(template))
        with pytest.raises(ValueError, match="prepared by a LucasKanade with other channels"):
            LucasKanade(warp, pyramid=None).align_levels(prepared, pyramid(reference))

    def test_tracker_aligns_on_the_selection(self, scene):
        from kornia_lk.mosaic import RotationTracker

        template, reference, warp, _ = scene
        selection = score_channels(ImagePyramid(5, min_size=8), [torch.cat([template, reference])]).choose(count=2)
        tracker = RotationTracker(warp.K, pyramid=ImagePyramid(5, min_size=8), channels=selection)
        tracker.track(template)
        tracked = tracker.track(reference)
        assert tracked.tracked
        with pytest.raises(TypeError, match="ChannelSelection"):
            RotationTracker(warp.K, channels=[[0]])


def test_a_level_without_alive_channels_is_named():
    selection = _selection(levels=("a", "b"))
    selection.alive[1][:] = False
    with pytest.raises(ValueError, match=r"level\(s\) b have no alive channel"):
        selection.choose(fraction=0.1)


def test_weights_files_are_recorded_by_name(tmp_path):
    path = tmp_path / "vgg.pt"
    torch.save(VGG16Pyramid(levels=["relu1_1"], weights=None).state_dict(), path)
    assert describe_pyramid(VGG16Pyramid(levels=["relu1_1"], weights=path)) == ("vgg16", "vgg.pt")
