"""Inverse-compositional Gauss-Newton on one pyramid level, batched, with per-sample stopping.

The solver works in the level's *normalised* coordinates (those of ``grid_sample`` with ``align_corners=True``),
so the Gauss-Newton system is well conditioned whatever the level size. Channels are reduced first: per pixel the
2x2 structure tensor ``T_x = sum_c g g^T`` and the 2-vector ``q_x = sum_c g e`` (``g`` the template gradient,
``e`` the residual), so one iteration is one pass over the feature volumes and the P-dimensional algebra is per
pixel, never per pixel and channel:

- ``H = sum_x w_x D_x^T T_x D_x`` (``D_x = dW/dp`` at the identity, ``w_x`` validity times IRLS weight),
- ``b = sum_x w_x D_x^T q_x``, ``dp = H^-1 b``, ``W(p) <- W(p) o W(dp)^-1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import torch
import torch.nn.functional as F
from torch import Tensor

from kornia_lk.geometry import apply_matrix
from kornia_lk.gradients import image_gradient
from kornia_lk.normal_equations import make_assembler
from kornia_lk.normal_equations import select_samples as _select
from kornia_lk.robust import L2, RobustLoss
from kornia_lk.warps.base import Warp

__all__ = ["CPU_BLOCK_ELEMENTS", "LevelOutcome", "LevelSolver", "SolverOptions", "Status", "TemplateState"]

#: Values per channel block in the CPU residual pass (see ``LevelSolver._residual_reductions``).
CPU_BLOCK_ELEMENTS = 1 << 19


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
        if not self.tol >= 0:
            raise ValueError(f"tol must be >= 0, got {self.tol}")
        if self.damping is not None and not self.damping > 0:
            raise ValueError(f"damping must be None (Gauss-Newton) or > 0, got {self.damping}")
        if not self.border >= 0:
            raise ValueError(f"border must be >= 0, got {self.border}")
        if not 0 <= self.min_overlap < 1:
            raise ValueError(f"min_overlap must be in [0, 1), got {self.min_overlap}")
        if self.gradient not in ("sobel", "diff"):
            raise ValueError(f"gradient must be 'sobel' or 'diff', got {self.gradient!r}")
        if self.check_every is not None and self.check_every < 1:
            raise ValueError(f"check_every must be >= 1, got {self.check_every}")
        if self.stall_window is not None and self.stall_window < 1:
            raise ValueError(f"stall_window must be None or >= 1, got {self.stall_window}")
        if not self.stall_tol >= 0:
            raise ValueError(f"stall_tol must be >= 0, got {self.stall_tol}")


@dataclass
class LevelOutcome:
    """Per-sample result of one level, in the level's normalised frame.

    Attributes:
        params: ``(B, P)`` final parameters.
        status: ``(B,)`` :class:`Status` codes (int64).
        iterations: ``(B,)`` iterations run.
        cost: ``(B,)`` mean robust cost per valid template pixel at the last evaluated warp.
        overlap: ``(B,)`` weighted fraction of template pixels inside the reference at the last evaluation.
    """

    params: Tensor
    status: Tensor
    iterations: Tensor
    cost: Tensor
    overlap: Tensor


@dataclass
class TemplateState:
    """What a level's solver derives from the template alone, reusable for every reference aligned to it (a
    keyframe's levels, say): computing it is about a third of a short alignment.

    Attributes:
        template: ``(B, C, H, W)`` features, non-finite values replaced by 0.
        valid: ``(B, H * W)`` 1 where every channel was finite, or ``None`` when all were.
        gradient: ``(B, 2, C, H, W)`` derivatives in normalised units (:func:`~kornia_lk.gradients.image_gradient`).
        structure: ``(B, 3, H * W)`` channel sums ``g_x^2``, ``g_x g_y``, ``g_y^2``.
    """

    template: Tensor
    valid: Tensor | None
    gradient: Tensor
    structure: Tensor

    @classmethod
    def of(cls, template: Tensor, options: SolverOptions) -> TemplateState:
        """The state of ``(B, C, H, W)`` template features under ``options`` (its ``gradient`` mode)."""
        height, width = template.shape[-2:]
        half = (max(width - 1, 1) / 2.0, max(height - 1, 1) / 2.0)
        # A pixel is invalid where any channel is non-finite; the channel sum is non-finite exactly there.
        finite = torch.isfinite(template.sum(dim=1)).flatten(1)  # (B, N)
        valid = None
        if not bool(finite.all()):
            valid = finite.to(template.dtype)
            template = torch.nan_to_num(template, nan=0.0, posinf=0.0, neginf=0.0)
        gradient = image_gradient(template, options.gradient, half)  # (B, 2, C, H, W), normalised units
        g = gradient.flatten(3)  # (B, 2, C, N)
        structure = torch.stack(
            [(g[:, 0] * g[:, 0]).sum(1), (g[:, 0] * g[:, 1]).sum(1), (g[:, 1] * g[:, 1]).sum(1)], dim=1
        )
        return cls(template, valid, gradient, structure)

    @classmethod
    def cat(cls, states: list[TemplateState]) -> TemplateState:
        """States of templates of one geometry as one state whose batch is theirs in order."""
        if len(states) == 1:
            return states[0]
        valid = None
        if any(state.valid is not None for state in states):
            valid = torch.cat(
                [
                    state.valid
                    if state.valid is not None
                    else state.structure.new_ones(state.structure.shape[0], state.structure.shape[-1])
                    for state in states
                ]
            )
        return cls(
            torch.cat([state.template for state in states]),
            valid,
            torch.cat([state.gradient for state in states]),
            torch.cat([state.structure for state in states]),
        )


class LevelSolver:
    """Precomputes the template side of one level and runs the batched inverse-compositional iterations.

    Args:
        warp: the warp model expressed in this level's normalised frame.
        template: ``(B, C, H, W)`` or ``(1, C, H, W)`` template features.
        reference: ``(B, C, H, W)`` reference features (same ``C, H, W``), or ``(1, C, H, W)``: one reference for
            every sample (many starting warps on one image pair), never copied per sample.
        options: :class:`SolverOptions`.
        state: the template's :class:`TemplateState` (``TemplateState.of(template, options)``), to reuse one
            computed before; ``None`` computes it.
    """

    def __init__(
        self,
        warp: Warp,
        template: Tensor,
        reference: Tensor,
        options: SolverOptions,
        state: TemplateState | None = None,
    ) -> None:
        self.warp = warp
        self.active_warp = warp  # the model for the samples being iterated (a subset after compaction)
        self.options = options
        self.reference = reference
        height, width = template.shape[-2:]
        self.height, self.width = height, width
        self.half = (max(width - 1, 1) / 2.0, max(height - 1, 1) / 2.0)

        if state is None:
            state = TemplateState.of(template, options)
        elif state.template.shape != template.shape:
            raise ValueError(f"state holds a template of {tuple(state.template.shape)}, not {tuple(template.shape)}")
        template = state.template
        self.template_valid = state.valid
        self.template = template
        self.gradient = state.gradient
        self.structure = state.structure  # (Bt, 3, N): txx, txy, tyy

        like = dict(device=template.device, dtype=template.dtype)
        ys = torch.linspace(-1.0, 1.0, height, **like) if height > 1 else torch.zeros(1, **like)
        xs = torch.linspace(-1.0, 1.0, width, **like) if width > 1 else torch.zeros(1, **like)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        self.points = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (N, 2)
        self.homogeneous = torch.cat([self.points.T, torch.ones_like(self.points[:, :1]).T])  # (3, N)
        self.corners = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], **like)
        self.half_tensor = torch.tensor(self.half, **like)
        self.eye = torch.eye(warp.num_params, **like)

        self.assembler = make_assembler(warp, self.points, xs, ys)

    # -- one evaluation -------------------------------------------------------------------------------------------
    def _sample(self, reference: Tensor, grid: Tensor) -> Tensor:
        """Bilinear samples ``(b, C, H, W)`` of ``(b|1, C, H', W')`` features at a ``(b, H, W, 2)`` normalised grid."""
        b = grid.shape[0]
        channels = reference.shape[1]
        options = dict(mode="bilinear", padding_mode="zeros", align_corners=True)
        if reference.shape[0] == 1 and b > 1:
            # One reference for all samples: their grids stacked into one tall grid, so the reference is read as it
            # is (an expanded reference would be copied per sample by the sampler).
            tall = grid.reshape(1, b * self.height, self.width, 2)
            sampled = F.grid_sample(reference, tall, **options)  # (1, C, b H, W)
            return sampled.view(channels, b, self.height, self.width).transpose(0, 1)
        if b == 1 and reference.device.type == "cpu" and channels > 1:
            # Channels as the batch, the grid broadcast (a view): each channel plane is then gathered on its own,
            # which keeps the CPU sampler in cache (2-3x faster for many channels).
            planes = reference.reshape(channels, 1, *reference.shape[-2:])
            sampled = F.grid_sample(planes, grid.expand(channels, -1, -1, -1), **options)
            return sampled.view(1, channels, self.height, self.width)
        return F.grid_sample(reference, grid, **options)

    def _residual_reductions(
        self, reference: Tensor, template: Tensor, gradient: Tensor, grid: Tensor
    ) -> tuple[Tensor, Tensor]:
        """``sum_c e^2`` ``(b, N)`` and ``sum_c g e`` ``(b, 2, N)`` of the residual ``e = V_r(W(x)) - V_t(x)``.

        On the CPU the work is tiled so that every temporary holds about ``CPU_BLOCK_ELEMENTS`` values and stays in
        cache (whole volumes would allocate and page-fault tens of megabytes per iteration): chunks of samples with
        all their channels, or, where one sample is already larger, one sample at a time in channel blocks. On
        accelerators everything goes at once.
        """
        b, channels = grid.shape[0], reference.shape[1]
        n = self.height * self.width
        if reference.device.type != "cpu":
            return self._reduce_channels(reference, template, gradient, grid, channels)
        chunk = max(1, CPU_BLOCK_ELEMENTS // (n * channels))
        block = channels if chunk > 1 else max(1, CPU_BLOCK_ELEMENTS // n)
        if chunk >= b:
            return self._reduce_channels(reference, template, gradient, grid, block)
        squared, vector = [], []
        for first in range(0, b, chunk):
            rows = slice(first, first + chunk)
            parts = [t if t.shape[0] == 1 else t[rows] for t in (reference, template, gradient)]
            squared_rows, vector_rows = self._reduce_channels(*parts, grid[rows], block)
            squared.append(squared_rows)
            vector.append(vector_rows)
        return torch.cat(squared), torch.cat(vector)

    def _reduce_channels(
        self, reference: Tensor, template: Tensor, gradient: Tensor, grid: Tensor, block: int
    ) -> tuple[Tensor, Tensor]:
        """The reductions of :meth:`_residual_reductions` for one chunk of samples, ``block`` channels at a time."""
        squared = vector = None
        for start in range(0, reference.shape[1], block):
            part = slice(start, start + block)
            residual = self._sample(reference[:, part], grid) - template[:, part]
            squared_part = (residual * residual).sum(1)
            vector_part = (gradient[:, :, part] * residual.unsqueeze(1)).sum(2)
            squared = squared_part if squared is None else squared + squared_part
            vector = vector_part if vector is None else vector + vector_part
        return squared.flatten(1), vector.flatten(2)

    def evaluate(self, params: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Cost, Hessian, gradient vector and overlap of the warps ``params`` for the samples ``index``.

        Returns:
            ``cost (b,)``, ``hessian (b, P, P)``, ``vector (b, P)``, ``overlap (b,)``.
        """
        b = params.shape[0]
        n = self.points.shape[0]
        mapped = self.active_warp.matrix(params) @ self.homogeneous  # (b, 3, N)
        w = mapped[:, 2]
        w = w.masked_fill(w.abs() < 1e-12, 1e-12)
        x, y = mapped[:, 0] / w, mapped[:, 1] / w  # (b, N) normalised reference coordinates
        finite_grid = torch.isfinite(x + y)
        outside = ~finite_grid
        x, y = x.masked_fill(outside, -4.0), y.masked_fill(outside, -4.0)
        grid = torch.stack([x, y], dim=-1).view(b, self.height, self.width, 2)

        squared, vector_px = self._residual_reductions(
            _select(self.reference, index), _select(self.template, index), _select(self.gradient, index), grid
        )  # (b, N), (b, 2, N)

        mask = self._border_weight(x, y)
        if self.template_valid is not None:
            mask = mask * _select(self.template_valid, index)
        finite = torch.isfinite(squared + vector_px[:, 0] + vector_px[:, 1]) & finite_grid
        invalid = ~finite
        mask, squared = mask.masked_fill(invalid, 0.0), squared.masked_fill(invalid, 0.0)
        vector_px = vector_px.masked_fill(invalid[:, None], 0.0)

        rho, weight = self.options.robust(squared, mask)
        total = mask.sum(1)
        cost = (mask * rho).sum(1) / total.clamp_min(1e-12)
        omega = mask * weight  # (b, N)

        weights = omega.unsqueeze(1) * _select(self.structure, index)  # (b, 3, N)
        hessian, vector = self.assembler(weights, omega.unsqueeze(1) * vector_px, index)
        return cost, hessian, vector, total / n

    def _border_weight(self, x: Tensor, y: Tensor) -> Tensor:
        """Soft validity of reference samples at normalised ``(b, N)`` coordinates: 1 inside, a ramp of ``border``
        pixels down to 0 at the outermost pixel centres."""
        x = (x + 1.0) * self.half[0]
        y = (y + 1.0) * self.half[1]
        dist_x = torch.minimum(x, (self.reference.shape[-1] - 1) - x)
        dist_y = torch.minimum(y, (self.reference.shape[-2] - 1) - y)
        border = self.options.border
        if border == 0:
            return ((dist_x >= 0) & (dist_y >= 0)).to(x.dtype)
        return (dist_x / border).clamp(0.0, 1.0) * (dist_y / border).clamp(0.0, 1.0)

    def _solve(self, hessian: Tensor, vector: Tensor, damping: Tensor | None) -> tuple[Tensor, Tensor]:
        """Jacobi-scaled, optionally damped Cholesky solve; returns ``(dp, degenerate)``."""
        eye = self.eye
        finite = torch.isfinite(hessian.sum(dim=(1, 2)) + vector.sum(dim=1))
        hessian = torch.where(finite[:, None, None], hessian, eye)
        vector = vector.masked_fill(~finite[:, None], 0.0)
        diagonal = hessian.diagonal(dim1=-2, dim2=-1)
        scale = diagonal.clamp_min(torch.finfo(hessian.dtype).tiny).sqrt()
        scaled = hessian / (scale[:, :, None] * scale[:, None, :])
        with torch.no_grad():
            smallest = torch.linalg.eigvalsh(scaled).amin(dim=-1)
            tiny = diagonal.amax(-1).clamp_min(1e-30) * 1e-12
            degenerate = (~finite) | (smallest < self.options.min_eigenvalue) | (diagonal.amin(-1) <= tiny)
        scaled = torch.where(degenerate[:, None, None], eye, scaled)
        if damping is not None:
            scaled = scaled + damping[:, None, None] * eye
        rhs = (vector / scale).masked_fill(degenerate[:, None], 0.0)
        chol, _ = torch.linalg.cholesky_ex(scaled)
        delta = torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1) / scale
        delta = delta.masked_fill(degenerate[:, None], 0.0)
        return delta, degenerate

    def _step_size(self, delta: Tensor, start: Tensor | None = None) -> Tensor:
        """Largest displacement, in level pixels, of the level's corners under the update ``W(dp)``, or between the
        warps ``start`` and ``delta`` when ``start`` is given."""
        origin = self.corners if start is None else apply_matrix(self.active_warp.matrix(start), self.corners)
        moved = apply_matrix(self.active_warp.matrix(delta), self.corners) - origin
        return (moved * self.half_tensor).norm(dim=-1).amax(dim=-1)

    # -- the loop -------------------------------------------------------------------------------------------------
    def run(self, params: Tensor, iterations: int) -> LevelOutcome:
        """Iterate from ``params`` ``(B, P)`` (normalised frame) for at most ``iterations`` steps per sample."""
        opts = self.options
        batch = params.shape[0]
        device, dtype = params.device, params.dtype
        lm = opts.damping is not None
        state = {
            "trial": params,
            "accepted": params,
            "cost_acc": torch.full((batch,), math.inf, device=device, dtype=dtype),
            "hessian": torch.zeros(batch, params.shape[1], params.shape[1], device=device, dtype=dtype),
            "vector": torch.zeros_like(params),
            "lam": torch.full((batch,), opts.damping if lm else 0.0, device=device, dtype=dtype),
            "cost": torch.full((batch,), math.nan, device=device, dtype=dtype),
            "overlap": torch.zeros(batch, device=device, dtype=dtype),
            "status": torch.zeros(batch, device=device, dtype=torch.long),
            "done": torch.zeros(batch, device=device, dtype=torch.bool),
            "iterations": torch.zeros(batch, device=device, dtype=torch.long),
            "anchor": params,
        }
        full = dict(state)
        index: Tensor | None = None  # None: all samples, in order
        check_every = opts.check_every or (1 if device.type == "cpu" else 4)
        for it in range(iterations):
            if it > 0 and it % check_every == 0:
                running = ~state["done"]
                count = int(running.sum())
                if count == 0:
                    break
                if count <= 0.75 * running.shape[0]:
                    full = self._scatter(full, state, index)
                    keep = running.nonzero().squeeze(1)
                    index = keep if index is None else index.index_select(0, keep)
                    state = {key: value.index_select(0, keep) for key, value in state.items()}
                    self.active_warp = self.warp.select(index)
            state = self._iterate(state, index, lm)
            if opts.stall_window is not None and (it + 1) % opts.stall_window == 0:
                state = self._stall(state)
        full = self._scatter(full, state, index)
        self.active_warp = self.warp
        converged = full["status"] == Status.CONVERGED
        params_out = full["trial"] if not lm else torch.where(converged[:, None], full["trial"], full["accepted"])
        return LevelOutcome(params_out, full["status"], full["iterations"], full["cost"], full["overlap"])

    def _stall(self, s: dict[str, Tensor]) -> dict[str, Tensor]:
        """Stop running samples whose accepted warp moved at most ``stall_tol`` level pixels since the anchor."""
        stalled = (self._step_size(s["accepted"], s["anchor"]) <= self.options.stall_tol) & ~s["done"]
        status = s["status"].masked_fill(stalled, int(Status.STALLED))
        return {**s, "status": status, "done": s["done"] | stalled, "anchor": s["accepted"]}

    @staticmethod
    def _scatter(full: dict[str, Tensor], state: dict[str, Tensor], index: Tensor | None) -> dict[str, Tensor]:
        if index is None:
            return dict(state)
        return {key: full[key].index_copy(0, index, state[key]) for key in full}

    def _iterate(self, s: dict[str, Tensor], index: Tensor | None, lm: bool) -> dict[str, Tensor]:
        opts = self.options
        done = s["done"]
        cost, hessian, vector, overlap = self.evaluate(s["trial"], index)
        left = overlap < opts.min_overlap
        bad = ~torch.isfinite(cost) & ~left
        failed = (left | bad) & ~done

        if lm:
            accept = (cost <= s["cost_acc"]) & ~failed
            lam = torch.where(accept, s["lam"] * 0.1, s["lam"] * 10.0).clamp(1e-10, 1e10)
        else:
            accept = ~failed
            lam = s["lam"]
        accept = accept & ~done
        accepted = torch.where(accept[:, None], s["trial"], s["accepted"])
        hessian = torch.where(accept[:, None, None], hessian, s["hessian"])
        vector = torch.where(accept[:, None], vector, s["vector"])
        cost_acc = torch.where(accept, cost, s["cost_acc"])
        lam = torch.where(done, s["lam"], lam)

        delta, degenerate = self._solve(hessian, vector, lam if lm else None)
        trial = self.active_warp.compose_inverse(accepted, delta)
        finite = torch.isfinite(trial).all(dim=1)
        trial = torch.where(finite[:, None], trial, accepted)
        converged = (self._step_size(delta) <= opts.tol) & ~degenerate & finite

        # A running sample's status is MAX_ITERATIONS (0); the latest reason to stop wins, failures last.
        code = torch.zeros_like(s["status"]).masked_fill_(converged, int(Status.CONVERGED))
        code = code.masked_fill_(degenerate, int(Status.DEGENERATE)).masked_fill_(~finite | bad, int(Status.NON_FINITE))
        status = torch.where(done, s["status"], code.masked_fill_(left, int(Status.LEFT_IMAGE)))
        stop = converged | degenerate | ~finite | failed

        keep = done[:, None]
        return {
            "trial": torch.where(keep, s["trial"], torch.where(failed[:, None], s["accepted"], trial)),
            "accepted": torch.where(keep, s["accepted"], accepted),
            "cost_acc": cost_acc,
            "hessian": hessian,
            "vector": vector,
            "lam": lam,
            "cost": torch.where(done, s["cost"], cost),
            "overlap": torch.where(done, s["overlap"], overlap),
            "status": status,
            "done": done | stop,
            "iterations": s["iterations"] + (~done).long(),
            "anchor": s["anchor"],
        }
