"""Solver internals against independent references: gradients, normal equations, the residual pass."""

from __future__ import annotations

from dataclasses import astuple

import kornia
import pytest
import torch

import kornia_lk.solver.cost as cost_module
import kornia_lk.solver.gathered as gathered_module
import kornia_lk.solver.sampling as sampling_module
from kornia_lk.geometry import map_pixel_grid, pixel_from_normalized, project_grid
from kornia_lk.solver import SolverOptions, Status
from kornia_lk.solver.gradients import image_gradient
from kornia_lk.solver.loop import LevelSolver
from kornia_lk.solver.normal_equations import DenseAssembler, MomentAssembler, make_assembler
from kornia_lk.solver.sampling import residual_reductions
from kornia_lk.warps import Affine, Homography, Rotation, Translation, intrinsics_from_fov


@pytest.mark.parametrize("mode", ["sobel", "diff"])
@pytest.mark.parametrize("size", [(7, 9), (8, 8), (1, 5)])
def test_image_gradient_matches_kornia(mode, size):
    images = torch.rand(2, 3, *size, dtype=torch.float64)
    expected = kornia.filters.spatial_gradient(images, mode=mode).permute(0, 2, 1, 3, 4)
    torch.testing.assert_close(image_gradient(images, mode), expected)


def _grid(height: int, width: int):
    ys = torch.linspace(-1.0, 1.0, height, dtype=torch.float64)
    xs = torch.linspace(-1.0, 1.0, width, dtype=torch.float64)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1), xs, ys


def _frame_warps():
    frame = pixel_from_normalized(11, 13, torch.zeros(1, dtype=torch.float64))
    K = intrinsics_from_fov(60.0, 11, 13, dtype=torch.float64)
    batched = torch.stack([K, K * torch.tensor([1.2, 1.2, 1.0], dtype=torch.float64)[:, None]])
    return {
        "translation": Translation(),
        "affine": Affine(),
        "homography": Homography(),
        "rotation": Rotation(K).in_frame(frame),
        "rotation-batched": Rotation(batched).in_frame(frame),
    }


def test_projected_grid_is_the_matrix_times_every_homogeneous_grid_point():
    """The separable grid projection against the explicit product ``M (x, y, 1)^T`` per point, and the pixel-grid
    mapping built on it."""
    generator = torch.Generator().manual_seed(3)
    matrix = torch.randn(3, 3, 3, generator=generator, dtype=torch.float64)
    xs = torch.randn(7, generator=generator, dtype=torch.float64)
    ys = torch.randn(5, generator=generator, dtype=torch.float64)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    points = torch.stack([grid_x, grid_y, torch.ones_like(grid_x)], dim=-1)  # (H, W, 3)
    expected = torch.einsum("bkj,hwj->bhwk", matrix, points)
    torch.testing.assert_close(project_grid(matrix, xs, ys), expected, rtol=1e-12, atol=1e-12)
    x, y, ahead = map_pixel_grid(matrix, 5, 7, 1e-12)
    pixels = torch.stack(torch.meshgrid(torch.arange(5.0), torch.arange(7.0), indexing="ij")[::-1], -1)
    mapped = torch.einsum("bkj,nj->bnk", matrix, torch.cat([pixels.reshape(-1, 2), torch.ones(35, 1)], 1).double())
    torch.testing.assert_close(ahead, mapped[..., 2] > 1e-12)
    depth = torch.where(ahead, mapped[..., 2], 1.0)
    torch.testing.assert_close(x, mapped[..., 0] / depth, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(y, mapped[..., 1] / depth, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", sorted(_frame_warps()))
def test_moment_assembly_equals_dense(name):
    warp = _frame_warps()[name]
    points, xs, ys = _grid(11, 13)
    assembler = make_assembler(warp, points, xs, ys)
    assert isinstance(assembler, MomentAssembler), "polynomial Jacobians use the moment path"
    dense = DenseAssembler(warp.jacobian(points))
    generator = torch.Generator().manual_seed(0)
    weights = torch.rand(2, 3, points.shape[0], generator=generator, dtype=torch.float64)
    rhs = torch.randn(2, 2, points.shape[0], generator=generator, dtype=torch.float64)
    hessian, vector = assembler(weights, rhs, None)
    hessian_dense, vector_dense = dense(weights, rhs, None)
    torch.testing.assert_close(hessian, hessian_dense, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(vector, vector_dense, rtol=1e-9, atol=1e-9)
    # Dense assembly is itself the explicit sum over pixels of D^T W D and D^T r.
    jacobian = warp.jacobian(points).expand(2, -1, -1, -1)
    w = torch.stack([weights[:, 0], weights[:, 1], weights[:, 1], weights[:, 2]], dim=-1).view(2, -1, 2, 2)
    explicit = torch.einsum("bnkp,bnkl,bnlq->bpq", jacobian, w, jacobian)
    torch.testing.assert_close(hessian_dense, explicit, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(vector_dense, torch.einsum("bnkp,bkn->bp", jacobian, rhs), rtol=1e-9, atol=1e-9)


def test_jacobian_fits_are_reused_for_equal_models_only():
    """Rotations with equal intrinsics share one fit; other intrinsics get their own, still equal to the dense
    assembly; a learnt ``K`` (part of a graph) is fitted every time, and its gradient reaches ``K``."""
    points, xs, ys = _grid(11, 13)
    K = intrinsics_from_fov(60.0, 11, 13, dtype=torch.float64)
    frame = pixel_from_normalized(11, 13, torch.zeros(1, dtype=torch.float64))
    first = make_assembler(Rotation(K.clone()).in_frame(frame), points, xs, ys)
    again = make_assembler(Rotation(K.clone()).in_frame(frame), points, xs, ys)
    assert again.coefficients is first.coefficients
    wider = Rotation(intrinsics_from_fov(75.0, 11, 13, dtype=torch.float64)).in_frame(frame)
    other = make_assembler(wider, points, xs, ys)
    assert other.coefficients is not first.coefficients
    weights = torch.rand(1, 3, points.shape[0], generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    rhs = torch.rand(1, 2, points.shape[0], generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    for assembler, warp in ((other, wider), (first, Rotation(K).in_frame(frame))):
        expected = DenseAssembler(warp.jacobian(points))(weights, rhs, None)
        for got, want in zip(assembler(weights, rhs, None), expected, strict=True):
            torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    learnt = K.clone().requires_grad_(True)
    assert Rotation(learnt).jacobian_key() is None
    tracked = make_assembler(Rotation(learnt).in_frame(frame), points, xs, ys)
    assert tracked.coefficients is not first.coefficients
    tracked(weights, rhs, None)[0].sum().backward()
    assert learnt.grad is not None and bool(learnt.grad.abs().sum() > 0)


@pytest.mark.parametrize("name", ["homography", "rotation-batched"])
def test_sums_give_the_normal_equations_and_plain_sums_of_further_rows(name):
    """One moment product gives ``H``, ``b`` and the sums of the rows after them, for both assemblers."""
    warp = _frame_warps()[name]
    points, xs, ys = _grid(11, 13)
    generator = torch.Generator().manual_seed(1)
    images = torch.rand(2, 7, points.shape[0], generator=generator, dtype=torch.float64)
    for assembler in (make_assembler(warp, points, xs, ys), DenseAssembler(warp.jacobian(points))):
        hessian, vector, sums = assembler.sums(images, None)
        expected_hessian, expected_vector = DenseAssembler(warp.jacobian(points))(images[:, :3], images[:, 3:5], None)
        torch.testing.assert_close(hessian, expected_hessian, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(vector, expected_vector, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(sums, images[:, 5:].sum(-1), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", [0.0, 1.0, 2.5])
@pytest.mark.parametrize("size", [(9, 12), (1, 7), (6, 1)])
def test_border_weight_is_the_ramp_of_the_distance_to_the_nearer_edge(border, size):
    """The soft border weight against the explicit distance of a point to the nearer edge, in pixels."""
    height, width = size
    template = torch.rand(1, 1, 5, 5, dtype=torch.float64)
    reference = torch.rand(1, 1, height, width, dtype=torch.float64)
    solver = LevelSolver(Translation(), template, reference, SolverOptions(border=border))
    points = torch.rand(1, 500, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 2.6 - 1.3
    points[0, :4] = torch.tensor([[1.0, 1.0], [-1.0, 0.0], [0.0, 1.0], [1.0, -1.0]], dtype=torch.float64)
    x = (points[..., 0] + 1.0) * (max(width - 1, 1) / 2.0)
    y = (points[..., 1] + 1.0) * (max(height - 1, 1) / 2.0)
    dist_x, dist_y = torch.minimum(x, (width - 1) - x), torch.minimum(y, (height - 1) - y)
    if border == 0:
        # Inside up to 1e-4 pixels past the outermost centres; a one-pixel axis has its only centre at 0, where the
        # level grid puts it (normalized_grid), and half a pixel per normalised unit.
        inside_x = dist_x >= -1e-4 if width > 1 else points[..., 0].abs() * 0.5 <= 1e-4
        inside_y = dist_y >= -1e-4 if height > 1 else points[..., 1].abs() * 0.5 <= 1e-4
        expected = (inside_x & inside_y).to(points.dtype)
    else:
        expected = (dist_x / border).clamp(0, 1) * (dist_y / border).clamp(0, 1)
    weight = solver.cost._border_weight(points)
    torch.testing.assert_close(weight, expected, rtol=0, atol=1e-12)
    if border == 0 and height > 1 and width > 1:
        assert bool(weight[0, :4].eq(1).all()), "the outermost pixel centres are inside"


def test_non_polynomial_warp_falls_back_to_dense():
    points, xs, ys = _grid(6, 7)
    assert isinstance(make_assembler(_CubicHomography(), points, xs, ys), DenseAssembler)
    with pytest.raises(ValueError, match="width"):  # a band of rows needs the pixels per row
        DenseAssembler(_CubicHomography().jacobian(points)).partial(torch.zeros(1, 7, 7), None, slice(0, 1))


def test_blocked_residual_pass_equals_single_pass(monkeypatch):
    generator = torch.Generator().manual_seed(1)
    template = torch.rand(1, 10, 16, 18, generator=generator)
    reference = template.roll(1, dims=-1)
    params = torch.full((1, 8), 1e-3)
    whole = LevelSolver(Homography(), template, reference, SolverOptions()).evaluate(params)
    monkeypatch.setattr(sampling_module, "CPU_BLOCK_ELEMENTS", 16 * 18 * 3)  # blocks of 3 channels
    blocked = LevelSolver(Homography(), template, reference, SolverOptions()).evaluate(params)
    for a, b in zip(astuple(whole), astuple(blocked), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_evaluate_cost_is_mean_squared_residual_inside():
    generator = torch.Generator().manual_seed(2)
    template = torch.rand(1, 2, 12, 12, generator=generator, dtype=torch.float64)
    reference = template + 0.1
    solver = LevelSolver(Translation(), template, reference, SolverOptions(border=0.0))
    evaluation = solver.evaluate(torch.zeros(1, 2, dtype=torch.float64))
    assert evaluation.overlap.item() == pytest.approx(1.0)
    assert evaluation.cost.item() == pytest.approx(2 * 0.1**2)


@pytest.mark.parametrize("channels", [1, 5])
def test_one_reference_for_many_starts_equals_expanded_batch(channels, monkeypatch):
    """A reference of batch 1 with several starting warps gives what the reference copied per start gives."""
    generator = torch.Generator().manual_seed(2)
    template = torch.rand(1, channels, 16, 18, generator=generator)
    reference = template.roll(1, dims=-1)
    params = torch.randn(4, 8, generator=generator) * 1e-2
    options = SolverOptions()
    copied = LevelSolver(Homography(), template, reference.expand(4, -1, -1, -1).contiguous(), options)
    shared = LevelSolver(Homography(), template, reference, options)
    for a, b in zip(astuple(copied.evaluate(params)), astuple(shared.evaluate(params)), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    monkeypatch.setattr(sampling_module, "CPU_BLOCK_ELEMENTS", 16 * 18 * 2)  # chunks of samples, channel blocks
    tiled = LevelSolver(Homography(), template, reference, options)
    for a, b in zip(astuple(copied.evaluate(params)), astuple(tiled.evaluate(params)), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    index = torch.tensor([3, 1])
    for a, b in zip(
        astuple(copied.evaluate(params[index], index)), astuple(shared.evaluate(params[index], index)), strict=True
    ):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("channels", [2, 40])
@pytest.mark.parametrize("reference_batch", [1, 5])
def test_evaluation_in_groups_of_samples_equals_one_pass(channels, reference_batch, monkeypatch):
    """A batch evaluated a few samples at a time (the CPU's grouping of large levels) gives what one pass over the
    whole batch gives: for a shared reference and one per sample, all samples or a subset ``index``, with
    per-sample intrinsics (a rotation with one ``K`` per sample) and with a mask."""
    generator = torch.Generator().manual_seed(4)
    template = torch.rand(1, channels, 14, 16, generator=generator, dtype=torch.float64)
    reference = template.roll(1, dims=-1) + 0.05 * torch.rand(reference_batch, channels, 14, 16, generator=generator)
    K = intrinsics_from_fov(60.0, 14, 16, dtype=torch.float64)
    frame = pixel_from_normalized(14, 16, torch.zeros(1, dtype=torch.float64))
    scales = [torch.tensor([1.0 + 0.1 * i, 1.0 + 0.1 * i, 1.0], dtype=torch.float64)[:, None] for i in range(5)]
    batched = Rotation(torch.stack([K * scale for scale in scales])).in_frame(frame)
    weight = torch.rand(1, 1, 14, 16, generator=generator, dtype=torch.float64)
    cases = [(Homography(), torch.randn(5, 8, generator=generator, dtype=torch.float64) * 1e-2), (batched, None)]
    for warp, params in cases:
        params = torch.randn(5, 3, generator=generator, dtype=torch.float64) * 1e-2 if params is None else params
        solver = LevelSolver(warp, template, reference, SolverOptions(), weight=weight)
        assert solver.cost.cpu_tiling
        for rows in (None, torch.tensor([4, 0, 2])):
            sub = params if rows is None else params[rows]
            expected = solver.evaluate(sub, rows)
            monkeypatch.setattr(cost_module, "CPU_EVALUATION_ELEMENTS", 14 * 16 * 2)  # groups of two samples
            grouped = solver.evaluate(sub, rows)
            monkeypatch.undo()
            for a, b in zip(astuple(expected), astuple(grouped), strict=True):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


class _CubicHomography(Homography):
    """A homography whose Jacobian is not polynomial of degree 2 (the dense assembler's case)."""

    def jacobian(self, points):
        jac = super().jacobian(points).clone()
        jac[..., 0, 0] = points[:, 0] ** 3
        return jac


@pytest.mark.parametrize("channels", [1, 40])
@pytest.mark.parametrize("robust", [None, "huber fixed", "huber automatic"])
def test_evaluation_in_bands_of_rows_equals_one_pass(channels, robust, monkeypatch):
    """A level evaluated in bands of template rows (the CPU's banding of large levels) gives what one pass over
    every row gives: moment and dense assemblers, a mask, NaN reference pixels, a subset of samples, and robust
    losses with a fixed scale; a loss with an automatic scale (a median over the whole image) is one band."""
    from kornia_lk.robust import Huber

    generator = torch.Generator().manual_seed(6)
    template = torch.rand(1, channels, 13, 9, generator=generator, dtype=torch.float64)
    reference = template.roll(1, dims=-2) + 0.05 * torch.rand(1, channels, 13, 9, generator=generator)
    reference[:, :, 0, :2] = float("nan")
    weight = torch.rand(1, 1, 13, 9, generator=generator, dtype=torch.float64)
    options = SolverOptions()
    if robust is not None:
        options = SolverOptions(robust=Huber(0.2 if robust == "huber fixed" else None))
    params = torch.randn(4, 8, generator=generator, dtype=torch.float64) * 2e-2
    for warp in (Homography(), _CubicHomography()):
        solver = LevelSolver(warp, template, reference, options, weight=weight)
        for rows in (None, torch.tensor([3, 1])):
            sub = params if rows is None else params[rows]
            expected = solver.evaluate(sub, rows)
            assert len(solver.cost._bands()) == 1
            monkeypatch.setattr(cost_module, "CPU_BAND_PIXELS", 3 * 9)  # bands of 3 rows (13 = 3 + 3 + 3 + 3 + 1)
            bands = solver.cost._bands()
            banded = solver.evaluate(sub, rows)
            monkeypatch.undo()
            assert len(bands) == (1 if robust == "huber automatic" else 5)
            assert [(band.start, band.stop) for band in bands][-1][1] == 13
            for a, b in zip(astuple(expected), astuple(banded), strict=True):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_stall_rule_stops_samples_that_no_longer_move():
    """With ``tol=0`` a sample runs until its step is exactly zero; the stall rule stops it as soon as it moves
    less than ``stall_tol`` pixels over a window, at the same warp."""
    generator = torch.Generator().manual_seed(3)
    template = kornia.filters.gaussian_blur2d(
        torch.rand(1, 2, 24, 24, generator=generator, dtype=torch.float64), (5, 5), (1.5, 1.5)
    )
    reference = template.roll(1, dims=-1)  # one pixel to the right
    start = torch.tensor([[0.1, -0.1]], dtype=torch.float64)
    plain = LevelSolver(Translation(), template, reference, SolverOptions(tol=0.0)).run(start, 60)
    assert plain.status.tolist() == [int(Status.CONVERGED)] and plain.iterations.item() > 6
    options = SolverOptions(tol=0.0, stall_window=3, stall_tol=0.2)
    outcome = LevelSolver(Translation(), template, reference, options).run(start, 60)
    assert outcome.status.tolist() == [int(Status.STALLED)]
    assert outcome.iterations.item() % 3 == 0 and outcome.iterations.item() < plain.iterations.item()
    torch.testing.assert_close(outcome.params, plain.params, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="stall_window"):
        SolverOptions(stall_window=0)
    with pytest.raises(ValueError, match="stall_tol"):
        SolverOptions(stall_tol=-1.0)


@pytest.mark.parametrize("samples,reference_batch", [(1, 1), (3, 1), (3, 3)])
def test_generic_and_cpu_tiled_residual_passes_agree(samples, reference_batch, monkeypatch):
    """The generic (accelerator) residual pass and the CPU-tiled one give the same reductions on the same inputs,
    so code run on a GPU is code the CPU tests ran."""
    generator = torch.Generator().manual_seed(5)
    reference = torch.rand(reference_batch, 7, 15, 17, generator=generator, dtype=torch.float64)
    template = torch.rand(1, 7, 12, 14, generator=generator, dtype=torch.float64)
    gradient = torch.randn(1, 2, 7, 12, 14, generator=generator, dtype=torch.float64)
    grid = torch.rand(samples, 12, 14, 2, generator=generator, dtype=torch.float64) * 2.2 - 1.1
    generic = residual_reductions(reference, template, gradient, grid, cpu_tiling=False)
    monkeypatch.setattr(sampling_module, "CPU_BLOCK_ELEMENTS", 12 * 14 * 2)  # chunks of samples, channel blocks
    tiled = residual_reductions(reference, template, gradient, grid, cpu_tiling=True)
    for a, b in zip(generic, tiled, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    residual = (
        torch.nn.functional.grid_sample(
            reference.expand(samples, -1, -1, -1), grid, align_corners=True, padding_mode="zeros"
        )
        - template
    )
    torch.testing.assert_close(generic[0], (residual**2).sum(1).flatten(1))
    torch.testing.assert_close(generic[1], (gradient * residual[:, None]).sum(2).flatten(2))


@pytest.mark.parametrize("samples,reference_batch,rows", [(1, 1, None), (4, 1, None), (3, 3, None), (2, 5, [4, 1])])
@pytest.mark.parametrize("block", [1 << 17, 300])
def test_gathered_rows_equal_sampled_planes(samples, reference_batch, rows, block, monkeypatch):
    """The CPU's gathered pass (channels-last rows, two pair gathers per point) gives the reductions of
    ``grid_sample``'s planes, for points inside, on the outermost pixel centres and outside, for one shared
    reference or one per sample (``rows``: the samples left after a compaction), in blocks of samples or points."""
    monkeypatch.setattr(gathered_module, "GATHER_BLOCK_ELEMENTS", block)
    generator = torch.Generator().manual_seed(8)
    channels = 36
    reference = torch.rand(reference_batch, channels, 15, 17, generator=generator, dtype=torch.float64)
    template = torch.rand(samples, channels, 12, 14, generator=generator, dtype=torch.float64)
    gradient = torch.randn(samples, 2, channels, 12, 14, generator=generator, dtype=torch.float64)
    grid = torch.rand(samples, 12, 14, 2, generator=generator, dtype=torch.float64) * 2.4 - 1.2
    grid[:, 0, :4] = torch.tensor([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], dtype=torch.float64)
    index = None if rows is None else torch.tensor(rows)
    sampled = reference if index is None else reference[index]
    expected = residual_reductions(sampled, template, gradient, grid, cpu_tiling=False)
    gathered = gathered_module.GatheredReference(reference)
    template_rows = gathered_module.channels_last_rows(template)
    gradient_rows = gradient.flatten(3).transpose(2, 3).contiguous()
    found = gathered.reductions(grid, index, template_rows, gradient_rows)
    for a, b in zip(expected, found, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_gathered_pass_gradients_to_the_points_equal_grid_samples():
    """A graph through the warped points (the parameters of a coarser level, in training) goes through the gathered
    pass: its gradients with respect to the points are ``grid_sample``'s (away from pixel edges, where the bilinear
    map has kinks)."""
    generator = torch.Generator().manual_seed(9)
    channels = 33
    reference = torch.rand(1, channels, 11, 13, generator=generator, dtype=torch.float64)
    template = torch.rand(2, channels, 6, 7, generator=generator, dtype=torch.float64)
    gradient = torch.randn(2, 2, channels, 6, 7, generator=generator, dtype=torch.float64)
    points = torch.rand(2, 6, 7, 2, generator=generator, dtype=torch.float64) * 2.2 - 1.1
    weights = torch.rand(3, 2, 42, generator=generator, dtype=torch.float64)
    gathered = gathered_module.GatheredReference(reference)
    rows = gathered_module.channels_last_rows(template), gradient.flatten(3).transpose(2, 3).contiguous()
    grads = []
    for reduce in (
        lambda grid: residual_reductions(reference, template, gradient, grid, cpu_tiling=False),
        lambda grid: gathered.reductions(grid, None, *rows),
    ):
        grid = points.clone().requires_grad_()
        squared, vector = reduce(grid)
        loss = (weights[0] * squared).sum() + (weights[1:].transpose(0, 1) * vector).sum()
        grads.append(torch.autograd.grad(loss, grid)[0])
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-10, atol=1e-10)


def test_a_tracked_pass_samples_whole_volumes_with_the_same_gradients(monkeypatch):
    """With a graph, tiles would each cost a full-size zero gradient in the backward pass: the tracked pass samples
    whole volumes, and its gradients equal those of the tiled computation."""
    monkeypatch.setattr(sampling_module, "CPU_BLOCK_ELEMENTS", 16 * 18 * 3)  # blocks of 3 channels
    generator = torch.Generator().manual_seed(4)
    template = torch.rand(2, 10, 16, 18, generator=generator, dtype=torch.float64)
    params = torch.full((2, 8), 1e-3, dtype=torch.float64)
    gradients = []
    for tiling in (None, True):
        reference = template.roll(1, dims=-1).requires_grad_()
        solver = LevelSolver(Homography(), template, reference, SolverOptions())
        assert not solver.cost.cpu_tiling  # a tracked reference: whole volumes
        if tiling:
            solver.cost.cpu_tiling = True
        solver.evaluate(params).cost.sum().backward()
        gradients.append(reference.grad)
    torch.testing.assert_close(gradients[0], gradients[1])
    with torch.no_grad():
        assert LevelSolver(Homography(), template, template, SolverOptions()).cost.cpu_tiling


def test_sobel_support_is_the_3x3_erosion_inside_the_image():
    """The gradient's 3x3 support equals max-pooling's erosion (the outside ignored) on random 0/1 and fractional
    weights, for any leading dimensions."""
    from kornia_lk.solver.gradients import sobel_support

    generator = torch.Generator().manual_seed(2)
    for valid in (
        (torch.rand(2, 3, 7, 9, generator=generator) > 0.3).float(),
        torch.rand(1, 1, 5, 4, generator=generator),
    ):
        expected = -torch.nn.functional.max_pool2d(-valid, 3, stride=1, padding=1)
        assert torch.equal(sobel_support(valid), expected)
