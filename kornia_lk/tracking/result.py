"""What a planar tracker reports: one :class:`FrameTrack` per frame and the :class:`Track` of a sequence."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["KEYFRAME", "LOST", "RELOCALISED", "STATUSES", "TRACKED", "FrameTrack", "Track"]

#: The frame was aligned and accepted.
TRACKED = "tracked"
#: The frame was aligned, accepted and became a keyframe (the first frame is one).
KEYFRAME = "keyframe"
#: No alignment of the frame passed the checks: its matrix is the last tracked one and the state is unchanged.
LOST = "lost"
#: The first frame tracked again after one or more lost frames.
RELOCALISED = "relocalised"

#: Every status, in the order of precedence a frame's single status takes (a relocalised frame may also be a
#: keyframe: ``FrameTrack.keyframe`` says so).
STATUSES = (LOST, RELOCALISED, KEYFRAME, TRACKED)


@dataclass
class FrameTrack:
    """What :meth:`~kornia_lk.tracking.PlanarTracker.track` reports for one frame.

    Attributes:
        index: position of the frame in the sequence (0-based, lost frames included).
        matrix: ``(3, 3)`` pixel matrix mapping **first-frame** (template) pixels to this frame's pixels,
            ``x_t ~ M x_0`` (pixel centres at integers); for a lost frame the last tracked matrix.
        status: :data:`TRACKED`, :data:`KEYFRAME`, :data:`LOST` or :data:`RELOCALISED`.
        converged: the accepted alignment's finest level converged (``False`` for a lost frame).
        quality: gradient NCC of the keyframe's region and the frame warped by the alignment, in ``[-1, 1]``
            (:func:`~kornia_lk.quality.warped_gradient_ncc` on gray images of at most 320 px; 0 without
            alignment); for a lost frame that of its best attempt.
        keyframe: the frame became a keyframe.
        keyframe_index: the keyframe the frame was aligned to (index in
            :attr:`~kornia_lk.tracking.PlanarTracker.keyframes`), -1 for the first frame or without alignment.
        overlap: fraction of that keyframe's region seen in the frame at ``matrix`` (0 without alignment).
        attempts: alignments run for this frame (1 unless recovery ran, 2 when an anchored keyframe was aligned to
            the first frame too).
        cost: the alignment's final mean cost on the finest level (``nan`` without alignment).
        anchored: the matrix came from aligning the frame directly to the first keyframe (``anchor_keyframes``).
    """

    index: int
    matrix: Tensor
    status: str
    converged: bool
    quality: float
    keyframe: bool = False
    keyframe_index: int = -1
    overlap: float = 0.0
    attempts: int = 0
    cost: float = float("nan")
    anchored: bool = False

    @property
    def tracked(self) -> bool:
        """Whether the frame was tracked (any status but :data:`LOST`)."""
        return self.status != LOST


@dataclass
class Track:
    """The frames of a :meth:`~kornia_lk.tracking.PlanarTracker.track_sequence` call.

    Attributes:
        frames: one :class:`FrameTrack` per frame tracked, in order.
        total: the number of frames given (``None`` for an iterable without a length).
        interrupted: the call was stopped by ``KeyboardInterrupt`` (Ctrl-C) before the last frame; ``frames`` holds
            those done.
        seconds: wall time spent tracking (pyramids included, reading the frames excluded).
    """

    frames: list[FrameTrack] = field(default_factory=list)
    total: int | None = None
    interrupted: bool = False
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def matrices(self) -> Tensor:
        """``(T, 3, 3)`` first-frame -> frame matrices (lost frames hold the last tracked one)."""
        if not self.frames:
            raise ValueError("no frame tracked")
        return torch.stack([frame.matrix for frame in self.frames])

    @property
    def lost(self) -> list[int]:
        """Indices of the lost frames."""
        return [frame.index for frame in self.frames if not frame.tracked]

    @property
    def keyframes(self) -> list[int]:
        """Indices of the frames that became keyframes."""
        return [frame.index for frame in self.frames if frame.keyframe]
