"""The settings of :class:`~kornia_lk.mosaic.RotationTracker`: one typed dataclass, the one place of their defaults."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

__all__ = ["MOTION_MODELS", "QUALITY_SOURCES", "SEARCH_RANKS", "TrackerConfig"]

#: Pose predictions accepted by :class:`~kornia_lk.mosaic.RotationTracker`.
MOTION_MODELS = ("constant_velocity", "constant_pose")

#: What :class:`~kornia_lk.mosaic.RotationTracker` scores alignments on.
QUALITY_SOURCES = ("image", "features")

#: How the global search ranks its grid of rotations (:class:`~kornia_lk.mosaic.search.RotationSearch`).
SEARCH_RANKS = ("correlation", "cost")


@dataclass(frozen=True)
class TrackerConfig:
    """Settings of a :class:`~kornia_lk.mosaic.RotationTracker` (what it does with each is told there, by step).

    The camera (``K``), the pyramid, the device and the dtype are the tracker's constructor arguments, not settings.
    Every value is checked here, once; a bad one raises ``ValueError`` naming the field and its rule.

    Attributes:
        fov: horizontal field of view in degrees, in ``(0, 180)``, from which the tracker builds ``K`` once the
            first frame's size is known (principal point at the centre, square pixels); ``None`` when ``K`` is
            given.
        iterations: LK iterations per level, one int or one per level (finest first), each ``>= 0``.
        keyframe_overlap: a tracked frame overlapping every keyframe less than this becomes a keyframe, in
            ``(0, 1]``.
        refresh_ratio: a strong frame scoring below this fraction of its keyframe's best score becomes a keyframe,
            in ``(0, 1]``; ``None`` adds keyframes on overlap alone.
        keyframe_quality: smallest score of a *strong* alignment (one that may refresh the map and measure the rate
            of turn), in ``[min_quality, 1]``.
        min_quality: smallest :func:`~kornia_lk.mosaic.warped_gradient_ncc` score of an accepted alignment, in
            ``[-1, 1]``.
        min_view_overlap: smallest fraction of the keyframe's pixels inside the frame for an accepted alignment,
            and smallest predicted overlap of a keyframe tried near the prediction in recovery, in ``[0, 1)``. (Not
            the LK layer's ``min_overlap``, which stops a sample leaving the image; pass that in ``lk_options``.)
        quality_level: 0-based level index (0 is the finest) on which alignments are scored: of the RGB Gaussian
            pyramid with ``quality_source="image"``, of the alignment pyramid (clamped to its depth) with
            ``"features"``; ``>= 0``.
        quality_source: ``"image"`` or ``"features"`` (:data:`QUALITY_SOURCES`).
        motion_model: ``"constant_velocity"`` or ``"constant_pose"`` (:data:`MOTION_MODELS`).
        coast_frames: lost frames in a row over which ``"constant_velocity"`` keeps predicting motion, ``>= 0``.
        recovery_budget: recovery alignments per frame at most (besides the first alignment), ``>= 0``; 0 turns
            recovery off. It bounds the cost of a hard frame: each costs about one alignment.
        recovery_batch: recovery alignments run at once, in order of promise, stopping after the first batch that
            holds a strong alignment, ``>= 1``; ``None`` runs all ``recovery_budget`` candidates in one batch (in a
            fixed order, repeats included: the exhaustive search of earlier versions) and keeps the best.
        search: when the prediction and the recovery give no accepted alignment, search rotations around the last
            pose and every keyframe (:class:`~kornia_lk.mosaic.search.RotationSearch`) before reporting the frame
            lost; ``False`` reports it lost there.
        search_starts: full alignments the search runs at most (its best grid rotations), ``>= 1``.
        search_spacing: the search grid's step in pixels of the coarsest level searched, ``> 0``.
        search_levels: coarsest levels whose cost ranks the search grid with ``search_rank="cost"``, ``>= 1``.
        search_roll: largest roll searched, degrees in ``[0, 90)`` (0: pan and tilt only).
        search_rank: how the search grid is ranked, one of :data:`SEARCH_RANKS`: ``"correlation"`` (the gradient
            correlation, the measure the quality check thresholds, of gray levels at the coarsest level's stride) or
            ``"cost"`` (the LK cost of the coarsest ``search_levels`` levels,
            :meth:`~kornia_lk.lk.LucasKanade.cost_at`, over its median).
        search_ratio: accept a frame the search found on distinct evidence (:mod:`~kornia_lk.mosaic.evidence`):
            the best of the search's alignments passes ``min_quality`` at one of two scales and beats the others by
            Lowe's ratio test at this ratio of gradient distances, in ``(0, 1)``; ``None``: the search's alignments
            pass the tracker's checks only. Used with ``search_rank="correlation"``.
        search_wide_overlap: where the search finds nothing, search once more over the ring of rotations beyond
            its grid out to this overlap with a keyframe, the ring's alignments judged by the checks at this
            overlap instead of ``min_view_overlap`` (never on evidence): a photograph overlapping its neighbour by
            less than ``min_view_overlap``; in ``(0, min_view_overlap)``, or ``None``: no second search.
        search_wide_roll: largest roll the second search tries, degrees in ``[0, 90)``: a photograph held at
            another angle, found where it overlaps little; it runs only for a frame the first search missed.
        refine: after tracking, align every pair of overlapping keyframes and refine the keyframe rotations
            jointly (:func:`~kornia_lk.mosaic.consistency.refine_map`, which ``kornia-lk mosaic`` calls; tracking
            itself is the same either way); ``False`` keeps the poses as tracked.
        refine_overlap: smallest view overlap of a keyframe pair aligned for the refinement, in ``(0, 1]``.
        min_texture: smallest standard deviation of a frame's gray image (values in [0, 1]) for it to be tracked,
            ``>= 0``.
        overlap_grid: grid points per side on which view overlaps are measured, ``>= 1``.
        tol: LK step tolerance in level pixels, ``>= 0``.
        require_convergence: accept only alignments whose finest level converged; with ``False`` one that ran out
            of iterations is judged by its overlap and score alone.
        border_crop: level pixels removed from every side of every level of at least 16 pixels before alignment,
            ``>= 0``; ``None``: :data:`~kornia_lk.mosaic.CNN_BORDER_CROP` for the convolutional backbones, else 0.
        cache_templates: keep each keyframe's prepared template
            (:meth:`~kornia_lk.lk.LucasKanade.prepare`: gradients and their products, about twice the memory of its
            levels; on the CPU, levels of 32 channels or more also keep a channels-last copy of the template and its
            gradients for the gathered residual pass, about four times) so that alignments to it do not recompute
            them.
        lk_options: further :class:`~kornia_lk.LucasKanade` arguments (``robust``, ``damping``, ``border``,
            ``min_overlap``, ...), checked when the tracker builds its layer.

    Example:
        >>> config = TrackerConfig(min_quality=0.4)
        >>> config.min_quality, config.keyframe_overlap
        (0.4, 0.8)
        >>> TrackerConfig(keyframe_overlap=1.5)
        Traceback (most recent call last):
        ...
        ValueError: keyframe_overlap must be in (0, 1], got 1.5
    """

    fov: float | None = None
    iterations: int | Sequence[int] = 30
    keyframe_overlap: float = 0.8
    refresh_ratio: float | None = 0.85
    keyframe_quality: float = 0.7
    min_quality: float = 0.5
    min_view_overlap: float = 0.3
    quality_level: int = 1
    quality_source: str = "image"
    motion_model: str = "constant_velocity"
    coast_frames: int = 5
    recovery_budget: int = 4
    recovery_batch: int | None = 2
    search: bool = True
    search_starts: int = 4
    search_spacing: float = 2.0
    search_levels: int = 1
    search_roll: float = 0.0
    search_rank: str = "correlation"
    search_ratio: float | None = 0.8
    search_wide_overlap: float | None = 0.15
    search_wide_roll: float = 20.0
    refine: bool = True
    refine_overlap: float = 0.3
    min_texture: float = 0.01
    overlap_grid: int = 16
    tol: float = 1e-3
    require_convergence: bool = False
    border_crop: int | None = None
    cache_templates: bool = True
    lk_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.fov is not None and not 0.0 < self.fov < 180.0:
            raise ValueError(f"fov must be in (0, 180) degrees or None, got {self.fov}")
        if isinstance(self.iterations, numbers.Integral):
            if self.iterations < 0:
                raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        elif isinstance(self.iterations, Sequence) and not isinstance(self.iterations, str):
            if not self.iterations or any(not isinstance(n, numbers.Integral) or n < 0 for n in self.iterations):
                raise ValueError(f"iterations must be a non-empty sequence of ints >= 0, got {self.iterations!r}")
            object.__setattr__(self, "iterations", tuple(int(n) for n in self.iterations))
        else:
            raise ValueError(
                f"iterations must be an int or a sequence of ints (one per level), got {self.iterations!r}"
            )
        if not 0.0 < self.keyframe_overlap <= 1.0:
            raise ValueError(f"keyframe_overlap must be in (0, 1], got {self.keyframe_overlap}")
        if self.refresh_ratio is not None and not 0.0 < self.refresh_ratio <= 1.0:
            raise ValueError(f"refresh_ratio must be in (0, 1] or None, got {self.refresh_ratio}")
        if not -1.0 <= self.min_quality <= 1.0:
            raise ValueError(f"min_quality must be in [-1, 1], got {self.min_quality}")
        if not self.min_quality <= self.keyframe_quality <= 1.0:
            raise ValueError(
                f"keyframe_quality must be in [min_quality={self.min_quality}, 1], got {self.keyframe_quality}"
            )
        if not 0.0 <= self.min_view_overlap < 1.0:
            raise ValueError(f"min_view_overlap must be in [0, 1), got {self.min_view_overlap}")
        if self.quality_level < 0:
            raise ValueError(f"quality_level must be >= 0 (a 0-based level index), got {self.quality_level}")
        if self.quality_source not in QUALITY_SOURCES:
            raise ValueError(f"quality_source must be one of {QUALITY_SOURCES}, got {self.quality_source!r}")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {MOTION_MODELS}, got {self.motion_model!r}")
        if self.coast_frames < 0:
            raise ValueError(f"coast_frames must be >= 0, got {self.coast_frames}")
        if isinstance(self.recovery_budget, bool) or not isinstance(self.recovery_budget, numbers.Integral):
            raise ValueError(f"recovery_budget must be an int >= 0, got {self.recovery_budget!r}")
        if self.recovery_budget < 0:
            raise ValueError(f"recovery_budget must be an int >= 0, got {self.recovery_budget}")
        if self.recovery_batch is not None and (
            isinstance(self.recovery_batch, bool)
            or not isinstance(self.recovery_batch, numbers.Integral)
            or self.recovery_batch < 1
        ):
            raise ValueError(f"recovery_batch must be an int >= 1 or None, got {self.recovery_batch!r}")
        if not isinstance(self.search, bool):
            raise ValueError(f"search must be True or False, got {self.search!r}")
        for name in ("search_starts", "search_levels"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if not self.search_spacing > 0.0:
            raise ValueError(f"search_spacing must be > 0 (coarse level pixels), got {self.search_spacing}")
        for name in ("search_roll", "search_wide_roll"):
            if not 0.0 <= getattr(self, name) < 90.0:
                raise ValueError(f"{name} must be in [0, 90) degrees, got {getattr(self, name)}")
        if self.search_rank not in SEARCH_RANKS:
            raise ValueError(f"search_rank must be one of {SEARCH_RANKS}, got {self.search_rank!r}")
        if self.search_ratio is not None and not 0.0 < self.search_ratio < 1.0:
            raise ValueError(f"search_ratio must be in (0, 1) or None, got {self.search_ratio}")
        if self.search_wide_overlap is not None and not 0.0 < self.search_wide_overlap < self.min_view_overlap:
            raise ValueError(
                f"search_wide_overlap must be in (0, min_view_overlap={self.min_view_overlap}) or None, "
                f"got {self.search_wide_overlap}"
            )
        if not isinstance(self.refine, bool):
            raise ValueError(f"refine must be True or False, got {self.refine!r}")
        if not 0.0 < self.refine_overlap <= 1.0:
            raise ValueError(f"refine_overlap must be in (0, 1], got {self.refine_overlap}")
        if not self.min_texture >= 0.0:
            raise ValueError(f"min_texture must be >= 0, got {self.min_texture}")
        if self.overlap_grid < 1:
            raise ValueError(f"overlap_grid must be >= 1, got {self.overlap_grid}")
        if not self.tol >= 0.0:
            raise ValueError(f"tol must be >= 0, got {self.tol}")
        if self.border_crop is not None and self.border_crop < 0:
            raise ValueError(f"border_crop must be >= 0 or None, got {self.border_crop}")
        if not isinstance(self.lk_options, dict):
            raise ValueError(
                f"lk_options must be a dict of LucasKanade arguments, got {type(self.lk_options).__name__}"
            )
        object.__setattr__(self, "lk_options", dict(self.lk_options))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The names of the settings, in their order."""
        return tuple(f.name for f in fields(cls))

    def with_overrides(self, **overrides: Any) -> TrackerConfig:
        """A copy with ``overrides`` (field names) replaced, checked again.

        Raises:
            TypeError: an override is not a field name.

        Example:
            >>> TrackerConfig().with_overrides(min_quality=0.4) == TrackerConfig(min_quality=0.4)
            True
        """
        names = set(self.field_names())
        unknown = [name for name in overrides if name not in names]
        if unknown:
            hints = {
                "min_overlap": " (the tracker's is min_view_overlap)",
                "max_candidates": " (now recovery_budget)",
            }
            raise TypeError(
                "unknown tracker setting "
                + ", ".join(f"{name!r}{hints.get(name, '')}" for name in unknown)
                + f"; TrackerConfig fields are {', '.join(sorted(names))} (LucasKanade options go in lk_options)"
            )
        values = {name: getattr(self, name) for name in names}
        return TrackerConfig(**{**values, **overrides})
