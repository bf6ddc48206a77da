"""Tests of the evaluation tools: cost landscapes, convergence basins and their plots."""

from __future__ import annotations

import matplotlib
import pytest
import torch
from helpers import BUNDLED, render

from kornia_lk.evaluation import (
    ConvergenceBasin,
    CostLandscape,
    convergence_basin,
    cost_landscape,
    grid_values,
    parameter_grid,
    plot_basin,
    plot_landscape,
)
from kornia_lk.evaluation.study_report import mean_areas, plot_basin_study, study_markdown
from kornia_lk.geometry import pixel_from_normalized
from kornia_lk.io import load_image
from kornia_lk.pyramids import ImagePyramid
from kornia_lk.solver import LevelSolver, SolverOptions
from kornia_lk.warps import Homography, Rotation

matplotlib.use("Agg")

SIZE = 64
FOCAL = 80.0


def intrinsics(size: int) -> torch.Tensor:
    centre = (size - 1) / 2.0
    return torch.tensor([[FOCAL, 0.0, centre], [0.0, FOCAL, centre], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def crop() -> torch.Tensor:
    image = load_image(BUNDLED / "graf1.jpg")
    top, left = image.shape[-2] // 2 - 48, image.shape[-1] // 2 - 48
    return image[..., top : top + 96, left : left + 96].contiguous()


@pytest.fixture(scope="module")
def pyramid() -> ImagePyramid:
    return ImagePyramid(3, min_size=8)


@pytest.fixture(scope="module")
def identical(crop, pyramid):
    levels = pyramid(crop[..., 16:80, 16:80])
    return levels, Rotation(intrinsics(SIZE))


@pytest.fixture(scope="module")
def rendered(crop, pyramid):
    """A reference rendered from the 96x96 crop under a known rotation, both cropped to the central 64x64."""
    truth = torch.tensor([[0.015, -0.02, 0.0]])
    big = Rotation(intrinsics(96))
    reference = render(crop, big.matrix(truth))
    template_levels = pyramid(crop[..., 16:80, 16:80])
    reference_levels = pyramid(reference[..., 16:80, 16:80].contiguous())
    return template_levels, reference_levels, Rotation(intrinsics(SIZE)), truth


class TestGrid:
    def test_values_and_grid(self):
        a, b = grid_values(range=(0.1, 0.2), n=(3, 5))
        assert a.tolist() == pytest.approx([-0.1, 0.0, 0.1]) and b.shape == (5,)
        params = parameter_grid(torch.tensor([1.0, 2.0, 3.0]), (1, 0), (a, b))
        assert params.shape == (15, 3)
        assert params[1 * 5 + 4].tolist() == pytest.approx([1.2, 2.0, 3.0])

    def test_exceptions(self, identical):
        levels, warp = identical
        with pytest.raises(ValueError, match="axes"):
            cost_landscape(levels, levels, warp, axes=(0, 0), n=3)
        with pytest.raises(ValueError, match="axes"):
            convergence_basin(levels, levels, warp, torch.zeros(3), axes=(0, 3), n=3)
        with pytest.raises(ValueError, match="truth"):
            convergence_basin(levels, levels, warp, torch.zeros(8), n=3)
        with pytest.raises(ValueError, match="values"):
            cost_landscape(levels, levels, warp, values=torch.zeros(2, 2))
        with pytest.raises(ValueError, match="same"):
            cost_landscape(levels, levels[:2], warp, n=3)


class TestCostLandscape:
    def test_minimum_at_identity(self, identical):
        levels, warp = identical
        land = cost_landscape(levels, levels, warp, range=0.05, n=(7, 5))
        assert isinstance(land, CostLandscape)
        assert land.costs.shape == (3, 7, 5) and land.overlap.shape == (3, 7, 5)
        assert land.minimum.tolist() == [[3, 2]] * 3
        assert land.names == ["level1", "level2", "level3"] and land.strides[2] == (4.0, 4.0)
        assert land.labels == ("pan (rad)", "tilt (rad)")
        assert torch.isfinite(land.costs).all()

    def test_matches_direct_evaluation(self, identical, rendered):
        template_levels, reference_levels, warp, _ = rendered
        center = torch.tensor([0.01, 0.0, 0.0])
        values = (torch.tensor([-0.03, 0.0, 0.02]), torch.tensor([-0.01, 0.025]))
        land = cost_landscape(template_levels, reference_levels, warp, values=values, center=center, chunk_size=4)
        for level in (0, 2):
            tpl, ref = template_levels[level].features, reference_levels[level].features
            frame = template_levels[level].input_from_level() @ pixel_from_normalized(tpl.shape[-2], tpl.shape[-1], tpl)
            solver = LevelSolver(warp.in_frame(frame), tpl, ref, SolverOptions())
            for i, j in ((0, 1), (2, 0)):
                params = center.clone()
                params[1] += values[0][i]
                params[0] += values[1][j]
                cost, _, _, overlap = solver.evaluate(warp.params_to_frame(params[None], frame), None)
                assert land.costs[level, i, j] == pytest.approx(float(cost[0]), rel=1e-5)
                assert land.overlap[level, i, j] == pytest.approx(float(overlap[0]), rel=1e-5)


class TestConvergenceBasin:
    def test_identical_pair_full_basin(self, identical):
        levels, warp = identical
        basin = convergence_basin(levels, levels, warp, torch.zeros(3), range=0.03, n=5, iterations=50, threshold=0.005)
        assert isinstance(basin, ConvergenceBasin)
        assert basin.success.shape == (3, 5, 5) and basin.final_error.shape == (3, 5, 5)
        assert basin.whole_success.shape == (5, 5)
        assert basin.success.all() and basin.whole_success.all()
        assert basin.area.tolist() == [1.0, 1.0, 1.0] and float(basin.whole_area) == 1.0
        assert basin.area_units == pytest.approx(torch.full((3,), 0.06 * 0.06), rel=1e-5)
        assert (basin.iterations <= 50).all() and (basin.iterations[:, 2, 2] <= 2).all()

    def test_rendered_rotation(self, rendered):
        template_levels, reference_levels, warp, truth = rendered
        calls = []
        basin = convergence_basin(
            template_levels,
            reference_levels,
            warp,
            truth,
            range=0.04,
            n=5,
            iterations=50,
            threshold=0.005,
            levels=[0, 2],
            progress=lambda done, total, name: calls.append((done, total, name)),
        )
        assert calls == [(1, 3, "level1"), (2, 3, "level3"), (3, 3, "whole")]
        assert basin.levels == [0, 2]
        # The start at the ground truth (grid centre) stays there, on each level and coarse-to-fine.
        assert basin.success[0, 2, 2] and basin.success[2, 2, 2] and basin.whole_success[2, 2]
        assert basin.whole_area > 0.5
        # Level 2 did not run on its own.
        assert not basin.success[1].any() and torch.isnan(basin.final_error[1]).all()

    def test_matrix_warp_corner_error(self, identical):
        levels, _ = identical
        basin = convergence_basin(
            levels,
            levels,
            Homography(),
            torch.zeros(8),
            axes=(2, 5),
            range=1.5,
            n=3,
            iterations=50,
            threshold=0.1,
            levels=[],
            chunk_size=4,
        )
        assert basin.success.shape == (3, 3, 3) and not basin.success.any()
        assert basin.whole_success.all() and (basin.whole_error < 0.1).all()
        assert basin.labels == ("p[2]", "p[5]")

    def test_interrupt_propagates(self, identical):
        levels, warp = identical

        def stop(done: int, total: int, name: str) -> None:
            raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            convergence_basin(levels, levels, warp, torch.zeros(3), n=3, range=0.01, iterations=5, progress=stop)


class TestPlots:
    def test_plots(self, identical):
        levels, warp = identical
        land = cost_landscape(levels, levels, warp, range=0.05, n=5)
        ax = plot_landscape(land, level=1)
        assert ax.figure is not None
        ax3d = plot_landscape(land, level=2, kind="surface")
        assert hasattr(ax3d, "plot_surface")
        with pytest.raises(ValueError, match="kind"):
            plot_landscape(land, kind="contour")
        basin = convergence_basin(levels, levels, warp, torch.zeros(3), range=0.02, n=3, iterations=10)
        fig = plot_basin(basin)
        assert len([a for a in fig.axes if a.get_visible()]) == 4
        import matplotlib.pyplot as plt

        plt.close("all")


def _record(areas, whole, strides):
    levels = [
        {"level": i + 1, "name": f"l{i + 1}", "stride": [s, s], "area": a, "success": [[a > 0.5]]}
        for i, (a, s) in enumerate(zip(areas, strides, strict=True))
    ]
    return {"levels": levels, "whole": {"area": whole, "success": [[whole > 0.5]]}}


@pytest.fixture
def study_document():
    pairs = {}
    for t in ("a", "b"):
        for r in ("a", "b"):
            same = t == r
            pairs[f"{t}->{r}"] = {
                "rgb": _record([1.0, 1.0] if same else [0.0, 0.5], 1.0 if same else 0.25, [1, 2]),
                "vgg16": _record([1.0, 1.0, 1.0] if same else [0.2, 0.4, 1.0], 1.0, [1, 1, 2]),
            }
    return {"settings": {"size": 64}, "pairs": pairs}


class TestStudyReport:
    def test_mean_areas(self, study_document):
        rows = {(r["method"], r["level"]): r for r in mean_areas(study_document)}
        assert rows[("rgb", 2)]["mean"] == pytest.approx(0.5) and rows[("rgb", 2)]["pairs"] == 2
        assert rows[("rgb", 0)]["name"] == "whole" and rows[("rgb", 0)]["mean"] == pytest.approx(0.25)
        assert rows[("vgg16", 2)]["group"] == 0 and rows[("vgg16", 3)]["group"] == 1
        same = {(r["method"], r["level"]): r for r in mean_areas(study_document, same_frame=True)}
        assert all(row["mean"] == 1.0 for row in same.values())

    def test_markdown_and_figure(self, study_document, tmp_path):
        table = study_markdown({"scene": study_document, "again": study_document})
        assert "| rgb | l2 | 2 | 0.50 | 0.50 | 0.50 |" in table
        assert "| vgg16 | whole | - | 1.00 | 1.00 | 1.00 |" in table
        figure = plot_basin_study(study_document, tmp_path / "study.png", title="t")
        assert (tmp_path / "study.png").stat().st_size > 0
        assert len([axis for axis in figure.axes if axis.get_visible()]) == 4
        # One bar per level and method plus one per method for the whole schedule, in every pair.
        assert len(figure.axes[0].patches) == 2 + 3 + 2
        with pytest.raises(ValueError, match="no pairs"):
            plot_basin_study({"pairs": {}})
