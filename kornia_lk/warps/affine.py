"""Affine warp: ``x' = A x + t``, 6 parameters."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.geometry import flat_identity
from kornia_lk.warps.base import Warp

__all__ = ["Affine"]


class Affine(Warp):
    """Affine warp with matrix ``[[1 + p0, p1, p2], [p3, 1 + p4, p5], [0, 0, 1]]``.

    Example:
        >>> Affine().matrix(torch.zeros(1, 6))
        tensor([[[1., 0., 0.],
                 [0., 1., 0.],
                 [0., 0., 1.]]])
    """

    name = "affine"

    @property
    def num_params(self) -> int:
        return 6

    def matrix(self, params: Tensor) -> Tensor:
        return (F.pad(params, (0, 3)) + flat_identity(params)).view(-1, 3, 3)

    def from_matrix(self, matrix: Tensor) -> Tensor:
        normalized = matrix / matrix[:, 2:, 2:]
        return (normalized.reshape(-1, 9) - flat_identity(matrix))[:, :6]

    def jacobian(self, points: Tensor) -> Tensor:
        x, y = points[:, 0], points[:, 1]
        one, zero = torch.ones_like(x), torch.zeros_like(x)
        du = torch.stack([x, y, one, zero, zero, zero], dim=-1)
        dv = torch.stack([zero, zero, zero, x, y, one], dim=-1)
        return torch.stack([du, dv], dim=-2).unsqueeze(0)
