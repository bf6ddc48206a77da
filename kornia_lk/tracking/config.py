"""The settings of :class:`~kornia_lk.tracking.PlanarTracker`: one typed dataclass, the one place of their defaults."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from kornia_lk.checks import check_number
from kornia_lk.pyramids.resize import fit_size
from kornia_lk.quality import GOOD_QUALITY

__all__ = ["MOTION_MODELS", "TRACKING_WARPS", "TrackingConfig"]

#: Warps a :class:`~kornia_lk.tracking.PlanarTracker` tracks with.
TRACKING_WARPS = ("translation", "affine", "homography", "rotation")

#: Predictions of the next frame's matrix.
MOTION_MODELS = ("constant_velocity", "constant_pose")


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of a :class:`~kornia_lk.tracking.PlanarTracker` (what it does with each is told there, by step).

    The warp, the pyramid, the region of interest, ``K`` and the device are the tracker's constructor arguments,
    not settings. Every value is checked here, once; a bad one raises ``ValueError`` naming the field and its rule.

    Attributes:
        iterations: LK iterations per level, one int or one per level (finest first), each ``>= 0``.
        tol: LK step tolerance in level pixels, ``>= 0``.
        max_size: frames are aligned on pyramids of copies resized so that the longer side is at most this (an int
            ``>= 16``) or to exactly ``(h, w)``; matrices stay in the frames' own pixels. ``None``: as they are.
        min_quality: smallest ``AlignmentResult.quality`` (gradient NCC against the keyframe,
            :func:`~kornia_lk.quality.warped_gradient_ncc`) of an accepted alignment, in ``[-1, 1]``; default
            :data:`~kornia_lk.quality.GOOD_QUALITY`.
        keyframe_quality: smallest quality of a *strong* alignment (one that may refresh a keyframe, stop the
            recovery or anchor a keyframe to the first frame), in ``[min_quality, 1]``.
        refresh_ratio: a strong frame scoring below this fraction of the best score any frame reached against its
            keyframe becomes a keyframe (the appearance drifted), in ``(0, 1]``; ``None``: keyframes on overlap only.
        keyframe_overlap: a tracked frame that sees less than this fraction of its keyframe's region becomes a
            keyframe, in ``(0, 1]``.
        min_view_overlap: smallest fraction of the keyframe's region inside the frame for an accepted alignment,
            in ``[0, 1)`` (not the LK layer's ``min_overlap``: pass that in ``lk_options``).
        anchor_keyframes: align a new keyframe once more, directly to the first keyframe from its composed matrix,
            and keep that matrix when the alignment is strong: the drift composed through the keyframes in between
            is dropped.
        recovery_budget: alignments tried per frame besides the first (other starts, other keyframes), ``>= 0``.
        motion_model: ``"constant_velocity"`` (the last frame-to-frame motion applied again) or ``"constant_pose"``.
        min_texture: smallest standard deviation of a frame's gray values (in [0, 1]) for it to be tracked,
            ``>= 0``; a flatter frame (all black) is lost without alignment.
        overlap_grid: points per side of the grid on which region overlaps are measured, ``>= 2``.
        border_crop: level pixels removed from every side of every level of at least 16 pixels, ``>= 0``;
            ``None``: :data:`~kornia_lk.mosaic.CNN_BORDER_CROP` for the convolutional backbones, else 0.
        cache_templates: keep each keyframe's prepared template (:meth:`~kornia_lk.lk.LucasKanade.prepare`, about
            twice the memory of its levels) so that alignments to it do not recompute it.
        prewarp: align each frame through the pre-warp (:func:`~kornia_lk.tracking.prewarped.align_prewarped`: the
            frame resampled into the keyframe's geometry by the start, its pyramid computed again per start);
            ``None``: for CNN pyramids and every warp but a translation
            (:func:`~kornia_lk.tracking.prewarped.prewarps_by_default`), whose features are not equivariant to the
            scale and shear of a viewpoint change.
        lk_options: further :class:`~kornia_lk.LucasKanade` arguments (``robust``, ``damping``, ``border``, ...).

    Example:
        >>> TrackingConfig(min_quality=0.4).keyframe_overlap
        0.7
        >>> TrackingConfig(keyframe_overlap=0.0)
        Traceback (most recent call last):
        ...
        ValueError: keyframe_overlap must be in (0, 1], got 0.0
    """

    iterations: int | Sequence[int] = 30
    tol: float = 1e-3
    max_size: int | tuple[int, int] | None = None
    min_quality: float = GOOD_QUALITY
    keyframe_quality: float = 0.7
    refresh_ratio: float | None = 0.85
    keyframe_overlap: float = 0.7
    min_view_overlap: float = 0.3
    anchor_keyframes: bool = True
    recovery_budget: int = 4
    motion_model: str = "constant_velocity"
    min_texture: float = 0.01
    overlap_grid: int = 16
    border_crop: int | None = None
    cache_templates: bool = True
    prewarp: bool | None = None
    lk_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.iterations, numbers.Integral) and not isinstance(self.iterations, bool):
            if self.iterations < 0:
                raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        elif isinstance(self.iterations, Sequence) and not isinstance(self.iterations, str):
            if not self.iterations or any(
                isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0 for n in self.iterations
            ):
                raise ValueError(f"iterations must be a non-empty sequence of ints >= 0, got {self.iterations!r}")
            object.__setattr__(self, "iterations", tuple(int(n) for n in self.iterations))
        else:
            raise ValueError(
                f"iterations must be an int or a sequence of ints (one per level), got {self.iterations!r}"
            )
        if not (isinstance(self.tol, numbers.Real) and self.tol >= 0.0):
            raise ValueError(f"tol must be >= 0, got {self.tol!r}")
        if self.max_size is not None:
            if isinstance(self.max_size, numbers.Integral) and not isinstance(self.max_size, bool):
                if self.max_size < 16:
                    raise ValueError(f"max_size must be >= 16 pixels, got {self.max_size}")
            else:
                try:
                    fit_size(2, 2, self.max_size)
                except ValueError:
                    raise ValueError(
                        f"max_size must be an int >= 16, an (h, w) pair of ints or None, got {self.max_size!r}"
                    ) from None
        self._fraction("min_quality", -1.0, 1.0)
        if not self.min_quality <= self.keyframe_quality <= 1.0:
            raise ValueError(
                f"keyframe_quality must be in [min_quality={self.min_quality}, 1], got {self.keyframe_quality}"
            )
        if self.refresh_ratio is not None and not 0.0 < self.refresh_ratio <= 1.0:
            raise ValueError(f"refresh_ratio must be in (0, 1] or None, got {self.refresh_ratio}")
        if not 0.0 < self.keyframe_overlap <= 1.0:
            raise ValueError(f"keyframe_overlap must be in (0, 1], got {self.keyframe_overlap}")
        if not 0.0 <= self.min_view_overlap < 1.0:
            raise ValueError(f"min_view_overlap must be in [0, 1), got {self.min_view_overlap}")
        if not isinstance(self.anchor_keyframes, bool):
            raise ValueError(f"anchor_keyframes must be True or False, got {self.anchor_keyframes!r}")
        if isinstance(self.recovery_budget, bool) or not isinstance(self.recovery_budget, numbers.Integral):
            raise ValueError(f"recovery_budget must be an int >= 0, got {self.recovery_budget!r}")
        if self.recovery_budget < 0:
            raise ValueError(f"recovery_budget must be an int >= 0, got {self.recovery_budget}")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {MOTION_MODELS}, got {self.motion_model!r}")
        check_number(self.min_texture, "min_texture", minimum=0.0)
        if isinstance(self.overlap_grid, bool) or not isinstance(self.overlap_grid, numbers.Integral):
            raise ValueError(f"overlap_grid must be an int >= 2, got {self.overlap_grid!r}")
        if self.overlap_grid < 2:
            raise ValueError(f"overlap_grid must be an int >= 2, got {self.overlap_grid}")
        if self.border_crop is not None and (
            isinstance(self.border_crop, bool)
            or not isinstance(self.border_crop, numbers.Integral)
            or self.border_crop < 0
        ):
            raise ValueError(f"border_crop must be an int >= 0 or None, got {self.border_crop!r}")
        if self.prewarp not in (None, True, False):
            raise ValueError(f"prewarp must be None (automatic), True or False, got {self.prewarp!r}")
        if not isinstance(self.lk_options, dict):
            raise ValueError(
                f"lk_options must be a dict of LucasKanade arguments, got {type(self.lk_options).__name__}"
            )
        object.__setattr__(self, "lk_options", dict(self.lk_options))

    def _fraction(self, name: str, low: float, high: float) -> None:
        value = getattr(self, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not low <= value <= high:
            raise ValueError(f"{name} must be in [{low:g}, {high:g}], got {value!r}")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The names of the settings, in their order."""
        return tuple(f.name for f in fields(cls))

    def with_overrides(self, **overrides: Any) -> TrackingConfig:
        """A copy with ``overrides`` (field names) replaced, checked again.

        Raises:
            TypeError: an override is not a field name.

        Example:
            >>> TrackingConfig().with_overrides(min_quality=0.4) == TrackingConfig(min_quality=0.4)
            True
        """
        names = self.field_names()
        unknown = [name for name in overrides if name not in names]
        if unknown:
            hint = " (the tracker's is min_view_overlap)" if "min_overlap" in unknown else ""
            raise TypeError(
                f"unknown tracking setting {', '.join(repr(name) for name in unknown)}{hint}; TrackingConfig fields "
                f"are {', '.join(sorted(names))} (LucasKanade options go in lk_options)"
            )
        values = {name: getattr(self, name) for name in names}
        return TrackingConfig(**{**values, **overrides})
