"""Real photo sets: frames registered and time per frame of kornia-lk's rotation tracker (RGB and VGG-16, the global
search off and on) against OpenCV's ``cv2.Stitcher`` on the same frames.

The sets are under ``../shared/data/panoramas`` (the benchmark is skipped, with a message, when that folder is
absent): ``adobe_lowres`` halfdome (14 frames) and goldengate (6), ``openstitching`` weir_1..3, the ``vlfeat``
river and roofs pairs, and two sets of frames of different sizes, ``openstitching`` budapest1..6 (1142x806,
1140x808, 1143x806) and exposure_error_1, _2 (a landscape and a portrait photograph, exposed differently); frames
larger than ``--max-size`` are downscaled (antialiased) first, for both methods, a set of different sizes by one
factor (``_panorama_sets``). The tracker takes frames of different sizes on one canvas
(``RotationTracker(..., canvas=canvas_size(...))``, as ``kornia-lk mosaic`` does; the field of view spans the
canvas' width) and their panoramas are rendered with :func:`~kornia_lk.mosaic.render_frames`.

kornia-lk runs :class:`~kornia_lk.mosaic.RotationTracker` with the defaults of ``kornia-lk mosaic`` (the global
search on; ``search=False`` gives the tracker as it was before the search); the sets have no calibration, so, as in
``examples/mosaic_panorama.py``, every run is repeated at each field of view of ``--fovs`` and the one with the
highest sum of its tracked frames' qualities is kept (the first frame counts 1); ``--fov-of FILE`` takes instead the
fov an earlier RGB run (its ``--json``) chose for each set and search setting, so VGG-16 runs once per setting.
"registered" counts the tracked
frames of that run, the first included; "s/frame" is its tracking time (features included) over all frames of the
set, "search s" the time of all its field-of-view candidates. OpenCV registers what ``stitch`` keeps in its final
panorama (``Stitcher.component()``; none when ``stitch`` fails), in ``PANORAMA`` mode with its own defaults.
Panoramas of both go to ``--out`` (kornia-lk's of the search-on runs, with their coverage maps,
``<set>_<pyramid>_coverage.png``, and the fraction covered in the table; the weir set carries no licence, so keep
them out of the repository).

``--seams`` also fits exposure gains to each search-on panorama (:func:`~kornia_lk.mosaic.render_frames` or
``render_panorama`` with ``exposure="gain"``), writes it with gains and multi-band blending
(``<set>_<pyramid>_gain_multiband.png``) and a red/cyan overlay of each pair of consecutive tracked frames over their
overlap (``_overlay_<i>_<j>.png``), and reports each overlapping pair's mean absolute difference without and with the
gains.

``goldengate`` is held back: the search's defaults were not tuned on it, and it is reported in a table of its own;
so are ``budapest`` and ``exposure_error``, added after the tracker's settings were fixed.

``--refinement`` measures instead the joint refinement of the keyframe rotations
(:func:`~kornia_lk.mosaic.consistency.refine_map`) on each set: ``cv2.Stitcher`` runs first and gives its cameras
(``Stitcher.cameras()``: rotation and focal length of every frame it kept, after its bundle adjustment); the tracker
runs once (global search on) at the field of view of OpenCV's median focal length (across the canvas' width for
frames of different sizes), so that the two sets of rotations
are comparable, and its poses before and after the refinement are compared with OpenCV's: the mean and largest
angle of ``(R_i^T R_j)^T C_i^T C_j`` over every pair of frames both registered (``R`` ours, ``C`` OpenCV's;
independent of either world frame). Both panoramas go to ``--out`` (``<set>_<pyramid>_tracked.png`` and
``_refined.png``).

Run: ``python benchmarks/bench_panoramas.py [--sets halfdome,goldengate,weir,river,roofs,budapest,exposure_error]
[--pyramids rgb,vgg16]
[--fovs 30,40,50,60] [--fov-of F] [--max-size 480] [--no-opencv] [--seams] [--refinement] [--out out/panoramas]
[--threads 1]
[--markdown F] [--json F]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import Report, environment, load_average, shared_data_absent, write_outputs
from _panorama_sets import (
    GROUPS,
    SETS,
    frame_canvas,
    group,
    load_set,
    pairwise_degrees,
    render,
    seam_figures,
    set_size,
    to_bgr,
)
from torch import Tensor
from tqdm import tqdm

from kornia_lk.io import save_image
from kornia_lk.mosaic import RotationTracker, TrackerConfig, coverage_image, coverage_record
from kornia_lk.mosaic.consistency import refine_map


def track(frames: list[Tensor], pyramid: Any, fov: float, search: bool) -> dict[str, Any]:
    """One run of the tracker over the frames at one field of view (across the canvas for different sizes)."""
    config = TrackerConfig(fov=fov, search=search)
    tracker = RotationTracker(pyramid=pyramid, config=config, canvas=frame_canvas(frames))
    start = time.perf_counter()
    results = [tracker.track(frame) for frame in frames]
    seconds = time.perf_counter() - start
    score = sum(r.quality if i else 1.0 for i, r in enumerate(results) if r.tracked)
    return {"fov": fov, "results": results, "tracker": tracker, "seconds": seconds, "score": score}


def chosen_fovs(path: Path | None) -> dict[tuple[str, bool], float]:
    """``{(set, search): fov}`` chosen by the RGB runs of an earlier ``--json`` file (``--fov-of``), or empty."""
    if path is None:
        return {}
    sets = json.loads(path.read_text())["sets"]
    return {(name, search): run[key]["fov"] for name, run in sets.items() for key, search in
            (("rgb", False), ("rgb_search", True)) if key in run}  # fmt: skip


def run_kornia(frames: list[Tensor], pyramid: Any, fovs: list[float], search: bool, label: str) -> dict[str, Any]:
    """Every field of view of ``fovs``; the best-scoring run with its counts."""
    trials = [track(frames, pyramid, fov, search) for fov in tqdm(fovs, desc=label, unit="fov", leave=False)]
    best = max(trials, key=lambda trial: trial["score"])
    found = [r.found for r in best["results"]]
    tracked = [r.quality for r in best["results"][1:] if r.tracked]
    return {
        **best,
        "registered": sum(r.tracked for r in best["results"]),
        "searched": found.count("searched"),
        "relocalised": found.count("relocalised"),
        "lost_frames": [i for i, f in enumerate(found) if f == "lost"],
        "mean_quality": sum(tracked) / len(tracked) if tracked else float("nan"),
        "attempts": sum(r.attempts for r in best["results"]),
        "search_seconds": sum(trial["seconds"] for trial in trials),
        "candidates": {trial["fov"]: sum(r.tracked for r in trial["results"]) for trial in trials},
    }


def run_opencv(frames: list[Tensor], threads: int | None) -> dict[str, Any]:
    """``cv2.Stitcher`` (``PANORAMA``) on the same frames: status, frames kept, seconds, the panorama (BGR)."""
    import cv2

    if threads is not None:
        cv2.setNumThreads(threads)
    images = to_bgr(frames)
    stitcher = cv2.Stitcher.create(cv2.Stitcher_PANORAMA)
    start = time.perf_counter()
    status, panorama = stitcher.stitch(images)
    seconds = time.perf_counter() - start
    names = {getattr(cv2, n): n.removeprefix("Stitcher_") for n in dir(cv2) if n.startswith("Stitcher_ERR")}
    names[cv2.Stitcher_OK] = "OK"
    registered = len(np.asarray(stitcher.component()).reshape(-1)) if status == cv2.Stitcher_OK else 0
    return {"status": names.get(status, str(status)), "registered": registered, "seconds": seconds, "image": panorama}


def opencv_cameras(frames: list[Tensor]) -> tuple[dict[int, np.ndarray], float | None]:
    """``cv2.Stitcher``'s rotation of every frame it kept (``{index: (3, 3)}``) and its median focal length."""
    import cv2

    images = to_bgr(frames)
    stitcher = cv2.Stitcher.create(cv2.Stitcher_PANORAMA)
    if stitcher.stitch(images)[0] != cv2.Stitcher_OK:
        return {}, None
    kept = np.asarray(stitcher.component()).reshape(-1)
    cameras = stitcher.cameras()
    rotations = {int(i): np.asarray(camera.R, dtype=np.float64) for i, camera in zip(kept, cameras, strict=True)}
    return rotations, float(np.median([camera.focal for camera in cameras]))


def run_refinement(name: str, frames: list[Tensor], pyramid: str, out: Path) -> tuple[list[object], dict[str, Any]]:
    """The tracker at OpenCV's focal length (across the canvas for frames of different sizes), before and after the
    refinement, against OpenCV's cameras."""
    cameras, focal = opencv_cameras(frames)
    canvas = frame_canvas(frames)
    width = frames[0].shape[-1] if canvas is None else canvas[1]
    fov = float(np.degrees(2.0 * np.arctan(width / 2.0 / focal))) if focal else 40.0
    tracker = RotationTracker(pyramid=pyramid, config=TrackerConfig(fov=fov), canvas=canvas)
    start = time.perf_counter()
    results = [tracker.track(frame) for frame in frames]
    seconds = time.perf_counter() - start

    def poses() -> dict[int, np.ndarray]:
        return {r.index: r.rotation.double().numpy() for r in tracker.history if r.tracked}

    def picture(suffix: str) -> None:
        chosen = [r.index for r in tracker.history if r.tracked]
        rotations = torch.stack([tracker.history[i].rotation for i in chosen])
        panorama = render([frames[i] for i in chosen], rotations, tracker.K, canvas)
        save_image(out / f"{name}_{pyramid}_{suffix}.png", panorama.image)

    before = pairwise_degrees(poses(), cameras)
    picture("tracked")
    start = time.perf_counter()
    refinement = refine_map(tracker)
    refine_seconds = time.perf_counter() - start
    after = pairwise_degrees(poses(), cameras)
    picture("refined")
    record = refinement.record() if refinement is not None else {}
    nan = float("nan")
    registered = sum(r.tracked for r in results)
    row = [
        name,
        pyramid,
        round(fov, 2),
        f"{registered} / {len(frames)}",
        len(cameras),
        f"{record.get('pairs_accepted', 0)} / {record.get('pairs_aligned', 0)}",
        record.get("loop_edges", 0),
        f"{record.get('mean_edge_degrees_before', nan):.3f} -> {record.get('mean_edge_degrees_after', nan):.3f}",
        f"{before[0]:.3f} -> {after[0]:.3f}",
        f"{before[1]:.3f} -> {after[1]:.3f}",
        seconds / len(frames),
        refine_seconds,
    ]
    extra = {"opencv_mean_before": before[0], "opencv_mean_after": after[0], "opencv_max_before": before[1]}
    extra |= {"opencv_max_after": after[1], "seconds": seconds, "refine_seconds": refine_seconds}
    extra |= {"frames_tracked": sorted(poses()), "opencv_frames": sorted(cameras)}
    return row, {"fov": fov, "registered": registered, "opencv_registered": len(cameras), **record, **extra}


def _panorama(run: dict[str, Any], frames: list[Tensor], out: Path, stem: str, seams: bool) -> str:
    """Write the run's panorama and its coverage map (``_coverage.png``, the figures into ``run["coverage"]``;
    ``--seams``: also its gains and overlaps, into ``run["seams"]``); its ``WxH`` and the fraction covered."""
    chosen = [i for i, r in enumerate(run["results"]) if r.tracked]
    rotations = torch.stack([run["results"][i].rotation for i in chosen])
    tracked, K, canvas = [frames[i] for i in chosen], run["tracker"].K, frame_canvas(frames)
    panorama = render(tracked, rotations, K, canvas)
    save_image(out / f"{stem}.png", panorama.image)
    save_image(out / f"{stem}_coverage.png", coverage_image(panorama.coverage))
    run["coverage"] = coverage_record(panorama.coverage)
    if seams:
        run["seams"] = seam_figures(tracked, rotations, K, canvas, out, stem)
        for pair in run["seams"]["pairs"]:
            pair["pair"] = [chosen[k] for k in pair["pair"]]
    return f"{panorama.size[1]}x{panorama.size[0]}, {run['coverage']['covered']:.0%} covered"


def _seam_lines(name: str, key: str, seams: dict[str, Any]) -> list[str]:
    gains = ", ".join(f"{gain:.3f}" for gain in seams["gains"])
    pairs = "; ".join(
        f"{a}-{b} ({pair['pixels']} px): {pair['none']:.3f} -> {pair['gain']:.3f}"
        for pair in seams["pairs"]
        for a, b in [pair["pair"]]
    )
    return [f"{name} {key}: gains {gains}; overlap |difference| without -> with gains: {pairs or 'no overlap'}"]


def _names(text: str, allowed: tuple[str, ...]) -> list[str]:
    names = [item.strip() for item in text.split(",") if item.strip()]
    if not names or any(name not in allowed for name in names):
        raise argparse.ArgumentTypeError(f"choose from {', '.join(allowed)} (comma-separated), got {text!r}")
    return names


def _fovs(text: str) -> list[float]:
    values = [float(item) for item in text.split(",") if item.strip()]
    if not values or any(not 0 < v < 180 for v in values):
        raise argparse.ArgumentTypeError(f"fields of view must be in (0, 180) degrees, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=lambda s: _names(s, tuple(SETS)), default=list(SETS), help="comma-separated")
    parser.add_argument("--pyramids", type=lambda s: _names(s, ("rgb", "vgg16")), default=["rgb", "vgg16"])
    parser.add_argument("--fovs", type=_fovs, default=_fovs("30,40,50,60"), help="candidate fovs (default: 30..60)")
    parser.add_argument(
        "--fov-of",
        type=Path,
        default=None,
        help="a --json file of an earlier RGB run: use the fov it chose per set and search setting (VGG-16 runs at "
        "RGB's fov, one run instead of one per candidate)",
    )
    parser.add_argument("--max-size", type=int, default=480, help="longer side of the frames (default: 480)")
    parser.add_argument("--no-opencv", action="store_true", help="leave out cv2.Stitcher")
    parser.add_argument(
        "--refinement",
        action="store_true",
        help="measure the joint refinement of the keyframe rotations against cv2.Stitcher's cameras instead",
    )
    parser.add_argument(
        "--seams",
        action="store_true",
        help="also fit exposure gains to each search-on panorama, write it with gains and multi-band blending and "
        "report each pair of frames' overlap difference without and with the gains",
    )
    parser.add_argument("--out", type=Path, default=Path("out/panoramas"), help="panoramas (default: out/panoramas)")
    parser.add_argument("--threads", type=int, default=None, help="torch and OpenCV threads (default: theirs)")
    parser.add_argument("--json", type=Path, default=None, help="write every measured number to this JSON file")
    parser.add_argument("--markdown", type=Path, default=None, help="write the printed tables to this Markdown file")
    args = parser.parse_args(argv)
    if shared_data_absent():
        return 0
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    fov_of = chosen_fovs(args.fov_of)
    report = Report(write=tqdm.write)
    if args.refinement:
        return _refinement_report(args, report)
    report.heading("Panoramas of real photo sets: frames registered and time per frame")
    fovs = f"those RGB chose in {args.fov_of}" if fov_of else str(args.fovs)
    report.line(f"load average at the start: {load_average()[0]:.2f}; fovs tried: {fovs}")
    rows: dict[str, list[list[object]]] = {key: [] for key in GROUPS}
    seam_notes: list[str] = []
    output: dict[str, Any] = {"environment": environment(), "fovs": args.fovs, "sets": {}}
    for name in tqdm(args.sets, desc="sets", unit="set"):
        paths, frames = load_set(name, args.max_size)
        size = set_size(frames)
        record: dict[str, Any] = {"frames": len(paths), "size": size}
        for pyramid in args.pyramids:
            for search in (False, True):
                label = f"{name} {pyramid} search {'on' if search else 'off'}"
                fovs = [fov_of[name, search]] if (name, search) in fov_of else args.fovs
                run = run_kornia(frames, pyramid, fovs, search, label)
                picture = ""
                if search:
                    picture = _panorama(run, frames, args.out, f"{name}_{pyramid}", args.seams)
                    if args.seams:
                        seam_notes += _seam_lines(name, pyramid, run["seams"])
                key = f"{pyramid}_search" if search else pyramid
                record[key] = {k: v for k, v in run.items() if k not in ("results", "tracker")}
                record[key]["found"] = [r.found for r in run["results"]]
                record[key]["quality"] = [r.quality for r in run["results"]]
                rows[group(name)].append(
                    [
                        name,
                        size,
                        f"kornia-lk {pyramid}",
                        "on" if search else "off",
                        f"{run['registered']} / {len(paths)}",
                        run["searched"] + run["relocalised"],
                        run["fov"],
                        run["mean_quality"],
                        run["seconds"] / len(paths),
                        run["search_seconds"],
                        picture,
                    ]
                )
        if not args.no_opencv:
            cv = run_opencv(frames, args.threads)
            picture = ""
            if cv["image"] is not None and cv["status"] == "OK":
                image = torch.from_numpy(cv["image"][..., ::-1].copy()).permute(2, 0, 1)[None].float() / 255.0
                save_image(args.out / f"{name}_opencv.png", image)
                picture = f"{image.shape[-1]}x{image.shape[-2]}"
            record["opencv"] = {k: v for k, v in cv.items() if k != "image"}
            rows[group(name)].append(
                [
                    name,
                    size,
                    "cv2.Stitcher",
                    cv["status"],
                    f"{cv['registered']} / {len(paths)}",
                    "",
                    "",
                    "",
                    cv["seconds"] / len(paths),
                    "",
                    picture,
                ]
            )
        output["sets"][name] = record
    headers = [
        "set",
        "size",
        "method",
        "search",
        "registered",
        "by search",
        "fov",
        "quality",
        "s/frame",
        "all fovs s",
        "panorama",
    ]
    for key, title in GROUPS.items():
        if rows[key]:
            report.table(title, headers, rows[key])
    if seam_notes:
        report.line("Exposure gains of the search-on panoramas and the frames' overlaps (--seams):")
        report.note(*seam_notes)
    report.line(f"load average at the end: {load_average()[0]:.2f}")
    write_outputs(output, report, args.json, args.markdown)
    return 0


def _refinement_report(args: argparse.Namespace, report: Report) -> int:
    report.heading("Joint refinement of the keyframe rotations, against cv2.Stitcher's cameras")
    report.line(f"load average at the start: {load_average()[0]:.2f}")
    rows, output = [], {"environment": environment(), "sets": {}}
    for name in tqdm(args.sets, desc="sets", unit="set"):
        _, frames = load_set(name, args.max_size)
        for pyramid in args.pyramids:
            row, record = run_refinement(name, frames, pyramid, args.out)
            rows.append(row)
            output["sets"][f"{name}_{pyramid}"] = record
    headers = ["set", "pyramid", "fov", "registered", "cv2", "pairs", "loop edges", "mean pair deg", "vs cv2 mean deg"]
    report.table("Before -> after the refinement", [*headers, "vs cv2 max deg", "s/frame", "refine s"], rows)
    report.line(f"load average at the end: {load_average()[0]:.2f}")
    write_outputs(output, report, args.json, args.markdown)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
