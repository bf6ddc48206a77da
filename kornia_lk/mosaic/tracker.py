"""Rotation tracking against a keyframe map with the inverse-compositional LK layer, with loss detection.

The tracker's settings are :class:`~kornia_lk.mosaic.config.TrackerConfig`; it scores alignments with
:mod:`~kornia_lk.mosaic.quality`, predicts poses with :mod:`~kornia_lk.mosaic.prediction`, picks the keyframes
to align to with :mod:`~kornia_lk.mosaic.recovery`, keeps them in :mod:`~kornia_lk.mosaic.keyframes` and reports
each frame as a :class:`~kornia_lk.mosaic.tracked.TrackedFrame`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from kornia_lk.lk import LucasKanade
from kornia_lk.mosaic.canvas import FrameCanvas
from kornia_lk.mosaic.checks import check_frame, check_intrinsics, check_pose_guess, check_sequence_frame
from kornia_lk.mosaic.config import TrackerConfig
from kornia_lk.mosaic.features import CNN_BORDER_CROP, TRACKER_VGG16_LEVELS, tracker_pyramid
from kornia_lk.mosaic.keyframes import Keyframe, KeyframeMap
from kornia_lk.mosaic.prediction import PosePredictor
from kornia_lk.mosaic.quality import QualityLevel
from kornia_lk.mosaic.recovery import RecoveryPlanner, keyframe_order
from kornia_lk.mosaic.search import RotationSearch
from kornia_lk.mosaic.tracked import Attempts, TrackedFrame
from kornia_lk.pyramids import PyramidLevel
from kornia_lk.selection import ChannelSelection
from kornia_lk.warps import Rotation, intrinsics_from_fov

__all__ = ["CNN_BORDER_CROP", "TRACKER_VGG16_LEVELS", "RotationTracker"]


class RotationTracker:
    """Track the rotation of a camera turning in place against a map of keyframes.

    Conventions: rotations are world-from-camera (``R_wc`` takes camera rays to world rays; axes ``x`` right,
    ``y`` down, ``z`` forward, see :mod:`kornia_lk.mosaic.projection`); the world frame is the first keyframe's
    (unless :meth:`track` is given its pose). Each frame is aligned with
    :meth:`~kornia_lk.lk.LucasKanade.align_levels` and the :class:`~kornia_lk.warps.Rotation` warp,
    keyframe as template (prepared once, when it joins the map) and frame as reference. That warp maps template
    pixels to reference pixels, ``x_f ~ K R K^-1 x_k`` with ``R = R_wf^T R_wk``, so the frame's pose is
    ``R_wf = R_wk R^T``. The settings named below are fields of :class:`~kornia_lk.mosaic.TrackerConfig`.

    For every frame:

    1. Its pyramid is computed once. A frame that is not finite, or whose gray image has a standard deviation
       below ``min_texture`` (e.g. all black), is reported lost without alignment.
    2. Its pose is predicted from the last tracked frames (``motion_model``, ``coast_frames``:
       :class:`~kornia_lk.mosaic.prediction.PosePredictor`), unless :meth:`track` is given a guess.
    3. The overlap of the predicted view with every keyframe is measured at once (:func:`view_overlap`) and the
       frame is aligned to the keyframe that overlaps most (:func:`~kornia_lk.mosaic.recovery.keyframe_order`),
       starting from the prediction.
    4. The alignment is accepted when its parameters are finite, its finest level ran and did not stop on a
       failure (a singular system, the warp leaving the image; with ``require_convergence`` it must also have
       converged rather than run out of ``iterations``), at least ``min_view_overlap`` of the keyframe's pixels
       land inside the frame, and its :func:`warped_gradient_ncc` is at least ``min_quality``; by default
       (``quality_source="image"``) the score compares the RGB images themselves on level ``quality_level``
       (0-based) of their Gaussian pyramid, whatever pyramid the alignment used
       (:class:`~kornia_lk.mosaic.quality.QualityLevel`), so that one threshold means the same for every pyramid.
    5. Recovery: an alignment is *strong* when it was accepted, converged and scores at least
       ``keyframe_quality``. If the first is not, the frame is aligned again, at most ``recovery_budget`` times,
       ``recovery_batch`` alignments at once, most promising first (other keyframes from the prediction, then other
       starting poses: :class:`~kornia_lk.mosaic.recovery.RecoveryPlanner`), skipping starts that would repeat an
       alignment already run, and stopping after the first batch that holds a strong alignment. The accepted
       attempt of highest quality wins. If none is accepted and ``search`` is on, a grid of rotations around the
       last pose and every keyframe is scored on the coarsest level and at most ``search_starts`` full
       alignments run from the best (:class:`~kornia_lk.mosaic.search.RotationSearch`; ``found`` says
       ``"searched"``, or ``"relocalised"`` after lost frames); if none of those is accepted either, the
       alignments so far are judged at ``search_wide_overlap``, and where none passes the ring of rotations beyond
       that grid out to that overlap (with rolls up to ``search_wide_roll``) is searched the same way, its
       alignments judged at that overlap. If still none is accepted the frame is lost: it keeps the last tracked
       pose and is not added to the map.
    6. A tracked frame becomes a keyframe when its overlap with every keyframe is below ``keyframe_overlap``, or
       (``refresh_ratio``) when its quality fell below ``refresh_ratio`` times the best quality any frame scored
       against the same keyframe and the alignment is strong: the scene's appearance has drifted (lighting,
       exposure) and a fresh keyframe keeps the next frames well above ``min_quality``; a weak alignment is never
       built into the map that way.

    The first frame with texture becomes keyframe 0 with the identity rotation (or the pose passed with it).

    The defaults suit video of a turning camera under changing light; the measurements behind each are on the
    mosaicing results page (``docs/mosaic.md``).

    Attributes:
        config: the :class:`~kornia_lk.mosaic.TrackerConfig` in use.
        border_crop: level pixels cropped from every side (``config.border_crop`` with ``None`` resolved).
        K: ``(3, 3)`` intrinsics in use (``None`` before the first frame when built from ``fov``).
        size: ``(H, W)`` of the frames (set by the first frame), or of the canvas where one is given.
        history: :class:`TrackedFrame` of every frame tracked since the last :meth:`reset`.
        map: the :class:`~kornia_lk.mosaic.keyframes.KeyframeMap` (``keyframes`` lists it).

    Args:
        K: ``(3, 3)`` intrinsics in pixels of the frames; or ``None`` with the setting ``fov``.
        pyramid: ``"rgb"``, ``"gray"``, ``"vgg16"``, ``"sift"`` (built with :func:`~kornia_lk.pyramids.make_pyramid`
            and ``pyramid_options``; ``"vgg16"`` with ``TRACKER_VGG16_LEVELS`` unless they name ``levels``) or a
            module mapping ``(B, 3, H, W)`` images to levels.
        config: the settings; ``None`` for the defaults.
        device: device of the map; ``None`` for the first frame's.
        dtype: floating dtype of the computations; ``None`` for the first frame's.
        pyramid_options: constructor arguments of a named pyramid (e.g. ``{"levels": [...]}`` for VGG-16).
        channels: a :class:`~kornia_lk.selection.ChannelSelection` with chosen channels, scored on this pyramid:
            frames are aligned on those channels only (:class:`~kornia_lk.selection.SelectedPyramid`).
        canvas: ``(H, W)`` for frames of different sizes up to it, each centred on it, its principal point at its own
            centre (:mod:`~kornia_lk.mosaic.canvas`); ``K`` (or ``fov``, across ``W``) is then the canvas'.
        **overrides: :class:`~kornia_lk.mosaic.TrackerConfig` fields replacing those of ``config``
            (``RotationTracker(K, min_quality=0.4)``); any other name is a ``TypeError``.

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation, render_rotation_sequence
        >>> K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]])
        >>> source = torch.rand(1, 3, 128, 128)
        >>> source = torch.nn.functional.avg_pool2d(source, 5, 1, 2)  # smooth texture
        >>> frames, _ = render_rotation_sequence(source, K, K, pan_tilt_rotation(torch.tensor([0.0, 0.02])), (64, 64))
        >>> tracker = RotationTracker(K)
        >>> first, second = tracker.track(frames[0]), tracker.track(frames[1])
        >>> first.keyframe, second.tracked, second.keyframe_index
        (True, True, 0)
    """

    def __init__(
        self,
        K: Tensor | None = None,
        pyramid: str | nn.Module | Callable = "rgb",
        config: TrackerConfig | None = None,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        pyramid_options: dict | None = None,
        channels: ChannelSelection | None = None,
        canvas: tuple[int, int] | None = None,
        **overrides: Any,
    ) -> None:
        if config is None:
            config = TrackerConfig()
        elif not isinstance(config, TrackerConfig):
            raise TypeError(f"config must be a TrackerConfig, got {type(config).__name__}")
        self.config = config.with_overrides(**overrides) if overrides else config
        if K is None and self.config.fov is None:
            raise ValueError("RotationTracker needs intrinsics: pass K=(3, 3) tensor or fov=degrees")
        if K is not None and self.config.fov is not None:
            raise ValueError("pass one of K and fov, not both")
        self._K_given = None if K is None else check_intrinsics(K, batch=1)[0]
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating-point dtype, got {dtype}")
        self.channels = channels
        self.pyramid, self._cropped, self.border_crop = tracker_pyramid(
            pyramid, pyramid_options, self.config.border_crop, channels
        )
        self._quality_level = QualityLevel(self.config.quality_source, self.config.quality_level)
        self._canvas = FrameCanvas(canvas, self.border_crop)
        self._device = torch.device(device) if device is not None else None
        self._dtype = dtype
        self._make_lk(torch.eye(3))  # checks the LK options now rather than at the first frame
        self.reset()

    # -- state --------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the map, the history and the motion state (the settings stay)."""
        self.K: Tensor | None = None
        self.size: tuple[int, int] | None = None
        self.device: torch.device | None = self._device
        self.dtype: torch.dtype | None = self._dtype
        self.map: KeyframeMap | None = None
        self.lk: LucasKanade | None = None
        self.history: list[TrackedFrame] = []
        self._motion = PosePredictor(self.config.motion_model, self.config.coast_frames)
        config = self.config
        self._recovery = RecoveryPlanner(config.recovery_budget, config.min_view_overlap, config.recovery_batch)
        self._search = RotationSearch.of(config) if config.search else None
        self._wide_search = RotationSearch.wide_of(config) if config.search else None

    @property
    def keyframes(self) -> list[Keyframe]:
        """The keyframes, in the order they joined the map."""
        return list(self.map) if self.map is not None else []

    @property
    def keyframe_images(self) -> Tensor:
        """``(N, 3, H, W)`` keyframe images (for :func:`~kornia_lk.mosaic.render_panorama`)."""
        return self._nonempty_map().images

    @property
    def keyframe_rotations(self) -> Tensor:
        """``(N, 3, 3)`` world-from-camera rotations of the keyframes."""
        return self._nonempty_map().rotations

    @property
    def rotations(self) -> Tensor:
        """``(T, 3, 3)`` rotations of every frame tracked so far (lost frames hold the last tracked pose)."""
        if not self.history:
            raise ValueError("no frame tracked yet")
        return torch.stack([frame.rotation for frame in self.history])

    def _nonempty_map(self) -> KeyframeMap:
        if self.map is None or not len(self.map):
            raise ValueError("the map is empty: track a frame first")
        return self.map

    def _make_lk(self, K: Tensor) -> LucasKanade:
        config = self.config
        return LucasKanade(
            Rotation(K), pyramid=None, iterations=config.iterations, tol=config.tol, detach=True, **config.lk_options
        )

    def _setup(self, frame: Tensor) -> None:
        self.device = self.device or frame.device
        self.dtype = self.dtype or frame.dtype
        height, width = frame.shape[-2:]
        self.size = (int(height), int(width))
        K = self._K_given if self._K_given is not None else intrinsics_from_fov(self.config.fov, height, width)
        self.K = K.to(self.device, self.dtype)
        self.map = KeyframeMap(self.K, self.size, self.config.overlap_grid)
        self.lk = self._make_lk(self.K)
        if isinstance(self.pyramid, nn.Module):
            self.pyramid.to(self.device)

    def _check_frame(self, frame: Tensor) -> Tensor:
        """The boundary check of a frame (:func:`~kornia_lk.mosaic.checks.check_sequence_frame`), on the canvas."""
        frame, self._region = self._canvas.place(check_frame(frame))
        return check_sequence_frame(frame, self.size, self._setup).to(self.device, self.dtype)

    # -- tracking -----------------------------------------------------------------------------------------------
    def _textured(self, frame: Tensor) -> bool:
        if not bool(torch.isfinite(frame).all()):
            return False
        return float(frame.mean(1).std()) >= self.config.min_texture

    @torch.no_grad()
    def track(self, frame: Tensor, rotation: Tensor | None = None) -> TrackedFrame:
        """Track one frame.

        Args:
            frame: ``(1, 3, H, W)`` or ``(3, H, W)`` floating RGB image, finite values in [0, 1] (a 0-255 image is
                refused; a frame that is not finite is reported lost), the size of the first frame.
            rotation: optional guess of the frame's world-from-camera rotation (from an IMU, a global search): a
                ``(3, 3)`` rotation matrix (:func:`~kornia_lk.mosaic.checks.check_pose_guess`) or a ``(3,)``
                axis-angle vector in radians, used instead of the motion model's prediction (recovery still tries
                the keyframes' own poses); for the frame that starts the map, that keyframe's pose.

        Returns:
            :class:`TrackedFrame`; it is also appended to :attr:`history`.

        Raises:
            ValueError: ``frame`` or ``rotation`` breaks the rules above (the message names which, and the rule).
        """
        guess = None if rotation is None else check_pose_guess(rotation, "rotation")
        frame = self._check_frame(frame)
        guess = None if guess is None else guess.to(self.device, self.dtype)
        index = len(self.history)
        assert self.map is not None and self.K is not None
        if not self._textured(frame):
            return self._record_lost(index)
        levels = self._canvas.mask(self._cropped(frame), self._region)
        score_level = self._canvas.mask([self._quality_level(frame, levels)], self._region)[0]
        if not len(self.map):
            return self._start_map(frame, levels, score_level, index, guess)
        prediction = self._motion.predict() if guess is None else guess
        overlaps = self.map.overlaps(prediction)
        order = keyframe_order(overlaps)
        align = functools.partial(self._align, levels, score_level)
        attempt = align([order[0]], [prediction])
        if not bool(attempt.strong[0]) and self.config.recovery_budget > 0:
            attempt = self._recovery.recover(align, attempt, self.map, order, overlaps, prediction, self._motion.last)
        before = len(attempt.indices)
        for search in (self._search, self._wide_search):  # the second: the ring beyond the first's grid
            if search is not None and not bool(attempt.accepted.any()):
                attempt = search.recover(align, attempt, self.lk, self.map, frame, levels, self._motion.last)
        attempts, k = len(attempt.indices), attempt.best()
        found = "tracked" if k < before else "relocalised" if self._motion.missed else "searched"
        keyframe_index, rotation, status = attempt.indices[k], attempt.rotations[k], int(attempt.status[k])
        cost, quality = float(attempt.cost[k]), float(attempt.quality[k])
        if not bool(attempt.accepted[k]):
            return self._record_lost(index, keyframe_index, cost, quality, status, attempts)
        all_overlaps = self.map.overlaps(rotation)
        map_overlap = float(all_overlaps.max())
        aligned_to = self.map[keyframe_index]
        aligned_to.best_quality = max(aligned_to.best_quality, quality)
        aligned_to.last_quality = quality
        strong = bool(attempt.strong[k])
        refresh = self.config.refresh_ratio
        faded = refresh is not None and quality < refresh * aligned_to.best_quality
        is_keyframe = map_overlap < self.config.keyframe_overlap or (faded and strong)
        if is_keyframe:
            self.map.add(self._keyframe(frame, levels, rotation, index, score_level))
        self._motion.accept(rotation, strong)
        result = TrackedFrame(
            index,
            rotation.clone(),
            tracked=True,
            keyframe=is_keyframe,
            keyframe_index=keyframe_index,
            cost=cost,
            overlap=float(all_overlaps[keyframe_index]),
            quality=quality,
            map_overlap=map_overlap,
            status=status,
            attempts=attempts,
            strong=strong,
            found=found,
        )
        self.history.append(result)
        return result

    def _start_map(
        self, frame: Tensor, levels: list[PyramidLevel], score_level: PyramidLevel, index: int, guess: Tensor | None
    ) -> TrackedFrame:
        """The first textured frame becomes keyframe 0, at the identity or the pose it was given."""
        assert self.map is not None
        rotation = torch.eye(3, device=self.device, dtype=self.dtype) if guess is None else guess
        self.map.add(self._keyframe(frame, levels, rotation, index, score_level))
        result = TrackedFrame(
            index,
            rotation.clone(),
            tracked=True,
            keyframe=True,
            keyframe_index=-1,
            cost=0.0,
            overlap=1.0,
            quality=1.0,
            strong=True,
        )
        self._motion.accept(rotation)
        self.history.append(result)
        return result

    def _keyframe(
        self, frame: Tensor, levels: list[PyramidLevel], rotation: Tensor, index: int, score_level: PyramidLevel
    ) -> Keyframe:
        assert self.lk is not None
        prepared = self.lk.prepare(levels) if self.config.cache_templates else None
        return Keyframe(frame, levels, rotation, index, score_level, prepared=prepared, region=self._region)

    def _align(
        self,
        levels: list[PyramidLevel],
        score_level: PyramidLevel,
        indices: list[int],
        inits: list[Tensor],
        min_view_overlap: float | None = None,
    ) -> Attempts:
        """Align the frame to keyframes ``indices`` from predicted poses ``inits`` (one batch), judged by the
        tracker's checks (with ``min_view_overlap`` instead of its own where given)."""
        assert self.map is not None and self.lk is not None
        result, rotations, quality = self.map.align(self.lk, levels, score_level, indices, inits, self._canvas.fraction)
        return Attempts.judge(indices, rotations, result, quality, self.config, min_view_overlap)

    def _record_lost(
        self,
        index: int,
        keyframe_index: int = -1,
        cost: float = math.nan,
        quality: float = 0.0,
        status: int = -1,
        attempts: int = 0,
    ) -> TrackedFrame:
        last = self._motion.last
        rotation = torch.eye(3, device=self.device, dtype=self.dtype) if last is None else last.clone()
        self._motion.miss()
        # TrackedFrame(index, rotation, tracked, keyframe, keyframe_index, cost, overlap, quality, ...)
        result = TrackedFrame(index, rotation, False, False, keyframe_index, cost, 0.0, quality, 0.0, status, attempts)
        self.history.append(result)
        return result

    def track_sequence(self, frames: Iterable[Tensor], progress: bool = True) -> list[TrackedFrame]:
        """Track frames in order, with a progress bar.

        On ``KeyboardInterrupt`` the bar is closed and the exception propagates; the frames tracked so far are in
        :attr:`history`.

        Args:
            frames: iterable of ``(1, 3, H, W)`` or ``(3, H, W)`` frames, or a ``(T, 3, H, W)`` tensor.
            progress: show a ``tqdm`` bar (keyframes and lost frames in its postfix).

        Returns:
            The :class:`TrackedFrame` of each frame of this call.
        """
        total = len(frames) if hasattr(frames, "__len__") else None
        results: list[TrackedFrame] = []
        lost = 0
        bar = tqdm(frames, total=total, disable=not progress, desc="tracking", unit="frame")
        try:
            for frame in bar:
                tracked = self.track(frame)
                results.append(tracked)
                lost += not tracked.tracked
                if progress:
                    bar.set_postfix(keyframes=len(self.keyframes), lost=lost, refresh=False)
        finally:
            bar.close()
        return results
