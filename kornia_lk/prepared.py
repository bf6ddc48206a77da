"""A template's pyramid prepared once for the LK layer, and the per-level costs of given warps."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from kornia_lk.pyramids import PyramidLevel
from kornia_lk.solver.cost import TemplateState

__all__ = ["LevelCosts", "PreparedTemplate"]


@dataclass
class PreparedTemplate:
    """A template pyramid with what the solver derives from it alone (gradients and their products), computed
    once by :meth:`~kornia_lk.LucasKanade.prepare` and reused for every reference aligned to it (a keyframe).

    Computing it is about a third of a short alignment. It belongs to the layer that prepared it: another layer
    (other channel subsets or gradient mode) refuses it.

    Attributes:
        levels: the template's levels, finest first, with the layer's channel subsets applied.
        states: per level the solver's template state, or ``None`` for a level the schedule skips.
        signature: the layer settings the states depend on (channels and gradient mode).
        weights: per level the template mask's weights ``(B|1, 1, h, w)`` (:func:`~kornia_lk.masks.level_weights`),
            or ``None`` without a mask.
    """

    levels: list[PyramidLevel]
    states: list[TemplateState | None]
    signature: tuple
    weights: list[Tensor] | None = None

    @property
    def batch_size(self) -> int:
        """The number of templates."""
        return self.levels[0].features.shape[0]

    def __len__(self) -> int:
        return len(self.levels)

    @classmethod
    def cat(cls, prepared: Sequence[PreparedTemplate]) -> PreparedTemplate:
        """Prepared templates of one geometry and layer as one, their batches stacked in order (several keyframes
        aligned at once)."""
        if not prepared:
            raise ValueError("prepared must hold at least one PreparedTemplate")
        first = prepared[0]
        if len(prepared) == 1:
            return first
        if any(p.signature != first.signature or len(p) != len(first) for p in prepared):
            raise ValueError("prepared templates must come from one LucasKanade and pyramid to be stacked")
        levels = [
            level.with_features(torch.cat([p.levels[index].features for p in prepared]))
            for index, level in enumerate(first.levels)
        ]
        states = [
            None if state is None else TemplateState.cat([p.states[index] for p in prepared])
            for index, state in enumerate(first.states)
        ]
        weights = None
        if any(p.weights is not None for p in prepared):
            weights = [
                torch.cat(
                    [
                        (p.weights[index] if p.weights is not None else level.features.new_ones(1, 1, 1, 1)).expand(
                            p.batch_size, 1, *level.features.shape[-2:]
                        )
                        for p in prepared
                    ]
                )
                for index, level in enumerate(first.levels)
            ]
        return cls(levels, states, first.signature, weights)


@dataclass
class LevelCosts:
    """The alignment cost of a batch of warps on every level (no iterations), from
    :meth:`~kornia_lk.LucasKanade.cost_at`.

    Attributes:
        cost: ``(L, B)`` mean robust cost per valid template pixel (the solver's cost), levels finest first.
        overlap: ``(L, B)`` weighted fraction of template pixels inside the reference.
    """

    cost: Tensor
    overlap: Tensor
