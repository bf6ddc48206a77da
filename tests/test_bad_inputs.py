"""Bad inputs, one table, two surfaces: each row is one bad input (a shape, a dtype, a range, a NaN or infinite
option, a path, a size) given to the Python API and, where the command line has the same input, to ``kornia-lk``.

The API must raise the row's error type with a message naming the argument; the command line must exit with
status 2 and print one line ``kornia-lk: error: ...`` naming its option, with no traceback and no output file.
:data:`ROWS` is the table; ``len(ROWS)`` and the number of surfaces each row tries are reported by
:func:`test_the_table_is_large`.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

import kornia_lk as kl
from kornia_lk.cli import main
from kornia_lk.evaluation import blurred_pairs, convergence_basin, cost_landscape, study_pyramids
from kornia_lk.evaluation.study import basin_study
from kornia_lk.io import check_writable, load_image, save_image
from kornia_lk.pyramids import CroppedPyramid, DenseSIFTPyramid, ImagePyramid, VGG16Pyramid, fit_size, resize_images
from kornia_lk.warps import Rotation, intrinsics_from_fov

NAN, INF = float("nan"), float("inf")


@dataclass(frozen=True)
class Bad:
    """One bad input.

    Attributes:
        id: the row's name.
        api: ``api(files)`` calls the Python API with the bad input (``None``: the command line only).
        error: the exception type (or types) the API raises.
        words: what the API message must contain (the argument's name, the rule).
        cli: ``cli(files)`` gives the command line with the same bad input (``None``: the API only).
        cli_words: what the one error line must contain (default: ``words``).
        pending: where the refusal is still to be written, for a row that fails today (an expected failure until
            then, reported as XPASS once it passes: remove the note then).
    """

    id: str
    api: Callable[[Files], Any] | None
    error: type[BaseException] | tuple[type[BaseException], ...] = ValueError
    words: tuple[str, ...] = ()
    cli: Callable[[Files], list[str]] | None = None
    cli_words: tuple[str, ...] | None = None
    pending: str | None = None


#: The LK layer's image check (kornia_lk.checks.check_pair / check_images) does not refuse these yet.
class Files:
    """The files the rows read: small images, matrices, weights, all in one folder (the current one)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        image = Image.open(Path(__file__).resolve().parents[1] / "data" / "graf1.jpg").convert("RGB")
        image.resize((64, 48)).save(folder / "a.png")
        image.resize((64, 48)).save(folder / "b.png")
        image.resize((40, 40)).save(folder / "small.png")
        (folder / "text.png").write_text("not an image")
        Image.fromarray(np.array([[0, 70000]], dtype=np.int32)).save(folder / "int32.tif")
        Image.fromarray(np.full((48, 64), 3.0, dtype=np.float32)).save(folder / "float3.tif")
        self._bomb(folder / "bomb.png", 20000)
        K = intrinsics_from_fov(60.0, 48, 64, dtype=torch.float64).numpy()
        for name, change in {"K_negative": (1, 1, -K[1, 1]), "K_row": (2, 0, 0.5), "K_nan": (0, 2, np.nan)}.items():
            bad = K.copy()
            bad[change[0], change[1]] = change[2]
            np.savetxt(folder / f"{name}.txt", bad)
        np.savetxt(folder / "K.txt", K)
        np.savetxt(folder / "init_zeros.txt", np.zeros((3, 3)))
        np.savetxt(folder / "init_nan.txt", np.where(np.eye(3) > 0, np.nan, 0.0))
        (folder / "init_four.txt").write_text("1 2 3 4\n")
        (folder / "garbage.pt").write_bytes(os.urandom(400))
        (folder / "a_file").write_text("a file where a folder is expected")

    @staticmethod
    def _bomb(path: Path, side: int) -> None:
        def chunk(kind: bytes, data: bytes) -> bytes:
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

        header = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
        path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IEND", b""))

    def __getitem__(self, name: str) -> str:
        return str(self.folder / name)


def _image(*shape: int, dtype: torch.dtype = torch.float32, scale: float = 1.0) -> torch.Tensor:
    return (torch.rand(*shape, generator=torch.Generator().manual_seed(0)) * scale).to(dtype)


T = _image(1, 3, 32, 32)
K = intrinsics_from_fov(60.0, 32, 32)


def _K(**changes: float) -> torch.Tensor:
    bad = K.clone()
    for key, value in changes.items():
        bad[int(key[1]), int(key[2])] = value
    return bad


def _levels() -> list:
    return ImagePyramid(2, min_size=8)(T)


def _basin(**options: Any) -> Any:
    levels = _levels()
    arguments = {"truth": torch.zeros(3), "n": 3, "iterations": 5, **options}
    return convergence_basin(levels, levels, Rotation(K), **arguments)


def _align(*extra: str) -> Callable[[Files], list[str]]:
    return lambda f: ["align", f["a.png"], f["b.png"], *extra]


def _align_files(template: str, reference: str = "b.png", *extra: str) -> Callable[[Files], list[str]]:
    return lambda f: ["align", f[template], f[reference], *extra]


def _basin_cli(*extra: str) -> Callable[[Files], list[str]]:
    return lambda f: ["basin", f["a.png"], f["b.png"], "--pyramids", "rgb", "--out", "study", *extra]


def _mosaic(*extra: str, out: str = "pano.png") -> Callable[[Files], list[str]]:
    return lambda f: ["mosaic", f["a.png"], f["b.png"], "--out", out, *extra]


ROWS: list[Bad] = [
    # -- images: shapes, dtypes, ranges ----------------------------------------------------------------------------
    Bad("template 3-D", lambda f: kl.align(T[0], T), ValueError, ("template", "(B, C, H, W)")),
    Bad("reference uint8", lambda f: kl.align(T, (T * 255).to(torch.uint8)), ValueError, ("reference", "floating")),
    Bad("template 0-255", lambda f: kl.align(T * 255, T), ValueError, ("template", "[0, 1]")),
    Bad(
        "mask of another size",
        lambda f: kl.align(T, _image(1, 3, 40, 40), mask=torch.ones(1, 1, 40, 40, dtype=torch.bool)),
        ValueError,
        ("mask", "(1, 1, 32, 32)"),
        lambda f: ["align", f["a.png"], f["small.png"], "--mask", f["small.png"]],
        ("--mask", "template's size"),
    ),
    Bad("mask 0-255", lambda f: kl.align(T, T, mask=torch.full((1, 1, 32, 32), 255.0)), ValueError, ("mask", "[0, 1]")),
    Bad(
        "roi outside the template",
        lambda f: kl.align(T, T, roi=(20, 0, 20, 20)),
        ValueError,
        ("roi", "inside"),
        _align("--roi", "50,0,20,20"),
        ("--roi", "inside"),
    ),
    Bad("1x1 image", lambda f: kl.align(_image(1, 3, 1, 1), _image(1, 3, 1, 1)), ValueError, ("template", "2x2")),
    Bad(
        "empty batch",
        lambda f: kl.align(_image(0, 3, 32, 32), _image(0, 3, 32, 32)),
        ValueError,
        ("template",),
    ),
    Bad(
        "zero channels",
        lambda f: kl.align(_image(1, 0, 32, 32), _image(1, 0, 32, 32)),
        ValueError,
        ("template",),
    ),
    Bad(
        "mixed float dtypes",
        lambda f: kl.align(T, T.double()),
        (ValueError, TypeError),
        ("template", "reference", "dtype"),
    ),
    # -- pyramids --------------------------------------------------------------------------------------------------
    Bad("ImagePyramid min_size 0", lambda f: ImagePyramid(min_size=0), ValueError, ("min_size",)),
    Bad("DenseSIFT min_size -1", lambda f: DenseSIFTPyramid(min_size=-1), ValueError, ("min_size",)),
    Bad("ImagePyramid num_levels 2.5", lambda f: ImagePyramid(num_levels=2.5), TypeError, ("num_levels",)),
    Bad(
        "levels 0",
        lambda f: ImagePyramid(num_levels=0),
        ValueError,
        ("num_levels",),
        _align("--levels", "0"),
        ("--levels",),
    ),
    Bad("pyramid on uint8", lambda f: ImagePyramid()(T.to(torch.uint8)), ValueError, ("images", "floating")),
    Bad("resize to 0 rows", lambda f: resize_images(T, (0, 8)), ValueError, ("size",)),
    Bad(
        "crop -1",
        lambda f: CroppedPyramid(ImagePyramid(), -1),
        ValueError,
        ("margin",),
        _basin_cli("--crop", "-1"),
        ("--crop",),
    ),
    Bad(
        "normalize l2",
        lambda f: ImagePyramid(normalize="l2"),
        ValueError,
        ("normalize",),
        _align("--normalize", "l2"),
        ("--normalize",),
    ),
    Bad(
        "max_size 4",
        lambda f: kl.align(T, T, max_size=4),
        ValueError,
        ("max_size",),
        _align("--max-size", "4"),
        ("--max-size",),
    ),
    Bad(
        "max_size text",
        lambda f: fit_size(48, 64, "64"),
        ValueError,
        ("max_size",),
        _align("--max-size", "sixty"),
        ("--max-size",),
    ),
    # -- warps and intrinsics --------------------------------------------------------------------------------------
    Bad(
        "negative focal length",
        lambda f: Rotation(_K(k11=-40.0)),
        ValueError,
        ("K", "positive focal lengths"),
        _align("--warp", "rotation", "--K", "K_negative.txt"),
        ("--K", "positive focal lengths"),
    ),
    Bad(
        "K last row",
        lambda f: Rotation(_K(k20=0.5)),
        ValueError,
        ("K", "last row 0 0 1"),
        _align("--warp", "rotation", "--K", "K_row.txt"),
        ("--K", "last row"),
    ),
    Bad(
        "K NaN",
        lambda f: Rotation(_K(k02=NAN)),
        ValueError,
        ("K", "finite"),
        _align("--warp", "rotation", "--K", "K_nan.txt"),
        ("--K", "non-finite"),
    ),
    Bad(
        "fov NaN",
        lambda f: intrinsics_from_fov(NAN, 48, 64),
        ValueError,
        ("fov",),
        _align("--warp", "rotation", "--fov", "nan"),
        ("--fov",),
    ),
    Bad(
        "fov 200",
        lambda f: kl.align(T, T, warp="rotation", fov=200.0),
        ValueError,
        ("fov",),
        _align("--warp", "rotation", "--fov", "200"),
        ("--fov",),
    ),
    Bad("fov of 0 rows", lambda f: intrinsics_from_fov(60.0, 0, 64), ValueError, ("height",)),
    Bad(
        "rotation without intrinsics",
        lambda f: kl.align(T, T, warp="rotation"),
        ValueError,
        ("K", "fov"),
        _align("--warp", "rotation"),
        ("--fov", "--K"),
    ),
    Bad(
        "unknown warp",
        lambda f: kl.align(T, T, warp="similarity"),
        ValueError,
        ("warp",),
        _align("--warp", "similarity"),
        ("--warp",),
    ),
    # -- the LK layer ----------------------------------------------------------------------------------------------
    Bad("tol inf", lambda f: kl.align(T, T, tol=INF), ValueError, ("tol",)),
    Bad("tol NaN", lambda f: kl.LucasKanade(tol=NAN), ValueError, ("tol",)),
    Bad(
        "iterations True",
        lambda f: kl.LucasKanade(iterations=True),
        TypeError,
        ("iterations",),
        _align("--iterations", "true"),
        ("--iterations",),
    ),
    Bad(
        "iterations 2.5",
        lambda f: kl.align(T, T, iterations=2.5),
        TypeError,
        ("iterations",),
        _align("--iterations", "2.5"),
        ("--iterations",),
    ),
    Bad(
        "iterations -1",
        lambda f: kl.LucasKanade(iterations=-1),
        ValueError,
        ("iterations",),
        _align("--iterations", "-1"),
        ("--iterations",),
    ),
    Bad(
        "damping inf",
        lambda f: kl.align(T, T, damping=INF),
        ValueError,
        ("damping",),
        _align("--damping", "inf"),
        ("--damping",),
    ),
    Bad(
        "damping -1",
        lambda f: kl.LucasKanade(damping=-1.0),
        ValueError,
        ("damping",),
        _align("--damping", "-1"),
        ("--damping",),
    ),
    Bad(
        "negative robust threshold", lambda f: kl.LucasKanade(robust="huber", robust_scale=-1.0), ValueError, ("scale",)
    ),
    Bad(
        "unknown robust loss",
        lambda f: kl.LucasKanade(robust="l3"),
        ValueError,
        ("robust",),
        _align("--robust", "l3"),
        ("--robust",),
    ),
    Bad(
        "singular init",
        lambda f: kl.align(T, T, init=torch.zeros(1, 3, 3)),
        ValueError,
        ("init", "singular"),
        _align("--init", "init_zeros.txt"),
        ("--init", "singular"),
    ),
    Bad(
        "NaN init",
        lambda f: kl.align(T, T, warp="translation", init=torch.tensor([[NAN, 0.0]])),
        ValueError,
        ("init", "finite"),
        _align("--init", "init_nan.txt"),
        ("--init", "non-finite"),
    ),
    Bad(
        "init shape",
        lambda f: kl.align(T, T, warp="translation", init=torch.zeros(1, 5)),
        ValueError,
        ("init",),
        _align("--init", "init_four.txt"),
        ("--init", "3x3"),
    ),
    Bad(
        "fov with a homography",
        lambda f: kl.align(T, T, warp="homography", fov=60.0),
        ValueError,
        ("fov", "rotation"),
        _align("--warp", "homography", "--fov", "60"),
        ("--fov", "rotation"),
    ),
    Bad(
        "fov and K together",
        lambda f: kl.align(T, T, warp="rotation", fov=60.0, K=K),
        ValueError,
        ("K", "fov"),
        _align("--warp", "rotation", "--fov", "60", "--K", "K.txt"),
        ("--K", "--fov"),
    ),
    # -- evaluation ------------------------------------------------------------------------------------------------
    Bad(
        "landscape extent NaN",
        lambda f: cost_landscape(_levels(), _levels(), Rotation(K), extent=NAN, n=3),
        ValueError,
        ("extent",),
        _basin_cli("--range", "nan"),
        ("--range",),
    ),
    Bad(
        "landscape values inf",
        lambda f: cost_landscape(_levels(), _levels(), Rotation(K), values=torch.tensor([INF])),
        ValueError,
        ("values",),
    ),
    Bad(
        "landscape mixed dtypes",
        lambda f: cost_landscape(_levels(), [lv.with_features(lv.features.double()) for lv in _levels()], Rotation(K)),
        ValueError,
        ("template", "reference", "dtype"),
    ),
    Bad("basin truth NaN", lambda f: _basin(truth=torch.tensor([NAN, 0.0, 0.0])), ValueError, ("truth", "finite")),
    Bad(
        "basin threshold -1",
        lambda f: _basin(threshold=-1.0),
        ValueError,
        ("threshold",),
        _basin_cli("--threshold", "-1"),
        ("--threshold",),
    ),
    Bad(
        "basin iterations 2.5",
        lambda f: _basin(iterations=2.5),
        TypeError,
        ("iterations",),
        _basin_cli("--iterations", "2.5"),
        ("--iterations",),
    ),
    Bad("basin grid 0", lambda f: _basin(n=0), ValueError, ("n must",), _basin_cli("--grid", "0"), ("--grid",)),
    Bad(
        "basin stall NaN",
        lambda f: _basin(stall=NAN),
        ValueError,
        ("stall",),
        _basin_cli("--stall", "nan"),
        ("--stall",),
    ),
    Bad(
        "blur sigma 0",
        lambda f: blurred_pairs({"a": T}, 0.0),
        ValueError,
        ("sigma",),
        _basin_cli("--blur", "0"),
        ("--blur",),
    ),
    Bad(
        "unknown study pyramid",
        lambda f: study_pyramids(["hog"]),
        ValueError,
        ("pyramid",),
        _basin_cli("--pyramids", "hog"),
        ("--pyramids",),
    ),
    Bad(
        "basin out is a file",
        lambda f: basin_study({"a": T, "b": T}, {}, Rotation(K), torch.zeros(3), f["a_file"]),
        NotADirectoryError,
        ("out",),
        lambda f: ["basin", f["a.png"], f["b.png"], "--pyramids", "rgb", "--out", f["a_file"]],
        ("--out", "not a directory"),
    ),
    # -- files -----------------------------------------------------------------------------------------------------
    Bad(
        "missing image",
        lambda f: load_image(f["missing.png"]),
        FileNotFoundError,
        ("missing.png",),
        _align_files("missing.png"),
        ("TEMPLATE", "missing.png"),
    ),
    Bad(
        "text as image",
        lambda f: load_image(f["text.png"]),
        ValueError,
        ("cannot read image", "text.png"),
        _align_files("a.png", "text.png"),
        ("REFERENCE", "cannot read image"),
    ),
    Bad(
        "decompression bomb",
        lambda f: load_image(f["bomb.png"]),
        ValueError,
        ("bomb.png", "decompression-bomb"),
        lambda f: ["mosaic", f["bomb.png"], "--fov", "60", "--out", "pano.png"],
        ("FRAMES", "decompression-bomb"),
    ),
    Bad(
        "32-bit integer image",
        lambda f: load_image(f["int32.tif"]),
        ValueError,
        ("int32.tif", "unsupported pixel format"),
        _align_files("int32.tif"),
        ("TEMPLATE", "unsupported pixel format"),
    ),
    Bad(
        "float image outside [0, 1]",
        lambda f: load_image(f["float3.tif"]),
        ValueError,
        ("float3.tif", "[0, 1]"),
        _align_files("float3.tif"),
        ("TEMPLATE", "[0, 1]"),
    ),
    Bad(
        "garbage weights",
        lambda f: VGG16Pyramid(weights=f["garbage.pt"]),
        ValueError,
        ("garbage.pt",),
        _align("--pyramid", "vgg16", "--weights", "garbage.pt"),
        ("garbage.pt",),
    ),
    Bad(
        "output in a missing folder",
        lambda f: check_writable(f["nowhere/result.json"]),
        FileNotFoundError,
        ("does not exist",),
        _align("--json", "nowhere/result.json"),
        ("--json", "does not exist"),
    ),
    Bad(
        "image output extension",
        lambda f: save_image(f["pano.xyz"], T[0]),
        ValueError,
        ("extension",),
        _mosaic("--fov", "60", out="pano.xyz"),
        ("--out", "extension"),
    ),
    Bad("--json over the template", None, cli=_align("--json", "a.png"), cli_words=("--json", "TEMPLATE", "input")),
    Bad("--poses = --out", None, cli=_mosaic("--fov", "60", "--poses", "pano.png"), cli_words=("--poses", "--out")),
    Bad("--pano-width 10^5", None, cli=_mosaic("--fov", "60", "--pano-width", "100000"), cli_words=("--pano-width",)),
    Bad("--device tpu", None, cli=_align("--device", "tpu"), cli_words=("--device",)),
    Bad(
        "--keyframe-overlap 1.5",
        None,
        cli=_mosaic("--fov", "60", "--keyframe-overlap", "1.5"),
        cli_words=("--keyframe-overlap",),
    ),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    return Files(tmp_path_factory.mktemp("bad_inputs"))


API_ROWS = [
    pytest.param(row, id=row.id, marks=[pytest.mark.xfail(reason=row.pending)] if row.pending else [])
    for row in ROWS
    if row.api is not None
]
CLI_ROWS = [pytest.param(row, id=row.id) for row in ROWS if row.cli is not None]


@pytest.mark.parametrize("row", API_ROWS)
def test_python_api(row: Bad, files: Files) -> None:
    with pytest.raises(row.error) as raised:
        row.api(files)
    message = str(raised.value)
    missing = [word for word in row.words if word not in message]
    assert not missing, f"{row.id}: the message {message!r} does not name {missing}"


@pytest.mark.parametrize("row", CLI_ROWS)
def test_command_line(row: Bad, files: Files, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(files.folder)
    before = {path.name for path in files.folder.iterdir()}
    assert main(row.cli(files)) == 2, f"{row.id}: expected exit status 2"
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("kornia-lk: error: "), f"{row.id}: stderr {captured.err!r}"
    assert "Traceback" not in captured.err
    words = row.cli_words if row.cli_words is not None else row.words
    missing = [word for word in words if word not in lines[0]]
    assert not missing, f"{row.id}: the line {lines[0]!r} does not name {missing}"
    assert {path.name for path in files.folder.iterdir()} == before, f"{row.id}: an output was created"


def test_the_table_is_large() -> None:
    both = sum(row.api is not None and row.cli is not None for row in ROWS)
    assert len(ROWS) >= 40 and len({row.id for row in ROWS}) == len(ROWS)
    assert both >= 25, f"only {both} rows try both the Python API and the command line"
    assert len(API_ROWS) + len(CLI_ROWS) >= 80


def test_a_far_translation_is_a_warp_on_both_surfaces(files: Files, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    """A 1e30 px translation was called singular; it is a (far) warp, refused nowhere, that leaves the image."""
    far = torch.tensor([[1.0, 0.0, 1e30], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    result = kl.align(T, T, init=far[None], iterations=2)
    assert not bool(result.converged[0])
    monkeypatch.chdir(files.folder)
    np.savetxt(files.folder / "far.txt", far.double().numpy())
    assert main(["align", files["a.png"], files["b.png"], "--init", "far.txt", "--iterations", "2"]) == 0
    assert "converged: no" in capsys.readouterr().out
