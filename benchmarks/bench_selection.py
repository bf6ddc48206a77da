"""The paper's channel-selection study: convergence basins of selected against random subsets of VGG-16's channels
on held-out hard lighting pairs, an Oxford check, and what a subset saves in time.

Usage::

    .venv/bin/python benchmarks/bench_selection.py [--only study|oxford|speed] [--percents 5,10,20,50,100]
                                                   [--draws 20] [--criterion combined] [--grid 7] [--extent 0.3]
                                                   [--iterations 200] [--stall 0.5|none] [--seed 0]
                                                   [--scenes chamonix,courbevoie,mexico] [--pairs N] [--resume]
                                                   [--repeats 5] [--speed-iterations 20] [--speed-pan 0.05]
                                                   [--out out/selection] [--threads 1]
    .venv/bin/python benchmarks/bench_selection.py --merge A/selection_study.json,B/selection_study.json --out C

Every part uses VGG-16 (``hed`` weights, the default precision) with the tracker's levels relu2_2, relu3_3,
relu4_3, relu5_3 (:data:`~kornia_lk.mosaic.TRACKER_VGG16_LEVELS`), frames resized with ``_common.load_resized``,
and one torch thread unless ``--threads`` says otherwise. Without ``--only`` all three parts run, in this order.

Study (``--only study``): three held-out folds. For each webcam scene S of chamonix, courbevoie and mexico the
channels are scored (:func:`kornia_lk.selection.score_channels`) on all twelve frames of the *other* two scenes
(each scene one sequence, identity warps, 224x224), and evaluated on S's hard lighting pairs: the first frame of
``_common.BASIN.frames[S]`` against each of the other two, both ways (4 ordered pairs per scene, 12 in all; no
evaluated frame is among the scored ones, which the script checks). For each pair and each ``--percents`` value p
below 100, the selected subset (``selection.select(fraction=p/100, criterion=--criterion)``) and ``--draws`` random
subsets of the alive channels (``selection.random``, seeded from ``(--seed, scene, p, draw)``: the same draws for
the four pairs of a scene); 100 is all channels (dead ones included: the levels unsliced), no draws. Each subset's
convergence basin (:func:`kornia_lk.evaluation.convergence_basin`): rotation warp, ``K`` from a 60 degree field of
view, ``--grid`` x ``--grid`` pan/tilt starts over +-``--extent`` rad around the truth (the identity: fixed cameras),
``--iterations`` per level, success within 0.07 rad, each level alone and the whole coarse-to-fine schedule. The
table gives per percentage the mean whole-schedule area over the pairs of the selected subsets, that of the random
ones, the 10th-90th percentile over draws of a draw's mean over the pairs, and both as ratios to all channels; the
same per level. The basins run one subset at a time: stacking a percentage's draws into one batch (template and
reference batch ``draws x starts``) ends every start with the same success but ran slower on the CPU (measured
with 4 draws at 10%, 7x7 starts, 200 iterations), where one reference read by all starts stays in cache. The time
per basin is printed after the first pair, with an estimate of the whole run; the JSON is rewritten after every
basin and ``--resume`` continues an interrupted run with the same settings from it. The folds can run side
by side (``--scenes mexico --out out/selection_mexico``, ...) and ``--merge`` writes their JSON files as one study
with its tables and figure.

Oxford (``--only oxford``): channels scored on all 36 webcam frames; homography basins on oxford leuven 1 -> 4
(lighting) and bikes 1 -> 6 (blur), both at 320x224 with the ground truth scaled to that size, ``--grid`` x
``--grid`` starts offsetting the truth's translation by +-40 px, success below 3 px mean corner error, ``--iterations``
per level: the 10% selected subset, ``--draws`` random 10% subsets and all channels.

Speed (``--only speed``): the bundled courbevoie pair (``data/webcam_courbevoie_20140405_112704.jpg`` against
``..._20140604_025707.jpg``) at 224x224, one start panned ``--speed-pan`` rad from the identity, channels scored
on the 36 webcam frames (on the bundled pair when ``../shared/data`` is absent; the output says which). Per
percentage (all channels at 100): (a) LK time per iteration on each level, features given
(``LucasKanade.align_levels`` with ``--speed-iterations`` on that level only and ``tol=0``, so every run makes the
same iterations; the time divided by them), (b) the whole alignment with features given (the layer's default
iterations and tolerance), (c) end to end from the two images, the pyramid included
(``LucasKanade(pyramid=VGG16Pyramid, channels=selection)``, which wraps it in a
:class:`~kornia_lk.selection.SelectedPyramid`: the last level's convolution computes only the chosen channels),
and that pyramid alone on one image; every time the median of ``--repeats`` calls after one warm-up
(``_common.time_call``), and each as a ratio to all channels.

Outputs in ``--out``: ``selection_study.json`` (settings, environment, the scored frames and subsets of each fold,
every basin area per pair, percentage, kind and draw, timings), ``selection_study.md`` and the figure
``selection_curves.png`` (mean basin area against the percentage of channels: selected, random mean and its
10-90% band; the whole schedule and each level), ``fold_<scene>.json`` (each fold's scores, a
:class:`~kornia_lk.selection.ChannelSelection` file), ``selection_oxford.json`` / ``.md``, ``selection_speed.json``
/ ``.md``, and ``selection_webcam.json``: the scores on all webcam scenes with the 10% ``--criterion`` subset chosen,
for ``benchmarks/bench_mosaic.py --channels``. Ctrl-C writes what finished. Skipped with a message where the data
are absent (the speed part falls back to the bundled pair).

To reproduce: ``bench_selection.py --only study`` (hours on one core: see the printed estimate), then
``--only oxford`` and ``--only speed`` on a quiet machine; ``--grid 3 --iterations 20 --draws 2 --percents 10,100
--pairs 1`` checks the script in a minute.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import (
    BASIN,
    BUNDLED,
    DATA_ROOT,
    Report,
    environment,
    load_average,
    load_oxford_pair,
    load_resized,
    time_call,
    write_outputs,
)
from torch import Tensor
from tqdm import tqdm

from kornia_lk.evaluation import ConvergenceBasin, convergence_basin, grid_values, save_figure
from kornia_lk.evaluation.plots import wrap_title
from kornia_lk.io import write_atomic
from kornia_lk.lk import LucasKanade
from kornia_lk.mosaic import TRACKER_VGG16_LEVELS
from kornia_lk.pyramids import PyramidLevel, VGG16Pyramid
from kornia_lk.selection import CRITERIA, ChannelSelection, SelectedPyramid, score_channels, select_levels
from kornia_lk.warps import Homography, Rotation

#: The VGG-16 levels of every part (the tracker's).
LEVELS = tuple(TRACKER_VGG16_LEVELS)
#: The webcam scenes of the study, one held-out fold each.
SCENES = tuple(BASIN.frames)
#: Success threshold of the rotation basins (radians).
ROTATION_THRESHOLD = 0.07
#: Oxford scene -> the image its first image is aligned with.
OXFORD_PAIRS = {"leuven": 4, "bikes": 6}
#: The percentage of channels of the Oxford check.
OXFORD_PERCENT = 10.0
#: The percentage of channels chosen in ``selection_webcam.json``.
WEBCAM_PERCENT = 10.0
#: The bundled pair of the speed part.
SPEED_PAIR = ("webcam_courbevoie_20140405_112704.jpg", "webcam_courbevoie_20140604_025707.jpg")
#: Panels of the study: the whole schedule, then each level.
PANELS = ("whole", *LEVELS)
#: Every part runs on the CPU.
DEVICE = torch.device("cpu")


# ---------------------------------------------------------------------------------------------------------------------
# data and features
# ---------------------------------------------------------------------------------------------------------------------
def vgg16() -> VGG16Pyramid:
    """The pyramid of every part: VGG-16, ``hed`` weights, the tracker's levels, the default precision."""
    return VGG16Pyramid(levels=list(LEVELS), weights="hed").eval()


def scene_sequence(scene: str) -> tuple[Tensor, list[str]]:
    """All frames of a webcam scene at ``BASIN.size``, ``(N, 3, 224, 224)``, and their names ``scene/stem``."""
    paths = sorted((DATA_ROOT / "webcam" / scene).glob("*.png"))
    return torch.cat([load_resized(path, BASIN.size) for path in paths]), [f"{scene}/{path.stem}" for path in paths]


def hard_pairs(scene: str) -> list[tuple[str, str]]:
    """The scene's four hard lighting pairs (template, reference): the first frame of ``BASIN.frames[scene]``
    against each of the other two, both ways."""
    first, *others = BASIN.frames[scene]
    return [pair for other in others for pair in ((first, other), (other, first))]


def score_scenes(pyramid: VGG16Pyramid, scenes: Sequence[str]) -> ChannelSelection:
    """Channel scores over all frames of ``scenes`` (each one sequence, identity warps)."""
    sequences, names = zip(*(scene_sequence(scene) for scene in scenes), strict=True)
    return score_channels(pyramid, list(sequences), frame_names=list(names))


def scored_frames(selection: ChannelSelection) -> set[str]:
    """The names of every frame a selection was scored on."""
    return {name for names in selection.frames for name in names}


@torch.no_grad()
def features(pyramid: VGG16Pyramid, image: Tensor) -> list[PyramidLevel]:
    """The full-channel levels of one ``(1, 3, H, W)`` image."""
    return pyramid(image)


def webcam_available() -> bool:
    """Whether the three webcam scenes of the study are there."""
    return all((DATA_ROOT / "webcam" / scene).is_dir() for scene in SCENES)


# ---------------------------------------------------------------------------------------------------------------------
# subsets
# ---------------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Subset:
    """One channel subset of a study: ``selected`` or ``random`` (draw ``draw``) at ``percent``, or ``all``
    (``channels`` ``None``: every channel, the levels unsliced)."""

    kind: str
    percent: float
    draw: int | None
    channels: list[Tensor] | None

    @property
    def key(self) -> tuple[float, str, int | None]:
        return self.percent, self.kind, self.draw

    @property
    def rule(self) -> dict[str, Any]:
        return {"kind": self.kind, "percent": self.percent, "draw": self.draw}

    def levels(self, levels: Sequence[PyramidLevel], selection: ChannelSelection) -> list[PyramidLevel]:
        """``levels`` restricted to this subset's channels."""
        if self.channels is None:
            return list(levels)
        return select_levels(levels, selection.with_channels(self.channels, self.rule))


def subset_label(subset: Subset) -> str:
    """``selected``, ``random 3``, ``all``."""
    return subset.kind if subset.draw is None else f"{subset.kind} {subset.draw}"


def draw_generator(seed: int, group: str, percent: float, draw: int) -> torch.Generator:
    """The CPU generator of one random draw, seeded from ``(seed, group, percent, draw)`` (CRC-32 of the text)."""
    return torch.Generator().manual_seed(zlib.crc32(f"{seed}/{group}/{percent:g}/{draw}".encode()))


def make_subsets(
    selection: ChannelSelection, group: str, percents: Sequence[float], draws: int, criterion: str, seed: int
) -> list[Subset]:
    """Per percentage below 100 the selected subset and ``draws`` random ones; 100 is all channels."""
    subsets = []
    for percent in percents:
        if percent >= 100:
            subsets.append(Subset("all", 100.0, None, None))
            continue
        fraction = percent / 100
        subsets.append(Subset("selected", percent, None, selection.select(fraction=fraction, criterion=criterion)))
        subsets += [
            Subset("random", percent, draw, selection.random(fraction, draw_generator(seed, group, percent, draw)))
            for draw in range(draws)
        ]
    return subsets


def subsets_document(subsets: Sequence[Subset]) -> dict[str, dict[str, Any]]:
    """The channel indices of each subset, by percentage: ``{"10": {"selected": [...], "random": [[...], ...]}}``."""
    document: dict[str, dict[str, Any]] = defaultdict(lambda: {"random": []})
    for subset in subsets:
        if subset.channels is None:
            continue
        indices = [channels.tolist() for channels in subset.channels]
        entry = document[f"{subset.percent:g}"]
        if subset.kind == "selected":
            entry["selected"] = indices
        else:
            entry["random"].append(indices)
    return dict(document)


def channel_counts(subset: Subset, levels: Sequence[PyramidLevel]) -> list[int]:
    """Channels per level of a subset (all of a level's for ``all``)."""
    if subset.channels is None:
        return [level.features.shape[1] for level in levels]
    return [channels.numel() for channels in subset.channels]


# ---------------------------------------------------------------------------------------------------------------------
# basins
# ---------------------------------------------------------------------------------------------------------------------
def rotation_basin(
    template: Sequence[PyramidLevel], reference: Sequence[PyramidLevel], args: argparse.Namespace
) -> ConvergenceBasin:
    """The study's basin: pan/tilt grid around the identity, rotation warp of a 60 degree field of view."""
    return convergence_basin(
        template,
        reference,
        Rotation.from_fov(BASIN.fov, *BASIN.size),
        torch.zeros(3),
        extent=args.extent,
        n=args.grid,
        iterations=args.iterations,
        threshold=ROTATION_THRESHOLD,
        stall=args.stall,
    )


def homography_basin(
    template: Sequence[PyramidLevel], reference: Sequence[PyramidLevel], truth: Tensor, args: argparse.Namespace
) -> ConvergenceBasin:
    """The Oxford basin: the truth's translation offset by +-40 px, success below 3 px mean corner error."""
    warp = Homography()
    return convergence_basin(
        template,
        reference,
        warp,
        warp.from_matrix(truth[None])[0],
        axes=(2, 5),
        values=grid_values(None, BASIN.bikes_extent, args.grid),
        iterations=args.iterations,
        threshold=BASIN.bikes_threshold,
        stall=args.stall,
    )


def basin_entry(basin: ConvergenceBasin) -> dict[str, Any]:
    """A basin's areas (fractions of the grid) per level and for the whole schedule, and its iterations."""
    return {
        "areas": {name: float(area) for name, area in zip(basin.names, basin.area, strict=True)},
        "whole_area": float(basin.whole_area),
        "iterations": int(basin.iterations.sum()) + int(basin.whole_iterations.sum()),
    }


def subset_record(subset: Subset, counts: list[int], basin: ConvergenceBasin, seconds: float) -> dict[str, Any]:
    """One basin of the JSON: the subset, its channel counts, areas and time."""
    return {**subset.rule, "channels": counts, **basin_entry(basin), "seconds": seconds}


def area_of(record: dict[str, Any], panel: str) -> float:
    """A record's area on a panel: ``whole`` or a level name."""
    return record["whole_area"] if panel == "whole" else record["areas"][panel]


# ---------------------------------------------------------------------------------------------------------------------
# part 1: the study
# ---------------------------------------------------------------------------------------------------------------------
#: The settings a resumed study must share with the run it continues.
RESUME_SETTINGS = ("percents", "draws", "criterion", "grid", "extent", "iterations", "stall", "seed", "precision")


def study_settings(args: argparse.Namespace, precision: str) -> dict[str, Any]:
    """The study's settings as recorded in its JSON."""
    return {
        "percents": args.percents,
        "draws": args.draws,
        "criterion": args.criterion,
        "grid": args.grid,
        "extent": args.extent,
        "iterations": args.iterations,
        "stall": args.stall,
        "seed": args.seed,
        "precision": precision,
        "threshold": ROTATION_THRESHOLD,
        "fov": BASIN.fov,
        "size": list(BASIN.size),
        "levels": list(LEVELS),
        "weights": "hed",
        "scenes": args.scenes,
        "pairs": args.pairs,
        "threads": torch.get_num_threads(),
    }


def study_pairs(args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """``(scene, template, reference)`` of the pairs to run: each scene's four, the first ``--pairs`` of them."""
    pairs = [(scene, template, reference) for scene in args.scenes for template, reference in hard_pairs(scene)]
    return pairs if args.pairs is None else pairs[: args.pairs]


def pair_name(scene: str, template: str, reference: str) -> str:
    return f"{scene}/{template}->{reference}"


def start_document(args: argparse.Namespace, settings: dict[str, Any]) -> dict[str, Any]:
    """A new study document, or the one ``--resume`` continues (its settings checked against these)."""
    path = args.out / "selection_study.json"
    if args.resume and path.is_file():
        document = json.loads(path.read_text())
        old = document.get("settings", {})
        changed = [name for name in RESUME_SETTINGS if old.get(name) != settings[name]]
        if changed:
            raise SystemExit(f"--resume: {path} was run with other {', '.join(changed)}; use another --out")
        document["settings"].update(settings)  # the same study; scenes, pairs and threads as this run's
        document["resumed"] = document.get("resumed", 0) + 1
        document.pop("interrupted", None)
        return document
    return {"settings": settings, "folds": {}, "pairs": {}, "timing": {}}


class Fold:
    """The held-out fold of one scene: channels scored on the other scenes, the scene's frames and features."""

    def __init__(self, scene: str, pyramid: VGG16Pyramid, args: argparse.Namespace) -> None:
        started = time.perf_counter()
        self.scene = scene
        self.scored_scenes = [other for other in SCENES if other != scene]
        self.selection = score_scenes(pyramid, self.scored_scenes)
        self.score_seconds = time.perf_counter() - started
        self.selection.save(args.out / f"fold_{scene}.json")
        self.subsets = make_subsets(self.selection, scene, args.percents, args.draws, args.criterion, args.seed)
        self.pyramid = pyramid
        self.levels: dict[str, list[PyramidLevel]] = {}

    def frame_levels(self, stem: str) -> list[PyramidLevel]:
        """The full-channel features of one of the scene's frames (computed once)."""
        name = f"{self.scene}/{stem}"
        if name in scored_frames(self.selection):
            raise AssertionError(f"frame {name} is evaluated but was among the scored frames")
        if stem not in self.levels:
            image = load_resized(DATA_ROOT / "webcam" / self.scene / f"{stem}.png", BASIN.size)
            self.levels[stem] = features(self.pyramid, image)
        return self.levels[stem]

    def document(self) -> dict[str, Any]:
        """What the JSON keeps of the fold: scored scenes and frames, alive channels, the subsets' indices."""
        return {
            "scored_scenes": self.scored_scenes,
            "scored_frames": self.selection.frames,
            "evaluated_frames": [f"{self.scene}/{stem}" for stem in BASIN.frames[self.scene]],
            "alive": [int(alive.sum()) for alive in self.selection.alive],
            "score_seconds": self.score_seconds,
            "selection_file": f"fold_{self.scene}.json",
            "subsets": subsets_document(self.subsets),
        }


def run_pair(
    fold: Fold,
    pair: tuple[str, str],
    records: list[dict[str, Any]],
    args: argparse.Namespace,
    bar: tqdm,
    save: Callable[[], None],
) -> int:
    """Every subset's basin on one ``(template, reference)`` pair, each appended to ``records`` (then ``save()``)
    as it finishes; subsets already there (a resumed run) are not rerun. Returns the number of basins run."""
    template, reference = pair
    template_levels, reference_levels = fold.frame_levels(template), fold.frame_levels(reference)
    kept = {(r["percent"], r["kind"], r["draw"]) for r in records}
    ran = 0
    for subset in fold.subsets:
        if subset.key in kept:
            bar.update(1)
            continue
        bar.set_postfix_str(f"{fold.scene} {subset.percent:g}% {subset_label(subset)}")
        started = time.perf_counter()
        basin = rotation_basin(
            subset.levels(template_levels, fold.selection), subset.levels(reference_levels, fold.selection), args
        )
        counts = channel_counts(subset, template_levels)
        records.append(subset_record(subset, counts, basin, time.perf_counter() - started))
        save()
        ran += 1
        bar.update(1)
    return ran


def seconds_per_basin(records: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Mean seconds of one basin per percentage and kind (``"10% random"``) over ``records``."""
    groups: dict[str, list[float]] = defaultdict(list)
    for record in records:
        groups[f"{record['percent']:g}% {record['kind']}"].append(record["seconds"])
    return {name: statistics.mean(times) for name, times in groups.items()}


def estimate_line(document: dict[str, Any], first: str, pair_seconds: float, remaining: int, folds_left: int) -> str:
    """The time estimate printed after the first pair."""
    per_basin = seconds_per_basin(document["pairs"][first]["records"])
    scoring = statistics.mean(fold["score_seconds"] for fold in document["folds"].values())
    estimate = remaining * pair_seconds + folds_left * scoring
    document["timing"].update({"first_pair_s": pair_seconds, "seconds_per_basin": per_basin, "estimate_s": estimate})
    basins = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in per_basin.items())
    return (
        f"first pair {pair_seconds:.0f} s (per basin: {basins}); scoring a fold {scoring:.0f} s; estimated "
        f"{estimate / 3600:.2f} h more for {remaining} pairs"
    )


def save_study(document: dict[str, Any], args: argparse.Namespace) -> None:
    """Write the study's JSON (atomically: an interruption leaves the previous one)."""
    write_atomic(args.out / "selection_study.json", json.dumps(document, indent=1) + "\n")


def part_study(args: argparse.Namespace, pyramid: VGG16Pyramid, meta: dict[str, Any]) -> dict[str, Any] | None:
    """Part 1: the held-out selected-vs-random study; the document is rewritten after every pair."""
    if not webcam_available():
        print(f"study skipped: the webcam scenes {', '.join(SCENES)} are not under {DATA_ROOT / 'webcam'}")
        return None
    document = start_document(args, study_settings(args, pyramid.precision))
    document["environment"] = meta
    pairs = study_pairs(args)
    per_pair = sum(1 if percent >= 100 else 1 + args.draws for percent in args.percents)
    bar = tqdm(total=len(pairs) * per_pair, desc="basins", unit="basin")
    folds: dict[str, Fold] = {}
    started, estimated = time.perf_counter(), False
    try:
        for index, (scene, template, reference) in enumerate(pairs):
            if scene not in folds:
                bar.set_postfix_str(f"scoring without {scene}")
                folds[scene] = Fold(scene, pyramid, args)
                document["folds"][scene] = folds[scene].document()
            name = pair_name(scene, template, reference)
            pair_started = time.perf_counter()
            pair = {"scene": scene, "template": template, "reference": reference, "records": []}
            records = document["pairs"].setdefault(name, pair)["records"]
            ran = run_pair(folds[scene], (template, reference), records, args, bar, lambda: save_study(document, args))
            if not estimated and ran > 0:
                estimated = True
                folds_left = len({scene for scene, *_ in pairs}) - len(folds)
                seconds = time.perf_counter() - pair_started
                tqdm.write(estimate_line(document, name, seconds, len(pairs) - index - 1, folds_left))
    except KeyboardInterrupt:
        tqdm.write("interrupted: the finished basins are reported and written")
        document["interrupted"] = True
    bar.close()
    seconds = time.perf_counter() - started
    document["timing"]["seconds_total"] = document["timing"].get("seconds_total", 0.0) + seconds  # resumed runs too
    document["timing"]["seconds"] = seconds
    document["timing"]["load_average_at_end"] = load_average()
    save_study(document, args)
    report_study(document, args)
    return document


def merge_studies(args: argparse.Namespace) -> dict[str, Any]:
    """``--merge``: the study documents of runs with the same settings (e.g. one per ``--scenes``, run side by side)
    as one, in ``--out`` with its fold files, tables and figure; no basin runs."""
    paths = [Path(item.strip()) for item in args.merge.split(",") if item.strip()]
    target = (args.out / "selection_study.json").resolve()
    if any(path.resolve() == target for path in paths):
        raise SystemExit(f"--merge: the merged study would overwrite its input {target}; use another --out")
    documents = [json.loads(path.read_text()) for path in paths]
    first = documents[0]["settings"]
    for path, document in zip(paths[1:], documents[1:], strict=True):
        changed = [name for name in RESUME_SETTINGS if document["settings"].get(name) != first.get(name)]
        if changed:
            raise SystemExit(f"--merge: {path} was run with other {', '.join(changed)} than {paths[0]}")
    scenes = [scene for scene in SCENES if any(scene in document["folds"] for document in documents)]
    merged = {
        "settings": {**first, "scenes": scenes, "pairs": None},
        "folds": {scene: fold for document in documents for scene, fold in document["folds"].items()},
        "pairs": merged_pairs(documents),
        "timing": {"seconds_total": sum(d["timing"].get("seconds_total", 0.0) for d in documents)},
        "environment": [document.get("environment") for document in documents],
        "merged_from": [str(path) for path in paths],
        **({"interrupted": True} if any(d.get("interrupted") for d in documents) else {}),
    }
    for path, document in zip(paths, documents, strict=True):  # the fold files beside each input
        for fold in document["folds"].values():
            source = path.parent / fold["selection_file"]
            if source.is_file() and source.resolve() != (args.out / source.name).resolve():
                write_atomic(args.out / source.name, source.read_bytes())
    save_study(merged, args)
    report_study(merged, args)
    return merged


def merged_pairs(documents: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The pairs of several study documents in the study's order; a pair in several, from the one with more of its
    basins."""
    pairs: dict[str, Any] = {}
    for document in documents:
        for name, pair in document["pairs"].items():
            if len(pair["records"]) > len(pairs.get(name, {"records": []})["records"]):
                pairs[name] = pair
    every = study_pairs(argparse.Namespace(scenes=SCENES, pairs=None))
    order = {pair_name(*pair): index for index, pair in enumerate(every)}
    return dict(sorted(pairs.items(), key=lambda item: order.get(item[0], len(order))))


# ---------------------------------------------------------------------------------------------------------------------
# the study's tables and figure
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class CurvePoint:
    """One percentage of a panel: means over the pairs of the selected, random and all-channel areas."""

    percent: float
    pairs: int
    selected: float
    random_mean: float
    random_low: float
    random_high: float
    all_channels: float


def panel_points(document: dict[str, Any], panel: str) -> list[CurvePoint]:
    """Per percentage, over the pairs that have its selected basin and every draw: the selected mean, the random
    mean, the 10th and 90th percentile over draws of a draw's mean over those pairs, and all channels' mean."""
    draws = document["settings"]["draws"]
    by_pair = {name: pair["records"] for name, pair in document["pairs"].items()}
    everything = {name: area_of(r, panel) for name, rs in by_pair.items() for r in rs if r["kind"] == "all"}
    points = []
    for percent in document["settings"]["percents"]:
        if percent >= 100:
            if everything:
                mean = statistics.mean(everything.values())
                points.append(CurvePoint(100.0, len(everything), mean, mean, mean, mean, mean))
            continue
        selected, random = {}, defaultdict(dict)
        for name, records in by_pair.items():
            mine = [r for r in records if r["percent"] == percent]
            if sum(r["kind"] == "random" for r in mine) < draws or not any(r["kind"] == "selected" for r in mine):
                continue
            for record in mine:
                if record["kind"] == "selected":
                    selected[name] = area_of(record, panel)
                else:
                    random[record["draw"]][name] = area_of(record, panel)
        if not selected:
            continue
        pair_means = [statistics.mean(areas.values()) for areas in random.values()] or [math.nan]
        low, high = np.percentile(pair_means, [10, 90]) if random else (math.nan, math.nan)
        reference = [everything[name] for name in selected if name in everything]
        points.append(
            CurvePoint(
                percent,
                len(selected),
                statistics.mean(selected.values()),
                statistics.mean(pair_means),
                float(low),
                float(high),
                statistics.mean(reference) if len(reference) == len(selected) else math.nan,
            )
        )
    return points


def ratio(value: float, reference: float) -> float:
    return value / reference if reference > 0 else math.nan


def report_study(document: dict[str, Any], args: argparse.Namespace) -> None:
    """The study's tables (printed and in ``selection_study.md``) and its figure."""
    settings = document["settings"]
    report = Report(write=tqdm.write)
    report.heading("Channel selection: selected against random VGG-16 channels, held-out basins")
    report.note(
        f"pairs: {len(document['pairs'])}{' (interrupted)' if document.get('interrupted') else ''}; "
        f"{settings['grid']}x{settings['grid']} pan/tilt starts over +-{settings['extent']:g} rad, "
        f"{settings['iterations']} iterations per level, stall {settings['stall']}, success within "
        f"{ROTATION_THRESHOLD} rad; {settings['draws']} random draws per percentage; criterion "
        f"{settings['criterion']}; VGG-16 hed {settings['precision']}, levels {', '.join(LEVELS)}",
        "areas: fraction of the starts that converge; random p10-p90: percentiles over the draws of a draw's mean "
        "over the pairs; all: every channel (dead ones included).",
    )
    for panel in PANELS:
        title = "whole schedule" if panel == "whole" else f"level {panel} alone"
        report.table(
            f"Mean basin area, {title}",
            ["percent", "pairs", "selected", "random", "random p10", "random p90", "selected/all", "random/all"],
            [
                [
                    f"{p.percent:g}",
                    p.pairs,
                    p.selected,
                    "-" if p.percent >= 100 else p.random_mean,
                    "-" if p.percent >= 100 else p.random_low,
                    "-" if p.percent >= 100 else p.random_high,
                    ratio(p.selected, p.all_channels),
                    ratio(p.random_mean, p.all_channels),
                ]
                for p in panel_points(document, panel)
            ],
        )
    timing = document.get("timing", {})
    if "seconds" in timing:
        report.line(f"{timing['seconds'] / 60:.1f} min in this run; torch threads {torch.get_num_threads()}.")
    write_outputs({}, report, None, args.out / "selection_study.md")
    plot_study(document, args.out / "selection_curves.png")


def plot_study(document: dict[str, Any], path: Path) -> None:
    """Mean basin area against the percentage of channels, one panel per schedule: selected, random mean and the
    10-90% band of its draws, all channels at 100%."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(
        1, len(PANELS), figsize=(3.0 * len(PANELS), 3.0), sharey=True, squeeze=False, layout="constrained"
    )
    for axis, panel in zip(axes[0], PANELS, strict=True):
        points = panel_points(document, panel)
        x = [p.percent for p in points]
        axis.plot(x, [p.selected for p in points], "o-", color="tab:blue", label="selected", markersize=3)
        axis.plot(x, [p.random_mean for p in points], "s--", color="tab:orange", label="random mean", markersize=3)
        low, high = [p.random_low for p in points], [p.random_high for p in points]
        axis.fill_between(x, low, high, color="tab:orange", alpha=0.25, label="random 10-90%")
        everything = [p for p in points if p.percent >= 100]
        axis.plot([100.0] * len(everything), [p.all_channels for p in everything], "k*", label="all channels")
        axis.set_title("whole schedule" if panel == "whole" else panel, fontsize=9)
        axis.set_xlabel("channels (%)", fontsize=8)
        axis.set_xlim(0, 102)
        axis.tick_params(labelsize=7)
        axis.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("mean basin area (fraction of starts)", fontsize=8)
    axes[0][0].legend(fontsize=7)
    title = f"VGG-16 channel subsets, {len(document['pairs'])} held-out lighting pairs"
    figure.suptitle(wrap_title(title, 0.95 * figure.get_figwidth(), 9), fontsize=9)
    save_figure(figure, path, dpi=100)
    plt.close(figure)
    print(f"wrote {path}")


# ---------------------------------------------------------------------------------------------------------------------
# part 2: Oxford
# ---------------------------------------------------------------------------------------------------------------------
def oxford_pair(scene: str, index: int) -> tuple[Tensor, Tensor, Tensor]:
    """Image 1 and image ``index`` of an Oxford scene at ``BASIN.bikes_size`` and the ground truth scaled to it
    (corners to corners, as the basin benchmark scales it)."""
    return load_oxford_pair(scene, index, BASIN.bikes_size)


def part_oxford(
    args: argparse.Namespace, pyramid: VGG16Pyramid, selection: ChannelSelection, meta: dict[str, Any]
) -> dict[str, Any] | None:
    """Part 2: homography basins on leuven 1 -> 4 and bikes 1 -> 6, 10% selected against random and all."""
    if not all((DATA_ROOT / "oxford" / scene).is_dir() for scene in OXFORD_PAIRS):
        print(f"oxford skipped: {', '.join(OXFORD_PAIRS)} not under {DATA_ROOT / 'oxford'}")
        return None
    subsets = make_subsets(selection, "oxford", [OXFORD_PERCENT, 100.0], args.draws, args.criterion, args.seed)
    output: dict[str, Any] = {
        "settings": {**study_settings(args, pyramid.precision), "percent": OXFORD_PERCENT},
        "environment": meta,
        "scored_frames": selection.frames,
        "subsets": subsets_document(subsets),
        "pairs": {},
    }
    bar = tqdm(total=len(OXFORD_PAIRS) * len(subsets), desc="oxford basins", unit="basin")
    try:
        for scene, index in OXFORD_PAIRS.items():
            template, reference, truth = oxford_pair(scene, index)
            template_levels, reference_levels = features(pyramid, template), features(pyramid, reference)
            records = output["pairs"].setdefault(f"{scene} 1->{index}", [])
            for subset in subsets:
                bar.set_postfix_str(f"{scene} {subset.percent:g}% {subset_label(subset)}")
                started = time.perf_counter()
                basin = homography_basin(
                    subset.levels(template_levels, selection), subset.levels(reference_levels, selection), truth, args
                )
                counts = channel_counts(subset, template_levels)
                records.append(subset_record(subset, counts, basin, time.perf_counter() - started))
                bar.update(1)
    except KeyboardInterrupt:
        tqdm.write("interrupted: the finished basins are reported and written")
        output["interrupted"] = True
    bar.close()
    report = Report(write=tqdm.write)
    report.heading("Channel selection on Oxford pairs: homography basins, 10% of the channels")
    report.note(
        f"channels scored on {sum(len(f) for f in selection.frames)} webcam frames; {args.grid}x{args.grid} starts "
        f"offsetting the truth's translation by +-{BASIN.bikes_extent:g} px at {BASIN.bikes_size[1]}x"
        f"{BASIN.bikes_size[0]}, {args.iterations} iterations per level, success below {BASIN.bikes_threshold:g} px "
        f"mean corner error; {args.draws} random draws; areas: fraction of the starts that converge."
    )
    report.table("Basin area per pair and schedule", OXFORD_HEADERS, oxford_rows(output["pairs"]))
    write_outputs(output, report, args.out / "selection_oxford.json", args.out / "selection_oxford.md")
    return output


OXFORD_HEADERS = ["pair", "schedule", "selected", "random", "random p10", "random p90", "all", "selected/all"]


def oxford_rows(pairs: dict[str, list[dict[str, Any]]]) -> list[list[object]]:
    """One row per pair and panel: the selected area, the random mean and 10-90% over draws, all channels."""
    rows = []
    for name, records in pairs.items():
        for panel in PANELS:
            areas = defaultdict(list)
            for record in records:
                areas[record["kind"]].append(area_of(record, panel))
            random = areas.get("random") or [math.nan]
            low, high = np.percentile(random, [10, 90])
            selected = areas.get("selected", [math.nan])[0]
            everything = areas.get("all", [math.nan])[0]
            mean = statistics.mean(random)
            rows.append([name, panel, selected, mean, float(low), float(high), everything, ratio(selected, everything)])
    return rows


# ---------------------------------------------------------------------------------------------------------------------
# part 3: speed
# ---------------------------------------------------------------------------------------------------------------------
def speed_selection(pyramid: VGG16Pyramid, webcam: ChannelSelection | None) -> tuple[ChannelSelection, str]:
    """The selection of the speed part: the one scored on the webcam scenes, or one scored on the bundled pair
    without them."""
    if webcam is not None:
        return webcam, f"the {len(SCENES)} webcam scenes ({sum(len(names) for names in webcam.frames)} frames)"
    pair = torch.cat([load_resized(BUNDLED / name, BASIN.size) for name in SPEED_PAIR])
    names = [[Path(name).stem for name in SPEED_PAIR]]
    return score_channels(pyramid, [pair], frame_names=names), "the bundled courbevoie pair (../shared/data absent)"


def per_iteration_ms(
    template: list[PyramidLevel], reference: list[PyramidLevel], init: Tensor, args: argparse.Namespace
) -> list[float]:
    """(a) ms per LK iteration on each level alone (``tol=0``: every run makes ``--speed-iterations``)."""
    warp, times = Rotation.from_fov(BASIN.fov, *BASIN.size), []
    for level in range(len(template)):
        schedule = [0] * len(template)
        schedule[level] = args.speed_iterations
        lk = LucasKanade(warp, pyramid=None, iterations=schedule, tol=0.0, detach=True)
        ms, result = time_call(lambda lk=lk: lk.align_levels(template, reference, init), args.repeats, DEVICE)
        ran = int(result.iterations[0, level])
        if ran != args.speed_iterations:
            raise RuntimeError(f"level {LEVELS[level]} ran {ran} iterations, not {args.speed_iterations}")
        times.append(ms / args.speed_iterations)
    return times


def speed_row(
    percent: float,
    choice: ChannelSelection | None,
    images: tuple[Tensor, Tensor],
    levels: tuple[list[PyramidLevel], list[PyramidLevel]],
    args: argparse.Namespace,
    pyramid: VGG16Pyramid,
) -> dict[str, Any]:
    """The speed measurements of one percentage (``choice`` ``None``: all channels)."""
    template = levels[0] if choice is None else select_levels(levels[0], choice)
    reference = levels[1] if choice is None else select_levels(levels[1], choice)
    init = torch.tensor([[0.0, args.speed_pan, 0.0]])
    warp = Rotation.from_fov(BASIN.fov, *BASIN.size)
    whole = LucasKanade(warp, pyramid=None, detach=True)
    whole_ms, result = time_call(lambda: whole.align_levels(template, reference, init), args.repeats, DEVICE)
    end_to_end = LucasKanade(warp, pyramid=pyramid, channels=choice, detach=True).eval()
    with torch.no_grad():
        e2e_ms, e2e = time_call(lambda: end_to_end(*images, init), args.repeats, DEVICE)
        alone = pyramid if choice is None else SelectedPyramid(pyramid, choice)
        alone_ms, _ = time_call(lambda: alone(images[0]), args.repeats, DEVICE)
    return {
        "percent": percent,
        "channels": [level.features.shape[1] for level in template],
        "ms_per_iteration": dict(zip(LEVELS, per_iteration_ms(template, reference, init, args), strict=True)),
        "whole_ms": whole_ms,
        "whole_iterations": result.iterations[0].tolist(),
        "whole_angle": float(warp.error(result.params, torch.zeros(1, 3))),
        "end_to_end_ms": e2e_ms,
        "end_to_end_angle": float(warp.error(e2e.params, torch.zeros(1, 3))),
        "pyramid_ms": alone_ms,
    }


SPEED_KEYS = ("whole_ms", "end_to_end_ms", "pyramid_ms")


def part_speed(
    args: argparse.Namespace, pyramid: VGG16Pyramid, webcam: ChannelSelection | None, meta: dict[str, Any]
) -> dict[str, Any]:
    """Part 3: LK and end-to-end times per percentage of channels, and their ratios to all channels."""
    selection, scored_on = speed_selection(pyramid, webcam)
    images = tuple(load_resized(BUNDLED / name, BASIN.size) for name in SPEED_PAIR)
    levels = (features(pyramid, images[0]), features(pyramid, images[1]))
    rows = []
    try:
        for percent in tqdm(args.percents, desc="speed", unit="percent"):
            choice = None if percent >= 100 else selection.choose(fraction=percent / 100, criterion=args.criterion)
            rows.append(speed_row(percent, choice, images, levels, args, pyramid))
    except KeyboardInterrupt:
        tqdm.write("interrupted: the finished percentages are reported and written")
    report = Report(write=tqdm.write)
    report.heading("Channel selection: what a subset saves in time")
    report.note(
        f"bundled pair {SPEED_PAIR[0]} -> {SPEED_PAIR[1]} at {BASIN.size[1]}x{BASIN.size[0]}, one start panned "
        f"{args.speed_pan:g} rad; channels scored on {scored_on}, criterion {args.criterion}; VGG-16 hed "
        f"{pyramid.precision}; torch threads {torch.get_num_threads()}; median of {args.repeats} calls after a "
        "warm-up.",
        f"per-iteration: --speed-iterations {args.speed_iterations} on one level, tol=0, the time divided by them; "
        "whole: align_levels with the default 50 iterations per level and tolerance, features given; end to end: "
        "LucasKanade(pyramid=VGG16Pyramid, channels=...) on the two images (the last level's convolution sliced); "
        "pyramid: that pyramid alone on one image; iterations: per level, finest first.",
    )
    per_level = [f"{name} /it" for name in LEVELS]
    headers = ["percent", "channels", *per_level, "whole", "iterations", "end to end", "pyramid"]
    report.table("Times (ms)", headers, [speed_cells(row) for row in rows])
    full = next((row for row in rows if row["percent"] >= 100), None)
    if full is not None:
        headers = ["percent", *per_level, "whole", "end to end", "pyramid"]
        report.table("Ratios to all channels", headers, [ratio_cells(row, full) for row in rows])
    output = {"environment": meta, "scored_on": scored_on, "scored_frames": selection.frames, "rows": rows}
    output["settings"] = {k: getattr(args, k) for k in ("percents", "criterion", "repeats", "speed_iterations")}
    write_outputs(output, report, args.out / "selection_speed.json", args.out / "selection_speed.md")
    return output


def speed_cells(row: dict[str, Any]) -> list[object]:
    return [
        f"{row['percent']:g}",
        "/".join(map(str, row["channels"])),
        *row["ms_per_iteration"].values(),
        row["whole_ms"],
        "/".join(map(str, row["whole_iterations"])),
        row["end_to_end_ms"],
        row["pyramid_ms"],
    ]


def ratio_cells(row: dict[str, Any], full: dict[str, Any]) -> list[object]:
    per_level = [ratio(row["ms_per_iteration"][n], full["ms_per_iteration"][n]) for n in LEVELS]
    return [f"{row['percent']:g}", *per_level, *(ratio(row[key], full[key]) for key in SPEED_KEYS)]


# ---------------------------------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------------------------------
def _percents(text: str) -> list[float]:
    try:
        values = sorted({float(item) for item in text.split(",") if item.strip()})
    except ValueError:
        values = []
    if not values or any(not 0 < value <= 100 for value in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated percentages in (0, 100], got {text!r}")
    return values


def _scenes(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names or any(name not in SCENES for name in names):
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {', '.join(SCENES)}, got {text!r}")
    return names


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The benchmark's options."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=("study", "oxford", "speed"), default=None, help="run one part only")
    parser.add_argument(
        "--percents", type=_percents, default=[5.0, 10.0, 20.0, 50.0, 100.0], help="default: 5,10,20,50,100"
    )
    parser.add_argument("--draws", type=int, default=20, help="random subsets per percentage (default: 20)")
    parser.add_argument("--criterion", choices=CRITERIA, default="combined", help="ranking of the selected subsets")
    parser.add_argument("--grid", type=int, default=7, help="starts per axis (default: 7)")
    parser.add_argument("--extent", type=float, default=0.3, help="pan/tilt half-width in rad (default: 0.3)")
    parser.add_argument("--iterations", type=int, default=200, help="iterations per level (default: 200)")
    parser.add_argument("--stall", default="0.5", help="convergence_basin's stall fraction, or 'none' (default: 0.5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random draws (default: 0)")
    parser.add_argument("--scenes", type=_scenes, default=list(SCENES), help="folds of the study (default: all)")
    parser.add_argument("--pairs", type=int, default=None, help="run only the study's first N pairs")
    parser.add_argument("--resume", action="store_true", help="continue the study in --out with the same settings")
    parser.add_argument(
        "--merge",
        default=None,
        help="comma-separated selection_study.json files of runs with the same settings (e.g. one per --scenes): "
        "write them as one study, its tables and figure to --out, run nothing",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per speed measurement (default: 5)")
    parser.add_argument("--speed-iterations", type=int, default=20, help="iterations of the per-level timing")
    parser.add_argument("--speed-pan", type=float, default=0.05, help="pan of the speed part's start in rad")
    parser.add_argument("--out", type=Path, default=Path("out/selection"), help="output folder")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    args = parser.parse_args(argv)
    for name in ("draws", "grid", "iterations", "repeats", "speed_iterations", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.pairs is not None and args.pairs < 1:
        parser.error("--pairs must be >= 1")
    args.stall = None if args.stall == "none" else float(args.stall)
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the parts asked for; returns the exit status."""
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.merge:
        merge_studies(args)
        return 0
    meta = environment()
    pyramid = vgg16()
    if args.only in (None, "study"):
        part_study(args, pyramid, meta)
    if args.only == "study":
        return 0
    webcam = webcam_selection(args, pyramid)
    if args.only in (None, "oxford"):
        if webcam is None:
            print(f"oxford skipped: the webcam scenes to score the channels on are not under {DATA_ROOT / 'webcam'}")
        else:
            part_oxford(args, pyramid, webcam, meta)
    if args.only in (None, "speed"):
        part_speed(args, pyramid, webcam, meta)
    return 0


def webcam_selection(args: argparse.Namespace, pyramid: VGG16Pyramid) -> ChannelSelection | None:
    """The scores on all webcam scenes, saved with the 10% subset chosen (``selection_webcam.json``)."""
    if not webcam_available():
        return None
    selection = score_scenes(pyramid, SCENES)
    selection.choose(fraction=WEBCAM_PERCENT / 100, criterion=args.criterion).save(args.out / "selection_webcam.json")
    print(f"wrote {args.out / 'selection_webcam.json'}")
    return selection


if __name__ == "__main__":
    sys.exit(main())
