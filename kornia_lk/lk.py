"""The inverse-compositional Lucas-Kanade layer over any feature pyramid."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from kornia_lk.geometry import pixel_from_normalized
from kornia_lk.pyramids import PyramidLevel, as_levels, make_pyramid
from kornia_lk.result import AlignmentResult
from kornia_lk.robust import RobustLoss, make_robust
from kornia_lk.solver import LevelSolver, SolverOptions, Status, TemplateState
from kornia_lk.warps import Warp, make_warp

__all__ = ["LucasKanade"]

Pyramid = nn.Module | Callable[[Tensor], Sequence[Tensor | PyramidLevel]]


class LucasKanade(nn.Module):
    """Coarse-to-fine inverse-compositional Gauss-Newton alignment over a multi-channel feature pyramid.

    The pyramid turns each image into levels, finest first; alignment runs from the last (coarsest) level to the
    first, carrying the warp across levels through each level's stride and offset. Each level's Hessian is built
    from the template alone (plus per-iteration validity and IRLS weights). Gradients flow through every
    iteration into the features (and so into a trainable pyramid) unless ``detach=True``.

    Args:
        warp: a :class:`~kornia_lk.warps.Warp` or one of ``"translation"``, ``"affine"``, ``"homography"``,
            ``"rotation"`` (then ``K`` is required).
        pyramid: a module mapping ``(B, 3, H, W)`` images to a list of levels (:class:`PyramidLevel` or plain
            tensors, see :func:`~kornia_lk.pyramids.as_levels`), or ``"rgb"`` / ``"gray"``; ``None`` if you only
            call :meth:`align_levels`.
        iterations: maximum iterations per level: one int for all, or one per level (finest first; 0 skips).
        tol: step tolerance in level pixels (see :class:`~kornia_lk.solver.SolverOptions`).
        damping: ``None`` (Gauss-Newton) or the initial Levenberg-Marquardt ``lambda``.
        robust: ``"l2"``, ``"huber"``, ``"cauchy"``, ``"tukey"`` or a :class:`~kornia_lk.robust.RobustLoss`.
        robust_scale: scale of the robust loss in feature units; ``None`` estimates it per iteration (MAD).
        border: soft border ramp width in level pixels.
        min_overlap: smallest weighted overlap before a sample is stopped as having left the image.
        channels: optional per-level channel subsets (finest first): a sequence of ``None`` or ``(C'_l,)`` index
            tensors, so that a chosen subset of each level's channels is aligned.
        detach: run without building an autograd graph (pure inference).
        K: intrinsics for ``warp="rotation"``.
        **options: further :class:`~kornia_lk.solver.SolverOptions` fields (``gradient``, ``min_eigenvalue``,
            ``check_every``, ``stall_window``, ``stall_tol``).

    Shape:
        - template, reference: ``(B, C, H, W)`` images of the same size (a template batch of 1 is broadcast).
        - init: ``None``, ``(B, P)`` parameters or ``(B, 3, 3)`` pixel matrices (template -> reference).
        - Output: :class:`~kornia_lk.result.AlignmentResult`.

    Example:
        >>> lk = LucasKanade("translation", pyramid="gray", iterations=20)
        >>> image = torch.rand(1, 3, 48, 64)
        >>> result = lk(image, image)
        >>> bool(result.converged.all()), result.matrix.shape
        (True, torch.Size([1, 3, 3]))
    """

    def __init__(
        self,
        warp: str | Warp = "homography",
        pyramid: str | Pyramid | None = "rgb",
        iterations: int | Sequence[int] = 50,
        tol: float = 1e-2,
        damping: float | None = None,
        robust: str | RobustLoss | None = "l2",
        robust_scale: float | None = None,
        border: float = 1.0,
        min_overlap: float = 0.1,
        channels: Sequence[Tensor | None] | None = None,
        detach: bool = False,
        K: Tensor | None = None,
        **options,
    ) -> None:
        super().__init__()
        self.warp = make_warp(warp, K)
        built = make_pyramid(pyramid) if pyramid is not None else None
        self.pyramid = built
        if isinstance(iterations, int):
            if iterations < 0:
                raise ValueError(f"iterations must be >= 0, got {iterations}")
        elif any(int(n) < 0 for n in iterations):
            raise ValueError(f"iterations must all be >= 0, got {list(iterations)}")
        self.iterations = iterations
        self.options = SolverOptions(
            tol=tol,
            damping=damping,
            robust=make_robust(robust, robust_scale),
            border=border,
            min_overlap=min_overlap,
            **options,
        )
        self.channels = channels
        self.detach = detach

    # -- inputs ---------------------------------------------------------------------------------------------------
    def _schedule(self, num_levels: int) -> list[int]:
        if isinstance(self.iterations, int):
            return [self.iterations] * num_levels
        schedule = [int(n) for n in self.iterations]
        if len(schedule) != num_levels:
            raise ValueError(
                f"iterations has {len(schedule)} entries but the pyramid has {num_levels} levels (finest first)"
            )
        return schedule

    def initial_params(self, init: Tensor | None, batch_size: int, like: Tensor, warp: Warp | None = None) -> Tensor:
        """Parameters ``(B, P)`` from ``init``: ``None`` (identity), ``(B|1, P)`` parameters or ``(B|1, 3, 3)``
        pixel matrices (template -> reference)."""
        warp = warp or self.warp
        if init is None:
            return warp.identity(batch_size, device=like.device, dtype=like.dtype)
        if not isinstance(init, Tensor):
            raise ValueError(f"init must be a tensor, got {type(init).__name__}")
        init = init.to(device=like.device, dtype=like.dtype)
        if init.ndim == 3 and init.shape[-2:] == (3, 3):
            params = warp.from_matrix(init)
        elif init.ndim == 2 and init.shape[-1] == warp.num_params:
            params = init
        else:
            raise ValueError(
                f"init must be (B, {warp.num_params}) parameters or (B, 3, 3) pixel matrices for the {warp.name} "
                f"warp, got {tuple(init.shape)}"
            )
        if params.shape[0] not in (1, batch_size):
            raise ValueError(f"init has batch size {params.shape[0]}, expected 1 or {batch_size}")
        if not torch.isfinite(params).all():
            raise ValueError("init must be finite")
        return params.expand(batch_size, -1).clone()

    def levels(self, images: Tensor) -> list[PyramidLevel]:
        """The pyramid of ``(B, C, H, W)`` images as :class:`PyramidLevel` objects, finest first."""
        if self.pyramid is None:
            raise ValueError("this LucasKanade has no pyramid: pass one, or call align_levels with feature levels")
        return as_levels(self.pyramid(images), images.shape[-2], images.shape[-1])

    # -- alignment ------------------------------------------------------------------------------------------------
    def forward(self, template: Tensor, reference: Tensor, init: Tensor | None = None) -> AlignmentResult:
        """Align ``reference`` to ``template``: the result maps template pixels to reference pixels."""
        check_images(template, "template")
        check_images(reference, "reference")
        if template.shape[1:] != reference.shape[1:]:
            raise ValueError(
                f"template and reference must have the same (C, H, W), got {tuple(template.shape[1:])} and "
                f"{tuple(reference.shape[1:])}"
            )
        if template.shape[0] not in (1, reference.shape[0]):
            raise ValueError(
                f"template batch size must be 1 or that of reference ({reference.shape[0]}), got {template.shape[0]}"
            )
        with torch.no_grad() if self.detach else contextlib.nullcontext():
            return self.align_levels(self.levels(template), self.levels(reference), init)

    def align_levels(
        self,
        template_levels: Sequence[PyramidLevel],
        reference_levels: Sequence[PyramidLevel],
        init: Tensor | None = None,
        template_states: Sequence[TemplateState] | None = None,
    ) -> AlignmentResult:
        """Align precomputed pyramids (e.g. a keyframe's, computed once).

        Args:
            template_levels: levels of the template, finest first; a batch of 1 broadcasts over the references.
            reference_levels: levels of the reference, same geometry and channels per level; a batch of 1 with an
                ``init`` of batch ``B > 1`` aligns ``B`` starting warps against the one reference (it is never
                copied per start).
            init: as in :meth:`forward`.
            template_states: :meth:`template_states` of ``template_levels``, computed once for a template aligned
                to many references; ``None`` computes them.
        """
        if len(template_levels) != len(reference_levels) or not template_levels:
            raise ValueError(
                f"template and reference pyramids must have the same, non-zero number of levels, got "
                f"{len(template_levels)} and {len(reference_levels)}"
            )
        schedule = self._schedule(len(template_levels))
        self._check_channels(len(template_levels))
        if template_states is not None and len(template_states) != len(template_levels):
            raise ValueError(f"template_states has {len(template_states)} entries, the pyramid {len(template_levels)}")
        first = reference_levels[0].features
        batch = first.shape[0]
        if batch == 1 and isinstance(init, Tensor) and init.ndim in (2, 3):
            batch = init.shape[0]  # many starts against one reference
        warp = self.warp.to(device=first.device, dtype=first.dtype)
        params = self.initial_params(init, batch, first, warp)
        num_levels = len(template_levels)
        status = torch.zeros(batch, num_levels, dtype=torch.long, device=first.device)
        iterations = torch.zeros_like(status)
        cost = torch.full((batch,), float("nan"), device=first.device, dtype=first.dtype)
        overlap = torch.zeros(batch, device=first.device, dtype=first.dtype)
        finest = None
        context = torch.no_grad() if self.detach else contextlib.nullcontext()
        with context:
            for level in reversed(range(num_levels)):
                if schedule[level] == 0:
                    continue
                tpl, ref = self._level_features(template_levels[level], reference_levels[level], level, batch)
                frame = template_levels[level].input_from_level() @ pixel_from_normalized(tpl.shape[-2], tpl.shape[-1], tpl)
                level_warp = warp.in_frame(frame)
                state = template_states[level] if template_states is not None else None
                solver = LevelSolver(level_warp, tpl, ref, self.options, state)
                outcome = solver.run(warp.params_to_frame(params, frame), schedule[level])
                # A sample whose warp left the image (or became non-finite) on this level keeps the warp it
                # entered the level with, so a failed coarse level does not hand a runaway warp to the finer ones.
                failed = (outcome.status == Status.LEFT_IMAGE) | (outcome.status == Status.NON_FINITE)
                params = torch.where(failed[:, None], params, warp.params_from_frame(outcome.params, frame))
                status[:, level] = outcome.status
                iterations[:, level] = outcome.iterations
                cost, overlap = outcome.cost, outcome.overlap
                finest = level
        if finest is None:
            converged = torch.zeros(batch, dtype=torch.bool, device=first.device)
        else:
            converged = status[:, finest] == Status.CONVERGED
        return AlignmentResult(warp.matrix(params), params, converged, cost, iterations, status, overlap, warp)

    def _level_features(
        self, template: PyramidLevel, reference: PyramidLevel, level: int, batch: int
    ) -> tuple[Tensor, Tensor]:
        tpl, ref = template.features, reference.features
        if tpl.shape[1:] != ref.shape[1:]:
            raise ValueError(
                f"level {level + 1}: template features {tuple(tpl.shape)} and reference features {tuple(ref.shape)} "
                "differ in (C, H, W)"
            )
        if (template.stride, template.offset) != (reference.stride, reference.offset):
            raise ValueError(f"level {level + 1}: template and reference levels have different geometry")
        if tpl.shape[0] not in (1, batch):
            raise ValueError(f"level {level + 1}: template batch {tpl.shape[0]} must be 1 or {batch}")
        if ref.shape[0] not in (1, batch):
            raise ValueError(f"level {level + 1}: reference batch {ref.shape[0]} must be 1 or {batch}")
        return self._used(tpl, level), self._used(ref, level)

    def _check_channels(self, num_levels: int) -> None:
        if self.channels is not None and len(self.channels) != num_levels:
            raise ValueError(f"channels has {len(self.channels)} entries, the pyramid {num_levels} levels")

    def _used(self, features: Tensor, level: int) -> Tensor:
        """The channels of ``level`` that are aligned (``channels``), detached with ``detach``."""
        if self.channels is not None and self.channels[level] is not None:
            subset = torch.as_tensor(self.channels[level], device=features.device, dtype=torch.long)
            if subset.ndim != 1 or subset.numel() == 0 or subset.min() < 0 or subset.max() >= features.shape[1]:
                raise ValueError(
                    f"channels[{level}] must be a non-empty 1-D index tensor into {features.shape[1]} channels"
                )
            features = features.index_select(1, subset)
        return features.detach() if self.detach else features

    def template_states(self, template_levels: Sequence[PyramidLevel]) -> list[TemplateState]:
        """The template side of every level's solver (:class:`~kornia_lk.solver.TemplateState`: gradients and
        their products), for :meth:`align_levels` to reuse when one template is aligned to many references."""
        self._check_channels(len(template_levels))
        context = torch.no_grad() if self.detach else contextlib.nullcontext()
        with context:
            return [
                TemplateState.of(self._used(level.features, index), self.options)
                for index, level in enumerate(template_levels)
            ]

    def extra_repr(self) -> str:
        return f"warp={self.warp!r}, iterations={self.iterations}, options={self.options}"


def check_images(images: Tensor, name: str) -> None:
    """Boundary check: a floating ``(B, C, H, W)`` tensor of at least 2x2 pixels; errors name ``name``."""
    if not isinstance(images, Tensor):
        raise ValueError(f"{name} must be a (B, C, H, W) tensor, got {type(images).__name__}")
    if images.ndim != 4:
        raise ValueError(f"{name} must be a (B, C, H, W) tensor, got shape {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor with values in [0, 1], got {images.dtype}")
    if min(images.shape[-2:]) < 2:
        raise ValueError(f"{name} must be at least 2x2 pixels, got {tuple(images.shape[-2:])}")
