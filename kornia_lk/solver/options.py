"""The settings of the per-level solver and the codes of why a sample stopped."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

from kornia_lk.checks import check_count, check_number
from kornia_lk.robust import L2, RobustLoss

__all__ = ["SolverOptions", "Status"]


class Status(IntEnum):
    """Why a sample stopped on a level."""

    #: Still iterating when the level's iteration budget ran out.
    MAX_ITERATIONS = 0
    #: The update fell below the step tolerance.
    CONVERGED = 1
    #: The Hessian was singular or ill-conditioned (no texture): the warp was left where it was.
    DEGENERATE = 2
    #: The warped template overlapped the reference too little (the warp left the image).
    LEFT_IMAGE = 3
    #: Residuals or parameters became non-finite (e.g. NaN features): the warp was left at its last finite value.
    NON_FINITE = 4
    #: The warp moved less than ``stall_tol`` level pixels over the last ``stall_window`` iterations (an early stop
    #: for samples that creep; off unless ``SolverOptions.stall_window`` is set). The warp is kept.
    STALLED = 5
    #: The template has no pixel to align on this level (every pixel non-finite, or none inside the border ramp,
    #: as in a 2x2 image): nothing was done, the warp is kept and the cost is NaN.
    NO_DATA = 6


@dataclass
class SolverOptions:
    """Settings of the per-level solver (one place lists the defaults).

    Attributes:
        tol: step tolerance, in level pixels: a sample stops when its update moves no corner of the level by more.
        damping: ``None`` for Gauss-Newton; a float ``lambda_0 > 0`` for Levenberg-Marquardt with Marquardt's
            diagonal scaling, ``lambda`` divided by 10 after a step that lowers the cost and multiplied by 10 (and
            the step undone) after one that raises it.
        robust: the M-estimator for IRLS (:mod:`kornia_lk.robust`).
        border: width in level pixels of the soft ramp that weights reference samples near the image edge
            (0 gives a hard 0/1 mask, which can make the iteration oscillate).
        min_overlap: a sample whose weighted overlap (fraction of template pixels) falls below this stops with
            :attr:`Status.LEFT_IMAGE`.
        min_eigenvalue: smallest eigenvalue allowed for the Jacobi-scaled (unit-diagonal) Hessian; below it the
            sample stops with :attr:`Status.DEGENERATE`.
        gradient: ``"sobel"`` or ``"diff"`` (central differences) for the template gradients.
        check_every: iterations between the checks that end the loop when every sample has stopped and drop
            stopped samples from the batch (each check synchronises with the device once); ``None`` checks every
            iteration on the CPU, where a check costs nothing, and every 4 iterations on accelerators.
        stall_window: ``None`` (off), or a number of iterations: every ``stall_window`` iterations a sample whose
            warp moved no corner of the level by more than ``stall_tol`` pixels since the last such check stops with
            :attr:`Status.STALLED`. It ends samples that creep far from any minimum (common on fine levels started
            far away) long before the iteration cap.
        stall_tol: the progress, in level pixels per ``stall_window`` iterations, below which a sample stalls.
    """

    tol: float = 1e-2
    damping: float | None = None
    robust: RobustLoss = field(default_factory=L2)
    border: float = 1.0
    min_overlap: float = 0.1
    min_eigenvalue: float = 1e-7
    gradient: str = "sobel"
    check_every: int | None = None
    stall_window: int | None = None
    stall_tol: float = 0.5

    def __post_init__(self) -> None:
        self.tol = check_number(self.tol, "tol", minimum=0.0)
        if self.damping is not None:
            self.damping = check_number(self.damping, "damping (None for Gauss-Newton)", minimum=0.0, above=True)
        if not isinstance(self.robust, RobustLoss):
            raise TypeError(f"robust must be a RobustLoss, got {type(self.robust).__name__}")
        self.border = check_number(self.border, "border", minimum=0.0)
        self.min_overlap = check_number(self.min_overlap, "min_overlap", minimum=0.0, maximum=1.0, below=True)
        self.min_eigenvalue = check_number(self.min_eigenvalue, "min_eigenvalue", minimum=0.0)
        if self.gradient not in ("sobel", "diff"):
            raise ValueError(f"gradient must be 'sobel' or 'diff', got {self.gradient!r}")
        if self.check_every is not None:
            self.check_every = check_count(self.check_every, "check_every", minimum=1)
        if self.stall_window is not None:
            self.stall_window = check_count(self.stall_window, "stall_window (None for off)", minimum=1)
        self.stall_tol = check_number(self.stall_tol, "stall_tol", minimum=0.0)
