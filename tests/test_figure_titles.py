"""Figure titles that carry long file names stay inside the figure and off the axes (matplotlib's Agg renderer)."""

from __future__ import annotations

from collections.abc import Iterator
from itertools import combinations
from typing import Any

import pytest

from kornia_lk.evaluation import plot_basin_study
from kornia_lk.evaluation.plots import wrap_title

matplotlib = pytest.importorskip("matplotlib")
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

#: A 150-character file name (stem), as ``kornia-lk basin`` names the frames of a study.
LONG = ("webcam_courbevoie_2014-04-05_11-27-04_exposure-bracket-" + "x" * 150)[:146] + "_day"


def _record(area: float) -> dict[str, Any]:
    levels = [{"name": f"l{i}", "stride": [2.0**i, 2.0**i], "area": area, "success": [[True]]} for i in range(3)]
    return {"levels": levels, "whole": {"area": area, "success": [[True]]}}


def _study(frames: list[str]) -> dict[str, Any]:
    pairs = {f"{t}->{r}": {"rgb": _record(0.5), "vgg16": _record(1.0)} for t in frames for r in frames}
    return {"settings": {"size": [224, 224]}, "pairs": pairs}


@pytest.fixture
def figures() -> Iterator[list[Any]]:
    made: list[Any] = []
    yield made
    for figure in made:
        plt.close(figure)


def _titles(figure: Any) -> list[Any]:
    texts = [axis.title for axis in figure.axes if axis.get_visible() and axis.get_title()]
    return texts + ([figure._suptitle] if figure._suptitle is not None else [])


def _check_layout(figure: Any) -> None:
    figure.canvas.draw()
    renderer = figure.canvas.get_renderer()
    frame = figure.bbox
    axes = [axis for axis in figure.axes if axis.get_visible()]
    boxes = [(text.get_text(), text.get_window_extent(renderer)) for text in _titles(figure)]
    assert len(boxes) >= len(axes)
    for text, box in boxes:
        inside = frame.x0 - 0.5 <= box.x0 and box.x1 <= frame.x1 + 0.5 and frame.y0 - 0.5 <= box.y0
        assert inside and box.y1 <= frame.y1 + 0.5, f"title {text!r} at {box} leaves the figure {frame}"
        for axis in axes:
            assert not box.overlaps(axis.get_window_extent(renderer)), f"title {text!r} overlaps an axes"
        for legend in figure.legends:
            assert not box.overlaps(legend.get_window_extent(renderer)), f"title {text!r} overlaps the legend"
    for (one, a), (other, b) in combinations(boxes, 2):
        assert not a.overlaps(b), f"titles {one!r} and {other!r} overlap"
    dpi = figure.dpi
    for axis in axes:  # the layout made room without crushing the panels
        box = axis.get_window_extent(renderer)
        assert box.width > 1.5 * dpi and box.height > 0.6 * dpi


def test_the_name_is_150_characters() -> None:
    assert len(LONG) == 150


@pytest.mark.parametrize("frames", [[LONG, "night"], [LONG, LONG[:-3] + "eve", "dawn"]])
def test_study_figure_with_long_frame_names(frames: list[str], figures: list[Any]) -> None:
    figure = plot_basin_study(_study(frames), title=f"../shared/data/webcam/{LONG}.png")
    figures.append(figure)
    _check_layout(figure)
    titles = {axis.get_title(): axis for axis in figure.axes if axis.get_visible()}
    assert all(len(title.splitlines()) <= 3 for title in titles)
    # Names that differ only at the end stay told apart: every pair's title keeps both names' ends.
    pairs = [(t, r) for t in frames for r in frames]
    flat = [title.replace("\n", "") for title in titles]  # distinct pairs, distinct titles: zip checks the count
    for title, (t, r) in zip(flat, pairs, strict=True):
        assert title.split(" -> ")[0].endswith(t[-4:]) and title.endswith(r[-4:]), title


def test_study_figure_with_short_names_is_unchanged(figures: list[Any]) -> None:
    figure = plot_basin_study(_study(["a", "b"]), title="lighting")
    figures.append(figure)
    _check_layout(figure)
    assert [axis.get_title() for axis in figure.axes][:2] == ["a -> a", "a -> b"]
    assert figure._suptitle.get_text() == "lighting"


def test_a_naive_title_would_overflow(figures: list[Any]) -> None:
    """The check above can fail: the same figure titled without fitting leaves it."""
    figure = plot_basin_study(_study([LONG, "night"]))
    figures.append(figure)
    figure.axes[0].set_title(f"{LONG} -> night", fontsize=8)
    with pytest.raises(AssertionError, match=r"leaves the figure|overlaps"):
        _check_layout(figure)


class TestWrapTitle:
    def test_lines_fit_the_width(self) -> None:
        text = wrap_title(f"../shared/data/{LONG}.png", width=3.0, fontsize=8, max_lines=4)
        columns = int(3.0 * 72 / (8 * 0.62))
        assert all(len(line) <= columns for line in text.splitlines()) and len(text.splitlines()) <= 4

    def test_pairs_keep_both_ends(self) -> None:
        text = wrap_title([LONG, LONG[:-3] + "eve"], width=3.0, fontsize=8, max_lines=3)
        flat = text.replace("\n", "")
        assert len(text.splitlines()) <= 3 and " -> " in flat
        assert flat.startswith("webcam_") and "_day -> webcam_" in flat and flat.endswith("_eve")

    def test_short_text_is_kept(self) -> None:
        assert wrap_title("vgg16 -> rgb", width=3.0, fontsize=8) == "vgg16 -> rgb"

    def test_bad_values(self) -> None:
        with pytest.raises(ValueError, match="width"):
            wrap_title("x", width=0.0, fontsize=8)
