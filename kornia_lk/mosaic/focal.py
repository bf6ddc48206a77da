"""The field of view of an uncalibrated rotation sequence, estimated by tracking it at candidate fields of view.

The rotation warp ``K R K^-1`` fits frames of a camera turning in place only with the right ``K``: with a wrong
focal length a pan no longer maps straight lines and distances the way the frames show, the aligned frames disagree
away from the image centre and the tracker's quality (the gradient correlation after the warp) drops, or frames
are lost. :func:`estimate_fov` tracks the first frames once per candidate field of view, then at ``refine`` degrees
either side of the best so far, and keeps the candidate with the highest :attr:`FovTrial.score` (the sum of the
tracked frames' qualities, the first frame counting 1). A field of view is an angle: it does not depend on the
image scale, so it can be estimated on downscaled frames.

It needs rotation: frames that differ by a few degrees look alike at any field of view (a small pan is nearly a
translation), and the estimate is as good as the sequence's extent (measured on ``docs/mosaic.md``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from torch import Tensor, nn
from tqdm.auto import tqdm

from kornia_lk.mosaic.config import TrackerConfig
from kornia_lk.mosaic.tracked import TrackedFrame
from kornia_lk.mosaic.tracker import RotationTracker

__all__ = ["FOV_CANDIDATES", "FOV_MAX_FRAMES", "FOV_REFINE", "FovEstimate", "FovTrial", "estimate_fov", "track_at_fov"]

#: Horizontal fields of view (degrees) tracked first by :func:`estimate_fov`: phone main cameras to wide angles.
FOV_CANDIDATES = (30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)

#: Steps (degrees) of the refinement around the best candidate: each tries the best so far plus and minus the step.
FOV_REFINE = (5.0, 2.5)

#: Frames :func:`estimate_fov` tracks by default (the first ones): its cost is bounded whatever the sequence.
FOV_MAX_FRAMES = 12


@dataclass
class FovTrial:
    """One tracking run at one field of view.

    Attributes:
        fov: horizontal field of view, degrees.
        frames: the :class:`~kornia_lk.mosaic.TrackedFrame` of each frame.
        tracker: the tracker of the run (its map and ``K``).
        seconds: wall time of the run.
    """

    fov: float
    frames: list[TrackedFrame]
    tracker: RotationTracker
    seconds: float

    @property
    def tracked(self) -> int:
        """Frames tracked (the first included)."""
        return sum(frame.tracked for frame in self.frames)

    @property
    def quality(self) -> float:
        """Mean quality of the tracked frames after the first (0 when none)."""
        scores = [frame.quality for frame in self.frames[1:] if frame.tracked]
        return sum(scores) / len(scores) if scores else 0.0

    @property
    def score(self) -> float:
        """Tracked frames weighted by their quality (the first counts 1): a wrong field of view may still track
        frames, but poorly registered ones."""
        return sum(frame.quality if index else 1.0 for index, frame in enumerate(self.frames) if frame.tracked)


@dataclass
class FovEstimate:
    """What :func:`estimate_fov` found.

    Attributes:
        fov: the estimated horizontal field of view, degrees (of the frames, or across a ``canvas``'s width).
        trials: every :class:`FovTrial`, best score first.
        frames: frames tracked per trial.
    """

    fov: float
    trials: list[FovTrial] = field(default_factory=list)
    frames: int = 0

    @property
    def best(self) -> FovTrial:
        """The trial of the highest score."""
        return self.trials[0]


def track_at_fov(
    frames: Sequence[Tensor],
    fov: float,
    pyramid: str | nn.Module | Callable = "rgb",
    config: TrackerConfig | None = None,
    **tracker_options: Any,
) -> FovTrial:
    """Track ``frames`` with a fresh :class:`~kornia_lk.mosaic.RotationTracker` at horizontal field of view
    ``fov`` degrees (``config`` with its ``fov`` replaced; ``tracker_options`` are the tracker's keyword arguments,
    e.g. ``canvas``, ``device``, or :class:`~kornia_lk.mosaic.TrackerConfig` fields such as ``search=False``)."""
    config = (config or TrackerConfig()).with_overrides(fov=float(fov))
    overrides = {
        name: tracker_options.pop(name) for name in list(tracker_options) if name in TrackerConfig.field_names()
    }
    config = config.with_overrides(**overrides) if overrides else config
    tracker = RotationTracker(pyramid=pyramid, config=config, **tracker_options)
    start = time.perf_counter()
    results = tracker.track_sequence(frames, progress=False)
    return FovTrial(float(fov), results, tracker, time.perf_counter() - start)


def estimate_fov(
    frames: Sequence[Tensor] | Tensor,
    pyramid: str | nn.Module | Callable = "rgb",
    candidates: Sequence[float] = FOV_CANDIDATES,
    *,
    refine: Sequence[float] = FOV_REFINE,
    config: TrackerConfig | None = None,
    max_frames: int | None = FOV_MAX_FRAMES,
    search: bool = False,
    progress: bool = True,
    **tracker_options: Any,
) -> FovEstimate:
    """Estimate the horizontal field of view of a rotation sequence (see the module docstring).

    Costs ``len(candidates) + 2 * len(refine)`` trackings of ``max_frames`` frames at most. On
    ``KeyboardInterrupt`` the progress bar is closed and the exception propagates.

    Args:
        frames: ``(T, 3, H, W)`` frames, or ``T`` frames ``(1, 3, H, W)`` / ``(3, H, W)`` in order (of different
            sizes with a ``canvas`` in ``tracker_options``).
        pyramid: the tracker's pyramid (a module is shared by every trial).
        candidates: fields of view tried first, degrees in ``(0, 180)``.
        refine: steps (degrees, ``> 0``) tried in turn either side of the best field of view so far; ``()`` for
            none.
        config: the tracker's settings (its ``fov`` is replaced; ``None``: the defaults).
        max_frames: track only the first ``max_frames`` frames (``None``: all).
        search: run the tracker's global search for lost frames in the trials (``config.search``); off by default:
            at a wrong field of view most frames are lost and the search would cost far more than the tracking
            (minutes per candidate on 12 frames of 256x171), and a lost frame simply counts 0.
        progress: show a ``tqdm`` bar over the trials (the best so far in its postfix).
        **tracker_options: keyword arguments of :class:`~kornia_lk.mosaic.RotationTracker` (``canvas``,
            ``device``, ``dtype``, ``pyramid_options``, ``channels``); not ``K``.

    Returns:
        :class:`FovEstimate` (``fov``, every trial best first).

    Raises:
        ValueError: no frame, a candidate or a step out of range, ``max_frames < 1``, or ``K`` given.

    Example:
        >>> import torch
        >>> from kornia_lk.mosaic import pan_tilt_rotation, render_rotation_sequence
        >>> from kornia_lk.warps import intrinsics_from_fov
        >>> source = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 128, 128), 5, 1, 2)
        >>> K = intrinsics_from_fov(50.0, 48, 48)
        >>> rotations = pan_tilt_rotation(torch.linspace(0.0, 0.3, 4))
        >>> frames, _ = render_rotation_sequence(source, K, K, rotations, (48, 48))
        >>> estimate = estimate_fov(frames, candidates=(40.0, 50.0), refine=(), progress=False)
        >>> len(estimate.trials), estimate.frames
        (2, 4)
    """
    if "K" in tracker_options:
        raise ValueError("estimate_fov estimates the intrinsics: pass no K")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be >= 1 or None, got {max_frames}")
    fovs = [float(fov) for fov in candidates]
    steps = [float(step) for step in refine]
    if not fovs or any(not 0.0 < fov < 180.0 for fov in fovs):
        raise ValueError(f"candidates must be fields of view in (0, 180) degrees, at least one, got {tuple(fovs)}")
    if any(not step > 0.0 for step in steps):
        raise ValueError(f"refine steps must be > 0 degrees, got {tuple(steps)}")
    frames = list(frames)[:max_frames] if max_frames is not None else list(frames)
    if not frames:
        raise ValueError("frames must hold at least one frame")
    trials: list[FovTrial] = []
    bar = tqdm(total=len(fovs) + 2 * len(steps), disable=not progress, desc="field of view", unit="fov")

    def run(fov: float) -> None:
        if 0.0 < fov < 180.0 and all(abs(trial.fov - fov) > 1e-9 for trial in trials):
            trials.append(track_at_fov(frames, fov, pyramid, config, search=search, **tracker_options))
            best = max(trials, key=lambda trial: trial.score)
            bar.set_postfix(fov=f"{fov:g}", best=f"{best.fov:g}", refresh=False)
        bar.update()

    try:
        for fov in fovs:
            run(fov)
        for step in steps:
            centre = max(trials, key=lambda trial: trial.score).fov
            run(centre - step)
            run(centre + step)
    finally:
        bar.close()
    trials.sort(key=lambda trial: trial.score, reverse=True)
    return FovEstimate(trials[0].fov, trials, len(frames))
