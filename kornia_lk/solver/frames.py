"""The normalised frames of a level pair: where the solver works (the template level's) and where it samples (the
reference level's), for levels of different sizes or geometries.

A level of ``h x w`` pixels with ``x_input = stride * u + offset`` has the normalised coordinates ``n`` of
``grid_sample`` (``align_corners=True``) with ``x_input = A n``, ``A = input_from_level @ pixel_from_normalized``.
A warp ``M`` (template input pixels -> reference input pixels) is solved for as ``A_t^-1 M A_t``; a template point
``n_t`` then lands at ``n_r = C (A_t^-1 M A_t) n_t`` in the reference level with ``C = A_r^-1 A_t``
(:func:`reference_from_template`), each level in its own image's pixels.
"""

from __future__ import annotations

import torch
from torch import Tensor

from kornia_lk.geometry import pixel_from_normalized
from kornia_lk.pyramids.base import PyramidLevel

__all__ = ["input_from_normalized", "reference_from_template"]


def input_from_normalized(level: PyramidLevel, like: Tensor) -> Tensor:
    """``(3, 3)`` map ``A`` from a level's normalised coordinates to its image's pixels, ``like``'s dtype/device."""
    height, width = level.features.shape[-2:]
    return level.input_from_level().to(like) @ pixel_from_normalized(height, width, like)


def reference_from_template(template: PyramidLevel, reference: PyramidLevel, like: Tensor) -> Tensor | None:
    """``C = A_r^-1 A_t``, the map from the template level's normalised coordinates to the reference level's, or
    ``None`` where both levels have one size, stride and offset (``C`` is then the identity).

    Example:
        >>> small = PyramidLevel(torch.zeros(1, 1, 5, 5))
        >>> large = PyramidLevel(torch.zeros(1, 1, 9, 9))
        >>> reference_from_template(small, large, torch.zeros(1))  # template pixels 0..4 are reference pixels 0..4
        tensor([[ 0.5000,  0.0000, -0.5000],
                [ 0.0000,  0.5000, -0.5000],
                [ 0.0000,  0.0000,  1.0000]])
        >>> reference_from_template(small, small, torch.zeros(1)) is None
        True
    """
    same = (
        template.features.shape[-2:] == reference.features.shape[-2:]
        and template.stride == reference.stride
        and template.offset == reference.offset
    )
    if same:
        return None
    return torch.linalg.inv(input_from_normalized(reference, like)) @ input_from_normalized(template, like)
