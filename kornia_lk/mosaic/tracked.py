"""What a rotation tracker reports for each frame, and the alignment attempts it picks the report from."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from kornia_lk.mosaic.config import TrackerConfig
from kornia_lk.result import AlignmentResult
from kornia_lk.solver.options import Status

__all__ = ["Attempts", "TrackedFrame"]


@dataclass
class TrackedFrame:
    """What :meth:`~kornia_lk.mosaic.RotationTracker.track` reports for one frame.

    Attributes:
        index: position of the frame in the tracked sequence (0-based, lost frames included).
        rotation: ``(3, 3)`` world-from-camera rotation ``R_wf`` (camera rays to world rays); for a lost frame the
            last tracked pose.
        tracked: the alignment passed every check (see :class:`~kornia_lk.mosaic.RotationTracker`).
        keyframe: the frame was added to the map.
        keyframe_index: index in :attr:`~kornia_lk.mosaic.RotationTracker.keyframes` of the keyframe the frame was
            aligned to (for a lost frame the best attempt's), -1 for a frame that started the map or had nothing to
            align to.
        cost: the alignment's final mean cost per valid pixel on the finest level (``nan`` without alignment).
        overlap: fraction of the frame seen by that keyframe at the final pose
            (:func:`~kornia_lk.mosaic.view_overlap`).
        quality: the photometric score :func:`~kornia_lk.mosaic.warped_gradient_ncc` of the alignment in
            ``[-1, 1]`` (0 without one).
        map_overlap: largest overlap of the final pose with any keyframe before this frame was added.
        status: the alignment's ``final_status`` of :class:`~kornia_lk.result.AlignmentResult` (a
            :class:`~kornia_lk.solver.Status`; -1 without alignment).
        attempts: alignments run for this frame (1 unless recovery ran).
        strong: the alignment converged and scored at least ``keyframe_quality`` (a tracked frame that is not
            strong was accepted on ``min_quality`` alone and may be off by a degree or more); the first keyframe
            counts as strong.
        found: how the pose was found, one of :data:`~kornia_lk.mosaic.search.FOUND`: ``"tracked"`` (from the
            prediction or the recovery), ``"searched"`` (by the global search, the frame before tracked),
            ``"relocalised"`` (by the global search after lost frames) or ``"lost"`` (every untracked frame).
    """

    index: int
    rotation: Tensor
    tracked: bool
    keyframe: bool
    keyframe_index: int
    cost: float
    overlap: float
    quality: float
    map_overlap: float = 0.0
    status: int = -1
    attempts: int = 0
    strong: bool = False
    found: str = "tracked"

    def __post_init__(self) -> None:
        if not self.tracked:
            self.found = "lost"


@dataclass
class Attempts:
    """Alignments of one frame to keyframes, one entry per alignment (``B`` of them, batches joined with ``+``).

    Attributes:
        indices: the keyframe index of each alignment.
        rotations: ``(B, 3, 3)`` world-from-camera rotations of the frame they give.
        accepted: ``(B,)`` bool, the alignment passed every check.
        strong: ``(B,)`` bool, accepted, converged and scoring at least ``keyframe_quality``.
        quality: ``(B,)`` :func:`~kornia_lk.mosaic.warped_gradient_ncc` scores (NaN as 0).
        cost: ``(B,)`` final costs.
        status: ``(B,)`` final statuses (``final_status`` of :class:`~kornia_lk.result.AlignmentResult`).
        overlap: ``(B,)`` fraction of the keyframe inside the frame at the end (NaN where not measured).
        sound: ``(B,)`` bool, the checks besides overlap and quality passed: finite parameters and cost, the finest
            level ran and ended converged (or at the iteration cap, without ``require_convergence``).
    """

    indices: list[int]
    rotations: Tensor
    accepted: Tensor
    strong: Tensor
    quality: Tensor
    cost: Tensor
    status: Tensor
    overlap: Tensor | None = None
    sound: Tensor | None = None

    def __post_init__(self) -> None:
        if self.overlap is None:
            self.overlap = torch.full_like(self.quality, float("nan"))
        if self.sound is None:
            self.sound = self.accepted.clone()

    @classmethod
    def judge(
        cls,
        indices: list[int],
        rotations: Tensor,
        result: AlignmentResult,
        quality: Tensor,
        config: TrackerConfig,
        min_view_overlap: float | None = None,
    ) -> Attempts:
        """The tracker's checks on one batch of alignments (steps 4 and 5 of
        :class:`~kornia_lk.mosaic.RotationTracker`).

        Accepted: finite parameters and cost, the finest level ran and ended converged (or, without
        ``config.require_convergence``, at the iteration cap), at least ``config.min_view_overlap`` of the keyframe
        inside the frame and ``quality`` at least ``config.min_quality``. Strong: accepted, converged and
        ``quality`` at least ``config.keyframe_quality``.

        Args:
            indices: keyframe index of each alignment.
            rotations: ``(B, 3, 3)`` world-from-camera rotations of the frame they give.
            result: the batch's :class:`~kornia_lk.result.AlignmentResult`.
            quality: ``(B,)`` :func:`~kornia_lk.mosaic.warped_gradient_ncc` scores.
            config: the tracker's settings.
            min_view_overlap: the view overlap required instead of ``config.min_view_overlap`` (the second, wider
                global search's), or ``None``.
        """
        status = result.final_status
        converged = status == Status.CONVERGED
        status_ok = converged if config.require_convergence else converged | (status == Status.MAX_ITERATIONS)
        ran = result.iterations[:, 0] > 0  # the finest level ran
        finite = torch.isfinite(result.params).all(-1) & torch.isfinite(result.cost)
        sound = status_ok & ran & finite
        min_view_overlap = config.min_view_overlap if min_view_overlap is None else min_view_overlap
        accepted = sound & (result.overlap >= min_view_overlap) & (quality >= config.min_quality)
        strong = accepted & converged & (quality >= config.keyframe_quality)
        quality = torch.nan_to_num(quality, nan=0.0)
        return cls(list(indices), rotations, accepted, strong, quality, result.cost, status, result.overlap, sound)

    def judged_at(self, min_view_overlap: float, min_quality: float) -> Attempts:
        """These alignments with those accepted too that are sound and keep at least ``min_view_overlap`` of the
        keyframe in view at ``quality`` at least ``min_quality`` (the checks of the second, wider search)."""
        wide = self.sound & (self.overlap >= min_view_overlap) & (self.quality >= min_quality)
        return replace(self, accepted=self.accepted | wide)

    def __add__(self, other: Attempts) -> Attempts:
        return Attempts(
            self.indices + other.indices,
            *(torch.cat([mine, theirs]) for mine, theirs in zip(self._tensors(), other._tensors(), strict=True)),
        )

    def _tensors(self) -> tuple[Tensor, ...]:
        tensors = self.rotations, self.accepted, self.strong, self.quality, self.cost, self.status
        return (*tensors, self.overlap, self.sound)

    def best(self) -> int:
        """The accepted alignment of highest quality, else (the frame is lost) the best-scoring one."""
        return int(torch.where(self.accepted, self.quality + 10.0, self.quality).argmax())
