"""The batched inverse-compositional iterations of one level, with per-sample stopping.

Each iteration evaluates the accepted warps (:class:`~kornia_lk.solver.cost.LevelCost`), solves for the update
``dp = H^-1 b`` (:func:`~kornia_lk.solver.step.damped_step`) and composes ``W(p) <- W(p) o W(dp)^-1``. Samples
stop on their own (converged, degenerate, left the image, non-finite, stalled); every ``check_every`` iterations
the loop ends when all have stopped, and drops stopped samples from the batch once a quarter of it has.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from kornia_lk.solver.cost import Evaluation, LevelCost, TemplateState
from kornia_lk.solver.options import SolverOptions, Status
from kornia_lk.solver.step import corner_displacement, damped_step, level_corners
from kornia_lk.warps.base import Warp

__all__ = ["LevelOutcome", "LevelSolver", "LoopState"]


@dataclass
class LevelOutcome:
    """Per-sample result of one level, in the level's normalised frame.

    Attributes:
        params: ``(B, P)`` final parameters.
        status: ``(B,)`` :class:`~kornia_lk.solver.options.Status` codes (int64).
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
class LoopState:
    """The per-sample state of the iterations; every field has the batch as its first dimension.

    Attributes:
        trial: ``(b, P)`` warp evaluated next.
        accepted: ``(b, P)`` last accepted warp (the trial, for Gauss-Newton; the best so far, for LM).
        cost_accepted: ``(b,)`` cost at ``accepted``.
        hessian: ``(b, P, P)`` and ``vector`` ``(b, P)``: the normal equations at ``accepted``.
        vector: see ``hessian``.
        damping: ``(b,)`` Levenberg-Marquardt ``lambda`` (0 for Gauss-Newton).
        cost: ``(b,)`` and ``overlap`` ``(b,)`` at the last evaluation.
        overlap: see ``cost``.
        status: ``(b,)`` :class:`Status` codes; ``done`` ``(b,)`` whether the sample has stopped.
        done: see ``status``.
        iterations: ``(b,)`` iterations run.
        anchor: ``(b, P)`` the accepted warp at the last stall check.
    """

    trial: Tensor
    accepted: Tensor
    cost_accepted: Tensor
    hessian: Tensor
    vector: Tensor
    damping: Tensor
    cost: Tensor
    overlap: Tensor
    status: Tensor
    done: Tensor
    iterations: Tensor
    anchor: Tensor

    @classmethod
    def start(cls, params: Tensor, damping: float | None) -> LoopState:
        """The state before the first iteration from ``(B, P)`` parameters."""
        batch, num_params = params.shape
        like = dict(device=params.device, dtype=params.dtype)
        flags = dict(device=params.device)
        return cls(
            trial=params,
            accepted=params,
            cost_accepted=torch.full((batch,), math.inf, **like),
            hessian=torch.zeros(batch, num_params, num_params, **like),
            vector=torch.zeros_like(params),
            damping=torch.full((batch,), damping if damping is not None else 0.0, **like),
            cost=torch.full((batch,), math.nan, **like),
            overlap=torch.zeros(batch, **like),
            status=torch.zeros(batch, dtype=torch.long, **flags),
            done=torch.zeros(batch, dtype=torch.bool, **flags),
            iterations=torch.zeros(batch, dtype=torch.long, **flags),
            anchor=params,
        )

    def select(self, keep: Tensor) -> LoopState:
        """The rows ``keep`` ``(k,)`` of every field."""
        return LoopState(**{f.name: getattr(self, f.name).index_select(0, keep) for f in fields(self)})

    def scatter_into(self, full: LoopState, index: Tensor | None) -> LoopState:
        """``full`` with its rows ``index`` replaced by this state's (this state itself when ``index`` is None)."""
        if index is None:
            return self
        return LoopState(
            **{f.name: getattr(full, f.name).index_copy(0, index, getattr(self, f.name)) for f in fields(self)}
        )


class LevelSolver:
    """The template side of one level, computed once, and the batched iterations against a reference.

    Args:
        warp: the warp model expressed in this level's normalised frame.
        template: ``(B, C, H, W)`` or ``(1, C, H, W)`` template features.
        reference: ``(B, C, H', W')`` reference features (same ``C``, any size), or ``(1, C, H', W')``: one
            reference for every sample (many starting warps on one image pair), never copied per sample.
        options: :class:`~kornia_lk.solver.options.SolverOptions`.
        state: the template's :class:`~kornia_lk.solver.cost.TemplateState`, to reuse one computed before;
            ``None`` computes it.
        reference_from_template: ``(3, 3)`` map from the template level's normalised coordinates to the reference
            level's (:class:`~kornia_lk.solver.cost.LevelCost`); ``None`` for levels of one size and geometry.
        weight: ``(B|1, 1, H, W)`` mask weights of the template's pixels for a ``state`` computed here (a given
            ``state`` carries its own).
    """

    def __init__(
        self,
        warp: Warp,
        template: Tensor,
        reference: Tensor,
        options: SolverOptions,
        state: TemplateState | None = None,
        reference_from_template: Tensor | None = None,
        weight: Tensor | None = None,
    ) -> None:
        if state is None:
            state = TemplateState.of(template, options, weight)
        elif state.template.shape != template.shape or state.gradient_mode != options.gradient:
            raise ValueError(
                f"state holds a template of {tuple(state.template.shape)} with {state.gradient_mode!r} gradients, "
                f"not {tuple(template.shape)} with {options.gradient!r}"
            )
        self.warp = warp
        self.options = options
        self.cost = LevelCost(warp, state, reference, options, reference_from_template)
        height, width = template.shape[-2:]
        self.half = template.new_tensor([max(width - 1, 1) / 2.0, max(height - 1, 1) / 2.0])
        self.corners = level_corners(template)

    def evaluate(self, params: Tensor, index: Tensor | None = None) -> Evaluation:
        """Cost, normal equations and overlap of the warps ``params`` ``(b, P)`` of the samples ``index`` ``(b,)``
        of the batch (``None``: all of them, in order)."""
        warp = self.warp if index is None else self.warp.select(index)
        return self.cost.evaluate(warp, params, index)

    def run(self, params: Tensor, iterations: int) -> LevelOutcome:
        """Iterate from ``params`` ``(B, P)`` (normalised frame) for at most ``iterations`` steps per sample."""
        opts = self.options
        state = LoopState.start(params, opts.damping)
        no_data = self.cost.template_support().expand(params.shape[0]) <= 0
        if bool(no_data.any()):  # one device sync per level, not per iteration
            state = replace(state, status=state.status.masked_fill(no_data, int(Status.NO_DATA)), done=no_data)
        full = state
        index: Tensor | None = None  # None: all samples, in order
        warp = self.warp  # the model of the samples being iterated (a subset after compaction)
        check_every = opts.check_every or (1 if params.device.type == "cpu" else 4)
        for it in range(iterations):
            if it > 0 and it % check_every == 0:
                running = ~state.done
                count = int(running.sum())
                if count == 0:
                    break
                if count <= 0.75 * running.shape[0]:
                    full = state.scatter_into(full, index)
                    keep = running.nonzero().squeeze(1)
                    index = keep if index is None else index.index_select(0, keep)
                    state = state.select(keep)
                    warp = self.warp.select(index)
            state = self._iterate(state, warp, index)
            if opts.stall_window is not None and (it + 1) % opts.stall_window == 0:
                state = self._stall(state, warp)
        full = state.scatter_into(full, index)
        converged = full.status == Status.CONVERGED
        final = full.trial if opts.damping is None else torch.where(converged[:, None], full.trial, full.accepted)
        return LevelOutcome(final, full.status, full.iterations, full.cost, full.overlap)

    def _stall(self, s: LoopState, warp: Warp) -> LoopState:
        """Stop running samples whose accepted warp moved at most ``stall_tol`` level pixels since the anchor."""
        moved = corner_displacement(warp, s.accepted, self.half, self.corners, start=s.anchor)
        stalled = (moved <= self.options.stall_tol) & ~s.done
        status = s.status.masked_fill(stalled, int(Status.STALLED))
        return replace(s, status=status, done=s.done | stalled, anchor=s.accepted)

    def _iterate(self, s: LoopState, warp: Warp, index: Tensor | None) -> LoopState:
        opts = self.options
        lm = opts.damping is not None
        done = s.done
        e = self.cost.evaluate(warp, s.trial, index)
        left = e.overlap < opts.min_overlap
        bad = ~torch.isfinite(e.cost)
        moving = ~(left | bad | done)  # the samples that take a step from this evaluation

        if lm:
            accept = (e.cost <= s.cost_accepted) & moving
            damping = torch.where(accept, s.damping * 0.1, s.damping * 10.0).clamp(1e-10, 1e10)
            hessian = torch.where(accept[:, None, None], e.hessian, s.hessian)
            vector = torch.where(accept[:, None], e.vector, s.vector)
            cost_accepted = torch.where(accept, e.cost, s.cost_accepted)
            damping = torch.where(done, s.damping, damping)  # a rejected trial: a larger damping from `accepted`
        else:
            # Gauss-Newton steps from the system just evaluated: a failed sample stops with its last accepted
            # warp (below), whatever its step, and the system of a sample that has stopped is never used again.
            accept = moving
            hessian, vector, cost_accepted, damping = e.hessian, e.vector, s.cost_accepted, s.damping
        accepted = torch.where(accept[:, None], s.trial, s.accepted)

        delta, degenerate = damped_step(hessian, vector, damping if lm else None, opts.min_eigenvalue)
        trial = warp.compose_inverse(accepted, delta)
        finite = torch.isfinite(trial).all(dim=1)
        # Convergence means the undamped problem is at a minimum: a heavily damped step is small anywhere.
        gauss_newton = damped_step(hessian, vector, None, opts.min_eigenvalue)[0] if lm else delta
        step = corner_displacement(warp, gauss_newton, self.half, self.corners)
        converged = (step <= opts.tol) & ~degenerate & finite

        # A running sample's status is MAX_ITERATIONS (0); the latest reason to stop wins, failures last.
        code = torch.where(degenerate, int(Status.DEGENERATE), converged.long())
        code = torch.where(left, int(Status.LEFT_IMAGE), torch.where(~finite | bad, int(Status.NON_FINITE), code))
        stop = code > 0
        # The next trial: the step's result; the last accepted warp for a failed sample or a non-finite step; the
        # same trial for a sample that had stopped.
        fallback = torch.where(done[:, None], s.trial, accepted)
        return LoopState(
            trial=torch.where((moving & finite)[:, None], trial, fallback),
            accepted=accepted,
            cost_accepted=cost_accepted,
            hessian=hessian,
            vector=vector,
            damping=damping,
            cost=torch.where(done, s.cost, e.cost),
            overlap=torch.where(done, s.overlap, e.overlap),
            status=torch.where(done, s.status, code),
            done=done | stop,
            iterations=s.iterations + (~done).long(),
            anchor=s.anchor,
        )
