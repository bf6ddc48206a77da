"""Tests of the evaluation tools: cost landscapes, convergence basins, basin studies, their tables and plots."""

from __future__ import annotations

import json

import matplotlib
import pytest
import torch
import torch.nn.functional as F
from helpers import BUNDLED, render

from kornia_lk.evaluation import (
    ConvergenceBasin,
    CostLandscape,
    basin_study,
    convergence_basin,
    cost_landscape,
    grid_values,
    mean_areas,
    parameter_grid,
    plot_basin,
    plot_basin_study,
    plot_landscape,
    study_markdown,
)
from kornia_lk.io import load_image
from kornia_lk.pyramids import ImagePyramid, PyramidLevel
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


def l2_cost(template: PyramidLevel, reference: PyramidLevel, matrix: torch.Tensor, border: float = 1.0):
    """The L2 cost of a warp written out, in float64: the reference features bilinearly sampled (``grid_sample``,
    zeros outside) at ``H x`` for every template pixel ``x`` of the level, the squared residual summed over channels,
    averaged with the weight of the reference's soft border (a ramp of ``border`` level pixels to 0 at the outermost
    pixel centres). ``matrix`` maps input pixels of the template to input pixels of the reference. Returns the cost
    and the overlap (the weights' sum over the number of template pixels)."""
    tpl, ref = template.features.double(), reference.features.double()
    level_to_input = template.input_from_level().double()
    homography = torch.linalg.inv(level_to_input) @ matrix.double() @ level_to_input  # level pixels -> level pixels
    height, width = tpl.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    points = torch.stack([xs.flatten(), ys.flatten(), torch.ones(height * width, dtype=torch.long)]).double()
    mapped = homography @ points
    x, y = mapped[0] / mapped[2], mapped[1] / mapped[2]
    grid = torch.stack([2 * x / (width - 1) - 1, 2 * y / (height - 1) - 1], dim=-1).view(1, height, width, 2)
    sampled = F.grid_sample(ref, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    squared = ((sampled - tpl) ** 2).sum(dim=1).flatten()
    ramp_x = (torch.minimum(x, (width - 1) - x) / border).clamp(0, 1)
    ramp_y = (torch.minimum(y, (height - 1) - y) / border).clamp(0, 1)
    weight = ramp_x * ramp_y
    return float((weight * squared).sum() / weight.sum()), float(weight.sum() / (height * width))


class TestGrid:
    def test_values_and_grid(self):
        a, b = grid_values(extent=(0.1, 0.2), n=(3, 5))
        assert a.tolist() == pytest.approx([-0.1, 0.0, 0.1]) and b.shape == (5,)
        params = parameter_grid(torch.tensor([1.0, 2.0, 3.0]), (1, 0), (a, b))
        assert params.shape == (15, 3)
        assert params[1 * 5 + 4].tolist() == pytest.approx([1.2, 2.0, 3.0])
        with pytest.raises(ValueError, match="extent"):
            grid_values(extent=-1.0)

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
        land = cost_landscape(levels, levels, warp, extent=0.05, n=(7, 5))
        assert isinstance(land, CostLandscape)
        assert land.costs.shape == (3, 7, 5) and land.overlap.shape == (3, 7, 5)
        assert land.minimum.tolist() == [[3, 2]] * 3
        assert land.names == ["level0", "level1", "level2"] and land.strides[2] == (4.0, 4.0)
        assert land.labels == ("pan (rad)", "tilt (rad)")
        assert torch.isfinite(land.costs).all()

    def test_matches_explicit_l2_cost(self, rendered):
        template_levels, reference_levels, warp, _ = rendered
        center = torch.tensor([0.01, 0.0, 0.0])
        values = (torch.tensor([-0.03, 0.0, 0.02]), torch.tensor([-0.01, 0.025]))
        land = cost_landscape(template_levels, reference_levels, warp, values=values, center=center, chunk_size=4)
        for level in range(3):
            for i in range(3):
                for j in range(2):
                    params = center.clone()
                    params[1] += values[0][i]
                    params[0] += values[1][j]
                    matrix = warp.matrix(params[None].double())[0]
                    cost, overlap = l2_cost(template_levels[level], reference_levels[level], matrix)
                    assert land.costs[level, i, j] == pytest.approx(cost, rel=1e-4)
                    assert land.overlap[level, i, j] == pytest.approx(overlap, rel=1e-5)

    def test_chunks_and_homography(self, rendered):
        template_levels, reference_levels, _, _ = rendered
        values = (torch.tensor([-2.0, 0.5]), torch.tensor([-1.0, 0.0, 3.0]))
        whole = cost_landscape(template_levels, reference_levels, Homography(), axes=(2, 5), values=values)
        chunked = cost_landscape(
            template_levels, reference_levels, Homography(), axes=(2, 5), values=values, chunk_size=1
        )
        # Chunks change the batch of the products, and with it their rounding (by a few float32 ulps).
        torch.testing.assert_close(chunked.costs, whole.costs, rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(chunked.overlap, whole.overlap, rtol=1e-6, atol=1e-7)
        matrix = torch.eye(3, dtype=torch.float64)
        matrix[0, 2], matrix[1, 2] = 0.5, 3.0
        cost, overlap = l2_cost(template_levels[1], reference_levels[1], matrix)
        assert whole.costs[1, 1, 2] == pytest.approx(cost, rel=1e-4)
        assert whole.overlap[1, 1, 2] == pytest.approx(overlap, rel=1e-5)


class TestConvergenceBasin:
    def test_identical_pair_full_basin(self, identical):
        levels, warp = identical
        basin = convergence_basin(
            levels, levels, warp, torch.zeros(3), extent=0.03, n=5, iterations=50, threshold=0.005
        )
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
            extent=0.04,
            n=5,
            iterations=50,
            threshold=0.005,
            levels=[0, 2],
            progress=lambda done, total, name: calls.append((done, total, name)),
        )
        assert calls == [(1, 3, "level0"), (2, 3, "level2"), (3, 3, "whole")]
        assert basin.levels == [0, 2]
        # The start at the ground truth (grid centre) stays there, on each level and coarse-to-fine.
        assert basin.success[0, 2, 2] and basin.success[2, 2, 2] and basin.whole_success[2, 2]
        assert basin.whole_area > 0.5
        # Level 1 did not run on its own.
        assert not basin.success[1].any() and torch.isnan(basin.final_error[1]).all()

    def test_matrix_warp_corner_error(self, identical):
        levels, _ = identical
        basin = convergence_basin(
            levels,
            levels,
            Homography(),
            torch.zeros(8),
            axes=(2, 5),
            extent=1.5,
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
            convergence_basin(levels, levels, warp, torch.zeros(3), n=3, extent=0.01, iterations=5, progress=stop)


class TestPlots:
    def test_plots(self, identical):
        levels, warp = identical
        land = cost_landscape(levels, levels, warp, extent=0.05, n=5)
        ax = plot_landscape(land, level=1)
        assert ax.figure is not None
        ax3d = plot_landscape(land, level=2, kind="surface")
        assert hasattr(ax3d, "plot_surface")
        with pytest.raises(ValueError, match="kind"):
            plot_landscape(land, kind="contour")
        basin = convergence_basin(levels, levels, warp, torch.zeros(3), extent=0.02, n=3, iterations=10)
        fig = plot_basin(basin)
        assert len([a for a in fig.axes if a.get_visible()]) == 4
        import matplotlib.pyplot as plt

        plt.close("all")


def _record(areas, whole, strides):
    levels = [
        {"name": f"l{i}", "stride": [s, s], "area": a, "success": [[a > 0.5]]}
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
        rows = mean_areas(study_document)
        assert [(r["method"], r["name"], r["level"]) for r in rows] == [
            ("rgb", "l0", 0),
            ("rgb", "l1", 1),
            ("rgb", "whole", None),
            ("vgg16", "l0", 0),
            ("vgg16", "l1", 1),
            ("vgg16", "l2", 2),
            ("vgg16", "whole", None),
        ]
        rows = {(r["method"], r["name"]): r for r in rows}
        assert rows[("rgb", "l1")]["mean"] == pytest.approx(0.5) and rows[("rgb", "l1")]["pairs"] == 2
        assert rows[("rgb", "whole")]["mean"] == pytest.approx(0.25) and rows[("rgb", "whole")]["group"] is None
        assert rows[("vgg16", "l1")]["group"] == 0 and rows[("vgg16", "l2")]["group"] == 1
        same = mean_areas(study_document, same_frame=True)
        assert all(row["mean"] == 1.0 for row in same)

    def test_markdown_and_figure(self, study_document, tmp_path):
        table = study_markdown({"scene": study_document, "again": study_document})
        assert "| rgb | l1 | 2 | 0.50 | 0.50 | 0.50 |" in table
        assert "| vgg16 | whole | - | 1.00 | 1.00 | 1.00 |" in table
        # Levels are matched by index: a study whose levels are named otherwise (ECC's HxW names) shares the rows.
        renamed = json.loads(json.dumps(study_document).replace('"l1"', '"other"'))
        table = study_markdown({"scene": study_document, "renamed": renamed})
        assert "| rgb | l1 | 2 | 0.50 | 0.50 | 0.50 |" in table and "other" not in table
        figure = plot_basin_study(study_document, tmp_path / "study.png", title="t")
        assert (tmp_path / "study.png").stat().st_size > 0
        assert len([axis for axis in figure.axes if axis.get_visible()]) == 4
        # One bar per level and method plus one per method for the whole schedule, in every pair.
        assert len(figure.axes[0].patches) == 2 + 3 + 2
        with pytest.raises(ValueError, match="no pairs"):
            plot_basin_study({"pairs": {}})


class TestBasinStudy:
    def test_document(self, crop, tmp_path):
        frames = {"a": crop[..., :32, :48].contiguous(), "b": crop[..., 4:36, 2:50].contiguous()}
        warp = Rotation.from_fov(60.0, 32, 48)
        labels = []
        document = basin_study(
            frames,
            {"rgb": ImagePyramid(2, min_size=8)},
            warp,
            torch.zeros(3),
            tmp_path,
            progress=labels.append,
            pairs=[("a", "a"), ("a", "b")],
            settings={"fov": 60.0, "note": ("kept", "as text")},
            extent=0.01,
            n=3,
            iterations=5,
        )
        assert labels == ["a->a rgb", "a->b rgb"]
        assert json.loads((tmp_path / "basins.json").read_text()) == document
        settings = document["settings"]
        assert settings["size"] == [32, 48] and settings["warp"] == "rotation" and settings["extent"] == 0.01
        assert settings["note"] == "('kept', 'as text')"
        record = document["pairs"]["a->a"]["rgb"]
        assert [entry["name"] for entry in record["levels"]] == ["level0", "level1"]
        assert set(record["levels"][0]) == {"name", "stride", "area", "success", "mean_iterations"}
        assert record["whole"]["area"] == 1.0 and len(record["whole"]["success"]) == 3
        assert set(document["timing"]["rgb"]) >= {"features_s", "basins_s", "frames"}
        figure = plot_basin_study(document, tmp_path / "study.png")
        assert [label.get_text() for label in figure.axes[0].get_xticklabels()] == ["48", "24", "c2f"]
        import matplotlib.pyplot as plt

        plt.close(figure)

    def test_exceptions(self, crop, tmp_path):
        frames = {"a": crop[..., :32, :32], "b": crop[..., :32, :40]}
        with pytest.raises(ValueError, match="one size"):
            basin_study(frames, {}, Rotation.from_fov(60.0, 32, 32), torch.zeros(3), tmp_path)
        with pytest.raises(ValueError, match="unknown"):
            basin_study(frames, {}, Rotation.from_fov(60.0, 32, 32), torch.zeros(3), tmp_path, pairs=[("a", "c")])


class TestBadSettings:
    """Non-finite grids, truths and thresholds, float counts: refused with the argument named, before any work."""

    @pytest.mark.parametrize(
        ("options", "error", "words"),
        [
            ({"extent": float("nan")}, ValueError, "extent"),
            ({"extent": float("inf")}, ValueError, "extent"),
            ({"extent": (0.1, float("nan"))}, ValueError, "extent"),
            ({"extent": -0.1}, ValueError, "extent"),
            ({"extent": "0.1"}, TypeError, "extent"),
            ({"n": 2.5}, TypeError, "n must"),
            ({"n": 0}, ValueError, "n must"),
            ({"n": True}, TypeError, "n must"),
            ({"values": torch.tensor([0.0, float("nan")])}, ValueError, "values"),
            ({"values": torch.tensor([0.0, float("inf")])}, ValueError, "values"),
            ({"axes": (1.5, 0)}, ValueError, "axes"),
            ({"chunk_size": 0}, ValueError, "chunk_size"),
            ({"center": torch.tensor([0.0, float("nan"), 0.0])}, ValueError, "center"),
            ({"options": {"tol": 0.1}}, TypeError, "options"),
        ],
    )
    def test_cost_landscape(self, identical, options, error, words):
        levels, warp = identical
        with pytest.raises(error, match=words):
            cost_landscape(levels, levels, warp, **{"n": 3, **options})

    def test_nan_extent_no_longer_gives_zero_costs(self, identical):
        levels, warp = identical
        with pytest.raises(ValueError, match="extent must be a finite number >= 0, got nan"):
            cost_landscape(levels, levels, warp, extent=float("nan"), n=3)

    @pytest.mark.parametrize(
        ("options", "error", "words"),
        [
            ({"truth": torch.tensor([float("nan"), 0.0, 0.0])}, ValueError, "truth"),
            ({"truth": torch.tensor([0.0, float("inf"), 0.0])}, ValueError, "truth"),
            ({"threshold": -0.1}, ValueError, "threshold"),
            ({"threshold": float("nan")}, ValueError, "threshold"),
            ({"threshold": 0.0}, ValueError, "threshold"),
            ({"iterations": 2.5}, TypeError, "iterations"),
            ({"iterations": True}, TypeError, "iterations"),
            ({"iterations": 0}, ValueError, "iterations"),
            ({"stall": float("nan")}, ValueError, "stall"),
            ({"stall": float("inf")}, ValueError, "stall"),
            ({"stall_window": 2.0}, TypeError, "stall_window"),
            ({"chunk_size": 1.5}, TypeError, "chunk_size"),
            ({"levels": [0.5]}, ValueError, "levels"),
            ({"levels": [7]}, ValueError, "levels"),
            ({"image_size": (0, 64)}, ValueError, "image_size"),
            ({"extent": float("nan")}, ValueError, "extent"),
        ],
    )
    def test_convergence_basin(self, identical, options, error, words):
        levels, warp = identical
        options = {"truth": torch.zeros(3), "n": 3, "iterations": 5, **options}
        with pytest.raises(error, match=words):
            convergence_basin(levels, levels, warp, **options)

    def test_mixed_dtypes(self, identical):
        levels, warp = identical
        doubled = [level.with_features(level.features.double()) for level in levels]
        with pytest.raises(ValueError, match="dtype"):
            cost_landscape(levels, doubled, warp, n=3)

    def test_levels_and_warp_types(self, identical):
        levels, warp = identical
        with pytest.raises(TypeError, match="warp"):
            convergence_basin(levels, levels, "rotation", torch.zeros(3), n=3)
        with pytest.raises(TypeError, match="template_levels"):
            cost_landscape([level.features for level in levels], levels, warp, n=3)
        basin = convergence_basin(levels, levels, warp, torch.zeros(3), n=3, iterations=5, levels=torch.tensor([1]))
        assert basin.levels == [1]

    def test_basin_study_checks_before_any_work(self, crop, tmp_path, monkeypatch):
        import kornia_lk.evaluation.study as study

        calls = []
        monkeypatch.setattr(study, "convergence_basin", lambda *args, **kwargs: calls.append(1))
        frames = {"a": crop[..., :32, :32], "b": crop[..., :32, :32]}

        def pyramid(images):
            calls.append("features")
            return ImagePyramid(2, min_size=8)(images)

        warp = Rotation.from_fov(60.0, 32, 32)
        with pytest.raises(ValueError, match="threshold"):
            basin_study(frames, {"rgb": pyramid}, warp, torch.zeros(3), tmp_path / "a", threshold=float("nan"))
        with pytest.raises(ValueError, match="extent"):
            basin_study(frames, {"rgb": pyramid}, warp, torch.zeros(3), tmp_path / "b", extent=float("nan"))
        with pytest.raises(ValueError, match=r"frames\['a'\].*\[0, 1\]"):
            basin_study({**frames, "a": frames["a"] * 255}, {"rgb": pyramid}, warp, torch.zeros(3), tmp_path / "c")
        (tmp_path / "file").write_text("x")
        with pytest.raises(NotADirectoryError, match="out"):
            basin_study(frames, {"rgb": pyramid}, warp, torch.zeros(3), tmp_path / "file")
        with pytest.raises(OSError, match="out"):
            basin_study(frames, {"rgb": pyramid}, warp, torch.zeros(3), tmp_path / "file" / "below")
        assert calls == [] and not (tmp_path / "a").exists()

    def test_basin_study_unwritable_folder(self, crop, tmp_path, monkeypatch):
        import kornia_lk.io as kio

        real = kio.tempfile.mkstemp

        def refuse(*args, dir=None, **kwargs):
            if "locked" in str(dir):
                raise PermissionError(13, "Permission denied")
            return real(*args, dir=dir, **kwargs)

        monkeypatch.setattr(kio.tempfile, "mkstemp", refuse)
        frames = {"a": crop[..., :32, :32], "b": crop[..., :32, :32]}
        with pytest.raises(PermissionError, match=r"locked.*Permission denied"):
            basin_study(
                frames,
                {"rgb": ImagePyramid(2, min_size=8)},
                Rotation.from_fov(60.0, 32, 32),
                torch.zeros(3),
                tmp_path / "locked",
            )

    @pytest.mark.parametrize("sigma", [0.0, float("nan"), float("inf")])
    def test_blur_sigma(self, crop, sigma):
        from kornia_lk.evaluation import blurred_pairs

        with pytest.raises(ValueError, match="sigma"):
            blurred_pairs({"a": crop}, sigma)


class TestFigureFiles:
    def test_written_whole_or_not_at_all(self, study_document, tmp_path, monkeypatch):
        import matplotlib.figure

        path = tmp_path / "study.png"
        real = matplotlib.figure.Figure.savefig

        def interrupted(self, *args, **kwargs):
            raise KeyboardInterrupt

        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", interrupted)
        with pytest.raises(KeyboardInterrupt):
            plot_basin_study(study_document, path)
        assert list(tmp_path.iterdir()) == []
        monkeypatch.setattr(matplotlib.figure.Figure, "savefig", real)
        import matplotlib.pyplot as plt

        plt.close(plot_basin_study(study_document, path))
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and [p.name for p in tmp_path.iterdir()] == ["study.png"]
        with pytest.raises(ValueError, match="format"):
            plt.close(plot_basin_study(study_document, tmp_path / "study.nope"))
