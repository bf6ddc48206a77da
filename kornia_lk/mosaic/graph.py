"""Joint refinement of rotations over a graph of measured relative rotations (rotation averaging on SO(3)).

Each edge ``(i, j)`` of the graph carries a measured relative rotation ``Z_ij``, a measurement of ``R_i^T R_j``
(``R`` world-from-camera: the rotation that takes camera ``j``'s rays to camera ``i``'s). Its residual is the
axis-angle vector

``r_ij = log(Z_ij^T R_i^T R_j)``

(zero where the poses agree with the measurement; its norm is the angle between them). :func:`refine_rotations`
minimises ``sum_ij w_ij rho(|r_ij|^2)`` with Levenberg-Marquardt steps on the right perturbations
``R_i <- R_i exp(d_i)``, one rotation (by default the first) held fixed to remove the gauge freedom, with an
optional Huber weight ``rho`` (iteratively reweighted). The Jacobians are closed form
(:func:`edge_jacobians`): with ``A = R_i^T R_j`` and ``J = J_r^-1(r)`` the inverse right Jacobian of SO(3),
``dr/dd_j = J`` and ``dr/dd_i = -J A^T``. Graphs here are small (tens of keyframes), so the normal equations are
solved densely in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from kornia.geometry.conversions import rotation_matrix_to_quaternion
from torch import Tensor

from kornia_lk.mosaic.checks import check_rotations
from kornia_lk.warps.so3 import log_quaternion, rotation_matrix

__all__ = [
    "GraphRefinement",
    "edge_jacobians",
    "edge_residuals",
    "log_rotation",
    "mean_degrees",
    "refine_rotations",
    "skew",
]


def skew(w: Tensor) -> Tensor:
    """``(..., 3, 3)`` cross-product matrices ``[w]_x`` of vectors ``(..., 3)``."""
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    rows = [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)]
    return torch.stack(rows, -2)


def log_rotation(R: Tensor) -> Tensor:
    """Axis-angle vectors ``(..., 3)`` (angles in ``[0, pi]``) of rotation matrices ``(..., 3, 3)``.

    Example:
        >>> log_rotation(rotation_matrix(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)))
        tensor([ 0.1000, -0.2000,  0.3000], dtype=torch.float64)
    """
    shape = R.shape[:-2]
    q = rotation_matrix_to_quaternion(R.reshape(-1, 3, 3).contiguous())  # (w, x, y, z)
    q = q / q.norm(dim=-1, keepdim=True)
    return log_quaternion(q).reshape(*shape, 3)


def _inverse_right_jacobian(r: Tensor) -> Tensor:
    """``J_r^-1(r)`` ``(..., 3, 3)``: ``log(exp(r) exp(e)) = r + J_r^-1(r) e + O(e^2)``."""
    theta2 = (r * r).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < 1e-8
    theta = theta2.clamp_min(1e-8).sqrt()
    coefficient = 1.0 / theta2.clamp_min(1e-8) - (1.0 + torch.cos(theta)) / (2.0 * theta * torch.sin(theta))
    coefficient = torch.where(small, torch.full_like(theta2, 1.0 / 12.0), coefficient)
    S = skew(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + 0.5 * S + coefficient * (S @ S)


def edge_residuals(rotations: Tensor, edges: Tensor, measured: Tensor) -> Tensor:
    """Residuals ``r_ij = log(Z_ij^T R_i^T R_j)`` ``(E, 3)`` of every edge.

    Args:
        rotations: ``(N, 3, 3)`` world-from-camera rotations ``R``.
        edges: ``(E, 2)`` integer pairs ``(i, j)``.
        measured: ``(E, 3, 3)`` measured ``Z_ij ~ R_i^T R_j``.

    Example:
        >>> R = rotation_matrix(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0]]))
        >>> edge_residuals(R, torch.tensor([[0, 1]]), R[:1].transpose(-1, -2) @ R[1:]).abs().max() < 1e-6
        tensor(True)
    """
    i, j = edges[:, 0], edges[:, 1]
    error = measured.transpose(-1, -2) @ rotations[i].transpose(-1, -2) @ rotations[j]
    return log_rotation(error)


def edge_jacobians(rotations: Tensor, edges: Tensor, residuals: Tensor) -> tuple[Tensor, Tensor]:
    """Jacobians ``(E, 3, 3)`` of each residual with respect to ``d_i`` and ``d_j`` (``R <- R exp(d)``).

    Args:
        rotations: ``(N, 3, 3)`` world-from-camera rotations.
        edges: ``(E, 2)`` pairs ``(i, j)``.
        residuals: ``(E, 3)`` their residuals (:func:`edge_residuals`).

    Returns:
        ``(J_i, J_j)``: ``J_j = J_r^-1(r)`` and ``J_i = -J_r^-1(r) (R_i^T R_j)^T``.
    """
    i, j = edges[:, 0], edges[:, 1]
    relative = rotations[i].transpose(-1, -2) @ rotations[j]
    inverse = _inverse_right_jacobian(residuals)
    return -inverse @ relative.transpose(-1, -2), inverse


@dataclass
class GraphRefinement:
    """What :func:`refine_rotations` returns.

    Attributes:
        rotations: ``(N, 3, 3)`` refined world-from-camera rotations.
        residuals_before: ``(E,)`` edge angles ``|r_ij|`` in radians at the initial rotations.
        residuals_after: ``(E,)`` the same at the refined rotations.
        weights: ``(E,)`` final robust weights (1 without ``huber``).
        iterations: Levenberg-Marquardt iterations run.
    """

    rotations: Tensor
    residuals_before: Tensor
    residuals_after: Tensor
    weights: Tensor
    iterations: int


def _huber_weights(angles: Tensor, huber: float | None) -> Tensor:
    if huber is None:
        return torch.ones_like(angles)
    return torch.where(angles <= huber, torch.ones_like(angles), huber / angles.clamp_min(1e-30))


def _cost(rotations: Tensor, edges: Tensor, measured: Tensor, weights: Tensor) -> float:
    residuals = edge_residuals(rotations, edges, measured)
    return float((weights * (residuals * residuals).sum(-1)).sum())


def refine_rotations(
    rotations: Tensor,
    edges: Tensor,
    measured: Tensor,
    weights: Tensor | None = None,
    fixed: int = 0,
    huber: float | None = None,
    iterations: int = 20,
    tol: float = 1e-10,
) -> GraphRefinement:
    """Refine rotations to agree best with measured relative rotations (Levenberg-Marquardt on SO(3)).

    Minimises ``sum_e w_e rho(|log(Z_e^T R_i^T R_j)|^2)`` over every rotation but ``rotations[fixed]``, from the
    given rotations. With exact measurements on a connected graph the minimum is the truth (up to rounding); with
    a loop whose measurements disagree, the disagreement is spread over the loop's edges.

    Args:
        rotations: ``(N, 3, 3)`` initial world-from-camera rotations.
        edges: ``(E, 2)`` integer pairs ``(i, j)``, ``i != j``, indices in ``[0, N)``.
        measured: ``(E, 3, 3)`` measured ``Z_ij ~ R_i^T R_j``.
        weights: ``(E,)`` non-negative edge weights (default 1).
        fixed: index of the rotation held fixed.
        huber: Huber threshold on an edge's angle in radians (edges further off are down-weighted), or ``None``.
        iterations: Levenberg-Marquardt iterations at most, ``>= 0``.
        tol: stop when the largest update angle (radians) falls below it.

    Returns:
        :class:`GraphRefinement`, in the dtype of ``rotations`` (computed in float64).

    Shape:
        rotations ``(N, 3, 3)``, edges ``(E, 2)``, measured ``(E, 3, 3)``, weights ``(E,)``.

    Example:
        >>> truth = rotation_matrix(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0], [0.1, 0.4, 0.0]]))
        >>> edges = torch.tensor([[0, 1], [1, 2], [0, 2]])
        >>> measured = truth[edges[:, 0]].transpose(-1, -2) @ truth[edges[:, 1]]
        >>> start = truth @ rotation_matrix(torch.tensor([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.0, -0.03]]))
        >>> result = refine_rotations(start, edges, measured)
        >>> bool((result.rotations - truth).abs().max() < 1e-5)
        True
    """
    rotations = check_rotations(rotations, "rotations")
    count = rotations.shape[0]
    if not isinstance(edges, Tensor) or edges.ndim != 2 or edges.shape[1] != 2 or edges.is_floating_point():
        raise ValueError(f"edges must be a (E, 2) integer tensor, got {getattr(edges, 'shape', type(edges))}")
    edges = edges.long().to(rotations.device)
    if edges.numel() and (edges.min() < 0 or edges.max() >= count or (edges[:, 0] == edges[:, 1]).any()):
        raise ValueError(f"edges must pair distinct indices in [0, {count}), got {edges.tolist()}")
    measured = check_rotations(measured, "measured", batch=edges.shape[0])
    if not 0 <= fixed < count:
        raise ValueError(f"fixed must be an index in [0, {count}), got {fixed}")
    if huber is not None and not huber > 0.0:
        raise ValueError(f"huber must be > 0 radians or None, got {huber}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    dtype = rotations.dtype
    R = rotations.double()
    Z = measured.to(R)
    base = torch.ones(edges.shape[0], dtype=R.dtype, device=R.device)
    if weights is not None:
        if weights.shape != base.shape or not bool((weights >= 0).all()):
            raise ValueError(f"weights must be ({edges.shape[0]},) non-negative, got {tuple(weights.shape)}")
        base = weights.to(R)
    before = edge_residuals(R, edges, Z).norm(dim=-1)
    free = torch.ones(count, dtype=torch.bool)
    free[fixed] = False
    columns = torch.arange(3 * count).view(count, 3)[free].flatten().to(R.device)
    damping, run = 1e-6, 0
    while run < iterations:
        run += 1
        residuals = edge_residuals(R, edges, Z)
        w = base * _huber_weights(residuals.norm(dim=-1), huber)
        J_i, J_j = edge_jacobians(R, edges, residuals)
        J = R.new_zeros(edges.shape[0], 3, 3 * count)
        rows = torch.arange(edges.shape[0], device=R.device)
        J.view(-1, 3, count, 3)[rows, :, edges[:, 0]] += J_i
        J.view(-1, 3, count, 3)[rows, :, edges[:, 1]] += J_j
        J = J[..., columns]  # (E, 3, 3F)
        H = torch.einsum("e,eai,eaj->ij", w, J, J)
        g = torch.einsum("e,eai,ea->i", w, J, residuals)
        cost = float((w * (residuals * residuals).sum(-1)).sum())
        while True:
            eye = torch.eye(H.shape[0], dtype=R.dtype, device=R.device)
            step = -torch.linalg.solve(H + damping * (torch.diagonal(H).clamp_min(1e-12).diag() + eye), g)
            delta = R.new_zeros(count, 3)
            delta[free] = step.view(-1, 3)
            candidate = R @ rotation_matrix(delta)
            if _cost(candidate, edges, Z, w) <= cost or damping > 1e8:
                break
            damping *= 10.0
        if _cost(candidate, edges, Z, w) > cost:
            break
        R, damping = candidate, max(damping / 10.0, 1e-12)
        if float(delta.norm(dim=-1).max()) < tol:
            break
    residuals = edge_residuals(R, edges, Z)
    final_weights = base * _huber_weights(residuals.norm(dim=-1), huber)
    return GraphRefinement(R.to(dtype), before.to(dtype), residuals.norm(dim=-1).to(dtype), final_weights, run)


def mean_degrees(angles: Tensor) -> float:
    """Mean of angles in radians, in degrees (``nan`` for none)."""
    return math.degrees(float(angles.mean())) if angles.numel() else math.nan
