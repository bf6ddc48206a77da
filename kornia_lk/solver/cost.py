"""The cost of one pyramid level: the template side computed once, and the residual pass per evaluation.

The solver works in the level's *normalised* coordinates (those of ``grid_sample`` with ``align_corners=True``),
so the Gauss-Newton system is well conditioned whatever the level size. One evaluation of warps ``W(p)`` is one
pass over the feature volumes (:mod:`~kornia_lk.solver.sampling`) and gives, per sample,

- the mean robust cost per valid template pixel and the weighted overlap,
- ``H = sum_x w_x D_x^T T_x D_x`` and ``b = sum_x w_x D_x^T q_x`` (:mod:`~kornia_lk.solver.normal_equations`),

with ``T_x = sum_c g g^T`` the template's structure tensor, ``q_x = sum_c g e``, ``D_x = dW/dp`` at the identity
and ``w_x`` the border ramp times template validity (and mask weight) times the IRLS weight.

The reference level may have another size and geometry than the template level (images of different sizes, a
region of the template): the warped template points are then carried into the reference level's normalised
coordinates by a fixed matrix, ``C W(x; p)`` (:class:`LevelCost`'s ``reference_from_template``). The template side,
and so the inverse-compositional Hessian, does not depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property

import torch
from torch import Tensor

from kornia_lk.geometry import project_grid
from kornia_lk.robust import L2
from kornia_lk.solver.gathered import GATHER_MIN_CHANNELS, GatheredReference, channels_last_rows
from kornia_lk.solver.gradients import image_gradient
from kornia_lk.solver.normal_equations import grid_points, make_assembler, select_samples
from kornia_lk.solver.options import SolverOptions
from kornia_lk.solver.sampling import residual_reductions, sample
from kornia_lk.warps.base import Warp

__all__ = ["CPU_BAND_PIXELS", "CPU_EVALUATION_ELEMENTS", "Evaluation", "LevelCost", "TemplateState", "normalized_grid"]

#: Template pixels per group of samples evaluated together on the CPU (:meth:`LevelCost.evaluate`): a batch of many
#: starts on a large level is evaluated this many pixels' worth of samples at a time.
CPU_EVALUATION_ELEMENTS = 1 << 18

#: Template pixels at most per band of rows of one CPU evaluation (bands of equal height; a smaller level: one band).
CPU_BAND_PIXELS = 1 << 16


@dataclass
class TemplateState:
    """What a level's solver derives from the template alone, reusable for every reference aligned to it.

    Attributes:
        template: ``(B, C, H, W)`` features, non-finite values replaced by 0.
        valid: ``(B', H * W)`` per-pixel weights: 0 where a channel was non-finite, else 1 or the mask's weight
            (:mod:`kornia_lk.masks`); ``None`` when every pixel is finite and there is no mask. ``B'`` is ``B`` or,
            for a template batch of 1 with one mask per alignment, the number of alignments.
        gradient: ``(B, 2, C, H, W)`` derivatives in normalised units (``image_gradient``).
        structure: ``(B, 3, H * W)`` channel sums ``g_x^2``, ``g_x g_y``, ``g_y^2``.
        gradient_mode: the ``SolverOptions.gradient`` it was computed with.
        mask_area: ``(B',)`` sum of the mask's weights (the template area the overlap is a fraction of), or
            ``None`` without a mask (then ``H * W``).
    """

    template: Tensor
    valid: Tensor | None
    gradient: Tensor
    structure: Tensor
    gradient_mode: str = "sobel"
    mask_area: Tensor | None = None

    @classmethod
    def of(cls, template: Tensor, options: SolverOptions, weight: Tensor | None = None) -> TemplateState:
        """The state of ``(B, C, H, W)`` template features under ``options`` (its ``gradient`` mode), with
        optional ``(B|1|B', 1, H, W)`` mask weights in ``[0, 1]`` (:func:`~kornia_lk.masks.level_weights`)."""
        height, width = template.shape[-2:]
        half = (max(width - 1, 1) / 2.0, max(height - 1, 1) / 2.0)
        # A pixel is invalid where any channel is non-finite; the channel sum is non-finite exactly there.
        finite = torch.isfinite(template.sum(dim=1)).flatten(1)  # (B, N)
        valid = None
        if not bool(finite.all()):
            valid = finite.to(template.dtype)
            template = torch.nan_to_num(template, nan=0.0, posinf=0.0, neginf=0.0)
        mask_area = None
        if weight is not None:
            weight = weight.flatten(1).to(template.dtype)  # (B', N)
            valid = weight if valid is None else valid * weight
            mask_area = weight.sum(dim=1)
        gradient = image_gradient(template, options.gradient, half)  # (B, 2, C, H, W), normalised units
        g = gradient.flatten(3)  # (B, 2, C, N)
        structure = torch.stack(
            [(g[:, 0] * g[:, 0]).sum(1), (g[:, 0] * g[:, 1]).sum(1), (g[:, 1] * g[:, 1]).sum(1)], dim=1
        )
        return cls(template, valid, gradient, structure, options.gradient, mask_area)

    @cached_property
    def channel_rows(self) -> tuple[Tensor, Tensor]:
        """The template ``(B, N, C)`` and its gradient ``(B, 2, N, C)`` channels last, for the CPU's gathered pass
        (:mod:`~kornia_lk.solver.gathered`), made once per state."""
        return channels_last_rows(self.template), channels_last_rows(self.gradient)

    @classmethod
    def cat(cls, states: list[TemplateState]) -> TemplateState:
        """States of templates of one geometry as one state whose batch is theirs in order."""
        if len(states) == 1:
            return states[0]
        valid = mask_area = None
        if any(state.valid is not None for state in states):
            valid = torch.cat(
                [
                    state.valid.expand(state.template.shape[0], -1)
                    if state.valid is not None
                    else state.structure.new_ones(state.structure.shape[0], state.structure.shape[-1])
                    for state in states
                ]
            )
        if any(state.mask_area is not None for state in states):
            mask_area = torch.cat(
                [
                    state.mask_area.expand(state.template.shape[0])
                    if state.mask_area is not None
                    else state.structure.new_full((state.structure.shape[0],), float(state.structure.shape[-1]))
                    for state in states
                ]
            )
        return cls(
            torch.cat([state.template for state in states]),
            valid,
            torch.cat([state.gradient for state in states]),
            torch.cat([state.structure for state in states]),
            states[0].gradient_mode,
            mask_area,
        )


@dataclass
class Evaluation:
    """One evaluation of a batch of warps on a level.

    Attributes:
        cost: ``(b,)`` mean robust cost per valid template pixel.
        hessian: ``(b, P, P)`` Gauss-Newton matrix.
        vector: ``(b, P)`` right-hand side.
        overlap: ``(b,)`` weighted fraction of template pixels (of the mask's weight, with a mask) inside the
            reference.
    """

    cost: Tensor
    hessian: Tensor
    vector: Tensor
    overlap: Tensor


def normalized_grid(height: int, width: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """The normalised column and row coordinates ``(W,)``, ``(H,)`` of a level's pixel centres (``[-1, 1]``)."""
    options = dict(device=like.device, dtype=like.dtype)
    ys = torch.linspace(-1.0, 1.0, height, **options) if height > 1 else torch.zeros(1, **options)
    xs = torch.linspace(-1.0, 1.0, width, **options) if width > 1 else torch.zeros(1, **options)
    return xs, ys


class LevelCost:
    """The cost of warps of one level's template against a reference, with its Gauss-Newton system.

    Args:
        warp: the warp model in this level's normalised frame, for the whole batch (its Jacobian is fixed here).
        state: the template's :class:`TemplateState`.
        reference: ``(B, C, H', W')`` reference features (same ``C``, any size), or ``(1, C, H', W')``: one reference
            for every sample, never copied per sample.
        options: :class:`~kornia_lk.solver.options.SolverOptions`.
        reference_from_template: ``(3, 3)`` map from the template level's normalised coordinates to the reference
            level's, applied after the warp; ``None`` where the two levels share size and geometry (the identity).
    """

    def __init__(
        self,
        warp: Warp,
        state: TemplateState,
        reference: Tensor,
        options: SolverOptions,
        reference_from_template: Tensor | None = None,
    ) -> None:
        self.state = state
        self.reference_from_template = reference_from_template
        # Non-finite reference features are masked before sampling, so that none reaches a sample or a gradient:
        # the values become 0 and a validity map is sampled beside them.
        finite = torch.isfinite(reference.sum(dim=1, keepdim=True))  # (B, 1, H', W')
        self.reference_valid: Tensor | None = None
        if not bool(finite.all()):
            self.reference_valid = finite.to(reference.dtype)
            reference = torch.nan_to_num(reference, nan=0.0, posinf=0.0, neginf=0.0)
        self.reference = reference
        self._reference_border = _border_constants(*reference.shape[-2:], state.template)
        self._one = state.template.new_ones(1, 1, 1)  # the pixel count's row, expanded per band
        self.options = options
        # Tiles of a volume that autograd tracks would each cost a full-size zero gradient in the backward pass
        # (a slice's backward), so a pass that builds a graph samples the whole volume at once.
        tracked = torch.is_grad_enabled() and (reference.requires_grad or state.template.requires_grad)
        self.cpu_tiling = reference.device.type == "cpu" and not tracked
        many = reference.shape[1] >= GATHER_MIN_CHANNELS
        self.gathered = GatheredReference(reference) if self.cpu_tiling and many else None
        height, width = state.template.shape[-2:]
        self.height, self.width = height, width
        self.xs, self.ys = normalized_grid(height, width, state.template)
        self.assembler = make_assembler(warp, None, self.xs, self.ys)

    def evaluate(self, warp: Warp, params: Tensor, index: Tensor | None = None) -> Evaluation:
        """Cost and normal equations of the warps ``params`` ``(b, P)`` of the samples ``index``.

        One pass maps the template points, one samples the reference and reduces the residual over channels, and
        one matrix product (:meth:`~kornia_lk.solver.normal_equations.MomentAssembler.sums`) gives the normal
        equations, the pixel count and the cost sum together; the pixel weights are a handful of elementwise ops.
        On the CPU (without a graph) a large batch is evaluated a few samples at a time
        (:data:`CPU_EVALUATION_ELEMENTS`), so that the per-pixel temporaries stay cache-sized instead of being
        fresh pages of tens of megabytes per iteration.

        Args:
            warp: the model for these samples (``warp.select(index)`` of the level's model).
            params: ``(b, P)`` parameters in the level's normalised frame.
            index: ``(b,)`` rows of the batch these samples are, or ``None`` for all of them in order.
        """
        matrix = warp.matrix(params)
        if self.reference_from_template is not None:
            matrix = self.reference_from_template.to(matrix) @ matrix
        b = matrix.shape[0]
        chunk = b if not self.cpu_tiling else max(1, CPU_EVALUATION_ELEMENTS // (self.height * self.width))
        if chunk >= b:
            return self._evaluate(matrix, index)
        parts = []
        for first in range(0, b, chunk):
            last = min(first + chunk, b)
            rows = index[first:last] if index is not None else torch.arange(first, last, device=matrix.device)
            parts.append(self._evaluate(matrix[first:last], rows))
        return Evaluation(*(torch.cat([getattr(part, f.name) for part in parts]) for f in fields(Evaluation)))

    def _evaluate(self, matrix: Tensor, index: Tensor | None) -> Evaluation:
        """:meth:`evaluate` of ``(b, 3, 3)`` normalised matrices (template to reference level) of the samples
        ``index``: one pass per band of template rows (:meth:`_bands`), whose moments add up."""
        partial = None
        for rows in self._bands():
            part = self.assembler.partial(self._band_images(matrix, index, rows), index, rows)
            partial = part if partial is None else partial.add_(part)
        hessian, vector, sums = self.assembler.finish(partial, index)  # sums: (b, 2) weight, cost
        total, cost_sum = sums[:, 0], sums[:, 1]
        # The mean over no pixel is undefined: NaN, never a cost of 0 that would look like a perfect fit. A
        # non-finite residual (features that overflow) makes the cost non-finite, which stops the sample.
        cost = torch.where(total > 0, cost_sum / total.clamp_min(1e-12), torch.nan)
        if self.state.mask_area is None:
            overlap = total / (self.height * self.width)
        else:
            overlap = total / select_samples(self.state.mask_area, index).clamp_min(1e-12)
        return Evaluation(cost, hessian, vector, overlap)

    def _bands(self) -> list[slice]:
        """The bands of template rows one evaluation passes over: on the CPU (without a graph, with a loss whose
        weights do not depend on the whole image) equal bands of at most about :data:`CPU_BAND_PIXELS` pixels, so
        that every per-pixel temporary is a cache-sized block that the allocator reuses instead of fresh pages (a
        whole 480x640 level page-faults tens of megabytes per iteration and can run at less than half the speed);
        one band of every row otherwise."""
        robust = self.options.robust
        banded = self.cpu_tiling and (isinstance(robust, L2) or robust.scale is not None)
        count = -(-self.height * self.width // CPU_BAND_PIXELS) if banded else 1  # bands of equal height
        step = -(-self.height // count)
        return [slice(first, min(first + step, self.height)) for first in range(0, self.height, step)]

    def _band_images(self, matrix: Tensor, index: Tensor | None, rows: slice) -> Tensor:
        """The weighted per-pixel images ``(b, 7, N_rows)`` of the template rows ``rows``: the structure tensor
        (3), ``sum_c g e`` (2), the weight and the cost, each times the pixel weight (and the IRLS weight)."""
        b = matrix.shape[0]
        mapped = project_grid(matrix, self.xs, self.ys[rows])  # (b, h, W, 3)
        w = mapped[..., 2:]
        w = torch.where(w.abs() < 1e-12, 1e-12, w)
        # Points that map to no finite place are sent outside the image, where their border weight is 0.
        grid = torch.nan_to_num_(mapped[..., :2] / w, nan=-4.0, posinf=-4.0, neginf=-4.0)  # (b, h, W, 2)
        points = grid.view(b, -1, 2)
        first, count = rows.start * self.width, points.shape[1]

        state = self.state
        if self.gathered is not None:
            template_rows, gradient_rows = state.channel_rows
            squared, vector_px = self.gathered.reductions(
                grid,
                index if self.reference.shape[0] > 1 else None,
                select_samples(template_rows, index).narrow(1, first, count),
                select_samples(gradient_rows, index).narrow(2, first, count),
            )
        else:
            squared, vector_px = residual_reductions(
                select_samples(self.reference, index),
                select_samples(state.template, index)[:, :, rows],
                select_samples(state.gradient, index)[:, :, :, rows],
                grid,
                self.cpu_tiling,
            )  # (b, n), (b, 2, n)

        mask = self._border_weight(points)
        if state.valid is not None:
            mask = mask * select_samples(state.valid, index).narrow(1, first, count)
        if self.reference_valid is not None:
            # A sample is valid where every reference pixel it interpolates is (the sampled validity is then 1).
            validity = sample(select_samples(self.reference_valid, index), grid).flatten(1)  # (b, n)
            mask = mask * (validity >= 1.0 - 1e-6).to(mask.dtype)

        robust = self.options.robust
        structure = select_samples(state.structure, index).narrow(2, first, count).expand(b, -1, -1)
        ones = self._one.to(mask.dtype).expand(b, 1, count)
        if isinstance(robust, L2):  # rho(s) = s, weight 1: every row is weighted by the mask
            return torch.cat([structure, vector_px, ones, squared.unsqueeze(1)], dim=1).mul_(mask.unsqueeze(1))
        rho, weight = robust(squared, mask)
        images = torch.cat([structure, vector_px, ones, rho.unsqueeze(1)], dim=1)
        images[:, :5].mul_((mask * weight).unsqueeze(1))
        images[:, 5:].mul_(mask.unsqueeze(1))
        return images

    def template_support(self) -> Tensor:
        """``(Bt,)`` (``(B',)`` with a mask per alignment) weighted fraction of template pixels that can take part at
        all: finite in every channel, not masked out and inside the border ramp (0 for an all-NaN template, an
        all-zero mask or a 2x2 level with a one-pixel ramp)."""
        state = self.state
        if state.valid is None:  # every pixel finite: is there a pixel inside the ramp? (no pass over the image)
            inside = self.options.border == 0 or min(self.height, self.width) >= 3
            return state.template.new_full((state.template.shape[0],), 1.0 if inside else 0.0)
        points = grid_points(self.xs, self.ys)[None]
        inside = self._border_weight(points, _border_constants(self.height, self.width, points))
        return (state.valid * inside).mean(dim=1)

    def _border_weight(self, points: Tensor, image: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """Soft validity ``(b, N)`` of samples at normalised ``(b, N, 2)`` points ``(x, y)`` of an image whose
        :func:`_border_constants` are ``image`` (default: the reference's, made once per level): 1 inside, a ramp
        of ``border`` pixels down to 0 at the outermost pixel centres.

        A point's distance to the nearer edge along an axis of ``n`` pixels is ``(n - 1) / 2 - |u| h`` pixels, with
        ``u`` its normalised coordinate and ``h = max(n - 1, 1) / 2`` pixels per normalised unit.
        """
        centre, scale = self._reference_border if image is None else image
        border = self.options.border
        if border == 0:  # inside up to a rounding error of the warp (1e-4 pixels) beyond the outermost centres
            return (points.abs().mul_(scale) <= centre + 1e-4).all(dim=-1).to(points.dtype)
        ramp = torch.addcmul(centre / border, points.abs(), -scale / border).clamp_(0.0, 1.0)
        return ramp[..., 0] * ramp[..., 1]


def _border_constants(height: int, width: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """The ``(2,)`` centre ``(x, y)`` of an ``height x width`` image and its pixels per normalised unit, in ``like``'s
    dtype and device."""
    centre = like.new_tensor([(width - 1) / 2.0, (height - 1) / 2.0])
    return centre, like.new_tensor([max(width - 1, 1) / 2.0, max(height - 1, 1) / 2.0])
