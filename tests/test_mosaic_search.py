"""The rotation tracker's global search: the grid of rotations, its ranking against a known pose, sparse
sequences with large jumps, relocalisation after a loss, and frames of another scene still reported lost."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import bundled_image

from kornia_lk.mosaic import RotationTracker, TrackerConfig, pan_tilt_rotation, render_rotation_sequence
from kornia_lk.mosaic.keyframes import Keyframe, KeyframeMap
from kornia_lk.mosaic.search import FOUND, RotationSearch, search_offsets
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


def views(name: str, pan: list[float], tilt: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Views of a bundled image seen as a 130-degree pinhole picture (wide enough that no view leaves it)."""
    source = bundled_image(name)
    rotations = pan_tilt_rotation(torch.deg2rad(torch.tensor(pan)), torch.deg2rad(torch.tensor(tilt)))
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


@pytest.mark.parametrize("bad", [dict(spacing=0.0), dict(spacing=0.1, min_overlap=1.0), dict(spacing=0.1, roll=-1)])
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
        dict(search_rank="ssd"),
        dict(search=1),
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
