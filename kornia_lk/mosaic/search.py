"""Global search over rotations for a frame the prediction and the recovery missed: a grid of pan, tilt (and roll)
offsets around the last pose and around every keyframe's pose, scored at the coarsest level without iterating, and
the few most promising rotations as starts for full alignments.

A large jump between photographs (a third of the field of view or more) or a return after a loss puts the frame far
outside the basin of the LK layer's coarsest level, so no start the tracker derives from its motion converges. The
grid's step is tied to that basin: ``spacing`` level pixels of the coarsest level searched, i.e.
``spacing * stride / f`` radians (``f`` the focal length in pixels), so that every pose within the grid's reach lies
within about ``spacing / 2`` coarse pixels of a grid point; its reach is tied to the field of view: every offset
whose view still overlaps the centre's by about ``min_overlap``. Each centre's grid is scored in one batch against
that keyframe, by default by the gradient correlation the tracker's quality check thresholds
(:func:`~kornia_lk.quality.warped_gradient_ncc`) on gray Gaussian levels of about the coarsest level's stride, so
that scoring costs the same for every pyramid (``rank="cost"``: the LK cost of the coarsest feature levels,
:meth:`~kornia_lk.lk.LucasKanade.cost_at`, over the median of the grid, which on real photographs favoured poses
where little texture overlaps, see ``docs/mosaic.md``), and at most ``starts`` full alignments run, most promising
first, no two from within two grid steps of each other: a hard frame costs a bounded time. Where none of those
alignments passes the tracker's checks, one may still be accepted on distinct evidence
(:mod:`~kornia_lk.mosaic.evidence`, ``ratio``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from kornia_lk.lk import LucasKanade
from kornia_lk.mosaic.config import SEARCH_RANKS, TrackerConfig
from kornia_lk.mosaic.evidence import SearchEvidence, Verdict, accept_on_evidence, choose_on_evidence, reached_before
from kornia_lk.mosaic.keyframes import KeyframeMap
from kornia_lk.mosaic.recovery import keyframe_order, shift_pixels
from kornia_lk.mosaic.search_grid import search_offsets
from kornia_lk.mosaic.tracked import Attempts
from kornia_lk.prepared import PreparedTemplate
from kornia_lk.pyramids import ImagePyramid, PyramidLevel
from kornia_lk.quality import warped_gradient_ncc
from kornia_lk.warps import Rotation

__all__ = ["FOUND", "MIN_GRID_POINTS", "RotationSearch", "SearchStart", "search_offsets"]

#: How a tracked frame's pose was found (``TrackedFrame.found``): from the prediction or the
#: recovery, by the global search while tracking, by the global search after lost frames, or not at all.
FOUND = ("tracked", "searched", "relocalised", "lost")

#: Grid points scored at once by the gradient correlation.
CHUNK = 256

#: A centre whose grid has fewer points overlapping the frame than this is not ranked (no median to compare with).
MIN_GRID_POINTS = 5


def _mean_focal(K: Tensor) -> float:
    """The mean of the focal lengths ``(fx + fy) / 2`` of ``(3, 3)`` intrinsics, in pixels."""
    return float(K[0, 0] + K[1, 1]) / 2.0


@dataclass(frozen=True)
class SearchStart:
    """A start for a full alignment found by :class:`RotationSearch`.

    Attributes:
        keyframe: index of the keyframe to align to.
        rotation: ``(3, 3)`` world-from-camera rotation of the frame to start from.
        score: its rank score, lower is more promising (minus the gradient correlation, or the cost over the median
            cost of its centre's grid).
    """

    keyframe: int
    rotation: Tensor
    score: float


class RotationSearch:
    """Scores a grid of rotations around the last pose and every keyframe on the coarsest level; the best are starts.

    Args:
        starts: full alignments the search hands out at most, ``>= 1``: a hard frame costs at most this many more.
        spacing: grid step in pixels of the coarsest level searched, ``> 0`` (about the half-width of its basin).
        levels: coarsest levels whose costs rank the grid (their scores are averaged), ``>= 1``.
        min_overlap: the grid reaches the offsets overlapping the centre's view by about this, and a grid point is
            ranked only where at least this fraction of the keyframe's coarsest level lands in the frame.
        roll: largest roll searched, radians (0: pan and tilt only).
        rank: ``"correlation"``: the gradient correlation (:func:`~kornia_lk.quality.warped_gradient_ncc`) of gray
            Gaussian levels at about the coarsest level's stride, what the tracker's quality check thresholds,
            insensitive to exposure and lowest where little texture overlaps; ``"cost"``: the LK cost of the
            ``levels`` coarsest levels
            (:meth:`~kornia_lk.lk.LucasKanade.cost_at`) over the median of the centre's grid.
        ratio: with ``rank="correlation"``, accept one of the search's alignments on distinct evidence
            (:mod:`~kornia_lk.mosaic.evidence`) at this ratio of gradient distances; ``None``: never.
        min_quality: the tracker's quality gate, which the evidence applies too.
        inner_overlap: search only the ring of the grid beyond the grid of this overlap (the second, wider search
            after a first one with ``min_overlap = inner_overlap`` found nothing); ``None``: the whole grid.

    Attributes:
        evidence: the :class:`~kornia_lk.mosaic.evidence.SearchEvidence` of each alignment of the last
            :meth:`recover` that judged evidence (empty before).
        verdict: that recover's :class:`~kornia_lk.mosaic.evidence.Verdict` (``None`` before).

    Example:
        >>> search = RotationSearch(starts=2)
        >>> search.starts, search.spacing
        (2, 2.0)
    """

    def __init__(
        self,
        starts: int = 4,
        spacing: float = 2.0,
        levels: int = 1,
        min_overlap: float = 0.3,
        roll: float = 0.0,
        rank: str = "correlation",
        ratio: float | None = None,
        min_quality: float = 0.5,
        inner_overlap: float | None = None,
    ) -> None:
        if starts < 1 or levels < 1 or not spacing > 0:
            raise ValueError(f"starts and levels must be >= 1 and spacing > 0, got {starts}, {levels}, {spacing}")
        if rank not in SEARCH_RANKS:
            raise ValueError(f"rank must be one of {SEARCH_RANKS}, got {rank!r}")
        self.starts, self.spacing, self.levels = int(starts), float(spacing), int(levels)
        self.min_overlap, self.roll = float(min_overlap), float(roll)
        self.rank, self.ratio, self.min_quality = rank, ratio, float(min_quality)
        if inner_overlap is not None and not self.min_overlap < inner_overlap < 1.0:
            raise ValueError(f"inner_overlap must be in (min_overlap={min_overlap}, 1) or None, got {inner_overlap}")
        self.inner_overlap = None if inner_overlap is None else float(inner_overlap)
        self.evidence: list[SearchEvidence] = []
        self.verdict: Verdict | None = None
        self._frame_gray: tuple[PyramidLevel, float] | None = None  # the last searched frame's gray level, stride
        self._offsets: tuple[tuple, Tensor] | None = None
        self._grays: dict[int, PyramidLevel] = {}  # keyframe index -> its gray level at the coarse stride

    @classmethod
    def of(cls, config: TrackerConfig) -> RotationSearch:
        """The search of a tracker's settings (``search_*`` and ``min_view_overlap``)."""
        roll = math.radians(config.search_roll)
        settings = (config.search_starts, config.search_spacing, config.search_levels, config.min_view_overlap, roll)
        evidence = {"ratio": config.search_ratio, "min_quality": config.min_quality}
        return cls(*settings, rank=config.search_rank, **evidence)

    @classmethod
    def wide_of(cls, config: TrackerConfig) -> RotationSearch | None:
        """The second, wider search of a tracker's settings: the ring out to ``search_wide_overlap`` beyond the
        first search's grid, its alignments judged by the tracker's checks at that overlap, never on evidence (with
        little of the keyframe in view the correlation of few pixels is high by chance), with rolls up to
        ``search_wide_roll``; ``None`` where ``search_wide_overlap`` is."""
        if config.search_wide_overlap is None:
            return None
        roll = math.radians(config.search_wide_roll)
        settings = (config.search_starts, config.search_spacing, config.search_levels, config.search_wide_overlap, roll)
        options = {"ratio": None, "min_quality": config.min_quality, "inner_overlap": config.min_view_overlap}
        return cls(*settings, rank=config.search_rank, **options)

    def recover(
        self,
        align: Callable[..., Attempts],
        attempts: Attempts,
        lk: LucasKanade,
        keyframes: KeyframeMap,
        frame: Tensor,
        levels: Sequence[PyramidLevel],
        last: Tensor | None,
    ) -> Attempts:
        """``attempts`` joined by the alignments from the search's starts (one batch; none when it finds none). The
        ring (``inner_overlap``) first judges ``attempts`` at its own overlap (an earlier alignment may have ended
        on a view overlapping less than the first search accepts): where one passes, it returns them, searching
        nothing.

        Args:
            align: aligns the frame to keyframe indices from ``(3, 3)`` starting rotations, as one batch, and
                judges them with the view overlap its third argument gives (this search's ``min_overlap``: the
                tracker's ``min_view_overlap``, or ``search_wide_overlap`` for the second search).
            attempts: the frame's alignments so far.
            lk: as in :meth:`search`.
            keyframes: as in :meth:`search`.
            frame: as in :meth:`search`.
            levels: as in :meth:`search`.
            last: as in :meth:`search`.
        """
        if self.inner_overlap is not None:  # the ring: first the alignments run so far, judged at its overlap
            judged = attempts.judged_at(self.min_overlap, self.min_quality)
            if bool(judged.accepted.any()):
                return judged
        starts = self.search(lk, keyframes, frame, levels, last)
        if not starts:
            return attempts
        keys, rotations = [start.keyframe for start in starts], [start.rotation for start in starts]
        found = align(keys, rotations, self.min_overlap)
        if self.ratio is not None and self.rank == "correlation":
            focal = _mean_focal(keyframes.K)
            self.evidence = self._evidence(keyframes, starts, found, focal)
            assert self._frame_gray is not None
            apart = 2.0 * self.spacing * self._frame_gray[1]
            settings = (self.ratio, self.min_quality, self.min_overlap)
            self.verdict = choose_on_evidence(self.evidence, found.rotations, focal, apart, *settings)
            confirm = self._confirmation(keyframes, starts, found, focal)
            if confirm is not None:  # support by construction: LK again from the grid point nearest the end
                more = align([confirm.keyframe], [confirm.rotation], self.min_overlap)
                self.evidence += self._evidence(keyframes, [confirm], more, focal)
                starts, found = [*starts, confirm], found + more
                self.verdict = choose_on_evidence(self.evidence, found.rotations, focal, apart, *settings)
            self.verdict = reached_before(self.verdict, attempts, found.rotations, focal, apart)
            found = accept_on_evidence(found, self.verdict)
        return attempts + found

    def _confirmation(
        self, keyframes: KeyframeMap, starts: list[SearchStart], found: Attempts, focal: float
    ) -> SearchStart | None:
        """Where the verdict fails condition 3 alone (the candidate slid more than two grid steps from its start,
        no alignment supports it, the other conditions hold), a start at the grid point of the candidate's keyframe
        nearest the candidate's end, whose basin the end lies in; else ``None``."""
        verdict = self.verdict
        if verdict is None or verdict.index is not None or verdict.candidate is None or verdict.supported:
            return None
        best = self.evidence[verdict.candidate]
        if best.overlap < self.min_overlap or best.score < self.min_quality or verdict.distance_ratio > self.ratio:
            return None
        assert self._frame_gray is not None
        keyframe = starts[verdict.candidate].keyframe
        grid = keyframes[keyframe].rotation @ self.offsets(keyframes.K, keyframes.size, self._frame_gray[1])
        nearest = int(shift_pixels(found.rotations[verdict.candidate], grid, focal).argmin())
        return SearchStart(keyframe, grid[nearest], math.nan)

    def _evidence(
        self, keyframes: KeyframeMap, starts: list[SearchStart], found: Attempts, focal: float
    ) -> list[SearchEvidence]:
        """The :class:`~kornia_lk.mosaic.evidence.SearchEvidence` of each of the search's alignments ``found``
        (``focal``: the map's mean focal length, pixels)."""
        assert self._frame_gray is not None and found.overlap is not None and found.sound is not None
        image, stride = self._frame_gray
        warp = Rotation(keyframes.K)
        evidence = []
        for i, start in enumerate(starts):
            end, sound = found.rotations[i], bool(found.sound[i])
            correlation = -math.inf
            if sound:
                params = warp.from_rotation_matrix((end.transpose(-1, -2) @ keyframes[start.keyframe].rotation)[None])
                template = self._gray(keyframes[start.keyframe].image, stride, start.keyframe)
                correlation = float(-self._correlation(warp, template, image, params)[0])
            shift = float(shift_pixels(start.rotation, end[None], focal)[0])
            quality, overlap = float(found.quality[i]), float(found.overlap[i])
            evidence.append(SearchEvidence(quality, correlation, shift, overlap, sound))
        return evidence

    def offsets(self, K: Tensor, size: tuple[int, int], stride: float) -> Tensor:
        """The grid's ``(G, 3, 3)`` offsets for a coarsest level of ``stride`` input pixels per level pixel
        (kept from one frame to the next)."""
        key = (tuple(K.flatten().tolist()), tuple(size), float(stride), K.device, K.dtype)
        if self._offsets is None or self._offsets[0] != key:
            focal = _mean_focal(K)
            spacing = self.spacing * stride / focal
            offsets = search_offsets(K, size, spacing, self.min_overlap, self.roll, self.inner_overlap)
            self._offsets = (key, offsets)
        return self._offsets[1]

    def _coarse(self, keyframes: KeyframeMap, index: int) -> PreparedTemplate | list[PyramidLevel]:
        keyframe = keyframes[index]
        if keyframe.prepared is None:
            return list(keyframe.levels[-self.levels :])
        p = keyframe.prepared
        weights = None if p.weights is None else p.weights[-self.levels :]
        return PreparedTemplate(p.levels[-self.levels :], p.states[-self.levels :], p.signature, weights)

    def _score(
        self, lk: LucasKanade, warp: Rotation, template: Any, coarse: list[PyramidLevel], params: Tensor
    ) -> Tensor:
        """``(G,)`` cost over the median cost of the grid (``inf`` where too little of the keyframe lands inside)."""
        depth = len(coarse)
        costs = lk.cost_at(template, coarse, params)
        cost = costs.cost[-depth:]  # (depth, G)
        valid = (costs.overlap[-1] >= self.min_overlap) & torch.isfinite(cost).all(0)
        if int(valid.sum()) < MIN_GRID_POINTS:
            return torch.full_like(cost[0], math.inf)
        median = cost[:, valid].median(dim=1).values.clamp_min(torch.finfo(cost.dtype).tiny)
        return torch.where(valid, (cost / median[:, None]).mean(0), torch.full_like(cost[0], math.inf))

    def _gray(self, image: Tensor, stride: float, keyframe: int | None = None) -> PyramidLevel:
        """The gray Gaussian level of ``image`` ``(1, 3, H, W)`` whose stride is about ``stride`` (at least 8 pixels a
        side), kept per keyframe: the correlation costs the same whatever pyramid the tracker aligns with."""
        if keyframe is not None and keyframe in self._grays:
            return self._grays[keyframe]
        depth = max(1, round(math.log2(max(stride, 1.0)))) + 1
        level = ImagePyramid(depth, mode="gray", min_size=8)(image.float())[-1]
        if keyframe is not None:
            self._grays[keyframe] = level
        return level

    def _correlation(self, warp: Rotation, template: PyramidLevel, reference: PyramidLevel, params: Tensor) -> Tensor:
        """``(G,)`` minus the gradient correlation of two gray levels (``inf`` where too little overlaps)."""
        scores = []
        for chunk in params.split(CHUNK):
            ncc, used = warped_gradient_ncc(template, reference, warp.matrix(chunk), min_valid=self.min_overlap)
            scores.append(torch.where(used >= self.min_overlap, -ncc, torch.full_like(ncc, math.inf)))
        return torch.cat(scores)

    @torch.no_grad()
    def search(
        self,
        lk: LucasKanade,
        keyframes: KeyframeMap,
        frame: Tensor,
        levels: Sequence[PyramidLevel],
        last: Tensor | None,
    ) -> list[SearchStart]:
        """The most promising starts (at most ``starts``, best first, no two within a grid step of each other).

        Args:
            lk: the tracker's LK layer (its :class:`~kornia_lk.warps.Rotation` warp and options).
            keyframes: the map; every keyframe is a centre, from its own pose.
            frame: ``(1, 3, H, W)`` the frame (scored with ``rank="correlation"``).
            levels: the frame's pyramid, finest first (batch 1; its coarsest level sets the grid's step, and is
                scored with ``rank="cost"``).
            last: ``(3, 3)`` last tracked pose, a centre too (against the keyframe that overlaps it most), or
                ``None``.
        """
        if not len(keyframes):
            return []
        depth = min(self.levels, len(levels))
        coarse = list(levels[-depth:])
        stride = float(max(coarse[-1].stride))
        offsets = self.offsets(keyframes.K, keyframes.size, stride)
        if not len(offsets):
            return []
        warp = Rotation(keyframes.K)
        image = self._gray(frame, stride) if self.rank == "correlation" else None
        self._frame_gray = None if image is None else (image, stride)
        centres = [(j, keyframes[j].rotation) for j in range(len(keyframes))]
        if last is not None:
            centres.insert(0, (keyframe_order(keyframes.overlaps(last))[0], last))
        scores, owners, poses = [], [], []
        for index, centre in centres:
            poses_c = centre @ offsets  # (G, 3, 3) R_wf
            params = warp.from_rotation_matrix(poses_c.transpose(-1, -2) @ keyframes[index].rotation)
            template = self._coarse(keyframes, index)
            if self.rank == "cost":
                score = self._score(lk, warp, template, coarse, params)
            else:
                score = self._correlation(warp, self._gray(keyframes[index].image, stride, index), image, params)
            if not bool(torch.isfinite(score).any()):
                continue
            scores.append(score)
            owners.append(torch.full_like(score, index, dtype=torch.long))
            poses.append(poses_c)
        if not scores:
            return []
        score, owner, pose = torch.cat(scores), torch.cat(owners), torch.cat(poses)
        focal = _mean_focal(keyframes.K)
        apart = 2.0 * self.spacing * stride  # input pixels: two grid steps
        chosen: list[SearchStart] = []
        for k in torch.argsort(score, stable=True).tolist():
            if not math.isfinite(float(score[k])) or len(chosen) == self.starts:
                break
            picked = [start.rotation for start in chosen]
            if picked and bool((shift_pixels(pose[k], torch.stack(picked), focal) < apart).any()):
                continue
            chosen.append(SearchStart(int(owner[k]), pose[k], float(score[k])))
        return chosen
