"""Planar tracking through a sequence with any warp, against keyframes, with loss detection.

The tracker's settings are :class:`~kornia_lk.tracking.config.TrackingConfig`; it keeps its keyframes, predicts
matrices and judges alignments with :mod:`~kornia_lk.tracking.keyframes`, handles the region of interest with
:mod:`~kornia_lk.tracking.region`, scores alignments with :mod:`kornia_lk.quality` and reports each frame as a
:class:`~kornia_lk.tracking.result.FrameTrack`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from itertools import islice
from typing import Any

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from kornia_lk.geometry import apply_matrix
from kornia_lk.lk import LucasKanade
from kornia_lk.mosaic.checks import check_sequence_frame
from kornia_lk.mosaic.features import tracker_pyramid
from kornia_lk.pyramids import PyramidLevel, ResizedPyramid
from kornia_lk.quality import quality_level, warped_gradient_ncc
from kornia_lk.tracking.config import TRACKING_WARPS, TrackingConfig
from kornia_lk.tracking.keyframes import Attempts, MatrixPredictor, PlaneKeyframe
from kornia_lk.tracking.prewarped import align_prewarped, prewarps_by_default
from kornia_lk.tracking.region import (
    Region,
    check_region,
    inside_fraction,
    mask_levels_outside,
    region_points,
    region_weights,
)
from kornia_lk.tracking.result import KEYFRAME, LOST, RELOCALISED, TRACKED, FrameTrack, Track
from kornia_lk.warps import make_warp, resolve_warp

__all__ = ["SAME_START_PIXELS", "PlanarTracker"]

#: Two starts to one keyframe whose region corners lie within this many frame pixels of each other are one start.
SAME_START_PIXELS = 1.0

#: Keyframes whose predicted overlap is within this of the largest count as tied; the newest of them is aligned to.
OVERLAP_TIE = 0.05


class PlanarTracker:
    """Track a plane (or the whole frame) through a sequence: per frame the matrix from first-frame pixels to it.

    Conventions: ``FrameTrack.matrix`` maps pixels of the first frame (the template) to pixels of the frame,
    ``x_t ~ M x_0``, pixel centres at integers (as ``AlignmentResult.matrix``); the first
    frame with texture is the template, with the identity. Frames are aligned with
    :meth:`~kornia_lk.lk.LucasKanade.align_levels`, keyframe as template (prepared once) and frame as reference.
    The settings named below are fields of :class:`~kornia_lk.tracking.TrackingConfig`.

    For every frame:

    1. Its pyramid and its quality level (gray, at most 320 px: :func:`~kornia_lk.quality.quality_level`) are
       computed once. A frame that is not finite or whose gray standard deviation is below ``min_texture`` is lost
       without alignment.
    2. Its matrix is predicted (``motion_model``), and it is aligned to the keyframe whose region the prediction
       sees most (the newest of those within ``OVERLAP_TIE``), from the prediction: the keyframe -> frame start is
       ``M_pred K_j^-1`` with ``K_j`` the keyframe's matrix, and the result ``A`` composes to ``M = A K_j``.
    3. An alignment is accepted when it ended well, at least ``min_view_overlap`` of the keyframe's region lands
       in the frame and its quality (gradient NCC of the keyframe's region and the warped frame) is at least
       ``min_quality``; it is *strong* when its quality is at least ``keyframe_quality`` too.
    4. Recovery: if the first alignment is not strong, at most ``recovery_budget`` more are run, batched per
       keyframe: that keyframe from the last tracked matrix and from its own (the motion stopped or jumped back),
       the first keyframe from the last tracked matrix and from the identity, then the other keyframes from their
       own, newest first (starts within ``SAME_START_PIXELS`` of one already run are skipped), stopping after
       the first batch holding a strong alignment. The accepted attempt of highest quality wins. If none is
       accepted the frame is **lost**: it keeps the last tracked matrix, nothing of the state changes, and the
       next frames are tried from the last tracked matrix against the keyframes (its keyframe first). The first
       frame tracked after a loss is **relocalised**.
    5. Keyframes: a tracked frame that sees less than ``keyframe_overlap`` of its keyframe's region, or a strong
       one scoring below ``refresh_ratio`` times the best score against its keyframe (the appearance drifted),
       becomes a keyframe. With ``anchor_keyframes`` it is first aligned directly to the first keyframe from its
       composed matrix, and that matrix is kept when the alignment is strong (the drift through intermediate
       keyframes is dropped).

    With a region of interest ``roi = (x, y, w, h)`` (first-frame pixels), keyframes align on the region only: its
    outline, carried into each keyframe by the keyframe's matrix, masks the keyframe's levels (NaN outside, which
    the solver ignores) and its quality; overlaps are those of the region. The matrices still map the whole first
    frame.

    Args:
        warp: ``"translation"``, ``"affine"``, ``"homography"`` or ``"rotation"`` (``x_t ~ K R K^-1 x_0``; needs
            ``K`` or ``fov``).
        pyramid: ``"rgb"``, ``"gray"``, ``"vgg16"``, ``"sift"`` or a module mapping ``(B, 3, H, W)`` images to
            levels (:func:`~kornia_lk.mosaic.features.tracker_pyramid`: put in eval mode, CNN borders cropped).
        config: the settings; ``None`` for the defaults.
        roi: region of interest ``(x, y, w, h)`` of the first frame, ints, at least 8x8; ``None``: the whole frame.
        K: ``(3, 3)`` intrinsics in the frames' pixels, for ``warp="rotation"``.
        fov: horizontal field of view in degrees, for ``warp="rotation"`` without ``K``.
        device: device of the state; ``None`` for the first frame's.
        dtype: floating dtype of the computations; ``None`` for the first frame's.
        pyramid_options: constructor arguments of a named pyramid.
        **overrides: :class:`~kornia_lk.tracking.TrackingConfig` fields replacing those of ``config``.

    Attributes:
        history: :class:`FrameTrack` of every frame since the last :meth:`reset`.
        keyframes: the :class:`~kornia_lk.tracking.keyframes.PlaneKeyframe` list.
        size: ``(H, W)`` of the frames (set by the first frame); roi: the region in use (set then too).

    Example:
        >>> image = torch.nn.functional.avg_pool2d(torch.rand(1, 3, 64, 64), 5, 1, 2)
        >>> tracker = PlanarTracker("translation", pyramid="gray")
        >>> first, second = tracker.track(image), tracker.track(torch.roll(image, 1, dims=-1))
        >>> first.status, second.status, round(float(second.matrix[0, 2]), 1)
        ('keyframe', 'tracked', 1.0)
    """

    def __init__(
        self,
        warp: str = "homography",
        pyramid: str | nn.Module | Callable = "rgb",
        config: TrackingConfig | None = None,
        *,
        roi: Sequence[int] | None = None,
        K: Tensor | None = None,
        fov: float | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        pyramid_options: dict | None = None,
        **overrides: Any,
    ) -> None:
        if config is None:
            config = TrackingConfig()
        elif not isinstance(config, TrackingConfig):
            raise TypeError(f"config must be a TrackingConfig, got {type(config).__name__}")
        self.config = config.with_overrides(**overrides) if overrides else config
        if warp not in TRACKING_WARPS:
            raise ValueError(f"warp must be one of {TRACKING_WARPS}, got {warp!r}")
        resolve_warp(warp, 64, 64, K=K, fov=fov)  # checks K / fov against the warp now
        self.warp_name, self._K, self._fov = warp, K, fov
        self._roi_given = roi if roi is None else check_region(roi, (1 << 30, 1 << 30))
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating-point dtype, got {dtype}")
        self.pyramid, aligned, self.border_crop = tracker_pyramid(pyramid, pyramid_options, self.config.border_crop)
        self._aligned = aligned if self.config.max_size is None else ResizedPyramid(aligned, self.config.max_size)
        self.prewarp = self.config.prewarp if self.config.prewarp is not None else prewarps_by_default(warp, aligned)
        self._make_lk(make_warp(warp, torch.eye(3) if warp == "rotation" else None))  # checks the LK options now
        self._device = torch.device(device) if device is not None else None
        self._dtype = dtype
        self.reset()

    # -- state ----------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the keyframes, the history and the motion (the settings stay)."""
        self.size: tuple[int, int] | None = None
        self.roi: Region | None = None
        self.device, self.dtype = self._device, self._dtype
        self.lk: LucasKanade | None = None
        self.keyframes: list[PlaneKeyframe] = []
        self.history: list[FrameTrack] = []
        self._motion = MatrixPredictor(self.config.motion_model)

    @property
    def matrices(self) -> Tensor:
        """``(T, 3, 3)`` first-frame -> frame matrices of every frame so far (lost frames hold the last tracked)."""
        if not self.history:
            raise ValueError("no frame tracked yet")
        return torch.stack([frame.matrix for frame in self.history])

    def _make_lk(self, warp: Any) -> LucasKanade:
        config = self.config
        lk = LucasKanade(
            warp, pyramid=self._aligned, iterations=config.iterations, tol=config.tol, detach=True, **config.lk_options
        )
        return lk.eval()

    def _setup(self, frame: Tensor) -> None:
        self.device = self.device or frame.device
        self.dtype = self.dtype or frame.dtype
        height, width = (int(side) for side in frame.shape[-2:])
        self.size = (height, width)
        self.roi = check_region(self._roi_given, self.size)
        self.lk = self._make_lk(resolve_warp(self.warp_name, height, width, K=self._K, fov=self._fov))
        if isinstance(self.pyramid, nn.Module):
            self.pyramid.to(self.device)

    def _check_frame(self, frame: Tensor) -> Tensor:
        return check_sequence_frame(frame, self.size, self._setup).to(self.device, self.dtype)

    # -- tracking -------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def track(self, frame: Tensor) -> FrameTrack:
        """Track one ``(1, 3, H, W)`` or ``(3, H, W)`` RGB frame (float, values in [0, 1], the first frame's size).

        Returns:
            its :class:`FrameTrack`, also appended to :attr:`history`.

        Raises:
            ValueError: the frame breaks those rules (the message names the rule).
        """
        return self._track_batch([frame])[0]

    def _track_batch(self, frames: list[Tensor]) -> list[FrameTrack]:
        """Track frames in order, their pyramids computed in one batch."""
        checked = [self._check_frame(frame) for frame in frames]
        assert self.lk is not None
        stack = torch.cat(checked)
        levels = self.lk.levels(stack)
        scores = quality_level(stack)
        tracked = []
        for i, frame in enumerate(checked):
            own = [level.with_features(level.features[i : i + 1]) for level in levels]
            tracked.append(self._track(frame, own, scores.with_features(scores.features[i : i + 1])))
        return tracked

    def _track(self, frame: Tensor, levels: list[PyramidLevel], score: PyramidLevel) -> FrameTrack:
        index = len(self.history)
        if not bool(torch.isfinite(frame).all()) or float(frame.mean(1).std()) < self.config.min_texture:
            return self._record_lost(index)
        if not self.keyframes:
            return self._start(frame, levels, score, index)
        prediction = self._motion.predict()
        assert prediction is not None
        candidates = self._candidates(prediction)
        attempts = self._align(levels, score, *candidates[0], frame)
        if not bool(attempts.strong[0]):
            for keyframe, inits in self._batches(candidates[1 : 1 + self.config.recovery_budget]):
                attempts = attempts + self._align(levels, score, keyframe, inits, frame)
                if bool(attempts.strong.any()):
                    break
        k = attempts.best()
        if not bool(attempts.accepted[k]):
            return self._record_lost(index, attempts, k)
        return self._accept(frame, levels, score, index, attempts, k)

    def _accept(
        self, frame: Tensor, levels: list[PyramidLevel], score: PyramidLevel, index: int, attempts: Attempts, k: int
    ) -> FrameTrack:
        config = self.config
        j = attempts.keyframes[k]
        aligned_to = self.keyframes[j]
        matrix, quality, overlap = attempts.matrices[k], float(attempts.quality[k]), float(attempts.overlap[k])
        converged, cost, count = bool(attempts.converged[k]), float(attempts.cost[k]), len(attempts)
        aligned_to.best_quality = max(aligned_to.best_quality, quality)
        faded = config.refresh_ratio is not None and quality < config.refresh_ratio * aligned_to.best_quality
        is_keyframe = overlap < config.keyframe_overlap or (faded and bool(attempts.strong[k]))
        anchored = False
        if is_keyframe and config.anchor_keyframes and j != 0:
            anchor = self._align(levels, score, 0, [matrix], frame)
            count += 1
            if bool(anchor.strong[0]) and float(anchor.quality[0]) > self._score(0, score, matrix):
                anchored, j = True, 0
                matrix, quality, overlap = anchor.matrices[0], float(anchor.quality[0]), float(anchor.overlap[0])
                converged, cost = bool(anchor.converged[0]), float(anchor.cost[0])
        if is_keyframe:
            self.keyframes.append(self._keyframe(frame, levels, score, matrix, index))
        relocalised = bool(self.history) and not self.history[-1].tracked
        self._motion.accept(matrix)
        status = RELOCALISED if relocalised else KEYFRAME if is_keyframe else TRACKED
        return self._record(
            FrameTrack(
                index, matrix.clone(), status, converged, quality, is_keyframe, j, overlap, count, cost, anchored
            )
        )

    def _start(self, frame: Tensor, levels: list[PyramidLevel], score: PyramidLevel, index: int) -> FrameTrack:
        """The first textured frame is keyframe 0, the template, with the identity."""
        matrix = torch.eye(3, device=self.device, dtype=torch.float64)
        self.keyframes.append(self._keyframe(frame, levels, score, matrix, index))
        self._motion.accept(matrix)
        return self._record(FrameTrack(index, matrix.clone(), KEYFRAME, True, 1.0, True, -1, 1.0, 0, 0.0))

    def _keyframe(
        self, frame: Tensor, levels: list[PyramidLevel], score: PyramidLevel, matrix: Tensor, index: int
    ) -> PlaneKeyframe:
        """A keyframe of the frame at ``matrix``: its region masks its levels and quality level."""
        assert self.lk is not None and self.roi is not None and self.size is not None
        height, width = self.size
        if self.roi == (0, 0, width, height):  # the whole frame: the keyframe's whole image is the template
            mask = None
            points = region_points(self.roi, self.config.overlap_grid, matrix)
        else:
            levels = mask_levels_outside(levels, matrix, self.roi)
            mask = region_weights(score, matrix, self.roi)
            points = apply_matrix(matrix, region_points(self.roi, self.config.overlap_grid, matrix))
            inside = (points[:, 0] >= -0.5) & (points[:, 0] <= width - 0.5)
            points = points[inside & (points[:, 1] >= -0.5) & (points[:, 1] <= height - 0.5)]
        prepared = self.lk.prepare(levels) if self.config.cache_templates else None
        return PlaneKeyframe(index, frame, matrix, levels, score, mask, points, prepared)

    def _current(self, prediction: Tensor) -> int:
        """The keyframe whose region the predicted view sees most (the newest of those within ``OVERLAP_TIE``)."""
        assert self.size is not None
        relative = torch.stack([prediction @ torch.linalg.inv(kf.matrix) for kf in self.keyframes])
        overlaps = torch.stack(
            [inside_fraction(relative[j : j + 1], kf.points, self.size)[0] for j, kf in enumerate(self.keyframes)]
        )
        best = float(overlaps.max())
        return max(j for j in range(len(self.keyframes)) if float(overlaps[j]) >= best - OVERLAP_TIE)

    def _candidates(self, prediction: Tensor) -> list[tuple[int, list[Tensor]]]:
        """``(keyframe, [start])`` pairs, the first from the prediction, the rest in recovery order, repeats out."""
        last = self._motion.last
        assert last is not None and self.roi is not None
        current = self._current(prediction)
        pairs = [(current, prediction), (current, last), (current, self.keyframes[current].matrix), (0, last)]
        pairs += [(0, self.keyframes[0].matrix)]
        pairs += [(j, self.keyframes[j].matrix) for j in reversed(range(1, len(self.keyframes))) if j != current]
        corners = region_points(self.roi, 2, prediction)
        kept: list[tuple[int, Tensor]] = []
        for j, start in pairs:
            mapped = apply_matrix(start, corners)
            if not any(i == j and _shift(apply_matrix(m, corners), mapped) < SAME_START_PIXELS for i, m in kept):
                kept.append((j, start))
        return [(j, [start]) for j, start in kept]

    @staticmethod
    def _batches(candidates: list[tuple[int, list[Tensor]]]) -> list[tuple[int, list[Tensor]]]:
        """Consecutive candidates to one keyframe joined into one batch of starts."""
        batches: list[tuple[int, list[Tensor]]] = []
        for j, starts in candidates:
            if batches and batches[-1][0] == j:
                batches[-1][1].extend(starts)
            else:
                batches.append((j, list(starts)))
        return batches

    def _align(
        self, levels: list[PyramidLevel], score: PyramidLevel, j: int, starts: list[Tensor], frame: Tensor
    ) -> Attempts:
        """Align the frame to keyframe ``j`` from first-frame -> frame ``starts``, as one batch (pre-warped where
        the ``prewarp`` setting says so: the frame's pyramid is then computed again per start)."""
        assert self.lk is not None and self.size is not None
        keyframe = self.keyframes[j]
        back = torch.linalg.inv(keyframe.matrix)
        init = torch.stack([start @ back for start in starts]).to(self.dtype)
        if self.prewarp:
            result = align_prewarped(self.lk, keyframe.template, frame, init, self.size)
        else:
            result = self.lk.align_levels(keyframe.template, levels, init)
        quality, _ = warped_gradient_ncc(keyframe.score_level, score, result.matrix, mask=keyframe.score_mask)
        overlap = inside_fraction(result.matrix, keyframe.points, self.size)
        matrices = result.matrix.double() @ keyframe.matrix
        return Attempts.judge([j] * len(starts), matrices, result, quality, overlap, self.config)

    def _score(self, j: int, score: PyramidLevel, matrix: Tensor) -> float:
        """The quality of first-frame -> frame ``matrix`` against keyframe ``j``."""
        keyframe = self.keyframes[j]
        relative = (matrix @ torch.linalg.inv(keyframe.matrix)).to(self.dtype)[None]
        return float(warped_gradient_ncc(keyframe.score_level, score, relative, mask=keyframe.score_mask)[0][0])

    def _record_lost(self, index: int, attempts: Attempts | None = None, k: int = 0) -> FrameTrack:
        last = self._motion.last
        matrix = torch.eye(3, device=self.device, dtype=torch.float64) if last is None else last.clone()
        self._motion.miss()
        if attempts is None:
            return self._record(FrameTrack(index, matrix, LOST, False, 0.0))
        quality, keyframe = float(attempts.quality[k]), attempts.keyframes[k]
        return self._record(FrameTrack(index, matrix, LOST, False, quality, False, keyframe, 0.0, len(attempts)))

    def _record(self, tracked: FrameTrack) -> FrameTrack:
        self.history.append(tracked)
        return tracked

    def track_sequence(self, frames: Iterable[Tensor], progress: bool = True, chunk: int = 1) -> Track:
        """Track frames in order, with a progress bar; Ctrl-C stops it and returns what was done.

        Args:
            frames: an iterable of ``(1, 3, H, W)`` or ``(3, H, W)`` frames, or a ``(T, 3, H, W)`` tensor.
            progress: show a ``tqdm`` bar (keyframes and lost frames in its postfix).
            chunk: frames whose pyramids are computed in one batch (more is faster on a GPU, and holds their
                levels at once), ``>= 1``.

        Returns:
            The :class:`Track` of this call (``interrupted`` set on ``KeyboardInterrupt``, its frames those done).
        """
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
        total = len(frames) if hasattr(frames, "__len__") else None
        track = Track(total=total)
        first = len(self.history)
        bar = tqdm(total=total, disable=not progress, desc="tracking", unit="frame")
        iterator = iter(frames)
        start = time.perf_counter()
        try:
            while batch := list(islice(iterator, chunk)):
                with torch.no_grad():
                    self._track_batch(batch)
                bar.update(len(batch))
                lost = sum(not frame.tracked for frame in self.history[first:])
                bar.set_postfix(keyframes=len(self.keyframes), lost=lost, refresh=False)
        except KeyboardInterrupt:
            track.interrupted = True
        finally:
            bar.close()
            track.seconds = time.perf_counter() - start
            track.frames = self.history[first:]
        return track


def _shift(a: Tensor, b: Tensor) -> float:
    """Largest distance between corresponding points ``(N, 2)``."""
    return float((a - b).norm(dim=-1).max())
