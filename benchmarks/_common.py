"""What the benchmark scripts share: where the data are, the machine they ran on, timing, image loading and resizing,
the frames of the basin studies, and the report (tables printed and kept as Markdown).

The scripts import it as ``from _common import ...`` (they run as ``python benchmarks/bench_x.py``, which puts this
folder on ``sys.path``); no benchmark script imports another one.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from kornia_lk.io import load_image, load_matrix, write_atomic
from kornia_lk.pyramids import fit_size, resize_images

__all__ = [
    "BASIN",
    "BUNDLED",
    "DATA_ROOT",
    "BasinData",
    "Report",
    "environment",
    "format_cell",
    "format_fine",
    "load_average",
    "load_oxford_pair",
    "load_resized",
    "parse_sizes",
    "shared_data_absent",
    "synchronize",
    "time_call",
    "write_outputs",
]

#: The shared data folder beside the checkout (``../shared/data``: Oxford pairs, webcam time-lapses, ...).
DATA_ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
#: The sample images bundled with the repository.
BUNDLED = Path(__file__).resolve().parents[1] / "data"


def shared_data_absent() -> bool:
    """Whether the shared data folder is absent; if so, says on standard error that the benchmark is skipped."""
    if DATA_ROOT.is_dir():
        return False
    print(f"skipped: the shared data folder {DATA_ROOT.resolve()} is absent", file=sys.stderr)
    return True


# -- the basin studies (bench_basins: the library; bench_basin_ecc: OpenCV ECC on the same grids) -------------------
@dataclass(frozen=True)
class BasinData:
    """The frames and grids both basin benchmarks use (:data:`BASIN`).

    Attributes:
        frames: three frames per webcam scene (file stem -> the light it shows), of clearly different lighting.
        size: ``(h, w)`` the webcam frames are resized to.
        fov: horizontal field of view (degrees) of the rotation warp's ``K``.
        blur_frame: ``(scene, stem)`` of the frame blurred in the blur experiment.
        blur_sigma: the Gaussian's sigma of that blur, in pixels.
        bikes_size: ``(h, w)`` of oxford/bikes 1 -> 6.
        bikes_extent: half-width of the bikes homography grid on the translation, in pixels.
        bikes_threshold: success threshold on bikes, mean corner error in pixels.
    """

    frames: dict[str, dict[str, str]] = field(
        default_factory=lambda: {
            "chamonix": {
                "20130630_081600": "morning sun",
                "20130602_174600": "dull evening",
                "20130721_062000": "dawn",
            },
            "courbevoie": {
                "20140402_132703": "sunny midday",
                "20140428_185701": "dusk, lamps on",
                "20140604_025707": "night",
            },
            "mexico": {
                "20130123_091713": "clear morning",
                "20130123_143213": "orange sky",
                "20130517_054725": "overcast",
            },
        }
    )
    size: tuple[int, int] = (224, 224)
    fov: float = 60.0
    blur_frame: tuple[str, str] = ("courbevoie", "20140402_132703")
    blur_sigma: float = 4.0
    bikes_size: tuple[int, int] = (224, 320)
    bikes_extent: float = 40.0
    bikes_threshold: float = 3.0


#: The basin studies' frames and grids.
BASIN = BasinData()


# -- the machine -------------------------------------------------------------------------------------------------------
def load_average() -> tuple[float, float, float]:
    """The 1, 5 and 15 minute load averages (NaN where the system has none)."""
    return os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3


def environment(device: torch.device | str = "cpu") -> dict[str, Any]:
    """Versions and machine of a run: python, torch, kornia, numpy and opencv versions, the device (with the GPU's
    name), the CPU, its cores, torch's threads and the load average now."""
    import cv2
    import kornia
    import numpy as np

    device = torch.device(device)
    gpu = f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "kornia": kornia.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "device": f"{device.type}{gpu}",
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_at_start": load_average(),
    }


# -- timing ------------------------------------------------------------------------------------------------------------
def synchronize(device: torch.device) -> None:
    """Wait for queued device work (a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_call(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> tuple[float, object]:
    """Median wall time in ms of ``fn()`` over ``repeats`` calls after ``warmup`` calls; also the last result."""
    result = None
    for _ in range(warmup):
        result = fn()
    synchronize(device)
    times = []
    for _ in range(max(repeats, 1)):
        start = time.perf_counter()
        result = fn()
        synchronize(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times), result


# -- images ------------------------------------------------------------------------------------------------------------
def load_resized(path: Path, max_size: int | tuple[int, int] | None) -> Tensor:
    """An image ``(1, 3, h, w)`` resized as the commands resize it: :func:`~kornia_lk.pyramids.fit_size` (an int
    bounds the longer side, ``(h, w)`` is exact), :func:`~kornia_lk.pyramids.resize_images` (bilinear, antialiased),
    then clamped to [0, 1]."""
    image = load_image(path)
    return resize_images(image, fit_size(*image.shape[-2:], max_size)).clamp(0, 1)


def load_oxford_pair(scene: str, index: int, size: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """Image 1 and image ``index`` of ``oxford/<scene>`` resized to ``size`` ``(h, w)`` (:func:`load_resized`), and
    the ground truth ``H1to<index>p`` ``(3, 3)`` float32 scaled by the ratio of the sizes (corners to corners, not
    pixel centres: as the basin studies ran)."""
    folder = DATA_ROOT / "oxford" / scene
    full_height, full_width = load_image(folder / "img1.ppm").shape[-2:]
    height, width = size
    scale = torch.diag(torch.tensor([width / full_width, height / full_height, 1.0], dtype=torch.float64))
    truth = (scale @ load_matrix(folder / f"H1to{index}p") @ torch.linalg.inv(scale)).float()
    return load_resized(folder / "img1.ppm", size), load_resized(folder / f"img{index}.ppm", size), truth


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"224x224,480x640"`` -> ``[(224, 224), (480, 640)]`` (height x width)."""
    sizes = []
    for item in text.split(","):
        height, width = (int(v) for v in item.strip().lower().split("x"))
        sizes.append((height, width))
    return sizes


# -- the report --------------------------------------------------------------------------------------------------------
def format_cell(value: object) -> str:
    """A table cell: floats with a precision that suits their magnitude (``nan`` as such), anything else as text."""
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if abs(value) >= 100:
            return f"{value:.0f}"
        if abs(value) >= 10:
            return f"{value:.1f}"
        return f"{value:.3g}" if abs(value) < 0.01 and value != 0 else f"{value:.2f}"
    return str(value)


def format_fine(value: object) -> str:
    """A table cell for small errors (radians): four decimals below 0.1, two above, ``-`` for NaN."""
    if isinstance(value, float):
        if math.isnan(value):
            return "-"
        return f"{value:.4f}" if abs(value) < 0.1 else f"{value:.2f}"
    return str(value)


def _numeric(text: str) -> bool:
    try:
        float(text.rstrip("x%"))
    except ValueError:
        return False
    return True


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


class Report:
    """Prints a benchmark's text and keeps the same text as Markdown (for ``--markdown``).

    Args:
        write: prints one piece of text (``print``, or ``tqdm.write`` under a progress bar).
        cell: formats a table value (:func:`format_cell` by default).
    """

    def __init__(self, write: Callable[[str], None] = print, cell: Callable[[object], str] = format_cell) -> None:
        self.markdown: list[str] = []
        self.write = write
        self.cell = cell

    def heading(self, text: str) -> None:
        """A title line (a Markdown heading)."""
        self.write(text)
        self.markdown += [f"# {text}", ""]

    def line(self, text: str) -> None:
        """A plain line after a blank one (a Markdown paragraph)."""
        self.write(f"\n{text}")
        self.markdown += [text, ""]

    def note(self, *lines: str) -> None:
        """Indented remarks, one per line; a line break inside one continues it, indented (a Markdown bullet)."""
        for line in lines:
            first, *rest = line.split("\n")
            self.write("\n".join([f"  {first}", *(f"    {more}" for more in rest)]))
            self.markdown.append("- " + " ".join([first, *rest]))
        self.markdown.append("")

    def table(self, title: str, headers: list[str], rows: list[list[object]]) -> None:
        """A table under a title line; numbers right-aligned."""
        cells = [[self.cell(value) for value in row] for row in rows]
        widths = [max(len(h), *(len(row[i]) for row in cells)) if cells else len(h) for i, h in enumerate(headers)]
        header = "  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
        lines = [f"\n{title}", header, "-" * len(header)]
        lines += [
            "  ".join(v.rjust(w) if _numeric(v) else v.ljust(w) for v, w in zip(row, widths, strict=True))
            for row in cells
        ]
        self.write("\n".join(lines))
        numeric = [bool(cells) and all(_numeric(row[i]) for row in cells if row[i]) for i in range(len(headers))]
        self.markdown += [
            f"## {title}",
            "",
            _markdown_row(headers),
            _markdown_row(["---:" if right else "---" for right in numeric]),
            *(_markdown_row(row) for row in cells),
            "",
        ]

    def text(self) -> str:
        """Everything reported so far, as one Markdown document."""
        return "\n".join(self.markdown).rstrip() + "\n"

    def write_markdown(self, path: Path) -> None:
        """Write everything reported so far as one Markdown file (atomically)."""
        write_atomic(path, self.text())


def write_outputs(output: Any, report: Report, json_path: Path | None, markdown_path: Path | None) -> None:
    """The ``--json`` (``output``, indented) and ``--markdown`` (the report) files of a run, where asked for, each
    written atomically and named on the console."""
    if json_path is not None:
        write_atomic(json_path, json.dumps(output, indent=1, default=str) + "\n")
        print(f"wrote {json_path}")
    if markdown_path is not None:
        report.write_markdown(markdown_path)
        print(f"wrote {markdown_path}")
