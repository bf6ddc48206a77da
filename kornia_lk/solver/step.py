"""The Gauss-Newton / Levenberg-Marquardt step of a batch of small systems, and how far a step moves a level."""

from __future__ import annotations

import torch
from torch import Tensor

from kornia_lk.geometry import device_constant
from kornia_lk.warps.base import Warp

__all__ = ["corner_displacement", "damped_step", "level_corners"]


def damped_step(
    hessian: Tensor, vector: Tensor, damping: Tensor | None, min_eigenvalue: float
) -> tuple[Tensor, Tensor]:
    """Solve ``(H~ + lambda I) dp~ = b~`` for the Jacobi-scaled system ``H~ = S^-1 H S^-1``, ``S = sqrt(diag H)``.

    A system is *degenerate* (no texture, a singular Hessian) where it is not finite, where the smallest
    eigenvalue of ``H~`` (unit diagonal) is below ``min_eigenvalue``, or where a diagonal entry is negligible
    against the largest; its step is zero.

    Args:
        hessian: ``(b, P, P)`` symmetric Gauss-Newton matrices.
        vector: ``(b, P)`` right-hand sides.
        damping: ``(b,)`` Levenberg-Marquardt ``lambda`` (Marquardt's scaling: added to the unit diagonal), or
            ``None`` for Gauss-Newton.
        min_eigenvalue: the degeneracy threshold.

    Returns:
        ``dp (b, P)`` and ``degenerate (b,)`` bool.
    """
    eye = _identity(hessian)
    finite = torch.isfinite(torch.cat([hessian.flatten(1), vector], dim=1).sum(dim=1))
    hessian = torch.where(finite[:, None, None], hessian, eye)
    diagonal = hessian.diagonal(dim1=-2, dim2=-1)
    inverse_scale = diagonal.clamp_min(torch.finfo(hessian.dtype).tiny).rsqrt()
    scaled = hessian * (inverse_scale[:, :, None] * inverse_scale[:, None, :])
    with torch.no_grad():
        smallest = torch.linalg.eigvalsh(scaled)[:, 0]  # eigenvalues come in ascending order
        low, high = torch.aminmax(diagonal, dim=-1)
        degenerate = ~finite | (smallest < min_eigenvalue) | (low <= high.clamp_min(1e-30) * 1e-12)
    scaled = torch.where(degenerate[:, None, None], eye, scaled)
    if damping is not None:
        scaled = scaled + damping[:, None, None] * eye
    # A non-finite system is degenerate: its right-hand side is zeroed here, before it reaches the solve.
    rhs = (vector * inverse_scale).masked_fill(degenerate[:, None], 0.0)
    chol, _ = torch.linalg.cholesky_ex(scaled)
    delta = torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1) * inverse_scale
    return delta.masked_fill(degenerate[:, None], 0.0), degenerate


def _identity(like: Tensor) -> Tensor:
    """The ``(P, P)`` identity of ``(b, P, P)`` matrices ``like`` (:func:`~kornia_lk.geometry.device_constant`)."""
    size = like.shape[-1]
    return device_constant(("identity", size), like, lambda **options: torch.eye(size, **options))


def level_corners(like: Tensor) -> Tensor:
    """``(3, 4)`` homogeneous normalised corners of a level (columns ``(x, y, 1)``), dtype/device of ``like``."""
    return torch.tensor(
        [[-1.0, 1.0, 1.0, -1.0], [-1.0, -1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]], device=like.device, dtype=like.dtype
    )


def corner_displacement(
    warp: Warp, params: Tensor, half: Tensor, corners: Tensor, start: Tensor | None = None
) -> Tensor:
    """Largest displacement, in level pixels, of the level's corners under the warps ``params``, or between the
    warps ``start`` and ``params`` when ``start`` is given.

    Args:
        warp: the model in the level's normalised frame.
        params: ``(b, P)`` parameters.
        half: ``(2,)`` level pixels per normalised unit, ``((W - 1) / 2, (H - 1) / 2)``.
        corners: ``(3, 4)`` homogeneous normalised corners (:func:`level_corners`).
        start: ``(b, P)`` parameters the displacement is measured from; ``None`` measures from the identity.

    Returns:
        ``(b,)``.
    """
    origin = corners[:2] if start is None else _mapped(warp.matrix(start) @ corners)
    moved = (_mapped(warp.matrix(params) @ corners) - origin) * half[:, None]  # (b, 2, 4) level pixels
    return moved.norm(dim=1).amax(dim=-1)


def _mapped(homogeneous: Tensor) -> Tensor:
    """``(b, 2, n)`` points of ``(b, 3, n)`` homogeneous columns; a homogeneous coordinate below ``1e-12`` in
    magnitude counts as ``1e-12`` (a point sent to infinity lands far away, not at NaN)."""
    w = homogeneous[:, 2:]
    return homogeneous[:, :2] / w.masked_fill(w.abs() < 1e-12, 1e-12)
