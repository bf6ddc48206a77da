"""Losses on recovered warps: differentiable warp errors and the robust, coarse-to-fine gated alignment loss."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from kornia_lk.geometry import apply_matrix, image_corners

__all__ = ["AlignmentLoss", "LossTerms", "corner_distance", "rotation_angle", "warp_errors"]

_EPS = 1e-12


def _safe_sqrt(squared: Tensor) -> Tensor:
    """``sqrt`` with a zero (not NaN) gradient at 0: the root of a distance that may be exactly zero."""
    tiny = torch.finfo(squared.dtype).tiny
    return torch.where(squared > tiny, squared.clamp_min(tiny).sqrt(), torch.zeros_like(squared))


def corner_distance(estimate: Tensor, truth: Tensor, height: int, width: int) -> Tensor:
    """Mean distance in pixels between the template's four corners mapped by two pixel matrices, differentiable
    everywhere (zero gradient at zero error; :func:`kornia_lk.geometry.corner_error` is the same value).

    Shape:
        - estimate, truth: ``(B, 3, 3)`` template -> reference pixel matrices.
        - Output: ``(B,)`` pixels.

    Example:
        >>> shift = torch.eye(3).repeat(2, 1, 1)
        >>> shift[1, 0, 2] = 3.0
        >>> corner_distance(shift, torch.eye(3).expand(2, 3, 3), 10, 20)
        tensor([0., 3.])
    """
    corners = image_corners(height, width, device=estimate.device, dtype=estimate.dtype)
    difference = apply_matrix(estimate, corners) - apply_matrix(truth.to(estimate), corners)
    return _safe_sqrt(difference.square().sum(-1)).mean(-1)


def rotation_angle(estimate: Tensor, truth: Tensor, K: Tensor) -> Tensor:
    """Angle in radians of ``R_est R_true^T`` for pixel matrices ``K R K^-1``, differentiable everywhere.

    The angle is computed from the chord ``|R_est - R_true|_F = 2 sqrt(2) sin(theta / 2)``, which, unlike
    ``acos((trace - 1) / 2)``, has a finite gradient at zero error.

    Shape:
        - estimate, truth: ``(B, 3, 3)`` pixel matrices; K: ``(3, 3)`` or ``(B, 3, 3)``.
        - Output: ``(B,)`` radians in ``[0, pi]``.
    """
    K = K.to(estimate)
    K_inv = torch.linalg.inv(K)
    rotation = K_inv @ estimate @ K
    target = K_inv @ truth.to(estimate) @ K
    # Normalise the scale a homography carries (K R K^-1 is defined up to scale; a recovered matrix is exact).
    rotation = rotation / torch.linalg.det(rotation).abs().clamp_min(_EPS).pow(1.0 / 3.0)[:, None, None]
    target = target / torch.linalg.det(target).abs().clamp_min(_EPS).pow(1.0 / 3.0)[:, None, None]
    chord = _safe_sqrt((rotation - target).square().sum((-2, -1)))
    return 2.0 * torch.asin((chord / (2.0 * math.sqrt(2.0))).clamp(0.0, 1.0 - 1e-7))


def warp_errors(estimates: Tensor, truth: Tensor, height: int, width: int, K: Tensor | None = None) -> Tensor:
    """Errors of estimated pixel matrices: rotation angles in radians when ``K`` is given, else mean corner
    distances in pixels of an ``(height, width)`` template.

    Shape:
        - estimates: ``(L, B, 3, 3)`` (one estimate per level) or ``(B, 3, 3)``; truth ``(B, 3, 3)``.
        - Output: ``(L, B)`` or ``(B,)``.
    """
    flat = estimates.reshape(-1, 3, 3)
    repeats = flat.shape[0] // truth.shape[0]
    target = truth.repeat(repeats, 1, 1)
    if K is None:
        errors = corner_distance(flat, target, height, width)
    else:
        errors = rotation_angle(flat, target, K if K.ndim == 2 else K.repeat(repeats, 1, 1))
    return errors.reshape(estimates.shape[:-2])


@dataclass
class LossTerms:
    """The parts of an :class:`AlignmentLoss`.

    Attributes:
        total: scalar loss.
        per_level: ``(L,)`` mean robust error of each level over the samples it counted (finest first; NaN for a
            level that counted none).
        counted: ``(L, B)`` bool: which samples each level's term counted (the gate).
    """

    total: Tensor
    per_level: Tensor
    counted: Tensor


class AlignmentLoss(torch.nn.Module):
    """Robust, clamped error of the warps recovered level by level, coarse levels gating fine ones.

    Each level's error ``e`` (pixels or radians) enters as ``rho(e) = clamp * tanh(e / clamp)``: about ``e`` for
    small errors, saturating at ``clamp`` with a vanishing gradient, so a sample that diverged adds a bounded
    constant and no gradient rather than dominating the batch. A level's term counts only the samples whose next
    coarser level ended within ``gate`` of the truth (the coarsest level counts every sample): the fine features
    are not asked to fix what the coarse ones could not bring into their basin.

    Args:
        clamp: saturation of the robust error (> 0), in the error's units.
        gate: the coarser level's error below which a finer level's term counts (> 0); ``inf`` counts all.

    Shape:
        - errors: ``(L, B)`` errors per level (finest first) and sample.
        - Output: :class:`LossTerms`.

    Example:
        >>> loss = AlignmentLoss(clamp=10.0, gate=4.0)
        >>> terms = loss(torch.tensor([[0.5, 30.0], [2.0, 50.0]]))
        >>> terms.counted.tolist()  # sample 1 failed on the coarse level: its fine term is gated off
        [[True, False], [True, True]]
    """

    def __init__(self, clamp: float = 10.0, gate: float = 4.0) -> None:
        super().__init__()
        for name, value in (("clamp", clamp), ("gate", gate)):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0):
                raise ValueError(f"{name} must be a number > 0 (in the error's units), got {value!r}")
        self.clamp = float(clamp)
        self.gate = float(gate)

    def robust(self, errors: Tensor) -> Tensor:
        """``clamp * tanh(errors / clamp)``; a non-finite error counts as ``clamp`` (with no gradient)."""
        finite = torch.isfinite(errors)
        safe = torch.where(finite, errors, torch.zeros_like(errors))
        return torch.where(finite, self.clamp * torch.tanh(safe / self.clamp), torch.full_like(errors, self.clamp))

    def forward(self, errors: Tensor) -> LossTerms:
        if errors.ndim != 2:
            raise ValueError(f"errors must be (L, B) per level and sample, got {tuple(errors.shape)}")
        coarser = torch.cat([errors[1:], torch.zeros_like(errors[:1])])  # the coarsest level is never gated
        counted = torch.isfinite(coarser) & (coarser.detach() < self.gate)
        values = self.robust(errors) * counted
        counts = counted.sum(-1)
        per_level = values.sum(-1) / counts.clamp_min(1)
        per_level = torch.where(counts > 0, per_level, torch.full_like(per_level, float("nan")))
        total = values.sum() / counted.sum().clamp_min(1)
        return LossTerms(total, per_level, counted)
