"""Acceptance on distinct evidence of a frame the global search found (``TrackerConfig.search_ratio``).

The tracker's checks judge an alignment by its gradient correlation at half resolution (``min_quality``). A
photograph taken far from the map can fail it and still be found beyond doubt: parallax, moving water or foliage
decorrelate the fine gradients of a correct alignment. The search has other evidence: it aligns its few best grid
rotations, the strongest alternatives of the whole grid, so it knows whether one result stands out, as a feature
matcher's ratio test knows whether a match beats the next best (Lowe, IJCV 2004). Of the search's alignments,
the one of highest *score* ``max(quality, correlation)`` (its gradient correlation at half resolution, the
tracker's quality, and at the search's coarse scale, where a few pixels of parallax are below a pixel) is accepted
on evidence when

1. it is sound (finite, the finest level ran and did not fail: ``Attempts.sound`` of
   :class:`~kornia_lk.mosaic.tracked.Attempts`) and at least ``min_overlap`` (the tracker's ``min_view_overlap``) of
   the keyframe lies inside the frame;
2. its score passes the tracker's own gate ``min_quality``;
3. the search supports it: LK ended within two grid steps of its start, in the basin that start stands for (or
   another alignment that did so ended within :data:`~kornia_lk.mosaic.recovery.AGREE_PIXELS` of it: several
   starts may converge to one pose, and the highest score among them is a matter of rounding). An alignment that
   slid further found a pose the grid did not rank; on unrelated photographs such slides ended where a
   quarter of the keyframe or less was in view, and the correlation of few pixels is high by chance. Where this
   is the only condition that fails, the search aligns once more from the grid point nearest the candidate's
   end (:meth:`~kornia_lk.mosaic.search.RotationSearch.recover`): that start lies in the end's basin, and the
   candidate is supported if LK from it ends there too;
4. it is distinct, by Lowe's ratio test on the distance ``d = sqrt(2 (1 - score))`` between the normalised gradient
   fields (a correlation is the cosine of their angle): ``d`` is at most ``ratio`` (Lowe's 0.8 by default) times the
   distance of every other alignment of the search that ended more than two grid steps away (another basin); with
   no such alignment there is no evidence, and no acceptance;
5. it is new: no sound alignment from the prediction or the recovery (run before the search, and refused by the
   checks) ended within two grid steps of it. Where the tracker's own alignments already reached that pose, the
   checks have judged it, and the evidence does not overrule them: under a lighting change every start can
   converge to one biased minimum (a video frame of the courbevoie steps sequence, 3.5 degrees from the truth, from
   the prediction and from five of six search starts alike), which the ratio test rewards; the photographs found on
   evidence had been reached by none of those (their ends 160-760 px away).

A frame of another scene has no distinct result (its alignments' scores are alike, condition 4, and low,
condition 2) and is still reported lost; nor is a repetitive scene whose second basin scores close to the first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from torch import Tensor

from kornia_lk.mosaic.recovery import AGREE_PIXELS, shift_pixels
from kornia_lk.mosaic.tracked import Attempts

__all__ = [
    "SearchEvidence",
    "Verdict",
    "accept_on_evidence",
    "choose_on_evidence",
    "gradient_distance",
    "reached_before",
]


@dataclass(frozen=True)
class SearchEvidence:
    """What the search knows of one of its alignments.

    Attributes:
        quality: its gradient correlation at the tracker's quality level (``Attempts.quality``).
        correlation: its gradient correlation at the search's coarse scale (``-inf`` where too little overlaps).
        shift: pixels between its start and its end (:func:`~kornia_lk.mosaic.recovery.shift_pixels`).
        overlap: fraction of the keyframe inside the frame at the end.
        sound: finite and did not fail.
    """

    quality: float
    correlation: float
    shift: float
    overlap: float
    sound: bool

    @property
    def score(self) -> float:
        """``max(quality, correlation)``: the better of its two scales (``-inf`` when unsound)."""
        return max(self.quality, self.correlation) if self.sound else float("-inf")


def gradient_distance(score: float) -> float:
    """The distance ``sqrt(2 (1 - score))`` between two unit vectors whose cosine is ``score`` (``inf`` for ``-inf``).

    Example:
        >>> gradient_distance(1.0), round(gradient_distance(0.0) ** 2, 6), gradient_distance(-1.0)
        (0.0, 2.0, 2.0)
    """
    return math.sqrt(2.0 * (1.0 - min(score, 1.0))) if score > -math.inf else math.inf


@dataclass(frozen=True)
class Verdict:
    """The evidence rule's outcome for the search's alignments of one frame.

    Attributes:
        index: the alignment accepted on evidence, or ``None``.
        candidate: the alignment of highest score (``None`` when none is sound).
        score: its score.
        runner_up: the highest score of the alignments ending more than two grid steps from it (``-inf`` without).
        supported: condition 3 held (the candidate, or an alignment ending with it, ended within two grid steps of
            its start).
        distance_ratio: ``gradient_distance(score) / gradient_distance(runner_up)`` (``inf`` without a runner-up).
        reached: condition 5 failed: an alignment run before the search ended within two grid steps of the
            candidate (see :func:`reached_before`).
    """

    index: int | None
    candidate: int | None
    score: float
    runner_up: float
    supported: bool
    distance_ratio: float = math.inf
    reached: bool = False


def choose_on_evidence(
    evidence: Sequence[SearchEvidence],
    ends: Tensor,
    focal: float,
    apart: float,
    ratio: float,
    min_quality: float,
    min_overlap: float,
) -> Verdict:
    """The four conditions of :mod:`~kornia_lk.mosaic.evidence` on the search's alignments of one frame.

    Args:
        evidence: one :class:`SearchEvidence` per alignment.
        ends: ``(B, 3, 3)`` world-from-camera rotations they ended at.
        focal: focal length in pixels.
        apart: two grid steps, in pixels.
        ratio: largest ratio of the distances (condition 4) of a distinct result, in ``(0, 1)``.
        min_quality: the tracker's quality gate.
        min_overlap: smallest overlap of the keyframe with the frame.

    Example:
        >>> import torch
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> ends = pan_tilt_rotation(torch.tensor([0.0, 0.5]))  # two basins, 50 px apart at focal 100
        >>> clear = [SearchEvidence(0.2, 0.9, 3.0, 0.2, True), SearchEvidence(0.1, 0.4, 4.0, 0.5, True)]
        >>> choose_on_evidence(clear, ends, 100.0, 10.0, 0.8, 0.5, 0.15).index  # distances 0.45 against 1.10
        0
        >>> alike = [SearchEvidence(0.2, 0.6, 3.0, 0.2, True), SearchEvidence(0.1, 0.5, 4.0, 0.5, True)]
        >>> print(choose_on_evidence(alike, ends, 100.0, 10.0, 0.8, 0.5, 0.15).index)  # 0.89 against 1.00
        None
    """
    scores = [item.score for item in evidence]
    if not evidence or max(scores) == float("-inf"):
        return Verdict(None, None, float("-inf"), float("-inf"), False)
    k = max(range(len(scores)), key=lambda i: scores[i])
    best = evidence[k]
    shifts = shift_pixels(ends[k], ends, focal).tolist()
    others = [scores[j] for j in range(len(evidence)) if j != k and shifts[j] > apart and evidence[j].sound]
    runner_up = max(others, default=float("-inf"))
    same = [j for j in range(len(evidence)) if shifts[j] <= AGREE_PIXELS and evidence[j].sound]
    supported = any(evidence[j].shift <= apart for j in same)
    distance_ratio = gradient_distance(best.score) / gradient_distance(runner_up) if others else math.inf
    distinct = distance_ratio <= ratio
    accepted = best.overlap >= min_overlap and best.score >= min_quality and supported and distinct
    return Verdict(k if accepted else None, k, best.score, runner_up, supported, distance_ratio)


def reached_before(verdict: Verdict, before: Attempts, ends: Tensor, focal: float, apart: float) -> Verdict:
    """``verdict`` refused by condition 5 where a sound alignment of ``before`` (the frame's alignments before the
    search) ended within ``apart`` pixels (two grid steps) of the accepted one; else ``verdict`` itself.

    Args:
        verdict: the search's :class:`Verdict`.
        before: the alignments run before the search.
        ends: ``(B, 3, 3)`` world-from-camera rotations the search's alignments ended at.
        focal: focal length in pixels.
        apart: two grid steps, in pixels.
    """
    if verdict.index is None or not len(before.indices):
        return verdict
    assert before.sound is not None
    near = shift_pixels(ends[verdict.index], before.rotations, focal) <= apart
    if not bool((near & before.sound).any()):
        return verdict
    return replace(verdict, index=None, reached=True)


def accept_on_evidence(attempts: Attempts, verdict: Verdict) -> Attempts:
    """``attempts`` (the search's alignments) with the one the ``verdict`` chose accepted; unchanged where it chose
    none or one of them already passed the tracker's checks. An alignment accepted this way stays weak (not strong):
    it failed the tracker's checks."""
    if verdict.index is None or bool(attempts.accepted.any()):
        return attempts
    accepted = attempts.accepted.clone()
    accepted[verdict.index] = True
    return replace(attempts, accepted=accepted)
