"""A consistent keyframe map: every pair of overlapping keyframes aligned, then the keyframe rotations refined
jointly.

While tracking, each keyframe is aligned only to the keyframe it was tracked against (its *parent*), so the error
of a chain of keyframes adds up: where a loop or a second row of the sequence comes back to old keyframes, the
panorama shows a seam. :func:`refine_map` closes it after tracking:

1. Every pair of keyframes whose views overlap by at least ``refine_overlap`` (the parents' pairs always) is
   aligned with the tracker's LK layer, the older keyframe as template (its prepared template, kept since it
   joined the map) and the newer one as reference, from the relative rotation of their current poses, in batches
   (:func:`align_keyframe_pairs`). An alignment is kept when it passes the tracker's own checks
   (:meth:`~kornia_lk.mosaic.tracked.Attempts.judge`); a parent's pair that fails them keeps the relative
   rotation it was tracked with, so the graph stays connected.
2. The keyframe rotations are refined over that graph (:func:`~kornia_lk.mosaic.graph.refine_rotations`, the
   first keyframe fixed, Huber weights beyond :data:`REFINE_HUBER_DEGREES`).
3. The map takes the refined rotations, and every frame of the history the correction of the keyframe it was
   tracked against (``R_f <- R_k' R_k^T R_f``: it was measured relative to that keyframe); a keyframe's own frame
   takes its refined rotation, a lost frame the pose of the tracked frame before it.

Call it once, after the sequence (``kornia-lk mosaic`` does unless ``--no-refine``); the tracker's motion model
is not updated, so frames tracked afterwards start from their unrefined prediction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from kornia.geometry.liegroup import So3
from torch import Tensor

from kornia_lk.mosaic.graph import GraphRefinement, mean_degrees, refine_rotations
from kornia_lk.mosaic.keyframes import KeyframeMap
from kornia_lk.mosaic.quality import warped_gradient_ncc
from kornia_lk.mosaic.tracked import Attempts, TrackedFrame
from kornia_lk.pyramids import PyramidLevel
from kornia_lk.warps import Rotation

__all__ = [
    "PAIR_BATCH",
    "REFINE_HUBER_DEGREES",
    "MapRefinement",
    "align_keyframe_pairs",
    "keyframe_pairs",
    "refine_map",
]

#: Edge angle (degrees) beyond which an edge's weight falls as ``threshold / angle`` (Huber).
REFINE_HUBER_DEGREES = 1.0
#: Keyframe pairs aligned in one batch.
PAIR_BATCH = 8


@dataclass
class MapRefinement:
    """What :func:`refine_map` did.

    Attributes:
        edges: ``(E, 2)`` keyframe pairs ``(i, j)`` of the graph (``i < j``).
        measured: ``(E, 3, 3)`` their measured ``R_i^T R_j``.
        aligned: ``(E,)`` bool, the pair's alignment was accepted (else a parent's tracked relative rotation).
        parent: ``(E,)`` bool, ``i`` is the keyframe ``j`` was tracked against.
        pairs_tried: keyframe pairs aligned.
        graph: the :class:`~kornia_lk.mosaic.graph.GraphRefinement` (``None`` when there was no edge).
        rotations_before: ``(N, 3, 3)`` keyframe rotations before.
        rotations_after: ``(N, 3, 3)`` after.
    """

    edges: Tensor
    measured: Tensor
    aligned: Tensor
    parent: Tensor
    pairs_tried: int
    graph: GraphRefinement | None
    rotations_before: Tensor
    rotations_after: Tensor

    def record(self) -> dict[str, Any]:
        """A JSON-ready summary: pairs, and the mean and largest edge angle (degrees) before and after; the loop
        edges (aligned pairs that are not parents) separately."""
        graph = self.graph
        before = graph.residuals_before if graph is not None else self.edges.new_zeros(0, dtype=torch.float64)
        after = graph.residuals_after if graph is not None else before
        loop = self.aligned & ~self.parent
        change = _angles(self.rotations_before, self.rotations_after)

        def largest(angles: Tensor) -> float:
            return math.degrees(float(angles.max())) if angles.numel() else math.nan

        return {
            "keyframes": int(self.rotations_before.shape[0]),
            "pairs_aligned": self.pairs_tried,
            "pairs_accepted": int(self.aligned.sum()),
            "loop_edges": int(loop.sum()),
            "mean_edge_degrees_before": mean_degrees(before),
            "mean_edge_degrees_after": mean_degrees(after),
            "max_edge_degrees_before": largest(before),
            "max_edge_degrees_after": largest(after),
            "mean_loop_edge_degrees_before": mean_degrees(before[loop]),
            "mean_loop_edge_degrees_after": mean_degrees(after[loop]),
            "max_keyframe_change_degrees": largest(change),
            "iterations": graph.iterations if graph is not None else 0,
        }


def _angles(a: Tensor, b: Tensor) -> Tensor:
    """Angles (radians) between rotations ``(..., 3, 3)``."""
    trace = (a.double().transpose(-1, -2) @ b.double()).diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.acos(((trace - 1.0) / 2.0).clamp(-1.0, 1.0))


def keyframe_pairs(keyframes: KeyframeMap, min_overlap: float, parents: dict[int, int]) -> list[tuple[int, int]]:
    """Pairs ``(i, j)``, ``i < j``, of keyframes whose views overlap by at least ``min_overlap`` (the larger of the
    two fractions, :func:`~kornia_lk.mosaic.view_overlap`), plus every ``(parents[j], j)``."""
    count = len(keyframes)
    if count < 2:
        return []
    overlaps = keyframes.overlaps(keyframes.rotations)  # (N, N): view of row seen by column
    overlaps = torch.maximum(overlaps, overlaps.T)
    pairs = {(i, j) for i in range(count) for j in range(i + 1, count) if float(overlaps[i, j]) >= min_overlap}
    pairs |= {(min(p, j), max(p, j)) for j, p in parents.items() if 0 <= p < count and p != j}
    return sorted(pairs)


def _batched(levels: list[PyramidLevel]) -> PyramidLevel:
    return levels[0].with_features(torch.cat([level.features for level in levels]))


def align_keyframe_pairs(tracker: Any, pairs: list[tuple[int, int]]) -> tuple[Tensor, Tensor]:
    """Align keyframe ``i`` (template) to keyframe ``j`` (reference) for every pair, ``PAIR_BATCH`` at a time.

    Args:
        tracker: a :class:`~kornia_lk.mosaic.RotationTracker` with a map of at least two keyframes.
        pairs: ``(i, j)`` keyframe indices.

    Returns:
        ``(measured, accepted)``: ``(P, 3, 3)`` measured ``R_i^T R_j`` and ``(P,)`` bool, the tracker's checks
        passed (:meth:`~kornia_lk.mosaic.tracked.Attempts.judge`).
    """
    keyframes: KeyframeMap = tracker.map
    rotations = keyframes.rotations
    measured, accepted = [], []
    for start in range(0, len(pairs), PAIR_BATCH):
        chunk = pairs[start : start + PAIR_BATCH]
        first, second = [i for i, _ in chunk], [j for _, j in chunk]
        R_i, R_j = rotations[first], rotations[second]
        init = Rotation(tracker.K).from_rotation_matrix(R_j.transpose(-1, -2) @ R_i)  # R = R_j^T R_i
        depth = len(keyframes[0].levels)
        references = [_batched([keyframes[j].levels[level] for j in second]) for level in range(depth)]
        with torch.no_grad():
            result = tracker.lk.align_levels(keyframes.templates(first), references, init)
            relative = So3.exp(result.params).matrix()
            scores = _batched([keyframes[j].score_level for j in second])
            quality, _ = warped_gradient_ncc(keyframes.score_levels(first), scores, result.matrix)
        attempts = Attempts.judge(first, R_j, result, quality, tracker.config)
        measured.append(relative.transpose(-1, -2))
        accepted.append(attempts.accepted)
    return torch.cat(measured), torch.cat(accepted)


def _parents(tracker: Any) -> dict[int, int]:
    """Keyframe index -> index of the keyframe it was tracked against (the first keyframe has none)."""
    by_frame = {keyframe.frame_index: k for k, keyframe in enumerate(tracker.map)}
    history: list[TrackedFrame] = tracker.history
    return {
        k: history[frame].keyframe_index
        for frame, k in by_frame.items()
        if frame < len(history) and history[frame].keyframe_index >= 0
    }


def _update_history(tracker: Any, before: Tensor, after: Tensor) -> None:
    """Every frame takes the correction of the keyframe it was tracked against (keyframes their own pose)."""
    by_frame = {keyframe.frame_index: k for k, keyframe in enumerate(tracker.map)}
    corrections = after @ before.transpose(-1, -2)  # R_k' R_k^T
    last = None
    for n, frame in enumerate(tracker.history):
        if frame.tracked and frame.index in by_frame:
            rotation = after[by_frame[frame.index]]
        elif frame.tracked and 0 <= frame.keyframe_index < after.shape[0]:
            rotation = corrections[frame.keyframe_index] @ frame.rotation
        elif frame.tracked or last is None:
            rotation = frame.rotation
        else:
            rotation = last
        last = rotation if frame.tracked else last
        tracker.history[n] = dataclasses.replace(frame, rotation=rotation.clone())


def refine_map(tracker: Any) -> MapRefinement | None:
    """Align every overlapping keyframe pair and refine the keyframe rotations of ``tracker`` jointly, in place.

    Args:
        tracker: a :class:`~kornia_lk.mosaic.RotationTracker` after tracking; its settings ``refine`` (``False``:
            nothing is done) and ``refine_overlap`` apply.

    Returns:
        The :class:`MapRefinement`, or ``None`` when ``refine`` is off or the map has fewer than two keyframes.

    Example:
        >>> from kornia_lk.mosaic import RotationTracker
        >>> tracker = RotationTracker(fov=60.0)
        >>> refine_map(tracker) is None  # nothing tracked yet
        True
    """
    config = tracker.config
    keyframes: KeyframeMap | None = tracker.map
    if not config.refine or keyframes is None or len(keyframes) < 2:
        return None
    parents = _parents(tracker)
    pairs = keyframe_pairs(keyframes, config.refine_overlap, parents)
    before = keyframes.rotations.clone()
    measured, accepted = align_keyframe_pairs(tracker, pairs)
    is_parent = torch.tensor([parents.get(j) == i for i, j in pairs], dtype=torch.bool, device=accepted.device)
    tracked = before[[i for i, _ in pairs]].transpose(-1, -2) @ before[[j for _, j in pairs]]
    keep = accepted | is_parent
    measured = torch.where(accepted[:, None, None], measured, tracked)[keep]
    edges = torch.tensor(pairs, dtype=torch.long).view(-1, 2)[keep.cpu()]
    aligned, is_parent = accepted[keep], is_parent[keep]
    graph = None
    after = before
    if edges.shape[0]:
        huber = math.radians(REFINE_HUBER_DEGREES)
        graph = refine_rotations(before, edges.to(before.device), measured, huber=huber)
        after = graph.rotations
        keyframes.set_rotations(after)
        _update_history(tracker, before, after)
    return MapRefinement(edges, measured, aligned, is_parent, len(pairs), graph, before, after.clone())
