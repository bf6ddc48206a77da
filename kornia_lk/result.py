"""The result object of an alignment."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from kornia_lk.solver.options import Status
from kornia_lk.warps.base import Warp

__all__ = ["AlignmentResult"]


@dataclass
class AlignmentResult:
    """What an alignment returns; it never raises on non-convergence.

    Attributes:
        matrix: ``(B, 3, 3)`` pixel homography mapping **template** pixels to **reference** pixels,
            ``x_r ~ M x_t``, in the input images' own pixel coordinates (pixel centres at integers).
        params: ``(B, P)`` warp parameters of ``warp`` (axis-angle radians for :class:`~kornia_lk.warps.Rotation`).
        cost: ``(B,)`` mean robust cost per valid template pixel on the finest level that ran.
        iterations: ``(B, L)`` iterations run on each pyramid level (0-based levels, finest first).
        status: ``(B, L)`` per-level :class:`~kornia_lk.solver.Status` codes (int64).
        overlap: ``(B,)`` weighted fraction of template pixels inside the reference on the finest level that ran.
        final_status: ``(B,)`` the :class:`~kornia_lk.solver.Status` of the finest level that ran
            (``Status.MAX_ITERATIONS`` where no level ran): the one code that says how the alignment ended.
        warp: the warp model the parameters belong to.
        quality: ``(B,)`` how well the warp explains the images, in ``[-1, 1]``: the normalised cross-correlation
            of the image gradients of the template and of the reference warped by ``matrix``, on gray images of at
            most 320 px (:func:`kornia_lk.quality.image_quality`). 1 for a perfect match, about 0 for unrelated
            images or a flat one; it falls quickly with misregistration, so unlike ``converged`` it tells a correct
            alignment from one that settled on a wrong warp: ``result.quality > 0.5``
            (:data:`kornia_lk.quality.GOOD_QUALITY`) is the threshold measured on real pairs (``docs/tracking.md``).
            Computed by :meth:`~kornia_lk.lk.LucasKanade.forward` and :func:`~kornia_lk.lk.align`, without a
            graph; ``None`` from :meth:`~kornia_lk.lk.LucasKanade.align_levels` (features, no images: compute it
            with :func:`kornia_lk.quality.with_quality`).
    """

    matrix: Tensor
    params: Tensor
    cost: Tensor
    iterations: Tensor
    status: Tensor
    overlap: Tensor
    final_status: Tensor
    warp: Warp
    quality: Tensor | None = None

    @property
    def converged(self) -> Tensor:
        """``(B,)`` bool: the step fell below the tolerance on the finest level that ran."""
        return self.final_status == Status.CONVERGED

    def error(self, target: Tensor, height: int, width: int) -> Tensor:
        """``warp.error`` against a ground truth: ``(B,)`` corner error in pixels (radians for rotations)."""
        return self.warp.error(self.params, target, height, width)
