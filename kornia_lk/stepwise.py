"""The coarse-to-fine schedule of an LK layer run one level at a time, to see (or train on) the warp after each
level."""

from __future__ import annotations

import copy
from collections.abc import Sequence

from torch import Tensor

from kornia_lk.lk import LucasKanade, Template
from kornia_lk.prepared import PreparedTemplate
from kornia_lk.pyramids import PyramidLevel
from kornia_lk.result import AlignmentResult

__all__ = ["align_each_level"]


def align_each_level(
    lk: LucasKanade,
    template: Template,
    reference_levels: Sequence[PyramidLevel],
    init: Tensor | None = None,
) -> list[tuple[int, AlignmentResult]]:
    """Run ``lk``'s schedule over precomputed levels one level at a time, coarsest first, each level starting
    from the warp the coarser one ended with.

    The warp after the finest level is the one a single :meth:`~kornia_lk.LucasKanade.align_levels` call returns
    (the same iterations, the same carry across levels, channels and graph settings); levels the schedule skips
    (0 iterations) are left out.

    Args:
        lk: the layer (its warp, options, channels and ``iterations`` schedule).
        template: template levels, finest first, or a template prepared by ``lk``.
        reference_levels: reference levels, finest first.
        init: the starting warp, as for :meth:`~kornia_lk.LucasKanade.align_levels`.

    Returns:
        ``(level, result)`` pairs, coarsest level first: ``result`` is the alignment after that level, its
        ``iterations`` and ``status`` zero / ``MAX_ITERATIONS`` on the levels that had not run yet.

    Example:
        >>> from kornia_lk.pyramids import ImagePyramid
        >>> levels = ImagePyramid(3, mode="gray")(torch.rand(1, 3, 96, 128))
        >>> steps = align_each_level(LucasKanade("translation", pyramid=None), levels, levels)
        >>> [level for level, _ in steps]
        [2, 1, 0]
    """
    levels = template.levels if isinstance(template, PreparedTemplate) else template
    schedule = lk.schedule(levels)
    steps, params = [], init
    for level in reversed(range(len(schedule))):
        if schedule[level] == 0:
            continue
        one_level = copy.copy(lk)  # shares the pyramid; only the schedule and this level's options differ
        one_level.iterations = tuple(count if index == level else 0 for index, count in enumerate(schedule))
        one_level.options, one_level.coarse_tol = lk.level_options(schedule, level), None
        result = one_level.align_levels(template, reference_levels, params)
        params = result.params
        steps.append((level, result))
    return steps
