"""Which keyframes a rotation tracker aligns a frame to: the first choice by predicted overlap, and the recovery
alignments tried when that alignment is not strong, in order of promise and within a budget per frame."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from kornia_lk.mosaic.keyframes import KeyframeMap
from kornia_lk.mosaic.tracked import Attempts

__all__ = [
    "AGREE_PIXELS",
    "OVERLAP_TIE",
    "SAME_START_PIXELS",
    "RecoveryPlanner",
    "RecoverySearch",
    "keyframe_order",
    "shift_pixels",
]

#: Keyframes whose predicted overlap is within this of the largest count as equally good; the newest is used.
OVERLAP_TIE = 0.05

#: A recovery start that moves the image centre by less than this many pixels from the start or the end of an
#: earlier alignment of the same frame to the same keyframe repeats that alignment and is skipped. Measured on the
#: ground-truth sequences of ``benchmarks/bench_mosaic.py`` (224x224, focal 194 px): of some 500 pairs of
#: alignments to one keyframe whose starts were less than 8 degrees (27 px) apart, every pair in which either was
#: accepted ended within 0.01 degree of the other. 16 px is one pixel of a stride-16 level.
SAME_START_PIXELS = 16.0


#: Two accepted alignments of a frame to different keyframes that end within this many pixels of each other (image
#: centre, :func:`shift_pixels`) confirm the pose: the recovery stops there. A pose off by a degree (3.4 px on the
#: benchmark's camera) is not confirmed.
AGREE_PIXELS = 1.0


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


def shift_pixels(rotation: Tensor, others: Tensor, focal: float) -> Tensor:
    """How far the image centre moves between a rotation and each of others: the angle between them (radians)
    times the focal length (pixels).

    Args:
        rotation: ``(3, 3)`` rotation.
        others: ``(N, 3, 3)`` rotations.
        focal: focal length in pixels.

    Returns:
        ``(N,)`` shifts in pixels.

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> shift_pixels(torch.eye(3), pan_tilt_rotation(torch.tensor([0.0, 0.01])), 200.0)
        tensor([0., 2.])
    """
    relative = rotation.transpose(-1, -2).double() @ others.double()  # (N, 3, 3)
    skew = relative - relative.transpose(-1, -2)
    sin = torch.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], dim=-1).norm(dim=-1) / 2.0
    cos = (relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    return (torch.atan2(sin, cos) * focal).to(rotation.dtype)


@dataclass
class RecoverySearch:
    """One frame's recovery alignments, handed out in batches in order of promise within a budget.

    The tracker asks for :meth:`next_batch`, aligns it and reports the outcome with :meth:`record` until
    ``settled`` (a strong alignment, or two accepted alignments to different keyframes within ``agree`` pixels of
    each other: the pose is confirmed) or :meth:`next_batch` is empty. A start within ``same_start`` pixels
    (:func:`shift_pixels`) of the start or the end of an alignment already run to the same keyframe is skipped: it
    would converge to the same pose. While keyframes away from the prediction are queued, the last alignment of the
    budget is kept for one of them, so that a tracker that has lost its way reaches the whole map over successive
    frames.

    Attributes:
        near: ``(keyframe, start)`` candidates overlapping the prediction, in order of promise.
        far: ``(keyframe, start)`` candidates of the keyframes away from the prediction, in their turn.
        budget: recovery alignments this frame may still run.
        batch: alignments run at once.
        focal: focal length in pixels (for :func:`shift_pixels`).
        same_start: shift in pixels under which a start repeats an earlier alignment.
        agree: shift in pixels under which two accepted alignments to different keyframes confirm each other.
        far_run: candidates of ``far`` that were handed out.
        settled: a strong alignment was recorded, or two accepted ones agreed.
    """

    near: list[tuple[int, Tensor]]
    far: list[tuple[int, Tensor]]
    budget: int
    batch: int
    focal: float
    same_start: float = SAME_START_PIXELS
    agree: float = AGREE_PIXELS
    far_run: int = 0
    settled: bool = False
    _poses: dict[int, list[Tensor]] = field(default_factory=dict, init=False, repr=False)
    _accepted: list[tuple[int, Tensor]] = field(default_factory=list, init=False, repr=False)

    def record(
        self, indices: Sequence[int], starts: Sequence[Tensor], ends: Tensor, accepted: Tensor, strong: Tensor
    ) -> None:
        """Note alignments run: keyframe ``indices``, ``(3, 3)`` ``starts`` and ``(B, 3, 3)`` ``ends`` (the frame's
        world-from-camera rotations), ``(B,)`` bool ``accepted`` and ``strong``."""
        self.settled = self.settled or bool(strong.any())
        for index, start, end, ok in zip(indices, starts, ends, accepted.tolist(), strict=True):
            self._poses.setdefault(index, []).extend([start, end])
            if not ok:
                continue
            others = [pose for j, pose in self._accepted if j != index]
            if others and bool((shift_pixels(end, torch.stack(others), self.focal) < self.agree).any()):
                self.settled = True
            self._accepted.append((index, end))

    def _repeats(self, index: int, start: Tensor, batch: list[tuple[int, Tensor]]) -> bool:
        poses = self._poses.get(index, []) + [init for j, init in batch if j == index]
        if not poses:
            return False
        return bool((shift_pixels(start, torch.stack(poses), self.focal) < self.same_start).any())

    def next_batch(self) -> list[tuple[int, Tensor]]:
        """The next ``(keyframe, start)`` alignments to run (at most ``batch``), empty when the search is over."""
        chosen: list[tuple[int, Tensor]] = []
        while len(chosen) < min(self.batch, self.budget):
            reserve = 1 if self.far and self.budget - len(chosen) <= 1 else 0
            queue = self.far if reserve or not self.near else self.near
            if not queue:
                break
            index, start = queue.pop(0)
            if self._repeats(index, start, chosen):
                continue
            chosen.append((index, start))
            self.far_run += queue is self.far
        self.budget -= len(chosen)
        return chosen


class RecoveryPlanner:
    """The keyframes and starting poses of recovery alignments, at most ``budget`` per frame.

    Candidates, most promising first: the other keyframes overlapping the prediction by at least
    ``min_view_overlap``, from the prediction, by decreasing promise (predicted overlap times the quality the last
    frame aligned to the keyframe scored: a keyframe seen recently under similar light first); the keyframe tried
    first, from its own pose and from the last tracked pose (a jump the prediction missed); those other keyframes from
    their own pose; then the keyframes away from the prediction from their own pose, in an order that moves on with
    every recovery, so that a lost tracker tries the whole map over successive frames. :meth:`search` hands them out
    (:class:`RecoverySearch`); :meth:`candidates` is the single batch of ``batch=None``.

    Args:
        budget: recovery alignments per frame at most, ``>= 0``.
        min_view_overlap: smallest predicted overlap of a keyframe tried from the prediction.
        batch: alignments run at once by :meth:`recover`, ``>= 1``, or ``None`` for all :meth:`candidates` at once.
    """

    def __init__(self, budget: int = 4, min_view_overlap: float = 0.3, batch: int | None = 2) -> None:
        self.budget = budget
        self.min_view_overlap = min_view_overlap
        self.batch = batch
        self.reset()

    def reset(self) -> None:
        """Start the far keyframes' turn from the first again."""
        self._offset = 0

    def _split(self, order: list[int], overlaps: Tensor) -> tuple[int, list[int], list[int]]:
        best, others = order[0], order[1:]
        near = [j for j in others if float(overlaps[j]) >= self.min_view_overlap]
        far = sorted(j for j in others if float(overlaps[j]) < self.min_view_overlap)
        return best, near, far

    def _in_turn(self, far: list[int]) -> list[int]:
        shift = self._offset % len(far) if far else 0
        return far[shift:] + far[:shift]

    def search(
        self,
        keyframes: KeyframeMap,
        order: list[int],
        overlaps: Tensor,
        prediction: Tensor,
        last: Tensor | None,
        first: Tensor,
        first_accepted: bool,
        batch: int,
    ) -> RecoverySearch:
        """The recovery of a frame whose first alignment (keyframe ``order[0]`` from ``prediction``, not strong) ended
        at ``first``, as a :class:`RecoverySearch` of ``batch`` alignments at a time.

        Args:
            keyframes: the map.
            order: keyframe indices from :func:`keyframe_order`, the first the one already tried.
            overlaps: ``(N,)`` predicted overlap with each keyframe.
            prediction: ``(3, 3)`` predicted rotation of the frame (the first attempt's start).
            last: ``(3, 3)`` last tracked rotation, or ``None``.
            first: ``(3, 3)`` rotation the first alignment ended at.
            first_accepted: whether it was accepted.
            batch: alignments run at once, ``>= 1``.
        """
        best, near, far = self._split(order, overlaps)
        near = sorted(near, key=lambda j: -float(overlaps[j]) * keyframes[j].last_quality)
        queue = [(j, prediction) for j in near] + [(best, keyframes[best].rotation)]
        if last is not None:
            queue.append((best, last))
        queue += [(j, keyframes[j].rotation) for j in near]
        far_queue = [(j, keyframes[j].rotation) for j in self._in_turn(far)]
        search = RecoverySearch(queue, far_queue, self.budget, batch, float(keyframes.K[0, 0]))
        accepted = torch.tensor([first_accepted])
        search.record([best], [prediction], first[None], accepted, torch.zeros_like(accepted))
        return search

    def finish(self, search: RecoverySearch) -> None:
        """Move the far keyframes' turn on by those ``search`` tried."""
        self._offset += search.far_run

    def recover(
        self,
        align: Callable[[list[int], list[Tensor]], Attempts],
        first: Attempts,
        keyframes: KeyframeMap,
        order: list[int],
        overlaps: Tensor,
        prediction: Tensor,
        last: Tensor | None,
    ) -> Attempts:
        """The recovery of a frame whose first alignment ``first`` (keyframe ``order[0]`` from ``prediction``) is not
        strong: ``first`` joined by the recovery alignments run, ``batch`` at a time through :meth:`search` or, with
        ``batch=None``, all :meth:`candidates` at once.

        Args:
            align: aligns the frame to keyframe indices from ``(3, 3)`` starting rotations, as one batch.
            first: the first alignment (one entry).
            keyframes: the map.
            order: keyframe indices from :func:`keyframe_order`, the first the one already tried.
            overlaps: ``(N,)`` predicted overlap with each keyframe.
            prediction: ``(3, 3)`` predicted rotation of the frame (the first attempt's start).
            last: ``(3, 3)`` last tracked rotation, or ``None``.
        """
        if self.batch is None:  # every candidate in one batch
            indices, inits = self.candidates(keyframes, order, overlaps, prediction, last)
            return first + align(indices, inits) if indices else first
        accepted = bool(first.accepted[0])
        search = self.search(keyframes, order, overlaps, prediction, last, first.rotations[0], accepted, self.batch)
        attempts = first
        while not search.settled and (chosen := search.next_batch()):
            indices, inits = [j for j, _ in chosen], [init for _, init in chosen]
            found = align(indices, inits)
            search.record(indices, inits, found.rotations, found.accepted, found.strong)
            attempts = attempts + found
        self.finish(search)
        return attempts

    def candidates(
        self,
        keyframes: KeyframeMap,
        order: list[int],
        overlaps: Tensor,
        prediction: Tensor,
        last: Tensor | None,
    ) -> tuple[list[int], list[Tensor]]:
        """Keyframe indices and ``(3, 3)`` initial world-from-camera rotations of one batch of at most ``budget``
        alignments, all run together (``recovery_batch=None``): the keyframe tried first, now from its own pose (and
        from the last tracked pose when the prediction moved away from it); then the other keyframes overlapping the
        prediction (most overlap first), from the prediction and from their own pose; then (at least one slot while
        ``budget > 1``) the remaining keyframes from their own pose, taken in turn.

        Args:
            keyframes: the map.
            order: keyframe indices from :func:`keyframe_order`, the first the one already tried.
            overlaps: ``(N,)`` predicted overlap with each keyframe.
            prediction: ``(3, 3)`` predicted rotation of the frame (the first attempt's start).
            last: ``(3, 3)`` last tracked rotation, or ``None``.
        """
        best, near, far = self._split(order, overlaps)
        pairs = [(best, keyframes[best].rotation)]  # the keyframe tried first, now from its own pose
        if last is not None and not torch.equal(last, prediction):
            pairs.append((best, last))
        for j in near:
            pairs += [(j, prediction), (j, keyframes[j].rotation)]
        # At least one slot for the keyframes away from the prediction, taken in turn.
        slots = min(len(far), max(1 if self.budget > 1 else 0, self.budget - len(pairs)))
        pairs = pairs[: self.budget - slots]
        if slots:
            far = self._in_turn(far)
            self._offset += slots
            pairs += [(j, keyframes[j].rotation) for j in far[:slots]]
        return [j for j, _ in pairs], [init for _, init in pairs]
