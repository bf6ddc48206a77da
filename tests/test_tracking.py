"""Planar tracking: synthetic homography sequences of a bundled image with known matrices, loss and relocalisation,
a region of interest, every warp, the settings, and the ``kornia-lk track`` command."""

from __future__ import annotations

import json
from pathlib import Path

import kornia
import numpy as np
import pytest
import torch
from helpers import bundled_image, render
from PIL import Image

from kornia_lk.cli import main
from kornia_lk.geometry import apply_matrix, corner_error
from kornia_lk.io import load_image
from kornia_lk.tracking import (
    KEYFRAME,
    LOST,
    RELOCALISED,
    TRACKED,
    PlanarTracker,
    Track,
    TrackingConfig,
    check_region,
)
from kornia_lk.tracking.keyframes import MatrixPredictor
from kornia_lk.tracking.prewarped import prewarps_by_default
from kornia_lk.tracking.region import inside_fraction, region_points
from kornia_lk.visualize import warp_to_template
from kornia_lk.warps import intrinsics_from_fov

SIZE = 128
#: Frames show graf1.jpg (320x256) from this crop origin: frame 0 is its pixels (96..223, 64..191).
CROP = torch.tensor([[1.0, 0.0, -96.0], [0.0, 1.0, -64.0], [0.0, 0.0, 1.0]])
CORNERS = torch.tensor([[0.0, 0.0], [SIZE - 1.0, 0.0], [SIZE - 1.0, SIZE - 1.0], [0.0, SIZE - 1.0]])

pytestmark = pytest.mark.usefixtures("one_thread")


def smooth_homographies(count: int, seed: int, step: float = 1.5) -> torch.Tensor:
    """``(count, 3, 3)`` first-frame -> frame homographies whose corners wander smoothly (up to ``step`` px a frame
    of fresh motion, damped velocity), the first the identity."""
    generator = torch.Generator().manual_seed(seed)
    offsets, velocity, matrices = torch.zeros(4, 2), torch.zeros(4, 2), [torch.eye(3)]
    for _ in range(count - 1):
        velocity = 0.6 * velocity + (torch.rand(4, 2, generator=generator) * 2 - 1) * step
        offsets = offsets + velocity
        matrices.append(kornia.geometry.get_perspective_transform(CORNERS[None], (CORNERS + offsets)[None])[0])
    return torch.stack(matrices)


def frames_of(matrices: torch.Tensor) -> torch.Tensor:
    """Frames ``frame_k(M_k x) = frame_0(x)`` cut from graf1.jpg, so they see the image everywhere."""
    return render(bundled_image("graf1.jpg"), matrices @ CROP)[..., :SIZE, :SIZE].clamp(0, 1)


def region_error(estimate: torch.Tensor, truth: torch.Tensor, roi: tuple[int, int, int, int]) -> torch.Tensor:
    """Mean distance of the region's corners mapped by two ``(B, 3, 3)`` matrices, pixels."""
    corners = region_points(roi, 2, estimate)
    return (apply_matrix(estimate, corners) - apply_matrix(truth.to(estimate), corners)).norm(dim=-1).mean(-1)


def other_scene() -> torch.Tensor:
    return bundled_image("leuven1.jpg")[..., 40 : 40 + SIZE, 60 : 60 + SIZE]


@pytest.fixture(scope="module")
def sequence() -> tuple[torch.Tensor, torch.Tensor]:
    matrices = smooth_homographies(12, seed=0)
    return frames_of(matrices), matrices


# -- the tracker ----------------------------------------------------------------------------------------------------
class TestPlanarTracker:
    def test_follows_a_homography_sequence(self, sequence):
        frames, truth = sequence
        track = PlanarTracker("homography", pyramid="rgb").track_sequence(frames, progress=False)
        assert isinstance(track, Track) and len(track) == 12 and not track.interrupted and track.total == 12
        errors = corner_error(track.matrices.float(), truth, SIZE, SIZE)
        assert float(errors.max()) < 0.1, errors
        assert track.frames[0].status == KEYFRAME and all(f.status in (TRACKED, KEYFRAME) for f in track.frames)
        assert all(f.quality > 0.9 and f.converged for f in track.frames) and not track.lost
        # The corners moved by several pixels overall: tracking had something to do.
        assert float(corner_error(torch.eye(3)[None], truth[-1:], SIZE, SIZE)) > 3.0

    def test_prewarped_tracking_follows_the_sequence(self, sequence):
        """``prewarp=True`` (the default of CNN pyramids) tracks the same sequence as closely, and the default is
        chosen by the pyramid and the warp."""
        frames, truth = sequence
        tracker = PlanarTracker("homography", pyramid="rgb", prewarp=True)
        assert tracker.prewarp and not PlanarTracker("homography", pyramid="rgb").prewarp
        track = tracker.track_sequence(frames, progress=False)
        errors = corner_error(track.matrices.float(), truth, SIZE, SIZE)
        assert float(errors.max()) < 0.1, errors
        assert not track.lost and all(f.quality > 0.9 for f in track.frames)
        cnn = torch.nn.Conv2d(3, 4, 3, padding=1)
        assert prewarps_by_default("homography", cnn) and prewarps_by_default("affine", cnn)
        assert not prewarps_by_default("translation", cnn) and not prewarps_by_default("homography", lambda x: [x])

    def test_other_scene_is_lost_and_the_next_frame_relocalised(self, sequence):
        frames, truth = sequence
        tracker = PlanarTracker("homography", pyramid="rgb")
        frames_in = [*frames[:6], other_scene()[0], *frames[6:]]
        track = tracker.track_sequence(frames_in, progress=False)
        lost = track.frames[6]
        assert lost.status == LOST and not lost.tracked and lost.quality < 0.3 and lost.attempts > 1
        assert torch.equal(lost.matrix, track.frames[5].matrix)  # the last tracked matrix, state untouched
        assert track.frames[7].status == RELOCALISED and track.lost == [6]
        kept = [f.matrix for f in track.frames if f.index != 6]
        errors = corner_error(torch.stack(kept).float(), truth, SIZE, SIZE)
        assert float(errors.max()) < 0.1, errors
        assert all(kf.frame_index != 6 for kf in tracker.keyframes)

    def test_region_of_interest_ignores_what_moves_otherwise(self, sequence):
        frames, truth = sequence
        roi = (32, 32, 64, 64)
        still = frames[:1].expand(len(frames), -1, -1, -1)  # the background stands still
        inside = torch.zeros(1, 1, SIZE, SIZE)
        inside[..., 28:100, 28:100] = 1.0  # the moving patch (the region and a margin), carried by the motion
        moving = render(inside, truth) > 0.5
        mixed = torch.where(moving, frames, still)
        tracker = PlanarTracker("homography", pyramid="rgb", roi=roi)
        track = tracker.track_sequence(mixed, progress=False)
        assert tracker.roi == roi and not track.lost
        errors = region_error(track.matrices.float(), truth, roi)
        assert float(errors.max()) < 0.15, errors
        # The whole frame tracked instead follows neither motion well.
        whole = PlanarTracker("homography", pyramid="rgb").track_sequence(mixed, progress=False)
        assert float(region_error(whole.matrices.float(), truth, roi).max()) > 1.0

    @pytest.mark.parametrize("warp", ["translation", "affine"])
    def test_warps_in_their_family(self, warp):
        shifts = torch.linspace(0.0, 6.0, 6)
        truth = torch.eye(3).repeat(6, 1, 1)
        truth[:, 0, 2], truth[:, 1, 2] = shifts, -0.5 * shifts
        if warp == "affine":
            truth[:, 0, 0] = 1.0 + 0.004 * shifts
            truth[:, 0, 1] = 0.003 * shifts
        track = PlanarTracker(warp, pyramid="gray").track_sequence(frames_of(truth), progress=False)
        errors = corner_error(track.matrices.float(), truth, SIZE, SIZE)
        assert float(errors.max()) < 0.1, errors
        if warp == "translation":
            linear = track.matrices[:, :2, :2]
            assert torch.equal(linear, torch.eye(2, dtype=linear.dtype).expand_as(linear))

    def test_rotation_warp_with_intrinsics(self):
        K = intrinsics_from_fov(60.0, SIZE, SIZE)
        angles = torch.linspace(0.0, 0.03, 5)
        rotations = kornia.geometry.axis_angle_to_rotation_matrix(torch.stack([0.3 * angles, angles, 0 * angles], -1))
        truth = K @ rotations @ torch.linalg.inv(K)
        tracker = PlanarTracker("rotation", pyramid="gray", K=K)
        track = tracker.track_sequence(frames_of(truth), progress=False)
        assert float(corner_error(track.matrices.float(), truth, SIZE, SIZE).max()) < 0.1

    def test_flat_frames_and_a_late_start(self, sequence):
        frames, _ = sequence
        tracker = PlanarTracker("translation", pyramid="gray")
        black = torch.zeros(1, 3, SIZE, SIZE)
        first, second, third = tracker.track(black), tracker.track(frames[0]), tracker.track(black)
        assert first.status == LOST and first.attempts == 0 and torch.equal(first.matrix, torch.eye(3).double())
        assert second.status == KEYFRAME and tracker.keyframes[0].frame_index == 1
        assert third.status == LOST and third.attempts == 0
        assert tracker.track(frames[0]).status == RELOCALISED

    def test_chunked_pyramids_give_the_same_track(self, sequence):
        frames, _ = sequence
        one = PlanarTracker("homography", pyramid="gray").track_sequence(frames[:5], progress=False)
        batched = PlanarTracker("homography", pyramid="gray").track_sequence(frames[:5], progress=False, chunk=3)
        torch.testing.assert_close(batched.matrices, one.matrices, atol=1e-4, rtol=0)

    def test_interrupt_returns_what_was_done(self, sequence):
        frames, _ = sequence

        def interrupted():
            yield from frames[:3]
            raise KeyboardInterrupt

        track = PlanarTracker("translation", pyramid="gray").track_sequence(interrupted(), progress=False)
        assert track.interrupted and len(track) == 3 and track.total is None

    def test_bad_inputs(self, sequence):
        frames, _ = sequence
        with pytest.raises(ValueError, match="warp must be one of"):
            PlanarTracker("similarity")
        with pytest.raises(ValueError, match="intrinsics"):
            PlanarTracker("rotation")
        with pytest.raises(ValueError, match="applies to warp='rotation' only"):
            PlanarTracker("homography", K=torch.eye(3))
        with pytest.raises(ValueError, match="four ints"):
            PlanarTracker(roi=(1.5, 0, 10, 10))
        with pytest.raises(TypeError, match=r"unknown tracking setting 'min_overlap'.*min_view_overlap"):
            PlanarTracker(min_overlap=0.2)
        tracker = PlanarTracker("translation", pyramid="gray", roi=(100, 100, 64, 64))
        with pytest.raises(ValueError, match="must lie inside the 128x128 first frame"):
            tracker.track(frames[0])
        tracker = PlanarTracker("translation", pyramid="gray")
        tracker.track(frames[0])
        with pytest.raises(ValueError, match="like the first frame"):
            tracker.track(frames[0, :, :64])
        with pytest.raises(ValueError, match="divide 8-bit"):
            tracker.track(frames[1] * 255)
        with pytest.raises(ValueError, match="chunk"):
            tracker.track_sequence(frames, chunk=0)


class TestParts:
    def test_config_checks(self):
        assert TrackingConfig().min_quality == 0.5
        for field, value, words in [
            ("keyframe_overlap", 0.0, "keyframe_overlap must be in"),
            ("min_quality", 2.0, "min_quality must be in"),
            ("keyframe_quality", 0.2, "keyframe_quality must be in"),
            ("iterations", -1, "iterations must be >= 0"),
            ("max_size", 8, "max_size must be >= 16"),
            ("motion_model", "jerk", "motion_model must be one of"),
            ("recovery_budget", 1.5, "recovery_budget must be an int"),
            ("prewarp", "yes", "prewarp must be None"),
        ]:
            with pytest.raises(ValueError, match=words):
                TrackingConfig(**{field: value})
        assert TrackingConfig(iterations=[5, 10]).iterations == (5, 10)

    def test_prediction(self):
        predictor = MatrixPredictor()
        step = torch.eye(3, dtype=torch.float64)
        step[0, 1] = 0.1
        predictor.accept(torch.eye(3, dtype=torch.float64))
        assert torch.equal(predictor.predict(), torch.eye(3, dtype=torch.float64))
        predictor.accept(step)
        torch.testing.assert_close(predictor.predict(), step @ step)
        predictor.miss()
        assert torch.equal(predictor.predict(), step)

    def test_region_geometry(self):
        assert check_region(None, (40, 50)) == (0, 0, 50, 40)
        points = region_points((10, 20, 5, 3), 2, torch.zeros(1))
        assert points.tolist() == [[10.0, 20.0], [14.0, 20.0], [10.0, 22.0], [14.0, 22.0]]
        half = torch.tensor([[[1.0, 0.0, 32.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        grid = region_points((0, 0, 64, 64), 8, half)
        assert float(inside_fraction(half, grid, (64, 64))) == pytest.approx(0.5)
        behind = -torch.eye(3)[None]  # maps every point behind the camera
        assert float(inside_fraction(behind, grid, (64, 64))) == 0.0


# -- the command ----------------------------------------------------------------------------------------------------
def _save(path: Path, image: torch.Tensor) -> str:
    array = (image.clamp(0, 1).permute(1, 2, 0).double().numpy() * 255.0).round().astype(np.uint8)
    Image.fromarray(array).save(path)
    return str(path)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> tuple[list[str], torch.Tensor]:
    folder = tmp_path_factory.mktemp("frames")
    truth = smooth_homographies(4, seed=1, step=1.0)
    frames = frames_of(truth)
    return [_save(folder / f"f{i}.png", frame) for i, frame in enumerate(frames)], truth


def test_track_writes_json_and_stabilised_frames(files, tmp_path, capsys):
    paths, truth = files
    out, document = tmp_path / "stable", tmp_path / "track.json"
    argv = ["track", *paths, "--pyramid", "gray", "--json", str(document), "--out-frames", str(out)]
    assert main(argv) == 0
    assert "frames: 4   tracked: 4   lost: 0" in capsys.readouterr().out
    report = json.loads(document.read_text())
    assert len(report["frames"]) == 4 and report["size"] == [SIZE, SIZE] and not report["interrupted"]
    first = report["frames"][0]
    assert set(first) >= {"file", "matrix", "converged", "quality", "status", "stabilised"}
    assert first["status"] == "keyframe" and first["file"] == paths[0]
    matrices = torch.tensor([frame["matrix"] for frame in report["frames"]])
    assert float(corner_error(matrices.float(), truth, SIZE, SIZE).max()) < 0.2
    stable = [load_image(frame["stabilised"]) for frame in report["frames"]]
    assert sorted(p.name for p in out.iterdir()) == [f"frame_{i:06d}.png" for i in range(4)]
    # Stabilised frames are the frames warped back by the true matrices (8-bit rounding aside), and move less.
    inner = (..., slice(16, -16), slice(16, -16))
    for index in (1, 3):
        frame = load_image(paths[index])
        by_truth = warp_to_template(frame, truth[index], (SIZE, SIZE))
        assert float((stable[index] - by_truth)[inner].abs().max()) < 0.03
        assert float((stable[index] - stable[0])[inner].abs().mean()) < float((frame - stable[0])[inner].abs().mean())
    # An output folder that holds files already is refused before any work.
    assert main(argv) == 2
    assert "not empty" in capsys.readouterr().err


def test_track_region_and_stdout(files, capsys):
    paths, _ = files
    assert (
        main(["track", *paths[:2], "--warp", "affine", "--pyramid", "gray", "--roi", "20,20,80,80", "--json", "-"]) == 0
    )
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["roi"] == [20, 20, 80, 80] and report["warp"] == "affine"
    assert "frames: 2" in captured.err


def test_track_writes_a_video(files, tmp_path, capsys):
    cv2 = pytest.importorskip("cv2")
    paths, _ = files
    video = tmp_path / "stable.avi"
    assert main(["track", *paths, "--pyramid", "gray", "--video", str(video)]) == 0
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    capture.release()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_track_interrupt_writes_what_was_done(files, tmp_path, monkeypatch, capsys):
    paths, _ = files
    calls = {"n": 0}
    original = PlanarTracker.track

    def track(self, frame):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, frame)

    monkeypatch.setattr(PlanarTracker, "track", track)
    document = tmp_path / "track.json"
    assert main(["track", *paths, "--pyramid", "gray", "--json", str(document)]) == 130
    assert "interrupted after 2 of 4 frames" in capsys.readouterr().err
    report = json.loads(document.read_text())
    assert len(report["frames"]) == 2 and report["interrupted"]


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--roi", "100,100,64,64"], "--roi 100,100,64,64: roi (100, 100, 64, 64) must lie inside"),
        (["--roi", "1,2,3"], "expected X,Y,W,H"),
        (["--fov", "60"], "--fov and --K only apply to --warp rotation"),
        (["--warp", "rotation"], "--warp rotation needs intrinsics"),
        (["--video", "out.gif"], "unknown video extension '.gif'"),
        (["--min-quality", "2"], "must be in [-1, 1]"),
        (["--min-quality", "high"], "expected a number in [-1, 1], got 'high'"),
        (["--keyframe-overlap", "0"], "must be in (0, 1], got 0"),
        (["--roi=-1,0,64,64"], "expected X,Y,W,H (4 ints >= 0"),
        (["--json", "SELF"], "refusing to overwrite an input"),
        (["--json", "missing/dir/x.json"], "does not exist"),
    ],
)
def test_bad_arguments_are_one_line_errors(files, tmp_path, monkeypatch, capsys, extra, words):
    paths, _ = files
    monkeypatch.chdir(tmp_path)
    extra = [paths[0] if item == "SELF" else item for item in extra]
    argv = ["track", *paths, "--pyramid", "gray", *extra]
    if "--json" not in extra and "--video" not in extra:
        argv += ["--json", "t.json"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kornia-lk: error: ") and words in err[0], err
    assert not (tmp_path / "t.json").exists()


def test_track_refuses_frames_of_different_sizes_and_nothing_to_write(files, tmp_path, capsys):
    paths, _ = files
    small = _save(tmp_path / "small.png", torch.rand(3, 32, 48))
    assert main(["track", paths[0], small, "--json", str(tmp_path / "t.json")]) == 2
    assert "all frames must have the same size" in capsys.readouterr().err
    assert main(["track", *paths]) == 2
    assert "nothing to write" in capsys.readouterr().err
