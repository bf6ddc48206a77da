"""The rotation tracker's global search: the grid of rotations, its ranking against a known pose, sparse
sequences with large jumps, relocalisation after a loss, frames of another scene still reported lost, and the
acceptance of a searched frame on distinct evidence."""

from __future__ import annotations

import math
from dataclasses import replace

import kornia
import pytest
import torch
from helpers import bundled_image

from kornia_lk.mosaic import RotationTracker, TrackerConfig, pan_tilt_rotation, render_rotation_sequence
from kornia_lk.mosaic.evidence import (
    SearchEvidence,
    Verdict,
    accept_on_evidence,
    choose_on_evidence,
    gradient_distance,
    reached_before,
)
from kornia_lk.mosaic.keyframes import Keyframe, KeyframeMap
from kornia_lk.mosaic.search import FOUND, RotationSearch, SearchStart, search_offsets
from kornia_lk.mosaic.tracked import Attempts
from kornia_lk.warps import intrinsics_from_fov

SIZE = (120, 160)
FOV = 60.0
SCENE = "graf1.jpg"  # fine texture: LK from a start 20 degrees off does not converge on it
OTHER = "webcam_courbevoie_20140405_112704.jpg"
TOLERANCE = 0.2  # degrees: a registered frame, against the rendered truth


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: these tests run many small alignments, which two threads on a shared machine slow down."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def angle_degrees(a: torch.Tensor, b: torch.Tensor) -> float:
    relative = a.double().transpose(-1, -2) @ b.double()
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(relative.trace()) - 1.0) / 2.0))))


def views(
    name: str, pan: list[float], tilt: list[float], roll: list[float] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Views of a bundled image seen as a 130-degree pinhole picture (wide enough that no view leaves it)."""
    source = bundled_image(name)
    angles = [torch.deg2rad(torch.tensor(values)) for values in (pan, tilt, roll or [0.0] * len(pan))]
    rotations = pan_tilt_rotation(*angles)
    K = intrinsics_from_fov(FOV, *SIZE)
    return render_rotation_sequence(source, intrinsics_from_fov(130.0, *source.shape[-2:]), K, rotations, SIZE)


def track(frames: torch.Tensor, **settings) -> list:
    tracker = RotationTracker(intrinsics_from_fov(FOV, *SIZE), "gray", **settings)
    return [tracker.track(frame) for frame in frames]


# -- the grid ------------------------------------------------------------------------------------------------------
def test_offsets_reach_and_step() -> None:
    K = intrinsics_from_fov(FOV, *SIZE)
    offsets = search_offsets(K, SIZE, spacing=0.1, min_overlap=0.3)
    pan = torch.atan2(offsets[:, 0, 2], offsets[:, 2, 2])  # the optical axis' longitude
    fov_x = math.radians(FOV)
    count = 2 * math.floor(0.7 * fov_x / 0.1) + 1
    fov_y = 2 * math.atan(60.0 / float(K[1, 1]))
    assert offsets.shape[0] == count * (2 * math.floor(0.7 * fov_y / 0.1) + 1)
    assert torch.equal(offsets[0], torch.eye(3))
    assert float(pan.abs().max()) == pytest.approx(0.1 * math.floor(0.7 * fov_x / 0.1), abs=1e-5)
    eye = torch.eye(3).expand_as(offsets)
    assert torch.allclose(offsets @ offsets.transpose(-1, -2), eye, atol=1e-5)
    angles = torch.tensor([angle_degrees(torch.eye(3), o) for o in offsets])
    assert bool((angles[1:] >= angles[:-1] - 1e-4).all())  # nearest first
    rolled = search_offsets(K, SIZE, spacing=0.1, min_overlap=0.3, roll=math.radians(10))
    assert rolled.shape[0] > offsets.shape[0] and rolled.shape[0] % offsets.shape[0] == 0


def test_ring_offsets_are_the_wider_grid_without_the_inner_one() -> None:
    K = intrinsics_from_fov(FOV, *SIZE)

    def pan_tilt(offsets: torch.Tensor) -> set[tuple[float, float]]:
        pan = torch.atan2(offsets[:, 0, 2], offsets[:, 2, 2])
        tilt = torch.asin(-offsets[:, 1, 2])
        return {(round(float(p), 4), round(float(t), 4)) for p, t in zip(pan, tilt, strict=True)}

    inner = pan_tilt(search_offsets(K, SIZE, spacing=0.1, min_overlap=0.3))
    wide = pan_tilt(search_offsets(K, SIZE, spacing=0.1, min_overlap=0.15))
    ring = pan_tilt(search_offsets(K, SIZE, spacing=0.1, min_overlap=0.15, inner_overlap=0.3))
    assert ring and not ring & inner and ring | inner == wide and (0.0, 0.0) not in ring
    assert search_offsets(K, SIZE, spacing=10.0, min_overlap=0.15, inner_overlap=0.3).shape == (0, 3, 3)


@pytest.mark.parametrize(
    "bad",
    [
        dict(spacing=0.0),
        dict(spacing=0.1, min_overlap=1.0),
        dict(spacing=0.1, roll=-1),
        dict(spacing=0.1, min_overlap=0.3, inner_overlap=0.3),
    ],
)
def test_offsets_refuse_bad_settings(bad) -> None:
    with pytest.raises(ValueError):
        search_offsets(intrinsics_from_fov(FOV, *SIZE), SIZE, **bad)


@pytest.mark.parametrize(
    "bad",
    [
        dict(search_starts=0),
        dict(search_levels=0),
        dict(search_spacing=0.0),
        dict(search_roll=90.0),
        dict(search_wide_roll=-1.0),
        dict(search_rank="ssd"),
        dict(search=1),
        dict(search_ratio=1.0),
        dict(search_ratio=0.0),
        dict(search_wide_overlap=0.3),
        dict(search_wide_overlap=0.0),
    ],
)
def test_config_refuses_bad_search_settings(bad) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        TrackerConfig(**bad)


@pytest.mark.parametrize("rank", ["correlation", "cost"])
def test_search_ranks_the_true_pose_first(rank) -> None:
    """The best start lies within one grid step of the rendered pose, 25 degrees from the keyframe."""
    frames, rotations = views(SCENE, [0.0, 25.0], [0.0, -8.0])
    tracker = RotationTracker(intrinsics_from_fov(FOV, *SIZE), "gray")
    tracker.track(frames[0])
    levels = tracker._cropped(frames[1:2])
    search = RotationSearch(starts=3, rank=rank)
    starts = search.search(tracker.lk, tracker.map, frames[1:2], levels, None)
    assert 1 <= len(starts) <= 3
    assert [s.score for s in starts] == sorted(s.score for s in starts)
    step = math.degrees(search.spacing * max(levels[-1].stride) / float(tracker.K[0, 0]))
    assert angle_degrees(starts[0].rotation, rotations[1]) < step
    assert angle_degrees(starts[0].rotation, rotations[0]) > 20.0


def test_search_of_an_empty_map() -> None:
    K = intrinsics_from_fov(FOV, *SIZE)
    tracker = RotationTracker(K, "gray")
    assert RotationSearch().search(tracker.lk, KeyframeMap(K, SIZE), torch.zeros(1, 3, *SIZE), [], None) == []
    assert isinstance(Keyframe, type) and FOUND[-1] == "lost"


# -- tracking ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sparse() -> tuple[torch.Tensor, torch.Tensor]:
    """Seven views jumping 20 degrees of pan and 12 of tilt (23 degrees) back and forth: a sparse photo set."""
    return views(SCENE, [0, 20, 0, -20, 0, 20, 0], [0, 12, 0, -12, 12, 0, -12])


def test_sparse_jumps_are_registered_by_the_search(sparse) -> None:
    frames, rotations = sparse
    without = track(frames, search=False)
    assert sum(not frame.tracked for frame in without) >= 3  # LK from the prediction misses these jumps
    found = track(frames)
    errors = [angle_degrees(frame.rotation, rotations[i]) for i, frame in enumerate(found)]
    assert all(frame.tracked for frame in found), [frame.found for frame in found]
    assert max(errors) < TOLERANCE, errors
    assert "searched" in {frame.found for frame in found}
    assert {frame.found for frame in found} <= set(FOUND)
    config = TrackerConfig()
    assert max(frame.attempts for frame in found) <= 1 + config.recovery_budget + config.search_starts


@pytest.mark.parametrize("pan", [45.0, 47.0])
def test_a_photograph_overlapping_by_a_quarter_is_registered_by_the_wider_search(pan) -> None:
    """A view 45-47 degrees of pan from the keyframe (60 degree field of view) overlaps it by 23-25%, below
    ``min_view_overlap = 0.3``: the first search cannot accept it, the ring of the second one finds it."""
    frames, rotations = views(SCENE, [0.0, pan], [0.0, 3.0])
    without = track(frames, search_wide_overlap=None)[1]
    assert not without.tracked
    found = track(frames)[1]
    assert found.tracked and found.found == "searched", (found.found, found.quality)
    assert 0.15 <= found.overlap < TrackerConfig().min_view_overlap
    assert angle_degrees(found.rotation, rotations[1]) < TOLERANCE
    config = TrackerConfig()
    assert found.attempts <= 1 + config.recovery_budget + 2 * config.search_starts


def test_a_rolled_photograph_overlapping_by_a_quarter_is_registered_by_the_rolls_of_the_wider_search() -> None:
    """A view 45 degrees of pan from the keyframe and rolled 30 degrees (a photograph held at another angle,
    overlapping by about a fifth): the second search finds it from its 20-degree rolls, not without them."""
    frames, rotations = views(SCENE, [0.0, 45.0], [0.0, 3.0], [0.0, 30.0])
    assert not track(frames, search_wide_roll=0.0)[1].tracked
    found = track(frames)[1]
    assert found.tracked and found.found == "searched", (found.found, found.quality)
    assert angle_degrees(found.rotation, rotations[1]) < TOLERANCE


def test_search_starts_bound_the_alignments(sparse) -> None:
    frames, _ = sparse
    found = track(frames[:2], search_starts=1)
    assert found[1].attempts <= 1 + TrackerConfig().recovery_budget + 1


def test_lost_camera_is_relocalised_and_another_scene_stays_lost() -> None:
    """Views of the scene, two views of another scene, then the scene again 15 degrees from the nearest keyframe."""
    first, _ = views(SCENE, [0, 20], [0, 12])
    other, _ = views(OTHER, [0, 5], [0, 3])
    back, back_truth = views(SCENE, [8, 10], [-12, -10])
    frames = torch.cat([first, other, back])
    found = track(frames)
    assert [frame.found for frame in found[:4]] == ["tracked", "searched", "lost", "lost"]
    assert found[4].found == "relocalised"
    assert angle_degrees(found[4].rotation, back_truth[0]) < TOLERANCE
    assert found[5].tracked and angle_degrees(found[5].rotation, back_truth[1]) < TOLERANCE
    assert all(frame.quality < TrackerConfig().min_quality for frame in found[2:4])
    without = track(frames, search=False)
    assert not without[4].tracked  # the return is beyond the recovery's reach


# -- acceptance on distinct evidence -------------------------------------------------------------------------------
def two_basins(second: float, shift: float = 3.0) -> tuple[list[SearchEvidence], torch.Tensor]:
    """Two alignments 50 px apart (focal 100): the first scores 0.9 at the coarse scale, the second ``second``."""
    ends = pan_tilt_rotation(torch.tensor([0.0, 0.5]))
    first = SearchEvidence(quality=0.2, correlation=0.9, shift=shift, overlap=0.4, sound=True)
    return [first, SearchEvidence(0.1, second, 4.0, 0.5, True)], ends


def choose(evidence, ends, **settings):
    return choose_on_evidence(evidence, ends, focal=100.0, apart=10.0, **{**EVIDENCE, **settings})


EVIDENCE = {"ratio": 0.8, "min_quality": 0.5, "min_overlap": 0.3}


def test_gradient_distance_is_that_of_unit_vectors() -> None:
    assert gradient_distance(1.0) == 0.0 and gradient_distance(-math.inf) == math.inf
    assert gradient_distance(0.5) == pytest.approx(1.0)


def test_evidence_accepts_a_distinct_result_and_refuses_an_ambiguous_one() -> None:
    clear = choose(*two_basins(0.4))  # distances 0.45 and 1.10: ratio 0.41
    assert clear.index == 0 and clear.supported and clear.distance_ratio == pytest.approx(0.447 / 1.095, abs=1e-3)
    ambiguous = choose(*two_basins(0.85))  # a second basin almost as good (ratio 0.82): a repetitive scene
    assert ambiguous.index is None and ambiguous.candidate == 0 and ambiguous.distance_ratio > 0.8
    assert choose(*two_basins(0.4, shift=25.0)).index is None  # LK slid beyond two grid steps from its start
    low, ends = two_basins(0.1)
    low[0] = SearchEvidence(0.2, 0.45, 3.0, 0.4, True)  # distinct, but below the quality gate at both scales
    assert choose(low, ends).index is None
    assert choose(*two_basins(0.4), min_overlap=0.45).index is None  # too little of the keyframe in view
    evidence, ends = two_basins(0.4)
    same_basin = choose(evidence, pan_tilt_rotation(torch.tensor([0.0, 0.05])))  # both ended in one basin
    assert same_basin.index is None and same_basin.runner_up == -math.inf  # no alternative: no evidence
    unsound = [SearchEvidence(0.9, 0.9, 0.0, 0.9, False)] * 2
    assert choose(unsound, ends).candidate is None


def test_evidence_does_not_overrule_the_checks_on_a_pose_they_judged() -> None:
    """Condition 5: an alignment run before the search (prediction, recovery) that ended in the candidate's basin
    and was sound refuses the verdict; one ending elsewhere, or unsound, does not."""
    evidence, ends = two_basins(0.4)  # the candidate, alignment 0, ends at the identity; two grid steps: 10 px
    verdict = choose(evidence, ends)
    assert verdict.index == 0 and not verdict.reached

    def before(pans: list[float], sound: list[bool]) -> Attempts:
        count = len(pans)
        rotations = pan_tilt_rotation(torch.tensor(pans))
        no = torch.zeros(count, dtype=torch.bool)
        zeros = torch.zeros(count)
        return Attempts([0] * count, rotations, no, no, zeros, zeros, zeros, zeros, torch.tensor(sound))

    judged = reached_before(verdict, before([0.5, 0.05], [True, True]), ends, focal=100.0, apart=10.0)  # 5 px away
    assert judged.index is None and judged.reached and judged.candidate == 0
    elsewhere = reached_before(verdict, before([0.5, -0.3], [True, True]), ends, focal=100.0, apart=10.0)  # 30 px
    assert elsewhere is verdict
    unsound = reached_before(verdict, before([0.0], [False]), ends, focal=100.0, apart=10.0)
    assert unsound is verdict
    assert reached_before(verdict, before([], []), ends, focal=100.0, apart=10.0) is verdict
    refused = choose(*two_basins(0.85))
    assert reached_before(refused, before([0.0], [True]), ends, focal=100.0, apart=10.0) is refused


def test_a_slid_candidate_gets_one_confirming_start_at_its_nearest_grid_point() -> None:
    """Condition 3 by construction: where only the support is missing, the search proposes one more start, the grid
    point of the candidate's keyframe nearest the candidate's end; it proposes none where another condition fails
    or the candidate is supported."""
    frames, _ = views(SCENE, [0.0, 25.0], [0.0, -8.0])
    tracker = RotationTracker(intrinsics_from_fov(FOV, *SIZE), "gray")
    tracker.track(frames[0])
    search = RotationSearch(ratio=0.8)
    levels = tracker._cropped(frames[1:2])
    assert search.search(tracker.lk, tracker.map, frames[1:2], levels, None)  # sets the coarse stride
    stride = search._frame_gray[1]
    end = pan_tilt_rotation(torch.tensor([0.31]), torch.tensor([-0.12]))
    found = Attempts([0], end, *(torch.zeros(1, dtype=torch.bool),) * 2, *(torch.zeros(1),) * 3)
    starts = [SearchStart(0, torch.eye(3), -0.5)]
    focal = float(tracker.K[0, 0] + tracker.K[1, 1]) / 2.0
    slid = Verdict(None, 0, 0.9, 0.2, False, 0.3)
    for evidence, verdict, proposed in (
        (SearchEvidence(0.2, 0.9, 80.0, 0.5, True), slid, True),
        (SearchEvidence(0.2, 0.9, 80.0, 0.5, True), replace(slid, supported=True), False),
        (SearchEvidence(0.2, 0.9, 80.0, 0.5, True), replace(slid, distance_ratio=0.9), False),
        (SearchEvidence(0.2, 0.45, 80.0, 0.5, True), slid, False),  # below the quality gate
        (SearchEvidence(0.2, 0.9, 80.0, 0.2, True), slid, False),  # too little overlap
    ):
        search.evidence, search.verdict = [evidence], verdict
        start = search._confirmation(tracker.map, starts, found, focal)
        assert (start is not None) == proposed
    search.evidence, search.verdict = [SearchEvidence(0.2, 0.9, 80.0, 0.5, True)], slid
    start = search._confirmation(tracker.map, starts, found, focal)
    grid = search.offsets(tracker.K, tracker.map.size, stride)  # keyframe 0 is the identity
    nearest = min(range(grid.shape[0]), key=lambda i: angle_degrees(grid[i], end[0]))
    assert start.keyframe == 0 and torch.equal(start.rotation, grid[nearest])
    step = math.degrees(search.spacing * stride / focal)
    assert angle_degrees(start.rotation, end[0]) < step  # within a grid step of the end


def test_accept_on_evidence_only_where_nothing_passed_the_checks() -> None:
    evidence, ends = two_basins(0.4)
    verdict = choose(evidence, ends)
    none = torch.tensor([False, False])
    attempts = Attempts([0, 1], ends, none, none, torch.tensor([0.2, 0.1]), torch.zeros(2), torch.ones(2))
    accepted = accept_on_evidence(attempts, verdict)
    assert accepted.accepted.tolist() == [True, False] and not bool(accepted.strong.any())
    passed = Attempts([0, 1], ends, torch.tensor([False, True]), none, torch.zeros(2), torch.zeros(2), torch.ones(2))
    assert accept_on_evidence(passed, verdict) is passed


def decorrelated_detail(image: torch.Tensor, detail: torch.Tensor, gain: float = 8.0) -> torch.Tensor:
    """``image`` with its fine detail (above a Gaussian of 1.5 px) replaced by ``gain`` times that of ``detail``: the
    coarse structure stays, the finest gradients no longer match (as foliage, water or parallax leave a photo)."""
    blur = kornia.filters.gaussian_blur2d
    smooth = blur(image, (9, 9), (1.5, 1.5), border_type="replicate")
    return (smooth + gain * (detail - blur(detail, (9, 9), (1.5, 1.5), border_type="replicate"))).clamp(0, 1)


def test_a_searched_frame_of_changed_detail_is_accepted_on_evidence() -> None:
    """A view 23 degrees away whose finest detail is foreign fails the quality gate at the finest level (0.40); the
    search's best alignment correlates at 0.92 at its coarse scale and its alternatives at 0.21: accepted, weak."""
    frames, rotations = views(SCENE, [0.0, 20.0], [0.0, 12.0])
    other, _ = views(OTHER, [0.0], [0.0])
    frames = torch.cat([frames[:1], decorrelated_detail(frames[1:2], other)])
    without = track(frames, quality_level=0, search_ratio=None)[1]
    assert not without.tracked and without.quality < 0.5
    tracker = RotationTracker(intrinsics_from_fov(FOV, *SIZE), "gray", quality_level=0)
    found = [tracker.track(frame) for frame in frames][1]
    assert found.tracked and found.found == "searched" and not found.strong and found.quality < 0.5
    assert angle_degrees(found.rotation, rotations[1]) < 0.5  # the foreign detail costs accuracy
    verdict = tracker._search.verdict
    assert verdict.index is not None and verdict.score > 0.8 and verdict.distance_ratio < 0.5


@pytest.mark.parametrize(
    ("keyframe", "intruder"),
    [("graf1.jpg", "leuven1.jpg"), ("leuven1.jpg", OTHER), (OTHER, "graf1.jpg"), ("leuven1.jpg", "graf1.jpg")],
)
def test_a_real_photograph_of_another_scene_is_not_accepted_on_evidence(keyframe, intruder) -> None:
    """Bundled photographs of unrelated scenes: the search aligns its best rotations, and no result is distinct."""
    first, _ = views(keyframe, [0.0], [0.0])
    other, _ = views(intruder, [10.0], [5.0])
    tracker = RotationTracker(intrinsics_from_fov(FOV, *SIZE), "gray")
    found = [tracker.track(frame) for frame in torch.cat([first, other])][1]
    assert found.found == "lost" and not found.tracked
    assert tracker._search.verdict is not None and tracker._search.verdict.index is None


def _attempts(overlap: list[float], quality: list[float], sound: list[bool]) -> Attempts:
    count = len(overlap)
    no = torch.zeros(count, dtype=torch.bool)
    rotations = torch.eye(3).expand(count, 3, 3)
    return Attempts(
        [0] * count, rotations, no, no, torch.tensor(quality), torch.zeros(count), torch.zeros(count),
        torch.tensor(overlap), torch.tensor(sound),
    )  # fmt: skip


def test_attempts_judged_at_a_lower_overlap() -> None:
    """Sound alignments keeping at least the lower overlap at the quality gate pass; the rest stay refused."""
    attempts = _attempts(
        [0.2, 0.1, 0.25, 0.2, float("nan")], [0.8, 0.9, 0.3, 0.8, 0.9], [True, True, True, False, True]
    )
    judged = attempts.judged_at(0.15, 0.5)
    assert judged.accepted.tolist() == [True, False, False, False, False]
    assert not bool(attempts.accepted.any()), "the attempts themselves are not changed"
    assert torch.equal(judged.quality, attempts.quality) and judged.indices == attempts.indices


def test_the_ring_accepts_an_earlier_alignment_at_its_overlap_before_searching() -> None:
    """An earlier alignment that ended on a view overlapping 20% at quality 0.8 (refused at 30%) is accepted by the
    second search without a grid or a new alignment; where none passes it searches."""
    wide = RotationSearch.wide_of(TrackerConfig())
    assert wide is not None and wide.min_overlap == 0.15

    def no_alignment(*_):
        raise AssertionError("the ring aligned again")

    earlier = _attempts([0.2, 0.5], [0.8, 0.1], [True, True])
    found = wide.recover(no_alignment, earlier, None, None, None, [], None)
    assert found.accepted.tolist() == [True, False]
    K = intrinsics_from_fov(FOV, *SIZE)
    tracker = RotationTracker(K, "gray")
    empty = (tracker.lk, KeyframeMap(K, SIZE), torch.zeros(1, 3, *SIZE), [], None)  # a map to search: no start
    refused = _attempts([0.1], [0.8], [True])
    assert not bool(wide.recover(no_alignment, refused, *empty).accepted.any()), "nothing passes: it searches"
    first = RotationSearch.of(TrackerConfig())
    assert not bool(first.recover(no_alignment, earlier, *empty).accepted.any()), "the first search never re-judges"
