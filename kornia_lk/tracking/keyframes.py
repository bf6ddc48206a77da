"""The parts of a planar tracker's state: its keyframes, the prediction of the next frame's matrix, and the checks
that accept or reject a batch of alignments."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from kornia_lk.prepared import PreparedTemplate
from kornia_lk.pyramids.base import PyramidLevel
from kornia_lk.result import AlignmentResult
from kornia_lk.solver.options import Status
from kornia_lk.tracking.config import MOTION_MODELS, TrackingConfig

__all__ = ["Attempts", "MatrixPredictor", "PlaneKeyframe"]


@dataclass
class PlaneKeyframe:
    """A tracked frame kept as an alignment template.

    Attributes:
        frame_index: index of the frame in the sequence.
        image: ``(1, 3, H, W)`` the frame.
        matrix: ``(3, 3)`` float64, first-frame pixels -> this keyframe's pixels.
        levels: its pyramid levels (finest first), NaN outside the tracked region.
        score_level: the gray level its alignments are scored on (:func:`~kornia_lk.quality.quality_level`).
        score_mask: ``(1, 1, h, w)`` weights of the region on ``score_level`` (``None``: all of it).
        points: ``(N, 2)`` points of the region in this keyframe's pixels (those inside it), for overlaps.
        prepared: its levels prepared as an LK template (:meth:`~kornia_lk.lk.LucasKanade.prepare`), or ``None``.
        best_quality: highest quality a frame scored against this keyframe (0 before the first).
    """

    frame_index: int
    image: Tensor
    matrix: Tensor
    levels: list[PyramidLevel]
    score_level: PyramidLevel
    score_mask: Tensor | None
    points: Tensor
    prepared: PreparedTemplate | None = None
    best_quality: float = 0.0

    @property
    def template(self) -> list[PyramidLevel] | PreparedTemplate:
        """What :meth:`~kornia_lk.lk.LucasKanade.align_levels` takes as this keyframe's template."""
        return self.prepared if self.prepared is not None else self.levels


class MatrixPredictor:
    """The next frame's matrix from the last tracked ones.

    ``"constant_velocity"`` applies the last frame-to-frame motion again, ``M_{t+1} = (M_t M_{t-1}^-1) M_t``
    (after two tracked frames in a row; otherwise the last matrix); ``"constant_pose"`` keeps the last matrix. A
    lost frame resets the motion, so the frames after a loss are tried from the last tracked matrix.

    Example:
        >>> predictor = MatrixPredictor()
        >>> for shift in (0.0, 2.0):
        ...     predictor.accept(torch.tensor([[1.0, 0.0, shift], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
        >>> predictor.predict()[0, 2].item()
        4.0
    """

    def __init__(self, model: str = "constant_velocity") -> None:
        if model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {MOTION_MODELS}, got {model!r}")
        self.model = model
        self.last: Tensor | None = None
        self._before: Tensor | None = None

    def accept(self, matrix: Tensor) -> None:
        """Record a tracked frame's matrix."""
        self._before, self.last = self.last, matrix

    def miss(self) -> None:
        """Record a lost frame: the motion is forgotten, the last matrix kept."""
        self._before = None

    def predict(self) -> Tensor | None:
        """The predicted ``(3, 3)`` matrix, ``None`` before the first tracked frame."""
        if self.last is None or self._before is None or self.model == "constant_pose":
            return self.last
        return self.last @ torch.linalg.inv(self._before) @ self.last


@dataclass
class Attempts:
    """Alignments of one frame, one entry per alignment (batches joined with ``+``).

    Attributes:
        keyframes: the keyframe index of each alignment.
        matrices: ``(B, 3, 3)`` float64 first-frame -> frame matrices they give.
        relative: ``(B, 3, 3)`` keyframe -> frame matrices (the alignments' own).
        accepted: ``(B,)`` bool, passed every check of :meth:`judge`.
        strong: ``(B,)`` bool, accepted, converged and scoring at least ``keyframe_quality``.
        converged: ``(B,)`` bool.
        quality: ``(B,)`` scores (NaN as 0).
        overlap: ``(B,)`` fraction of the keyframe's region inside the frame.
        cost: ``(B,)`` final costs.
    """

    keyframes: list[int]
    matrices: Tensor
    relative: Tensor
    accepted: Tensor
    strong: Tensor
    converged: Tensor
    quality: Tensor
    overlap: Tensor
    cost: Tensor

    @classmethod
    def judge(
        cls,
        keyframes: list[int],
        matrices: Tensor,
        result: AlignmentResult,
        quality: Tensor,
        overlap: Tensor,
        config: TrackingConfig,
    ) -> Attempts:
        """The tracker's checks on one batch of alignments: accepted when the parameters and cost are finite, some
        level ran, the finest level that ran converged or reached its iteration cap (not a failure: singular
        system, warp left the image, no data), at least ``config.min_view_overlap`` of the keyframe's region lands
        in the frame and the quality is at least ``config.min_quality``; strong when also converged with a quality
        of at least ``config.keyframe_quality``."""
        status = result.final_status
        converged = status == Status.CONVERGED
        ended_well = converged | (status == Status.MAX_ITERATIONS) | (status == Status.STALLED)
        ran = result.iterations.sum(-1) > 0
        finite = torch.isfinite(result.params).all(-1) & torch.isfinite(result.cost) & torch.isfinite(quality)
        finite = finite & torch.isfinite(matrices).flatten(1).all(-1)
        quality = torch.nan_to_num(quality, nan=0.0)
        accepted = ended_well & ran & finite & (overlap >= config.min_view_overlap) & (quality >= config.min_quality)
        strong = accepted & converged & (quality >= config.keyframe_quality)
        return cls(list(keyframes), matrices, result.matrix, accepted, strong, converged, quality, overlap, result.cost)

    def __add__(self, other: Attempts) -> Attempts:
        return Attempts(
            self.keyframes + other.keyframes,
            *(torch.cat([mine, theirs]) for mine, theirs in zip(self._tensors(), other._tensors(), strict=True)),
        )

    def _tensors(self) -> tuple[Tensor, ...]:
        return (
            self.matrices,
            self.relative,
            self.accepted,
            self.strong,
            self.converged,
            self.quality,
            self.overlap,
            self.cost,
        )

    def __len__(self) -> int:
        return len(self.keyframes)

    def best(self) -> int:
        """The accepted alignment of highest quality, else (the frame is lost) the best-scoring one."""
        return int(torch.where(self.accepted, self.quality + 10.0, self.quality).argmax())
