"""Translation warp: ``x' = x + t``, 2 parameters."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.geometry import flat_identity
from kornia_lk.warps.base import Warp

__all__ = ["Translation"]


class Translation(Warp):
    """Pure translation ``x' = x + (p0, p1)``.

    Example:
        >>> w = Translation()
        >>> w.matrix(torch.tensor([[2.0, -1.0]]))
        tensor([[[ 1.,  0.,  2.],
                 [ 0.,  1., -1.],
                 [ 0.,  0.,  1.]]])
    """

    name = "translation"

    @property
    def num_params(self) -> int:
        return 2

    def matrix(self, params: Tensor) -> Tensor:
        offset = F.pad(params.unsqueeze(-1), (2, 0)).reshape(-1, 6)  # rows (0, 0, tx), (0, 0, ty)
        return (F.pad(offset, (0, 3)) + flat_identity(params)).view(-1, 3, 3)

    def from_matrix(self, matrix: Tensor) -> Tensor:
        # Least-squares projection of a general matrix onto a translation is not unique; take the image of the
        # origin, which is exact for translations.
        return matrix[:, :2, 2] / matrix[:, 2:, 2]

    def jacobian(self, points: Tensor) -> Tensor:
        eye = torch.eye(2, device=points.device, dtype=points.dtype)
        return eye.expand(1, points.shape[0], 2, 2)

    def compose_inverse(self, params: Tensor, delta: Tensor) -> Tensor:
        return params - delta
