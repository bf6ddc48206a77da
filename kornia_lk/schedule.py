"""How many iterations the LK layer runs on each pyramid level: one count, one per level, one per level name, or the
default schedule of the warp model.

A pyramid's number of levels can depend on the image size (the image pyramids stop when the coarsest side would
fall below 20 px), so a schedule written per level name (``{"relu1_1": 0}``) or as one count survives a change of
size where a list does not.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from kornia_lk.checks import check_count
from kornia_lk.warps import Affine, Homography, Warp

__all__ = [
    "DEFAULT_ITERATIONS",
    "VIEWPOINT_SKIPPED_LEVELS",
    "Schedule",
    "check_schedule",
    "default_schedule",
    "level_schedule",
]

#: Iterations per level where a schedule does not say otherwise.
DEFAULT_ITERATIONS = 50

#: Levels the default schedule skips for warps that scale and shear (homography, affine): VGG-16's finest level
#: ``relu1_1`` raised the corner error it was handed on most viewpoint and lighting pairs (``docs/viewpoint.md``).
VIEWPOINT_SKIPPED_LEVELS = ("relu1_1",)

#: ``None`` (the warp's default), one count for every level, one per level (finest first), or a mapping from level
#: name to count (key ``"*"``: the levels not named; otherwise they get :data:`DEFAULT_ITERATIONS`).
Schedule = int | Sequence[int] | Mapping[str, int] | None


def check_schedule(iterations: Schedule) -> int | tuple[int, ...] | dict[str, int] | None:
    """``iterations`` checked (counts are ints ``>= 0``) and made immutable; raises ``TypeError``/``ValueError``
    naming the entry that is wrong."""
    if iterations is None:
        return None
    if isinstance(iterations, Mapping):
        checked = {}
        for name, count in iterations.items():
            if not isinstance(name, str):
                raise TypeError(f"iterations keys must be level names (str) or '*', got {name!r}")
            checked[name] = check_count(count, f"iterations[{name!r}]")
        return checked
    if isinstance(iterations, Sequence) and not isinstance(iterations, str):
        return tuple(check_count(n, f"iterations[{i}]") for i, n in enumerate(iterations))
    return check_count(iterations, "iterations (None, an int, one int per level or a {level name: int} mapping)")


def default_schedule(warp: Warp, names: Sequence[str]) -> list[int]:
    """The schedule of ``iterations=None``: :data:`DEFAULT_ITERATIONS` on every level, except that homographies and
    affine warps skip the levels named in :data:`VIEWPOINT_SKIPPED_LEVELS`.

    Example:
        >>> default_schedule(Homography(), ["relu1_1", "relu1_2", "relu2_1"])
        [0, 50, 50]
    """
    skipped = VIEWPOINT_SKIPPED_LEVELS if isinstance(warp, (Homography, Affine)) else ()
    schedule = [0 if name in skipped else DEFAULT_ITERATIONS for name in names]
    return schedule if any(schedule) else [DEFAULT_ITERATIONS] * len(names)  # never skip every level


def level_schedule(iterations: Schedule, names: Sequence[str], warp: Warp) -> list[int]:
    """Iterations per level, finest first, for a pyramid whose levels are called ``names`` (``""`` where unnamed).

    Args:
        iterations: a schedule as checked by :func:`check_schedule`.
        names: the level names, finest first; their number is the number of levels.
        warp: the warp model (it picks the default schedule).

    Raises:
        ValueError: a sequence of the wrong length, or a mapping naming a level the pyramid does not have; both
            say which levels the pyramid has.

    Example:
        >>> level_schedule({"relu1_1": 0, "*": 20}, ["relu1_1", "relu1_2"], Homography())
        [0, 20]
    """
    if iterations is None:
        return default_schedule(warp, names)
    if isinstance(iterations, int):
        return [iterations] * len(names)
    if isinstance(iterations, Mapping):
        unknown = sorted(set(iterations) - set(names) - {"*"})
        if unknown:
            raise ValueError(f"iterations names levels {unknown} the pyramid does not have; {_describe(names)}")
        rest = iterations.get("*", DEFAULT_ITERATIONS)
        return [iterations.get(name, rest) if name else rest for name in names]
    if len(iterations) != len(names):
        raise ValueError(
            f"iterations has {len(iterations)} entries but {_describe(names)}: pass one count per level (finest "
            f"first), one int for all, or a mapping by level name"
        )
    return list(iterations)


def _describe(names: Sequence[str]) -> str:
    """``"the pyramid has 3 levels at this image size (finest first: a, b, c)"``."""
    listed = ", ".join(name or f"level {index}" for index, name in enumerate(names))
    return f"the pyramid has {len(names)} levels at this image size (finest first: {listed})"
