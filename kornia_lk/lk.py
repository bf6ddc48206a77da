"""The inverse-compositional Lucas-Kanade layer over any feature pyramid, and the one-call :func:`align`.

Inputs are checked once, at this public boundary (:mod:`kornia_lk.checks`); the solver below trusts them.
Longer than 400 lines because the layer's entry points (``forward``, ``align_levels``, ``prepare``, ``cost_at``)
and :func:`align` share one set of private helpers (the schedule, the detach rule, the level solvers, the
channels), which a split would have to make public.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import replace

import torch
from torch import Tensor, nn

from kornia_lk.checks import (
    check_level_pair,
    check_mask,
    check_number,
    check_pair,
    initial_params,
    warn_training_mode,
)
from kornia_lk.masks import level_weights
from kornia_lk.prepared import LevelCosts, PreparedTemplate
from kornia_lk.prewarp import compose_result, prewarped_levels, uses_prewarp
from kornia_lk.pyramids import PyramidLevel, ResizedPyramid, make_pyramid, pyramid_levels
from kornia_lk.quality import with_quality
from kornia_lk.result import AlignmentResult
from kornia_lk.robust import RobustLoss, make_robust
from kornia_lk.roi import check_roi, crop_region, region_levels, used_region
from kornia_lk.schedule import Schedule, check_schedule, level_schedule
from kornia_lk.selection.levels import Channels, LevelChannels
from kornia_lk.selection.pyramid import SelectedPyramid
from kornia_lk.sizes import ScaledPyramid, pair_scale
from kornia_lk.solver.cost import TemplateState
from kornia_lk.solver.frames import input_from_normalized, reference_from_template
from kornia_lk.solver.loop import LevelSolver
from kornia_lk.solver.options import SolverOptions, Status
from kornia_lk.warps import Rotation, Warp, make_warp, resolve_warp

__all__ = ["LucasKanade", "align"]

Pyramid = nn.Module | Callable[[Tensor], Sequence[Tensor | PyramidLevel]]
Template = Sequence[PyramidLevel] | PreparedTemplate


class LucasKanade(nn.Module):
    """Coarse-to-fine inverse-compositional Gauss-Newton alignment over a multi-channel feature pyramid.

    The pyramid turns each image into levels, finest first (level 0); alignment runs from the last (coarsest)
    level to the first, carrying the warp across levels through each level's stride and offset. Each level's
    Hessian is built from the template alone (plus per-iteration validity and IRLS weights). Gradients flow through
    every iteration into the features (and so into a trainable pyramid) when a graph is built (see ``detach``).

    Args:
        warp: a :class:`~kornia_lk.warps.Warp` or one of ``"translation"``, ``"affine"``, ``"homography"``,
            ``"rotation"`` (then ``K`` is required).
        pyramid: a module mapping ``(B, 3, H, W)`` images to a list of levels (:class:`PyramidLevel` or plain
            tensors, see :func:`~kornia_lk.pyramids.as_levels`), or ``"rgb"`` / ``"gray"``; ``None`` if you only
            call :meth:`align_levels`.
        iterations: maximum iterations per level (0 skips a level): ``None`` (default: 50 on every level, except
            that homography and affine warps skip VGG-16's finest level ``relu1_1``, see
            :func:`~kornia_lk.schedule.default_schedule`), one int for all, one per level (finest first), or a
            mapping by level name (``{"relu1_1": 0, "*": 30}``; ``"*"`` for the levels not named, else 50).
        tol: step tolerance in level pixels (see :class:`~kornia_lk.solver.SolverOptions`) of the finest level the
            schedule runs.
        coarse_tol: the step tolerance, in level pixels, of the levels before it, or ``None`` for ``tol`` there too;
            the larger of ``tol`` and ``coarse_tol`` applies. A coarser level only hands a start to the next finer
            one, whose pixels are half as large: 0.1 of its pixels (the default) is 0.2 of the finer level's, well
            inside its basin, and the iterations that would refine it further are spent again on the finer level.
        damping: ``None`` (Gauss-Newton) or the initial Levenberg-Marquardt ``lambda``.
        robust: ``"l2"``, ``"huber"``, ``"cauchy"``, ``"tukey"`` or a :class:`~kornia_lk.robust.RobustLoss`.
        robust_scale: scale of the robust loss in feature units; ``None`` estimates it per iteration (MAD).
        border: soft border ramp width in level pixels.
        min_overlap: smallest weighted overlap before a sample is stopped as having left the image.
        prewarp: resample the reference through ``init`` before the pyramid and align the rest from the identity
            (:mod:`kornia_lk.prewarp`: CNN features are not equivariant to the scale and shear a homography brings).
            ``None`` (default): whenever there is an ``init``, one per reference, and the warp is not a translation;
            ``False`` never. :meth:`align_levels` (precomputed levels) never pre-warps.
        channels: optional channel subsets: per level (finest first) ``None`` or a ``(C'_l,)`` index tensor or list,
            or a :class:`~kornia_lk.selection.ChannelSelection` with chosen channels (matched to levels by name;
            the pyramid is wrapped in a :class:`~kornia_lk.selection.SelectedPyramid`, which computes only the
            selected channels of VGG-16's last level).
        detach: whether to build an autograd graph through the pyramid and the iterations: ``True`` never,
            ``False`` whenever grad mode is on, ``None`` (default) only where it can be used — grad mode on and
            either an input (images, ``init``) requires grad or the layer is in training mode (``.train()``, the
            default of a new module) with a pyramid that has trainable parameters. Call ``.eval()`` (or use
            ``torch.no_grad()``) for inference with a pretrained CNN: then no graph is kept and memory does not grow
            with the number of iterations. Without a graph, a pyramid with batch-norm or dropout layers in
            training mode is warned about (call ``pyramid.eval()``).
        K: intrinsics for ``warp="rotation"``, in the template's pixels (``x_r ~ K R K^-1 x_t``): a reference of
            another size is taken to be the same camera's image in the same pixel coordinates, so ``K`` holds in
            its pixels too (a template that is a region of a frame: pass the frame and ``roi=``).
        **options: further :class:`~kornia_lk.solver.SolverOptions` fields (``gradient``, ``min_eigenvalue``,
            ``check_every``, ``stall_window``, ``stall_tol``).

    Shape:
        - template: ``(B|1, C, Ht, Wt)`` images (a batch of 1 is broadcast); reference: ``(B, C, Hr, Wr)``, of any
          size: each level samples the reference in its own pixels (:mod:`kornia_lk.solver.frames`).
        - init: ``None``, ``(B, P)`` parameters or ``(B, 3, 3)`` pixel matrices (template -> reference).
        - mask: ``None`` or ``(B|1, 1, Ht, Wt)`` bool, or float weights in ``[0, 1]``, on the template (0 = ignore
          the pixel; carried to every level as :mod:`kornia_lk.masks` says).
        - roi: ``None`` or ``(x, y, w, h)`` ints: align only that region of the template (:mod:`kornia_lk.roi`).
        - Output: :class:`~kornia_lk.result.AlignmentResult`, ``matrix`` from (full) template pixels to reference
          pixels, each in its image's own pixel coordinates.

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
        iterations: Schedule = None,
        tol: float = 1e-2,
        coarse_tol: float | None = 0.1,
        damping: float | None = None,
        robust: str | RobustLoss | None = "l2",
        robust_scale: float | None = None,
        border: float = 1.0,
        min_overlap: float = 0.1,
        prewarp: bool | None = None,
        channels: Channels = None,
        detach: bool | None = None,
        K: Tensor | None = None,
        **options,
    ) -> None:
        super().__init__()
        self.warp = make_warp(warp, K)
        self.pyramid = make_pyramid(pyramid) if pyramid is not None else None
        self.iterations = check_schedule(iterations)
        if detach is not None and not isinstance(detach, bool):
            raise TypeError(f"detach must be None (automatic), True or False, got {detach!r}")
        robust = make_robust(robust, robust_scale)
        self.options = SolverOptions(
            tol=tol, damping=damping, robust=robust, border=border, min_overlap=min_overlap, **options
        )
        self.coarse_tol = None if coarse_tol is None else check_number(coarse_tol, "coarse_tol", minimum=0.0)
        self._channels = LevelChannels(channels)
        self.channels = self._channels.selection or self._channels.subsets
        if self._channels.selection is not None and self.pyramid is not None:
            self.pyramid = SelectedPyramid(self.pyramid, self._channels.selection)  # computes only what is aligned
        self.detach = detach
        if prewarp not in (None, True, False):
            raise TypeError(f"prewarp must be None (automatic), True or False, got {prewarp!r}")
        self.prewarp = prewarp

    # -- inputs ---------------------------------------------------------------------------------------------------
    def schedule(self, levels: Sequence[PyramidLevel]) -> list[int]:
        """The iterations this layer runs on each of ``levels``, finest first (0: skipped), resolved from
        ``iterations`` by :func:`~kornia_lk.schedule.level_schedule`."""
        return level_schedule(self.iterations, [level.name for level in levels], self.warp)

    def level_options(self, schedule: Sequence[int], level: int) -> SolverOptions:
        """The solver options of ``level`` under ``schedule`` (iterations per level, finest first): ``tol`` on the
        finest level that runs, the larger of ``tol`` and ``coarse_tol`` on the coarser ones."""
        finest = next((index for index, count in enumerate(schedule) if count > 0), 0)
        if self.coarse_tol is None or level <= finest or self.coarse_tol <= self.options.tol:
            return self.options
        return replace(self.options, tol=self.coarse_tol)

    def initial_params(self, init: Tensor | None, batch_size: int, like: Tensor, warp: Warp | None = None) -> Tensor:
        """Parameters ``(B, P)`` from ``init``: ``None`` (identity), ``(B|1, P)`` parameters or ``(B|1, 3, 3)``
        pixel matrices (template -> reference), checked by :func:`~kornia_lk.checks.initial_params`."""
        return initial_params(warp or self.warp, init, batch_size, like)

    def levels(self, images: Tensor) -> list[PyramidLevel]:
        """The pyramid of ``(B, C, H, W)`` images as :class:`PyramidLevel` objects, finest first; non-finite pixels
        mark pixels to ignore (:func:`~kornia_lk.pyramids.pyramid_levels`)."""
        if self.pyramid is None:
            raise ValueError("this LucasKanade has no pyramid: pass one, or call align_levels with feature levels")
        return pyramid_levels(self.pyramid, images)

    def _graph(self) -> contextlib.AbstractContextManager:
        """No graph with ``detach=True``; otherwise autograd tracks whatever requires grad."""
        return torch.no_grad() if self.detach else contextlib.nullcontext()

    def _tracks(self, *inputs: Tensor | None) -> bool:
        """Whether an alignment of images (and ``init``) builds an autograd graph (the ``detach`` rule)."""
        if self.detach is not None:
            return not self.detach and torch.is_grad_enabled()
        if not torch.is_grad_enabled():
            return False
        if any(isinstance(t, Tensor) and t.requires_grad for t in inputs):
            return True
        parameters = self.pyramid.parameters() if isinstance(self.pyramid, nn.Module) else ()
        return self.training and any(p.requires_grad for p in parameters)

    def _image_graph(self, *inputs: Tensor | None, stacklevel: int = 5) -> contextlib.AbstractContextManager:
        """A graph through the pyramid and the iterations only where :meth:`_tracks` says one is used; without
        one (inference), a warning where the pyramid's batch-norm or dropout layers are in training mode."""
        if self._tracks(*inputs):
            return contextlib.nullcontext()
        warn_training_mode(self.pyramid, stacklevel=stacklevel)  # 5: the caller of lk(...), through nn.Module
        return torch.no_grad()

    # -- the template side ----------------------------------------------------------------------------------------
    def prepare(self, template_levels: Sequence[PyramidLevel], mask: Tensor | None = None) -> PreparedTemplate:
        """The template side of every level's solver, computed once for a template aligned to many references
        (a keyframe): pass the result to :meth:`align_levels` or :meth:`cost_at` instead of the levels.

        ``mask``: ``None`` or ``(B|1, 1, H, W)`` bool or float weights in ``[0, 1]`` on the template's input pixels
        (those of the levels' geometry), ``B`` the template batch (see :meth:`forward`)."""
        schedule = self.schedule(template_levels)
        self._check_channel_count(len(template_levels))
        with self._graph():
            levels = [self._used_level(level, index) for index, level in enumerate(template_levels)]
            weights = self._mask_weights(mask, levels, levels[0].features.shape[0] if levels else 1)
            states = [
                TemplateState.of(level.features, self.options, None if weights is None else weights[index])
                if schedule[index] > 0
                else None
                for index, level in enumerate(levels)
            ]
        return PreparedTemplate(levels, states, self._signature(), weights)

    def _prepared(
        self, template: Template, num_levels: int, mask: Tensor | None = None, batch: int = 1
    ) -> PreparedTemplate:
        """``template`` as a :class:`PreparedTemplate` of this layer; plain levels get no precomputed states (each
        level's is computed when the level runs and dropped after it), and the mask's weights per level."""
        if isinstance(template, PreparedTemplate):
            if template.signature != self._signature():
                raise ValueError(
                    "template was prepared by a LucasKanade with other channels or gradient settings: prepare it "
                    "with this one"
                )
            if mask is not None:
                raise ValueError("mask: a prepared template carries its mask; pass it to prepare(levels, mask=...)")
            prepared = template
        else:
            self._check_channel_count(len(template))
            levels = [self._used_level(level, index) for index, level in enumerate(template)]
            weights = self._mask_weights(mask, levels, batch)
            prepared = PreparedTemplate(levels, [None] * len(levels), self._signature(), weights)
        if len(prepared) != num_levels or num_levels == 0:
            raise ValueError(
                f"template and reference pyramids must have the same, non-zero number of levels, got "
                f"{len(prepared)} and {num_levels} (pyramids of images of different sizes can differ in depth: "
                "pass the levels both have, finest first)"
            )
        return prepared

    def _mask_weights(self, mask: Tensor | None, levels: Sequence[PyramidLevel], batch: int) -> list[Tensor] | None:
        """The weights of a template ``mask`` (checked here: its size is that of the template's input pixels) on
        each level (:func:`~kornia_lk.masks.level_weights`), or ``None``."""
        if mask is None or not levels:
            return None
        return level_weights(check_mask(mask, None, batch, levels[0].features), levels)

    # -- alignment ------------------------------------------------------------------------------------------------
    def forward(
        self,
        template: Tensor,
        reference: Tensor,
        init: Tensor | None = None,
        mask: Tensor | None = None,
        *,
        roi: tuple[int, int, int, int] | None = None,
    ) -> AlignmentResult:
        """Align ``reference`` to ``template`` (float images in ``[0, 1]``, checked as :func:`align` checks them):
        the result maps template pixels to reference pixels, each in its image's own pixels.

        Args:
            template: ``(B|1, C, Ht, Wt)`` images.
            reference: ``(B, C, Hr, Wr)`` images of any size (the same channels).
            init: ``None``, ``(B, P)`` parameters or ``(B, 3, 3)`` pixel matrices (template -> reference).
            mask: ``None`` or ``(B|1, 1, Ht, Wt)`` bool or float weights in ``[0, 1]`` on the template, 0 = ignore
                the pixel (a moving object, an overlay), combined with the validity of finite pixels on every level
                (:mod:`kornia_lk.masks`). Where it leaves a level no pixel, that level ends ``Status.NO_DATA``,
                keeping the warp it was given (an all-zero mask: the ``init``, or the identity, and a NaN cost).
            roi: ``None`` or ``(x, y, w, h)`` ints: align only that region of the template
                (:mod:`kornia_lk.roi`); ``init``, ``mask`` and the result stay in the full template's pixels.
        """
        check_pair(template, reference)
        mask, roi = self._template_inputs(template, reference, init, mask, roi)
        with self._image_graph(template, reference, init):
            result = self._align_images(template, reference, init, mask, roi)
            return with_quality(result, template, reference, used_region(template, mask, roi))

    def _template_inputs(
        self, template: Tensor, reference: Tensor, init: object, mask: object, roi: object
    ) -> tuple[Tensor | None, tuple[int, int, int, int] | None]:
        """``mask`` as float weights on the template's device and ``roi`` as ints, checked against the template."""
        batch = max(template.shape[0], reference.shape[0])
        if isinstance(init, Tensor) and init.ndim in (2, 3):
            batch = max(batch, init.shape[0])
        size = (template.shape[-2], template.shape[-1])
        return check_mask(mask, size, batch, template), check_roi(roi, size)

    def _align_images(
        self,
        template: Tensor,
        reference: Tensor,
        init: Tensor | None,
        mask: Tensor | None = None,
        roi: tuple[int, int, int, int] | None = None,
    ) -> AlignmentResult:
        """The alignment of checked images, pre-warped where :func:`~kornia_lk.prewarp.uses_prewarp` says so; a
        ``roi``'s crop has its levels placed in the full template's pixels (:func:`~kornia_lk.roi.region_levels`)."""
        crop, full_from_crop = (template, None) if roi is None else crop_region(template, roi)
        template_levels = self.levels(crop) if roi is None else region_levels(self.levels(crop), roi)
        if not uses_prewarp(self.prewarp, self.warp, init, reference.shape[0]):
            template_levels, reference_levels = _common_levels(template_levels, self.levels(reference))
            return self.align_levels(template_levels, reference_levels, init, mask)
        batch = max(reference.shape[0], init.shape[0])
        warp = self._warp_for(_solver_like(template), batch)
        start = warp.matrix(self.initial_params(init, batch, _solver_like(template), warp))
        # R'(x) = R(M0 x) on the crop's pixels, x in the full template's pixels: a template-sized image.
        through = start if roi is None else start @ full_from_crop.to(start)
        moved_levels = prewarped_levels(self.levels, reference, through, tuple(crop.shape[-2:]))
        moved_levels = moved_levels if roi is None else region_levels(moved_levels, roi)
        return compose_result(self.align_levels(template_levels, moved_levels, mask=mask), start)

    def align_levels(
        self,
        template: Template,
        reference_levels: Sequence[PyramidLevel],
        init: Tensor | None = None,
        mask: Tensor | None = None,
    ) -> AlignmentResult:
        """Align precomputed pyramids.

        Args:
            template: levels of the template, finest first, or a :meth:`prepare`\\ d template; a batch of 1
                broadcasts over the references.
            reference_levels: levels of the reference, as many as the template's, with the same channels and
                strides per level (:func:`~kornia_lk.checks.check_level_pair`); their sizes and offsets may differ
                (each level's geometry places it in its own image). A batch of 1 with an ``init`` of batch
                ``B > 1`` aligns ``B`` starting warps against the one reference (it is never copied per start).
            init: as in :meth:`forward`.
            mask: ``None`` or ``(B|1, 1, H, W)`` bool or float weights in ``[0, 1]`` on the template's input pixels
                (those the levels' geometry refers to), as in :meth:`forward`; a prepared template carries its own
                (:meth:`prepare`).
        """
        batch = reference_levels[0].features.shape[0] if reference_levels else 1
        if batch == 1 and isinstance(init, Tensor) and init.ndim in (2, 3):
            batch = init.shape[0]  # many starts against one reference
        prepared = self._prepared(template, len(reference_levels), mask, batch)
        schedule = self.schedule(prepared.levels)
        first = _solver_like(reference_levels[0].features)
        warp = self._warp_for(first, batch)
        params = self.initial_params(init, batch, first, warp)
        num_levels = len(prepared)
        status = torch.zeros(batch, num_levels, dtype=torch.long, device=first.device)
        iterations = torch.zeros_like(status)
        cost = torch.full((batch,), float("nan"), device=first.device, dtype=first.dtype)
        overlap = torch.zeros(batch, device=first.device, dtype=first.dtype)
        final_status = torch.full((batch,), int(Status.MAX_ITERATIONS), dtype=torch.long, device=first.device)
        with self._graph():
            for level in reversed(range(num_levels)):
                if schedule[level] == 0:
                    continue
                solver, input_from_normalized = self._level_solver(
                    prepared, reference_levels, level, warp, batch, self.level_options(schedule, level)
                )
                with torch.profiler.record_function("kornia_lk.iterate"):
                    outcome = solver.run(warp.params_to_frame(params, input_from_normalized), schedule[level])
                # A sample whose warp left the image (or became non-finite) on this level keeps the warp it
                # entered the level with, so a failed coarse level does not hand a runaway warp to the finer ones.
                code = outcome.status
                failed = (code == Status.LEFT_IMAGE) | (code == Status.NON_FINITE) | (code == Status.NO_DATA)
                params = torch.where(
                    failed[:, None], params, warp.params_from_frame(outcome.params, input_from_normalized)
                )
                status[:, level] = outcome.status
                iterations[:, level] = outcome.iterations
                cost, overlap, final_status = outcome.cost, outcome.overlap, outcome.status
        return AlignmentResult(warp.matrix(params), params, cost, iterations, status, overlap, final_status, warp)

    def cost_at(
        self,
        template: Template,
        reference_levels: Sequence[PyramidLevel],
        params: Tensor,
        mask: Tensor | None = None,
    ) -> LevelCosts:
        """The solver's cost of given warps on every level, without iterating (a cost landscape's values).

        Args:
            template: levels of the template or a :meth:`prepare`\\ d template (batch 1 or ``B``).
            reference_levels: levels of the reference (batch 1 or ``B``).
            params: ``(B, P)`` parameters or ``(B, 3, 3)`` pixel matrices, in the input images' pixels
                (template -> reference), as ``init`` of :meth:`align_levels`.
            mask: as in :meth:`align_levels`.

        Returns:
            :class:`~kornia_lk.prepared.LevelCosts` with ``(L, B)`` costs and overlaps, levels finest first.
        """
        if not isinstance(params, Tensor) or params.ndim not in (2, 3):
            raise ValueError(f"params must be (B, P) parameters or (B, 3, 3) matrices, got {params!r}")
        batch = params.shape[0]
        prepared = self._prepared(template, len(reference_levels), mask, batch)
        first = _solver_like(reference_levels[0].features)
        warp = self._warp_for(first, batch)
        params = self.initial_params(params, batch, first, warp)
        costs, overlaps = [], []
        with self._graph():
            for level in range(len(prepared)):
                solver, input_from_normalized = self._level_solver(prepared, reference_levels, level, warp, batch)
                evaluation = solver.evaluate(warp.params_to_frame(params, input_from_normalized))
                costs.append(evaluation.cost)
                overlaps.append(evaluation.overlap)
        return LevelCosts(torch.stack(costs), torch.stack(overlaps))

    def _warp_for(self, like: Tensor, batch: int) -> Warp:
        """The warp model on ``like``'s device and dtype, its per-sample intrinsics checked against ``batch``."""
        warp = self.warp.to(device=like.device, dtype=like.dtype)
        if isinstance(warp, Rotation) and warp.K.ndim == 3 and warp.K.shape[0] not in (1, batch):
            raise ValueError(f"K has batch size {warp.K.shape[0]}, expected 1 or {batch}")
        return warp

    def _level_solver(
        self,
        prepared: PreparedTemplate,
        reference_levels: Sequence[PyramidLevel],
        level: int,
        warp: Warp,
        batch: int,
        options: SolverOptions | None = None,
    ) -> tuple[LevelSolver, Tensor]:
        """The solver of one level (under ``options``, default the layer's) and the map from its normalised
        coordinates to input pixels."""
        template_level = prepared.levels[level]
        tpl = template_level.features
        reference_level = self._used_level(reference_levels[level], level)
        ref = reference_level.features
        check_level_pair(template_level, reference_levels[level], tpl, ref, level, batch)
        frame = input_from_normalized(template_level, tpl)  # the solver works in the template level's frame
        to_reference = reference_from_template(template_level, reference_level, tpl)  # and samples the reference's
        weight = None if prepared.weights is None else prepared.weights[level]
        with torch.profiler.record_function("kornia_lk.prepare"):
            solver = LevelSolver(
                warp.in_frame(frame), tpl, ref, options or self.options, prepared.states[level], to_reference, weight
            )
        return solver, frame

    # -- channels -------------------------------------------------------------------------------------------------
    def _signature(self) -> tuple:
        return self._channels.key, self.options.gradient

    def _check_channel_count(self, num_levels: int) -> None:
        self._channels.check_count(num_levels)

    def _used_level(self, level: PyramidLevel, index: int) -> PyramidLevel:
        """``level`` with only the aligned channels (``channels``), in a solver dtype (float32 for half and
        bfloat16 features), detached with ``detach=True``."""
        features = self._channels.features(level, index)
        if features.dtype not in SOLVER_DTYPES:
            features = features.float()  # half / bfloat16 features: the solver works in float32
        features = features.detach() if self.detach else features
        return level if features is level.features else level.with_features(features)

    def extra_repr(self) -> str:
        return f"warp={self.warp!r}, iterations={self.iterations}, coarse_tol={self.coarse_tol}, options={self.options}"


#: The dtypes the solver computes in; features of other float dtypes (half, bfloat16) are aligned in float32, so
#: that sampling, the normal equations and the small P x P solves keep their precision.
SOLVER_DTYPES = (torch.float32, torch.float64)


def _common_levels(
    template: list[PyramidLevel], reference: list[PyramidLevel]
) -> tuple[list[PyramidLevel], list[PyramidLevel]]:
    """The levels both pyramids of one module have, finest first: on images of different sizes a Gaussian pyramid
    stops earlier on the smaller one (its coarsest side stays >= ``min_size``)."""
    depth = min(len(template), len(reference))
    return template[:depth], reference[:depth]


def _solver_like(features: Tensor) -> Tensor:
    """A tensor of ``features``' device and batch in the dtype the solver uses for them (no copy of the data)."""
    return features if features.dtype in SOLVER_DTYPES else features[:, :1, :1, :1].float()


def align(
    template: Tensor,
    reference: Tensor,
    warp: str | Warp = "homography",
    pyramid: str | Pyramid = "rgb",
    init: Tensor | None = None,
    *,
    K: Tensor | None = None,
    fov: float | None = None,
    max_size: int | tuple[int, int] | None = None,
    mask: Tensor | None = None,
    roi: tuple[int, int, int, int] | None = None,
    **options,
) -> AlignmentResult:
    """Align ``reference`` to ``template`` with coarse-to-fine inverse-compositional Lucas-Kanade.

    Args:
        template: ``(B, C, Ht, Wt)`` float images in ``[0, 1]`` (``B = 1`` broadcasts over the references).
        reference: ``(B, C, Hr, Wr)`` float images in ``[0, 1]``, the template's channels, any size (a template
            or a region of it inside a larger reference, or the other way round).
        warp: ``"translation"``, ``"affine"``, ``"homography"``, ``"rotation"`` or a
            :class:`~kornia_lk.warps.Warp` (e.g. ``Rotation(K)``, ``K`` ``(3, 3)`` or ``(B, 3, 3)``).
        pyramid: ``"rgb"``, ``"gray"``, ``"vgg16"`` (13 conv layers, ``hed`` weights), ``"sift"`` (dense SIFT on a
            Gaussian pyramid) or any module mapping images to pyramid levels.
        init: ``None`` (identity), ``(B, P)`` warp parameters (axis-angle ``(B, 3)`` for rotations) or
            ``(B, 3, 3)`` pixel matrices in the convention of the result's ``matrix``.
        K: intrinsics ``(3, 3)`` or ``(B, 3, 3)`` in the template's pixels, for ``warp="rotation"``: the reference
            is taken to be the same camera in the same pixel coordinates (for a region of a frame, pass the frame
            and ``roi``).
        fov: horizontal field of view in degrees, for ``warp="rotation"`` without ``K`` (``K`` from the template's
            size, :func:`~kornia_lk.warps.intrinsics_from_fov`).
        max_size: if given, both images are resized (antialiased) for the alignment — an int: the longer side at
            most this (at least 8; aspect kept, never up); an ``(h, w)`` pair: exactly that size — and the result
            expressed back in the input images' pixels (:func:`~kornia_lk.pyramids.fit_size`). Images of different
            sizes are resized by one factor (:mod:`kornia_lk.sizes`: the larger image's longer side at most ``N``;
            an ``(h, w)`` pair sizes the template, or its ``roi``, and scales the reference alike).
        mask: ``None`` or ``(B|1, 1, Ht, Wt)`` bool or float weights in ``[0, 1]`` on the template, 0 = ignore the
            pixel (see :meth:`LucasKanade.forward`).
        roi: ``None`` or ``(x, y, w, h)`` ints: align only that region of the template; the result is in the full
            template's pixels (:mod:`kornia_lk.roi`).
        **options: :class:`~kornia_lk.LucasKanade` options (``iterations``, ``tol``, ``damping``, ``robust``,
            ``robust_scale``, ``border``, ``channels``, ``detach``, ...). With the default ``detach=None`` an
            autograd graph is built only when grad mode is on and ``template``, ``reference`` or ``init`` requires
            grad; pass ``detach=False`` to train a pyramid module through this call (the pyramid's own ``training``
            flag is left as it is: for inference call ``pyramid.eval()``, or batch-norm and dropout layers in
            training mode are warned about).

    Returns:
        :class:`~kornia_lk.AlignmentResult` whose ``matrix`` ``(B, 3, 3)`` maps template pixels to reference
        pixels (``x_r ~ M x_t``) in the input images' own pixel coordinates.

    Example:
        >>> image = torch.rand(1, 3, 64, 80)
        >>> result = align(image, image, warp="affine", pyramid="gray")
        >>> result.matrix.shape, bool(result.converged[0])
        (torch.Size([1, 3, 3]), True)
    """
    check_pair(template, reference)
    if isinstance(max_size, int) and max_size < 8:
        raise ValueError(f"max_size must be >= 8 pixels, got {max_size}")
    height, width = template.shape[-2:]
    lk = LucasKanade(resolve_warp(warp, height, width, K=K, fov=fov), pyramid=pyramid, **options)
    mask, roi = lk._template_inputs(template, reference, init, mask, roi)
    if max_size is not None:
        aligned = (height, width) if roi is None else (roi[3], roi[2])
        if aligned == tuple(reference.shape[-2:]):
            lk.pyramid = ResizedPyramid(lk.pyramid, max_size)
        else:
            lk.pyramid = ScaledPyramid(lk.pyramid, pair_scale(aligned, tuple(reference.shape[-2:]), max_size))
    lk.training = False  # the pyramid is used, not trained, unless detach=False or an input requires grad
    with lk._image_graph(template, reference, init, stacklevel=3):
        result = lk._align_images(template, reference, init, mask, roi)
        return with_quality(result, template, reference, used_region(template, mask, roi))
