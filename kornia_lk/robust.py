"""M-estimators for iteratively reweighted least squares (IRLS).

Each loss takes the per-pixel squared residual norm ``s = ||e_x||^2`` (summed over channels) and returns the cost
``rho(s)`` and the IRLS weight ``rho'(s)`` together. The scale ``c`` is given in residual units; with
``scale=None`` it is re-estimated at every iteration from the median absolute residual of each sample
(``c = k * 1.4826 * median(||e_x||)``, with the usual tuning constant ``k`` of the loss), so the same setting works
for images in ``[0, 1]`` and for CNN features of any magnitude. The automatic scale is treated as a constant
when back-propagating (the median has no useful gradient); pass a fixed ``scale`` for exact gradients.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor

from kornia_lk.checks import check_number

__all__ = ["L2", "MEDIAN_SAMPLES", "ROBUST_NAMES", "Cauchy", "Huber", "RobustLoss", "Tukey", "make_robust"]

#: Pixels used (evenly strided) by the automatic scale estimate.
MEDIAN_SAMPLES = 16384


class RobustLoss(ABC):
    """Base class: ``rho(s)`` and ``rho'(s)`` of squared residual norms ``s``."""

    #: Tuning constant applied to the automatic scale estimate.
    tuning: float = 1.0
    name: str = "robust"

    def __init__(self, scale: float | None = None) -> None:
        if scale is not None:
            scale = check_number(scale, "robust scale (None for automatic)", minimum=0.0, above=True)
        self.scale = scale

    def threshold(self, squared: Tensor, mask: Tensor) -> Tensor:
        """Squared scale ``c^2`` per sample, ``(B, 1)``.

        Args:
            squared: ``(B, N)`` squared residual norms.
            mask: ``(B, N)`` pixel weights in ``[0, 1]``; pixels with weight 0 are ignored.
        """
        if self.scale is not None:
            return squared.new_full((squared.shape[0], 1), self.scale**2)
        # The median of an evenly strided subset of at most MEDIAN_SAMPLES pixels: a scale estimate needs no more,
        # and a full median of every pixel costs more than the rest of an iteration.
        stride = max(1, squared.shape[1] // MEDIAN_SAMPLES)
        squared, mask = squared.detach()[:, ::stride], mask.detach()[:, ::stride]
        norms = torch.where(mask > 0, squared.sqrt(), torch.full_like(squared, float("nan")))
        sigma = 1.4826 * torch.nanmedian(norms, dim=1, keepdim=True).values
        sigma = torch.nan_to_num(sigma, nan=1.0).clamp_min(1e-12)
        return (self.tuning * sigma) ** 2

    @abstractmethod
    def rho(self, squared: Tensor, c2: Tensor) -> tuple[Tensor, Tensor]:
        """Cost and IRLS weight of ``(B, N)`` squared residuals with squared scale ``(B, 1)``."""

    def __call__(self, squared: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Cost ``rho(s)`` and weight ``rho'(s)``, each ``(B, N)``."""
        return self.rho(squared, self.threshold(squared, mask))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(scale={self.scale})"


class L2(RobustLoss):
    """Plain least squares: ``rho(s) = s``, weight 1."""

    name = "l2"

    def threshold(self, squared: Tensor, mask: Tensor) -> Tensor:
        return squared.new_ones(squared.shape[0], 1)

    def rho(self, squared: Tensor, c2: Tensor) -> tuple[Tensor, Tensor]:
        return squared, torch.ones_like(squared)


class Huber(RobustLoss):
    """Huber: quadratic below ``c``, linear above. ``rho(s) = 2 c sqrt(s) - c^2`` for ``s > c^2``."""

    name = "huber"
    tuning = 1.345

    def rho(self, squared: Tensor, c2: Tensor) -> tuple[Tensor, Tensor]:
        inlier = squared <= c2
        root = torch.where(inlier, c2, squared).sqrt()  # finite gradient everywhere
        c = c2.sqrt()
        cost = torch.where(inlier, squared, 2.0 * c * root - c2)
        weight = torch.where(inlier, torch.ones_like(squared), c / root)
        return cost, weight


class Cauchy(RobustLoss):
    """Cauchy (Lorentzian): ``rho(s) = c^2 log(1 + s / c^2)``, weight ``1 / (1 + s / c^2)``."""

    name = "cauchy"
    tuning = 2.3849

    def rho(self, squared: Tensor, c2: Tensor) -> tuple[Tensor, Tensor]:
        ratio = squared / c2
        return c2 * torch.log1p(ratio), 1.0 / (1.0 + ratio)


class Tukey(RobustLoss):
    """Tukey biweight: ``rho(s) = c^2 / 3 (1 - (1 - s / c^2)^3)`` below ``c``, constant above (weight 0)."""

    name = "tukey"
    tuning = 4.6851

    def rho(self, squared: Tensor, c2: Tensor) -> tuple[Tensor, Tensor]:
        inside = (1.0 - squared / c2).clamp_min(0.0)
        return c2 / 3.0 * (1.0 - inside**3), inside**2


#: Names accepted by :func:`make_robust` and the command line.
ROBUST_NAMES = ("l2", "huber", "cauchy", "tukey")


def make_robust(robust: str | RobustLoss | None, scale: float | None = None) -> RobustLoss:
    """A robust loss from its name (``None`` means ``"l2"``) or pass an instance through."""
    if isinstance(robust, RobustLoss):
        return robust
    losses = {"l2": L2, "huber": Huber, "cauchy": Cauchy, "tukey": Tukey}
    name = "l2" if robust is None else robust
    if name not in losses:
        raise ValueError(f"robust must be one of {ROBUST_NAMES} or a RobustLoss instance, got {robust!r}")
    return losses[name](scale)
