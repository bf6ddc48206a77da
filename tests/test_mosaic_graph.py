"""Joint refinement of keyframe rotations: the Levenberg-Marquardt solve on SO(3) against closed forms and finite
differences, and the keyframe pairs of a tracked two-row sequence closing its loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import bundled_image

from kornia_lk.mosaic import RotationTracker, TrackerConfig, pan_tilt_rotation, render_rotation_sequence
from kornia_lk.mosaic.consistency import keyframe_pairs, refine_map
from kornia_lk.mosaic.graph import edge_jacobians, edge_residuals, log_rotation, refine_rotations
from kornia_lk.warps import intrinsics_from_fov
from kornia_lk.warps.so3 import rotation_matrix

SIZE = (120, 160)
FOV = 60.0
SCENE = "graf1.jpg"
TOLERANCE = 0.2  # degrees


def angle_degrees(a: torch.Tensor, b: torch.Tensor) -> float:
    relative = a.double().transpose(-1, -2) @ b.double()
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(relative.trace()) - 1.0) / 2.0))))


def relative(rotations: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    return rotations[edges[:, 0]].transpose(-1, -2) @ rotations[edges[:, 1]]


def random_rotations(count: int, scale: float, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return rotation_matrix(scale * torch.randn(count, 3, generator=generator, dtype=torch.float64))


# -- the solver ----------------------------------------------------------------------------------------------------
def test_exact_measurements_recover_the_truth() -> None:
    truth = random_rotations(6, 0.5, 0)
    truth[0] = torch.eye(3, dtype=torch.float64)
    edges = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [0, 3], [1, 4], [2, 5]])
    start = truth @ random_rotations(6, 0.05, 1)
    start[0] = truth[0]
    result = refine_rotations(start, edges, relative(truth, edges))
    assert float((result.rotations - truth).abs().max()) < 1e-6
    assert float(result.residuals_after.max()) < 1e-8 < float(result.residuals_before.max())
    assert torch.equal(result.rotations[0], truth[0])  # the first is fixed


def test_a_loop_spreads_its_error_as_least_squares_does() -> None:
    """Rotations about one axis commute: the solve is linear least squares on the angles, solved by numpy."""
    count, error = 5, 0.05
    angles = np.array([0.0, 0.3, 0.5, 0.9, 1.2])
    edges = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 4], [0, 4]])
    measured_angles = angles[edges[:, 1]] - angles[edges[:, 0]]
    measured_angles[-1] += error  # the loop's closing edge disagrees with the chain
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)

    def about_y(values) -> torch.Tensor:
        return rotation_matrix(torch.as_tensor(values, dtype=torch.float64)[:, None] * axis)

    result = refine_rotations(about_y(angles), edges, about_y(measured_angles))
    design = np.zeros((len(edges), count - 1))  # unknowns: angles 1..4, angle 0 fixed at 0
    for row, (i, j) in enumerate(edges.tolist()):
        if j > 0:
            design[row, j - 1] += 1.0
        if i > 0:
            design[row, i - 1] -= 1.0
    solution = np.linalg.lstsq(design, measured_angles, rcond=None)[0]
    refined = log_rotation(result.rotations)[:, 1].numpy()
    assert np.allclose(refined[1:], solution, atol=1e-9)
    assert torch.allclose(result.residuals_after, torch.full((5,), error / 5, dtype=torch.float64), atol=1e-9)
    assert float(result.residuals_before.max()) == pytest.approx(error, abs=1e-9)


def test_jacobians_match_finite_differences() -> None:
    rotations = random_rotations(4, 0.6, 2)
    edges = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 0], [0, 2]])
    measured = relative(rotations, edges) @ random_rotations(5, 0.3, 3)  # residuals of about 0.5 rad
    residuals = edge_residuals(rotations, edges, measured)
    assert float(residuals.norm(dim=-1).min()) > 0.1
    J_i, J_j = edge_jacobians(rotations, edges, residuals)
    step = 1e-6
    for node in range(4):
        for axis in range(3):
            delta = torch.zeros(4, 3, dtype=torch.float64)
            delta[node, axis] = step
            plus = edge_residuals(rotations @ rotation_matrix(delta), edges, measured)
            minus = edge_residuals(rotations @ rotation_matrix(-delta), edges, measured)
            numeric = (plus - minus) / (2 * step)  # (E, 3)
            analytic = torch.zeros_like(numeric)
            analytic += (edges[:, 0] == node)[:, None] * J_i[..., axis]
            analytic += (edges[:, 1] == node)[:, None] * J_j[..., axis]
            assert torch.allclose(numeric, analytic, atol=1e-7), (node, axis)


def test_residuals_gradcheck() -> None:
    rotations = random_rotations(3, 0.4, 4)
    edges = torch.tensor([[0, 1], [1, 2]])
    measured = relative(rotations, edges) @ random_rotations(2, 0.2, 5)
    delta = torch.zeros(3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda d: edge_residuals(rotations @ rotation_matrix(d + 0.01), edges, measured), (delta,)
    )


def test_huber_weights_keep_an_outlier_out() -> None:
    truth = random_rotations(5, 0.3, 6)
    edges = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 4], [0, 2], [1, 3], [2, 4], [0, 4]])
    measured = relative(truth, edges)
    measured[-1] = measured[-1] @ rotation_matrix(torch.tensor([0.0, math.radians(20.0), 0.0], dtype=torch.float64))
    plain = refine_rotations(truth, edges, measured)
    robust = refine_rotations(truth, edges, measured, huber=math.radians(1.0))
    plain_error = max(angle_degrees(a, b) for a, b in zip(plain.rotations, truth, strict=True))
    robust_error = max(angle_degrees(a, b) for a, b in zip(robust.rotations, truth, strict=True))
    assert robust_error < plain_error / 3
    assert float(robust.weights[-1]) < 0.1 and float(robust.weights[:-1].min()) > 0.5


@pytest.mark.parametrize(
    "bad",
    [
        dict(edges=torch.tensor([[0, 0]])),
        dict(edges=torch.tensor([[0, 5]])),
        dict(edges=torch.tensor([[0.0, 1.0]])),
        dict(fixed=3),
        dict(huber=0.0),
        dict(weights=-torch.ones(1)),
    ],
)
def test_refine_rotations_refuses_bad_input(bad) -> None:
    arguments = dict(edges=torch.tensor([[0, 1]]), fixed=0, huber=None, weights=None)
    arguments.update(bad)
    with pytest.raises(ValueError, match=next(iter(bad))):
        refine_rotations(torch.eye(3).expand(2, 3, 3), measured=torch.eye(3)[None], **arguments)


@pytest.mark.parametrize("bad", [dict(refine=1), dict(refine_overlap=0.0), dict(refine_overlap=1.5)])
def test_config_refuses_bad_refine_settings(bad) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        TrackerConfig(**bad)


# -- a tracked sequence with a second row --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def two_rows():
    """18 views: a row panning right at tilt 0, a second row panning back at tilt 15 degrees."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pans = list(range(-20, 21, 5))
    pans, tilts = pans + pans[::-1], [0.0] * 9 + [15.0] * 9
    rotations = pan_tilt_rotation(
        torch.deg2rad(torch.tensor(pans, dtype=torch.float32)), torch.deg2rad(torch.tensor(tilts))
    )
    source = bundled_image(SCENE)
    K = intrinsics_from_fov(FOV, *SIZE)
    frames, _ = render_rotation_sequence(source, intrinsics_from_fov(130.0, *source.shape[-2:]), K, rotations, SIZE)
    truth = rotations[0].transpose(-1, -2) @ rotations  # world: the first frame
    yield frames, truth, K
    torch.set_num_threads(threads)


def tracked(frames: torch.Tensor, K: torch.Tensor, **settings) -> RotationTracker:
    tracker = RotationTracker(K, "gray", **settings)
    for frame in frames:
        tracker.track(frame)
    return tracker


def test_second_row_is_aligned_to_the_first_and_stays_registered(two_rows) -> None:
    frames, truth, K = two_rows
    tracker = tracked(frames, K)
    refinement = refine_map(tracker)
    assert refinement is not None
    record = refinement.record()
    assert record["loop_edges"] >= 3  # second-row keyframes aligned to first-row keyframes besides their parents
    second_row = {k for k, keyframe in enumerate(tracker.keyframes) if keyframe.frame_index >= 9}
    first_row = set(range(len(tracker.keyframes))) - second_row
    loop = refinement.aligned & ~refinement.parent
    assert any(
        i in first_row and j in second_row
        for (i, j), is_loop in zip(refinement.edges.tolist(), loop, strict=True)
        if is_loop
    )
    assert record["mean_edge_degrees_after"] <= record["mean_edge_degrees_before"] + 1e-9
    errors = [angle_degrees(frame.rotation, truth[i]) for i, frame in enumerate(tracker.history)]
    assert max(errors) < TOLERANCE, errors
    assert torch.equal(tracker.keyframe_rotations, refinement.rotations_after)


def test_a_drifted_map_is_pulled_back_by_its_loop_edges(two_rows) -> None:
    """Keyframes rotated off by a drift growing along the chain (as a biased tracker would leave them, every frame
    with its keyframe) come back within 0.2 degree of the truth."""
    frames, truth, K = two_rows
    tracker = tracked(frames, K)
    count = len(tracker.keyframes)
    drift = pan_tilt_rotation(torch.zeros(count), torch.deg2rad(torch.linspace(0.0, 2.0, count)))  # world tilt
    by_frame = {keyframe.frame_index: k for k, keyframe in enumerate(tracker.keyframes)}
    tracker.map.set_rotations(drift @ tracker.keyframe_rotations)
    for n, frame in enumerate(tracker.history):
        k = by_frame.get(frame.index, frame.keyframe_index)
        tracker.history[n] = dataclasses.replace(frame, rotation=drift[k] @ frame.rotation)
    before = max(angle_degrees(frame.rotation, truth[i]) for i, frame in enumerate(tracker.history))
    record = refine_map(tracker).record()
    after = [angle_degrees(frame.rotation, truth[i]) for i, frame in enumerate(tracker.history)]
    assert before > 1.5
    assert max(after) < TOLERANCE, after
    assert record["mean_edge_degrees_before"] > 0.3 > 0.05 > record["mean_edge_degrees_after"]


def test_refine_off_changes_nothing(two_rows) -> None:
    frames, _, K = two_rows
    tracker = tracked(frames[:6], K, refine=False)
    poses = tracker.rotations.clone()
    assert refine_map(tracker) is None
    assert torch.equal(tracker.rotations, poses)
    pairs = keyframe_pairs(tracker.map, 0.3, {1: 0})
    assert (0, 1) in pairs and all(i < j for i, j in pairs)
