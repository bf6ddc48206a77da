"""The paper's convergence-basin experiments on real data: lighting (webcam time-lapses) and blur.

Usage::

    .venv/bin/python benchmarks/bench_basins.py [--only lighting|blur] [--scenes chamonix,courbevoie,mexico]
                                                [--pyramids rgb,sift,vgg16] [--grid 11] [--iterations 1000]
                                                [--stall 0.5|none] [--ecc out/ecc/ecc_basins.json]
                                                [--out out/basins] [--markdown FILE] [--threads T]

Lighting: for each webcam scene, three frames of clearly different lighting (``_common.BASIN.frames``), resized to
224x224, every ordered pair (a frame with itself included, as a control), rotation warp with ``K`` from a 60 degree
field of view, 11x11 pan/tilt starts over +-0.2 rad, up to 1000 iterations per level, success within 0.07 rad: the
basin per level alone and for the whole coarse-to-fine schedule (``kornia-lk basin`` does the same for any frames).

Blur: the courbevoie midday frame against a copy blurred by a Gaussian of sigma 4 px, both ways (rotation warp as
above); and ``oxford/bikes`` image 1 against image 6 (defocus) at 320x224 with the homography warp, 11x11 starts
offsetting the ground truth's translation by +-40 px, success below 3 px mean corner error.

Each study writes ``OUT/<name>/basins.json`` and the figure ``OUT/<name>/basins.png``; an ECC run of
``benchmarks/bench_basin_ecc.py`` on the same grids is merged into the figures and tables when ``--ecc`` names its
JSON. Times are wall-clock seconds of this process (feature extraction and basins, per method). Ctrl-C stops after
writing what finished.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import torch
from _common import (
    BASIN,
    DATA_ROOT,
    load_average,
    load_oxford_pair,
    load_resized,
)
from torch import Tensor
from tqdm import tqdm

from kornia_lk.evaluation import (
    basin_study,
    blurred_pairs,
    grid_values,
    mean_areas,
    plot_basin_study,
    study_markdown,
    study_pyramids,
)
from kornia_lk.io import write_atomic
from kornia_lk.warps import Homography, Rotation, intrinsics_from_fov


def frame_labels() -> dict[str, str]:
    """Panel labels: each frame's lighting, and that of the blurred copy."""
    labels = {name: text for frames in BASIN.frames.values() for name, text in frames.items()}
    name = BASIN.blur_frame[1]
    return {
        **labels,
        f"{name}_blur{BASIN.blur_sigma:g}": f"{labels[name]}, blurred",
        "bikes1": "bikes 1",
        "bikes6": "bikes 6",
    }


def webcam_frames(scene: str) -> dict[str, Tensor]:
    """The scene's three frames, resized to ``BASIN.size``: stem -> ``(1, 3, h, w)``."""
    folder = DATA_ROOT / "webcam" / scene
    return {name: load_resized(folder / f"{name}.png", BASIN.size) for name in BASIN.frames[scene]}


def rotation_study(args: argparse.Namespace, name: str, frames: dict, pairs: list | None, bar: tqdm) -> dict:
    """A basin study of ``pairs`` of ``frames`` on the pan/tilt rotation grid around the identity."""
    warp = Rotation(intrinsics_from_fov(BASIN.fov, *BASIN.size))
    return basin_study(
        frames,
        study_pyramids(args.pyramids, "hed", crop=args.crop),
        warp,
        torch.zeros(3),
        args.out / name,
        progress=lambda label: bar.set_postfix_str(f"{name} {label}"),
        pairs=pairs,
        settings={"fov": BASIN.fov, "crop": args.crop},
        extent=0.2,
        n=args.grid,
        iterations=args.iterations,
        threshold=0.07,
        stall=args.stall,
    )


def speed_study(args: argparse.Namespace, bar: tqdm) -> dict:
    """The timing case: one pair (courbevoie midday -> night), VGG-16 alone, all 13 levels and the whole schedule
    (with ``--grid`` and ``--iterations``, 11 and 1000 by default)."""
    frames = webcam_frames("courbevoie")
    pair = ("20140402_132703", "20140604_025707")
    args = argparse.Namespace(**{**vars(args), "pyramids": ["vgg16"]})
    return rotation_study(args, "speed", {name: frames[name] for name in pair}, [pair], bar)


def bikes_study(args: argparse.Namespace, bar: tqdm) -> dict:
    """oxford/bikes 1 -> 6 with the homography warp, starts offsetting the truth's translation."""
    first, sixth, truth = load_oxford_pair("bikes", 6, BASIN.bikes_size)
    frames = {"bikes1": first, "bikes6": sixth}
    warp = Homography()
    return basin_study(
        frames,
        study_pyramids(args.pyramids, "hed", crop=args.crop),
        warp,
        warp.from_matrix(truth[None])[0],
        args.out / "blur_bikes",
        progress=lambda label: bar.set_postfix_str(f"bikes {label}"),
        pairs=[("bikes1", "bikes6")],
        settings={"crop": args.crop},
        axes=(2, 5),
        values=grid_values(None, BASIN.bikes_extent, args.grid),
        iterations=args.iterations,
        threshold=BASIN.bikes_threshold,
        stall=args.stall,
    )


#: ECC benchmark pair names of the blur experiment -> this study's.
ECC_PAIR_NAMES = {
    "courbevoie_sharp->courbevoie_blur": f"{BASIN.blur_frame[1]}->{BASIN.blur_frame[1]}_blur{BASIN.blur_sigma:g}",
    "courbevoie_blur->courbevoie_sharp": f"{BASIN.blur_frame[1]}_blur{BASIN.blur_sigma:g}->{BASIN.blur_frame[1]}",
}


def merge_ecc(document: dict, ecc: dict | None) -> dict:
    """The study with the ECC records of the same pairs added (figures and tables compare them side by side)."""
    if not ecc:
        return document
    merged = json.loads(json.dumps(document))
    records = {ECC_PAIR_NAMES.get(pair, pair): record for pair, record in ecc.get("pairs", {}).items()}
    for pair, record in merged["pairs"].items():
        record.update(records.get(pair, {}))
    return merged


def timing_lines(name: str, document: dict, seconds: float) -> list[str]:
    parts = [
        f"{method} {t['features_s']:.1f} s features + {t['basins_s']:.0f} s basins"
        + (f" (CPU {t['features_cpu_s']:.1f} + {t['basins_cpu_s']:.0f} s)" if "basins_cpu_s" in t else "")
        for method, t in document.get("timing", {}).items()
    ]
    return [f"- {name}: {seconds / 60:.1f} min in all ({'; '.join(parts)})"]


def whole_and_best(document: dict) -> list[str]:
    """One line per method: mean coarse-to-fine basin and the best single level, over pairs of different frames."""
    lines = []
    rows = mean_areas(document)
    for method in dict.fromkeys(row["method"] for row in rows):
        mine = [row for row in rows if row["method"] == method]
        whole = next((row["mean"] for row in mine if row["level"] is None), float("nan"))
        best = max((row for row in mine if row["level"] is not None), key=lambda row: row["mean"])
        lines.append(f"  {method}: whole {whole:.2f}, best level {best['name']} {best['mean']:.2f}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=("lighting", "blur", "speed"), default=None)
    parser.add_argument("--pairs", choices=("all", "distinct"), default="all", help="lighting pairs (all: with self)")
    parser.add_argument("--scenes", default=",".join(BASIN.frames))
    parser.add_argument("--pyramids", default="rgb,sift,vgg16")
    parser.add_argument("--grid", type=int, default=11)
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--stall", default="0.5", help="stall fraction, or 'none'")
    parser.add_argument("--ecc", type=Path, default=Path("out/ecc/ecc_basins.json"))
    parser.add_argument("--out", type=Path, default=Path("out/basins"))
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--crop", type=int, default=0, help="VGG-16 border crop in level pixels (CroppedPyramid)")
    parser.add_argument("--report-only", action="store_true", help="tables and figures from OUT/*/basins.json")
    parser.add_argument("--reverse", action="store_true", help="run the lighting pairs in reverse order")
    args = parser.parse_args(argv)
    if not DATA_ROOT.exists():
        print(f"skipped: {DATA_ROOT} not found (the shared data folder beside the checkout is absent)")
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    args.pyramids = [name.strip() for name in args.pyramids.split(",") if name.strip()]
    args.stall = None if args.stall == "none" else float(args.stall)
    scenes = [scene.strip() for scene in args.scenes.split(",") if scene.strip()]
    ecc = json.loads(args.ecc.read_text()) if args.ecc and args.ecc.is_file() else None
    studies: dict[str, tuple[dict, float]] = {}
    jobs: list[tuple[str, Any]] = []
    if args.only in (None, "lighting"):

        def lighting(bar: tqdm, scene: str) -> dict:
            frames = webcam_frames(scene)
            pairs = [(t, r) for t in frames for r in frames if args.pairs == "all" or t != r]
            pairs = pairs[::-1] if args.reverse else pairs
            return rotation_study(args, scene, frames, pairs, bar)

        jobs += [(scene, lambda bar, s=scene: lighting(bar, s)) for scene in scenes]
    if args.only == "speed":
        jobs += [("speed", lambda bar: speed_study(args, bar))]
    if args.only in (None, "blur"):
        scene, frame = BASIN.blur_frame

        def blur_webcam(bar: tqdm) -> dict:
            frames = {frame: webcam_frames(scene)[frame]}
            return rotation_study(args, "blur_webcam", frames, blurred_pairs(frames, BASIN.blur_sigma), bar)

        jobs += [("blur_webcam", blur_webcam), ("blur_bikes", lambda bar: bikes_study(args, bar))]
    lines = [
        f"Machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, load {load_average()[0]:.1f} at start; grid {args.grid}x{args.grid}, "
        f"{args.iterations} iterations, stall {args.stall}"
    ]
    if args.report_only:
        lines = ["Settings of each study: see its basins.json (`settings`)."]
        jobs = [(name, lambda bar, n=name: json.loads((args.out / n / "basins.json").read_text())) for name, _ in jobs]
        jobs = [(name, job) for name, job in jobs if (args.out / name / "basins.json").is_file()]
    bar = tqdm(total=len(jobs), desc="studies", unit="study")
    try:
        for name, job in jobs:
            started = time.perf_counter()
            document = job(bar)
            studies[name] = (document, time.perf_counter() - started)
            merged = merge_ecc(document, ecc)
            figure = plot_basin_study(merged, args.out / name / "basins.png", title=name, labels=frame_labels())
            import matplotlib.pyplot as plt

            plt.close(figure)
            bar.update(1)
    except KeyboardInterrupt:
        print("interrupted: finished studies are reported below", file=sys.stderr)
    bar.close()
    lines.append("")
    for name, (document, seconds) in studies.items():
        pairs = {method for record in document["pairs"].values() for method in record}
        counts = ", ".join(f"{m} {sum(m in r for r in document['pairs'].values())}" for m in sorted(pairs))
        seconds = (
            sum(t["features_s"] + t["basins_s"] for t in document["timing"].values()) if args.report_only else seconds
        )
        lines += [*timing_lines(name, document, seconds), f"  pairs per method: {counts}"]
        lines += whole_and_best(merge_ecc(document, ecc))
    lighting = {
        name: merge_ecc(doc, ecc) for name, (doc, _) in studies.items() if name in BASIN.frames or name == "speed"
    }
    blur = {name: merge_ecc(doc, ecc) for name, (doc, _) in studies.items() if name.startswith("blur")}
    for title, group in (
        ("Lighting: mean basin area over the 6 pairs of different frames", lighting),
        ("Blur: mean basin area over the blur pairs", blur),
    ):
        if group:
            lines += ["", f"### {title}", "", study_markdown(group, methods=[*args.pyramids, "ecc"])]
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        write_atomic(args.markdown, text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
