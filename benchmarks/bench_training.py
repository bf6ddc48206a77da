"""Pretrained vs fine-tuned VGG-16 on scenes never seen in training: convergence basins of the same levels.

Held out from every training configuration of ``examples/train_vgg16.yaml``:

- webcam ``courbevoie`` (fixed camera, lighting change): the three basin-study frames, the six ordered pairs, a
  pan/tilt rotation grid around the identity (``K R K^-1``, 60 degree field of view, 224 x 224), success below
  0.02 rad;
- Oxford ``leuven`` (lighting), ``bikes`` (blur) and HPatches ``v_churchill`` (viewpoint): image 1 to images 2, 4
  and 6 (churchill: 2, 3, 4), a homography grid of the truth's translation offset by up to +-``--extent`` pixels,
  success below 1 px mean corner error.

For each pair and pyramid the basin of each level alone and of the whole coarse-to-fine schedule (the area: the
fraction of the grid that converges). Both pyramids are built with the same levels, precision and solver settings;
only the weights differ. ``--baseline`` measures the pretrained pyramid alone (the numbers to beat, before
training).

Run::

    python benchmarks/bench_training.py --checkpoint out/train/checkpoints/best.ckpt \\
        --json out/bench_training.json --markdown out/bench_training.md
"""

from __future__ import annotations

import argparse
import concurrent.futures
import itertools
import multiprocessing
import resource
import statistics
import sys
import time
from pathlib import Path

import torch
from _common import BASIN, BUNDLED, DATA_ROOT, Report, environment, load_resized, shared_data_absent, write_outputs
from tqdm import tqdm

from kornia_lk.evaluation import convergence_basin, grid_values
from kornia_lk.io import load_image, load_matrix
from kornia_lk.pyramids import VGG16Pyramid
from kornia_lk.training import load_pyramid, read_metadata
from kornia_lk.warps import Homography, Rotation

ROTATION_THRESHOLD = 0.02  # radians
PIXEL_THRESHOLD = 1.0  # mean corner error, pixels
LOOSE_ROTATION_THRESHOLD = 0.07  # the basin studies' threshold, radians
LOOSE_PIXEL_THRESHOLD = 3.0  # the basin studies' Oxford threshold, pixels
HOMOGRAPHY_SIZE = (224, 320)  # (h, w) of the Oxford and HPatches pairs (churchill: portrait, (320, 224))


def webcam_pairs(scene: str) -> list[dict]:
    """The ordered pairs of the basin-study frames of a webcam scene, truth the identity rotation."""
    folder = DATA_ROOT / "webcam" / scene
    frames = {stem: load_resized(folder / f"{stem}.png", BASIN.size) for stem in BASIN.frames[scene]}
    pairs = []
    for a, b in itertools.permutations(frames, 2):
        pairs.append(
            {"set": f"webcam {scene}", "name": f"{a[4:8]}->{b[4:8]}", "template": frames[a], "reference": frames[b]}
        )
    return pairs


def homography_pairs(kind: str, scene: str, targets: tuple[int, ...]) -> list[dict]:
    """Image 1 to each target of an Oxford (``kind="oxford"``) or HPatches scene, with the truth rescaled to the
    resized images (corners to corners)."""
    folder = DATA_ROOT / kind / scene
    first = folder / ("img1.ppm" if kind == "oxford" else "1.ppm")
    full = load_image(first).shape[-2:]
    size = HOMOGRAPHY_SIZE if full[1] >= full[0] else HOMOGRAPHY_SIZE[::-1]
    scale = torch.diag(torch.tensor([size[1] / full[1], size[0] / full[0], 1.0], dtype=torch.float64))
    template = load_resized(first, size)
    pairs = []
    for target in targets:
        image = folder / (f"img{target}.ppm" if kind == "oxford" else f"{target}.ppm")
        truth_file = folder / (f"H1to{target}p" if kind == "oxford" else f"H_1_{target}")
        truth = (scale @ load_matrix(truth_file).double() @ torch.linalg.inv(scale)).float()
        pairs.append(
            {
                "set": scene,
                "name": f"1->{target}",
                "template": template,
                "reference": load_resized(image, size),
                "truth": truth,
            }
        )
    return pairs


def basin(pyramid: VGG16Pyramid, pair: dict, args: argparse.Namespace) -> dict:
    """Areas per level and of the whole schedule on one pair."""
    alone = None if pair["set"].split()[-1] in args.levels_alone else []
    fine = float("nan")
    with torch.inference_mode():
        template, reference = pyramid(pair["template"]), pyramid(pair["reference"])
        if "truth" in pair:
            warp = Homography()
            truth = warp.from_matrix(pair["truth"][None])[0]
            values = grid_values(None, args.extent, args.grid)
            settings = {"axes": (2, 5), "values": values, "threshold": PIXEL_THRESHOLD}
        else:
            warp, truth = Rotation.from_fov(BASIN.fov, *BASIN.size), torch.zeros(3)
            settings = {"extent": args.rotation_extent, "n": args.grid, "threshold": ROTATION_THRESHOLD}
            if args.fine_extent > 0:  # the finest level alone on a grid its small basin can show
                fine_settings = {**settings, "extent": args.fine_extent}
                fine_result = convergence_basin(
                    template, reference, warp, truth, iterations=args.iterations, stall=args.stall,
                    levels=[0], whole=False, **fine_settings,
                )  # fmt: skip
                fine = float(fine_result.area[0])
        result = convergence_basin(
            template, reference, warp, truth, iterations=args.iterations, stall=args.stall, levels=alone, **settings
        )
    loose = LOOSE_PIXEL_THRESHOLD if "truth" in pair else LOOSE_ROTATION_THRESHOLD
    return {
        "whole": float(result.whole_area),
        "whole_loose": float((result.whole_error < loose).float().mean()),
        "levels": {
            name: float(area) if alone is None else float("nan")
            for name, area in zip(result.names, result.area, strict=True)
        },
        "fine": fine,
        "median_error": float(result.whole_error.median()),
    }


def step_throughput(args: argparse.Namespace, levels: list[str], weights: str) -> list[list[object]]:
    """Training steps (forward, backward, AdamW) of the example configuration at 224 x 224: seconds per step, pairs
    per second and the step's peak memory. Each batch size runs in a fresh process, whose peak resident set over
    the steps, less its resident set before the first step, is the step's memory."""
    rows = []
    context = multiprocessing.get_context("spawn")
    for batch_size in args.batch_sizes:
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=context) as pool:
            job = pool.submit(_time_steps, batch_size, levels, weights, args.train_iterations, args.repeats)
            seconds, peak = job.result()
        rows.append([batch_size, seconds, batch_size / seconds, peak / 2**20])
    return rows


def _resident_bytes() -> int:
    """The process's resident set now (Linux ``/proc/self/statm``)."""
    return int(Path("/proc/self/statm").read_text().split()[1]) * resource.getpagesize()


def _time_steps(batch_size: int, levels: list[str], weights: str, iterations: list[int], repeats: int) -> tuple:
    """Median seconds of a training step and the peak memory growth in bytes (one process, one batch size)."""
    from kornia_lk.training import AlignmentModule, SyntheticPairs

    torch.set_grad_enabled(True)
    pairs = SyntheticPairs(
        [BUNDLED / "graf1.jpg", BUNDLED / "leuven1.jpg"], warp="rotation", magnitude=(0.0, 0.25), pairs_per_image=8
    )
    batch = torch.utils.data.default_collate([pairs[i] for i in range(batch_size)])
    module = AlignmentModule(levels=levels, weights=weights, warp="rotation", iterations=iterations)
    optimizer = module.configure_optimizers()
    before = _resident_bytes()
    times = []
    for repeat in range(repeats + 1):  # the first is a warm-up
        started = time.perf_counter()
        terms, _ = module.step(batch)
        optimizer.zero_grad()
        terms.total.backward()
        optimizer.step()
        if repeat:
            times.append(time.perf_counter() - started)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - before  # ru_maxrss: KiB on Linux
    return statistics.median(times), max(peak, 0)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, help="a kornia-lk train checkpoint (.ckpt) of a VGG-16 pyramid")
    parser.add_argument("--baseline", action="store_true", help="only the pretrained pyramid (no checkpoint)")
    parser.add_argument("--levels", nargs="+", help="levels (default: the checkpoint's, else relu2_2 relu3_3)")
    parser.add_argument("--weights", default=None, help="pretrained weights (default: the checkpoint's, else hed)")
    parser.add_argument("--grid", type=int, default=7, help="grid points per axis")
    parser.add_argument("--extent", type=float, default=24.0, help="homography grid half-width, pixels")
    parser.add_argument("--rotation-extent", type=float, default=0.25, help="rotation grid half-width, radians")
    parser.add_argument(
        "--fine-extent", type=float, default=0.05, help="half-width of the finest level's own rotation grid (0: off)"
    )
    parser.add_argument("--iterations", type=int, default=100, help="iteration cap per level")
    parser.add_argument("--stall", type=float, default=0.5, help="stall rule (see convergence_basin)")
    parser.add_argument("--only", nargs="+", default=["courbevoie", "leuven", "bikes", "v_churchill"])
    parser.add_argument(
        "--levels-alone", nargs="*", default=["courbevoie"], help="sets whose levels also run alone (slower)"
    )
    parser.add_argument("--throughput", action="store_true", help="time training steps instead of the basins")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4], help="batch sizes timed")
    parser.add_argument("--train-iterations", type=int, nargs="+", default=[5, 10], help="LK iterations per level")
    parser.add_argument("--repeats", type=int, default=5, help="timed training steps per batch size")
    parser.add_argument("--figure", type=Path, help="bar chart of the whole-schedule areas (PNG)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--markdown", type=Path)
    args = parser.parse_args(argv)
    if not args.baseline and not args.throughput and args.checkpoint is None:
        parser.error("pass --checkpoint FILE, or --baseline for the pretrained pyramid alone")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if shared_data_absent():
        return 0
    torch.set_grad_enabled(False)
    meta = read_metadata(args.checkpoint) if args.checkpoint else {}
    levels = args.levels or meta.get("levels") or ["relu2_2", "relu3_3"]
    weights = args.weights or meta.get("weights") or "hed"
    if args.throughput:
        report = Report()
        report.heading("Training throughput, VGG-16 " + ", ".join(levels) + ", rotation warp, 224 x 224, bf16")
        report.note(f"LK iterations per level {args.train_iterations}; median of {args.repeats} steps; {weights}")
        rows = step_throughput(args, levels, weights)
        report.table("one training step", ["batch", "s / step", "pairs / s", "peak memory of the step, MiB"], rows)
        write_outputs({"environment": environment(), "throughput": rows}, report, args.json, args.markdown)
        return 0
    pyramids = {"pretrained": VGG16Pyramid(levels=levels, weights=weights).eval()}
    if args.checkpoint:
        pyramids["fine-tuned"] = load_pyramid(args.checkpoint, levels=levels)
    loaders = {
        "courbevoie": lambda: webcam_pairs("courbevoie"),
        "leuven": lambda: homography_pairs("oxford", "leuven", (2, 4, 6)),
        "bikes": lambda: homography_pairs("oxford", "bikes", (2, 4, 6)),
        "v_churchill": lambda: homography_pairs("hpatches", "v_churchill", (2, 3, 4)),
    }
    pairs = [pair for name in args.only for pair in loaders[name]()]
    rows, started = [], time.perf_counter()
    with tqdm(total=len(pairs) * len(pyramids), desc="basins", file=sys.stderr) as bar:
        for pair in pairs:
            for name, pyramid in pyramids.items():
                rows.append({"set": pair["set"], "pair": pair["name"], "pyramid": name, **basin(pyramid, pair, args)})
                bar.update()
    report = Report()
    report.heading("Pretrained vs fine-tuned VGG-16, held-out scenes")
    report.note(
        f"levels {', '.join(levels)}; weights {weights}; checkpoint {args.checkpoint}; grid {args.grid}x{args.grid}, "
        f"{args.iterations} iterations per level, stall {args.stall}; rotations +-{args.rotation_extent} rad "
        f"(success < {ROTATION_THRESHOLD} rad; loose: < {LOOSE_ROTATION_THRESHOLD} rad), homographies "
        f"+-{args.extent} px on the translation (success < {PIXEL_THRESHOLD} px; loose: < {LOOSE_PIXEL_THRESHOLD} px); "
        f"median error: median over the grid of the whole schedule's final error; {time.perf_counter() - started:.0f} s"
    )
    names = list(pyramids)
    keys = ["whole", "whole_loose", *levels, "fine"]
    titles = {"whole": "whole", "whole_loose": "whole (loose)", "fine": f"{levels[0]} +-{args.fine_extent} rad"}
    headers = ["set", "pair", *[f"{titles.get(key, key)} {n}" for key in keys for n in names], "median error"]
    table = []
    for (pair_set, pair_name), group in itertools.groupby(rows, key=lambda r: (r["set"], r["pair"])):
        group = {row["pyramid"]: row for row in group}
        errors = " / ".join(f"{group[n]['median_error']:.3g}" for n in names)
        table.append([pair_set, pair_name, *[100 * _value(group[n], key) for key in keys for n in names], errors])
    report.table("basin area, % of the grid (median error: pixels or radians, per pyramid)", headers, table)
    summary = []
    for pair_set in dict.fromkeys(row["set"] for row in rows):
        cells = [pair_set]
        for key in keys:
            for n in names:
                cells.append(100 * statistics.fmean(_of(rows, pair_set, n, key)))
        cells.append(" / ".join(f"{statistics.median(_errors(rows, pair_set, n)):.3g}" for n in names))
        summary.append(cells)
    report.table("mean basin area per set, %", ["set", *headers[2:]], summary)
    write_outputs({"environment": environment(), "rows": rows, "levels": levels}, report, args.json, args.markdown)
    if args.figure is not None:
        plot(rows, args.figure)
    return 0


def plot(rows: list[dict], path: Path) -> None:
    """Bars of the mean whole-schedule basin area per held-out set, strict and loose threshold, per pyramid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(dict.fromkeys(row["set"] for row in rows))
    pyramids = list(dict.fromkeys(row["pyramid"] for row in rows))
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    width = 0.8 / len(pyramids)
    for axis, key, title in zip(axes, ("whole", "whole_loose"), ("strict threshold", "loose threshold"), strict=True):
        for offset, name in enumerate(pyramids):
            heights = [100 * statistics.fmean(_of(rows, pair_set, name, key)) for pair_set in sets]
            positions = [index + (offset - (len(pyramids) - 1) / 2) * width for index in range(len(sets))]
            axis.bar(positions, heights, width, label=name)
        axis.set_xticks(range(len(sets)), [pair_set.replace("webcam ", "") for pair_set in sets])
        axis.set_title(f"whole schedule, {title}")
        axis.set_ylim(0, 100)
    axes[0].set_ylabel("basin area, % of the grid")
    axes[0].legend()
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(path.name + ".tmp.png")
    figure.savefig(temporary, dpi=110)
    plt.close(figure)
    temporary.replace(path)


def _value(row: dict, key: str) -> float:
    """A row's area of ``key``: ``"whole"``, ``"whole_loose"``, ``"fine"`` or a level name."""
    return row[key] if key in row else row["levels"][key]


def _of(rows: list[dict], pair_set: str, pyramid: str, key: str) -> list[float]:
    """The areas of ``key`` of one pyramid over the pairs of one set."""
    return [_value(row, key) for row in rows if row["set"] == pair_set and row["pyramid"] == pyramid]


def _errors(rows: list[dict], pair_set: str, pyramid: str) -> list[float]:
    return [row["median_error"] for row in rows if row["set"] == pair_set and row["pyramid"] == pyramid]


if __name__ == "__main__":
    sys.exit(main())
