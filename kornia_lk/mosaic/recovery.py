"""Which keyframes a rotation tracker aligns a frame to: the first choice by predicted overlap, and the batch of
keyframes and initial poses tried when that alignment is not strong."""

from __future__ import annotations

import torch
from torch import Tensor

from kornia_lk.mosaic.keyframes import KeyframeMap

__all__ = ["OVERLAP_TIE", "RecoveryPlanner", "keyframe_order"]

#: Keyframes whose predicted overlap is within this of the largest count as equally good; the newest is used.
OVERLAP_TIE = 0.05


def keyframe_order(overlaps: Tensor, tie: float = OVERLAP_TIE) -> list[int]:
    """Keyframe indices by decreasing overlap, the newest of those within ``tie`` of the largest first (its lighting
    is the closest).

    Args:
        overlaps: ``(N,)`` predicted overlap of the frame with each keyframe, ``N >= 1``.
        tie: overlaps this close to the largest count as equally good.

    Example:
        >>> keyframe_order(torch.tensor([0.9, 0.2, 0.88]))
        [2, 0, 1]
    """
    order = torch.argsort(overlaps, descending=True).tolist()
    close = [j for j in order if float(overlaps[j]) >= float(overlaps[order[0]]) - tie]
    first = max(close)
    return [first] + [j for j in order if j != first]


class RecoveryPlanner:
    """The keyframes and initial poses of a recovery batch, at most ``max_candidates`` alignments.

    The keyframe tried first, now from its own pose (and from the last tracked pose when the prediction moved away
    from it); then the other keyframes overlapping the prediction by at least ``min_view_overlap`` (most overlap
    first), from the prediction and from their own pose; then (at least one slot while ``max_candidates > 1``) the
    remaining keyframes from their own pose, in an order that moves on with every recovery, so that a lost tracker
    tries the whole map over successive frames.

    Args:
        max_candidates: alignments in one batch at most, ``>= 1``.
        min_view_overlap: smallest predicted overlap of a keyframe tried from the prediction.
    """

    def __init__(self, max_candidates: int = 8, min_view_overlap: float = 0.3) -> None:
        self.max_candidates = max_candidates
        self.min_view_overlap = min_view_overlap
        self.reset()

    def reset(self) -> None:
        """Start the far keyframes' turn from the first again."""
        self._offset = 0

    def candidates(
        self,
        keyframes: KeyframeMap,
        order: list[int],
        overlaps: Tensor,
        prediction: Tensor,
        last: Tensor | None,
    ) -> tuple[list[int], list[Tensor]]:
        """Keyframe indices and ``(3, 3)`` initial world-from-camera rotations of the recovery batch.

        Args:
            keyframes: the map.
            order: keyframe indices from :func:`keyframe_order`, the first the one already tried.
            overlaps: ``(N,)`` predicted overlap with each keyframe.
            prediction: ``(3, 3)`` predicted rotation of the frame (the first attempt's start).
            last: ``(3, 3)`` last tracked rotation, or ``None``.
        """
        best, others = order[0], order[1:]
        near = [j for j in others if float(overlaps[j]) >= self.min_view_overlap]
        far = sorted(j for j in others if float(overlaps[j]) < self.min_view_overlap)
        pairs = [(best, keyframes[best].rotation)]  # the keyframe tried first, now from its own pose
        if last is not None and not torch.equal(last, prediction):
            pairs.append((best, last))
        for j in near:
            pairs += [(j, prediction), (j, keyframes[j].rotation)]
        # At least one slot for the keyframes away from the prediction, taken in turn.
        slots = min(len(far), max(1 if self.max_candidates > 1 else 0, self.max_candidates - len(pairs)))
        pairs = pairs[: self.max_candidates - slots]
        if slots:
            shift = self._offset % len(far)
            far = far[shift:] + far[:shift]
            self._offset += slots
            pairs += [(j, keyframes[j].rotation) for j in far[:slots]]
        return [j for j, _ in pairs], [init for _, init in pairs]
