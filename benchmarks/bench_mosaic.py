"""Benchmark: rotation tracking with a keyframe map against ground truth under changing lighting, and its speed.

Usage::

    .venv/bin/python benchmarks/bench_mosaic.py [--scene panorama|courbevoie] [--frames 40] [--pan 50] [--tilt 3]
                                                [--pyramids rgb,vgg16] [--vgg-levels relu2_2,relu3_3,relu4_3,relu5_3]
                                                [--precisions fp32,bf16] [--recovery budget,exhaustive]
                                                [--channels SELECTION.json]
                                                [--lighting constant,sweep,relight,steps] [--rounds 1]
                                                [--speed-frames 20] [--threads T] [--plot FILE] [--json FILE]
                                                [--markdown FILE] [--only truth|speed]

Part 1 (ground truth): a virtual pinhole camera (224x224, 60 degree horizontal field of view) turns in place in
front of a real image of one webcam scene: it pans ``--pan`` degrees from left to right at constant speed while
tilting up and down by ``--tilt`` degrees (one sine period), over ``--frames`` frames rendered with
:func:`kornia_lk.mosaic.render_rotation_sequence`, which is exact for a camera that only rotates. The source image
is a frame of the scene seen by a pinhole camera at the same centre (focal length ``--source-focal`` pixels,
principal point at its centre). With ``sweep`` lighting the frames blend the scene's frames taken at different
hours and days, in file-name (date) order, linearly along the sequence (the first frame shows the first, the last
frame the last); ``constant`` lighting shows the first only, which separates drift from lighting failures;
``relight`` shows the first only under :func:`kornia_lk.mosaic.relight` growing from none to its strongest along the
sequence (darker, warmer, a shadow in one corner): a lighting change without the few pixels that the webcam itself
moves between its frames, which limit how well ``sweep`` can be scored; ``steps`` shows the scene's frames in
turn, each for two frames of the sequence (frame ``t`` shows source ``(t // 2) mod S``): the light jumps every second
frame, the hard case of the tracker's recovery (``--scene courbevoie --frames 24``: its twelve frames once each).
Each pyramid tracks the sequence with :class:`kornia_lk.mosaic.RotationTracker` (its defaults, intrinsics known)
and is scored by the angle between its world-from-camera rotation and the truth (world = the first camera) on every
frame; a lost frame is scored at the pose the tracker reports for it (the last tracked pose). VGG-16 runs once per
``--precisions`` entry (``bf16``: ``VGG16Pyramid(precision="bf16")``); ``--recovery`` lists the recovery settings
to run: ``budget`` (the tracker's defaults: ``recovery_budget`` alignments at most, in order of promise) and
``exhaustive`` (``recovery_budget=8, recovery_batch=None``: every candidate in one batch, the search of earlier
versions), so that both are timed in one run; ``nosearch`` is ``budget`` without the global search over rotations
(``search=False``: a frame the recovery misses is lost there, as before the search). The fps of a run is its frames
after the first (which only starts the map) over their wall time, recovery included; with ``--rounds R`` every run
is repeated R times in turn and each frame timed by its median (the poses are the same every round), so that a run
and the one it is compared with meet the same load. With ``--channels FILE`` (a
:class:`~kornia_lk.selection.ChannelSelection` with chosen channels, scored on VGG-16 with ``hed`` weights and
covering ``--vgg-levels``, e.g. ``selection_webcam.json`` of ``benchmarks/bench_selection.py`` or ``kornia-lk
select``) every VGG-16 run is repeated on the selected channels (``RotationTracker(channels=...)``: the method
``vgg16-selected``, ``vgg16-bf16-selected``), in the same run and on the same sequences, so that part 3 compares
their fps and poses with the all-channel run's.

Part 3 (speed target): the runs of part 1 side by side: fps, alignments per frame, lost frames and errors, and for
``bf16`` the largest angle between its pose and the ``fp32`` run's on the same frame, for a selected run the
largest angle to the same precision's all-channel run; the target is VGG-16 at 8 frames per second or more with
poses within 0.1 degree of fp32.

Part 2 (speed): the tracker on the first ``--speed-frames`` frames of the constant-lighting sequence, 224x224;
the pyramid's calls are timed by hooks on the module, so the time of feature extraction inside
:meth:`RotationTracker.track` is measured on the same calls, and the rest (overlaps, alignment, checks) is the
difference. The pyramid alone (for a selected run, its :class:`~kornia_lk.selection.SelectedPyramid`) is also
timed on one frame (median of repeats).

``--json`` writes every measured number, ``--markdown`` the printed tables as Markdown, ``--plot`` a figure of the
error against the frame index. Skipped with a message when ``../shared/data/webcam`` is absent.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from _common import DATA_ROOT, Report, environment, load_average, synchronize, time_call, write_outputs
from torch import Tensor, nn
from tqdm import tqdm

import kornia_lk
from kornia_lk.evaluation.plots import wrap_title
from kornia_lk.io import load_image
from kornia_lk.mosaic import (
    CNN_BORDER_CROP,
    TRACKER_VGG16_LEVELS,
    RotationTracker,
    TrackerConfig,
    pan_tilt_rotation,
    relight,
    render_rotation_sequence,
)
from kornia_lk.pyramids import ImagePyramid, VGG16Pyramid
from kornia_lk.selection import ChannelSelection, SelectedPyramid
from kornia_lk.solver import Status
from kornia_lk.warps import intrinsics_from_fov

#: Scene folder under ``webcam`` -> (default pan in degrees, default source focal length in source pixels).
SCENES = {"panorama": (50.0, 140.0), "courbevoie": (40.0, 200.0)}
SIZE, FOV = (224, 224), 60.0
LIGHTINGS = ("constant", "sweep", "relight", "steps")
PRECISIONS = ("fp32", "bf16")
#: ``--recovery`` settings: TrackerConfig overrides.
RECOVERY = {
    "budget": {},
    "exhaustive": {"recovery_budget": 8, "recovery_batch": None},
    "nosearch": {"search": False},
}
#: The speed target of VGG-16 tracking (frames per second, 224x224) and its pose tolerance against fp32 (degrees).
TARGET_FPS, TARGET_POSE = 8.0, 0.1
#: Frames that show one source under ``steps`` lighting before the next takes over.
STEP_FRAMES = 2
DEFAULT_VGG_LEVELS = ",".join(TRACKER_VGG16_LEVELS)
STATUS_SHORT = {"CONVERGED": "conv", "MAX_ITERATIONS": "max", "LEFT_IMAGE": "left", "NONE": "-"}
#: The suffix of a method that tracks on the ``--channels`` selection.
SELECTED = "-selected"


# ---------------------------------------------------------------------------------------------------------------------
# the sequence
# ---------------------------------------------------------------------------------------------------------------------
@dataclass
class Sequence:
    """A rendered sequence: frames ``(T, 3, H, W)``, true world-from-camera rotations ``(T, 3, 3)`` (world = the
    first camera), the lighting value of each frame and the source files."""

    frames: Tensor
    truth: Tensor
    lighting: Tensor
    sources: list[str]
    valid_fraction: float
    K: Tensor


def load_sources(scene: str, count: int | None = None) -> tuple[Tensor, list[str]]:
    """The scene's frames ``(S, 3, Hs, Ws)`` in file-name order, pixel-identical duplicates left out; with
    ``count``, that many spread evenly over the list (the first and the last included)."""
    images, names = [], []
    for path in sorted((DATA_ROOT / "webcam" / scene).glob("*.png")):
        image = load_image(path)
        if any(image.shape == other.shape and torch.equal(image, other) for other in images):
            continue
        images.append(image)
        names.append(path.name)
    if count is not None and count < len(images):
        keep = sorted({round(i * (len(images) - 1) / max(count - 1, 1)) for i in range(count)})
        images, names = [images[i] for i in keep], [names[i] for i in keep]
    return torch.cat(images), names


def trajectory(frames: int, pan: float, tilt: float) -> Tensor:
    """World-from-camera rotations ``(T, 3, 3)``: a pan from ``-pan/2`` to ``pan/2`` and one sine period of tilt
    of amplitude ``tilt`` (degrees in, float64 out)."""
    steps = torch.linspace(0.0, 1.0, frames, dtype=torch.float64)
    pans = torch.deg2rad(pan * (steps - 0.5))
    tilts = torch.deg2rad(tilt * torch.sin(2.0 * math.pi * steps))
    return pan_tilt_rotation(pans, tilts)


def render(args: argparse.Namespace, sources: Tensor, names: list[str], lighting: str) -> Sequence:
    """The sequence of ``args`` under ``lighting`` (one of :data:`LIGHTINGS`)."""
    count, _, height, width = sources.shape
    K_source = torch.tensor(
        [[args.source_focal, 0.0, (width - 1) / 2], [0.0, args.source_focal, (height - 1) / 2], [0.0, 0.0, 1.0]]
    )
    K = intrinsics_from_fov(FOV, *SIZE)
    rotations = trajectory(args.frames, args.pan, args.tilt).float()
    if lighting == "sweep":
        light = torch.linspace(0.0, count - 1, args.frames)
    elif lighting == "steps":
        light = ((torch.arange(args.frames) // STEP_FRAMES) % count).float()
    else:
        light = torch.zeros(args.frames)
    frames, rotations, valid = render_rotation_sequence(
        sources, K_source, K, rotations, SIZE, lighting=light, return_valid=True
    )
    if lighting == "relight":
        frames = relight(frames, torch.linspace(0.0, 1.0, args.frames))
    truth = rotations[0].T.double() @ rotations.double()
    used = names if lighting in ("sweep", "steps") else names[:1]
    return Sequence(frames, truth, light, used, float(valid.float().mean((1, 2, 3)).min()), K)


def rotation_angle(estimate: Tensor, truth: Tensor) -> float:
    """Angle in degrees of the rotation between two ``(3, 3)`` rotations (atan2: precise for small angles)."""
    relative = estimate.double().T @ truth.double()
    skew = relative - relative.T
    sin = float(torch.stack([skew[2, 1], skew[0, 2], skew[1, 0]]).norm()) / 2.0
    return math.degrees(math.atan2(sin, (float(relative.trace()) - 1.0) / 2.0))


# ---------------------------------------------------------------------------------------------------------------------
# tracking
# ---------------------------------------------------------------------------------------------------------------------
class PyramidTimer:
    """Records the wall time of every call of a pyramid module (after synchronising the device) through forward
    hooks: the module stays what it is, so the tracker's defaults for it (the CNN border crop) and a channel
    selection's check of its kind still apply."""

    def __init__(self, module: nn.Module) -> None:
        self.seconds: list[float] = []
        self._start = 0.0
        module.register_forward_pre_hook(self._before)
        module.register_forward_hook(self._after)

    def _before(self, module: nn.Module, inputs: tuple) -> None:
        synchronize(inputs[0].device)
        self._start = time.perf_counter()

    def _after(self, module: nn.Module, inputs: tuple, output: object) -> None:
        synchronize(inputs[0].device)
        self.seconds.append(time.perf_counter() - self._start)


def methods(args: argparse.Namespace) -> list[str]:
    """The methods to run: ``rgb`` and, for VGG-16, ``vgg16`` (fp32) and ``vgg16-bf16`` as ``--precisions`` asks,
    then with ``--channels`` the same on the selected channels (``vgg16-selected``, ``vgg16-bf16-selected``)."""
    names = []
    for pyramid in args.pyramids:
        if pyramid == "vgg16":
            vgg = ["vgg16" if precision == "fp32" else f"vgg16-{precision}" for precision in args.precisions]
            names += vgg + ([name + SELECTED for name in vgg] if args.selection is not None else [])
        else:
            names.append(pyramid)
    return names


def method_channels(name: str, args: argparse.Namespace) -> ChannelSelection | None:
    """The ``--channels`` selection for a ``-selected`` method, ``None`` (all channels) otherwise."""
    return args.selection if name.endswith(SELECTED) else None


def make_pyramid(name: str, args: argparse.Namespace) -> nn.Module:
    """The pyramid module of a method name: ``rgb`` (5 levels) or ``vgg16[-bf16][-selected]`` (hed weights,
    ``--vgg-levels``, the precision after the dash, fp32 without; all channels: the tracker applies a selection)."""
    if name == "rgb":
        return ImagePyramid(mode="rgb")
    pyramid, _, precision = name.removesuffix(SELECTED).partition("-")
    if pyramid == "vgg16":
        levels = [level.strip() for level in args.vgg_levels.split(",")]
        return VGG16Pyramid(levels=levels, weights="hed", precision=precision or "fp32")
    raise ValueError(f"unknown pyramid {name!r}: choose rgb or vgg16")


def method_label(name: str, args: argparse.Namespace, recovery: str = "budget") -> str:
    """The pyramid's name (``vgg16 bf16`` for the bf16 features) with its non-default settings."""
    label = name.replace("-", " ")
    if name.endswith(SELECTED):
        label += " " + "/".join(str(c.numel()) for c in args.selection.channels)
    if recovery != "budget":
        label += f" {recovery}"
    if name.startswith("vgg16") and args.vgg_levels != DEFAULT_VGG_LEVELS:
        label += " " + args.vgg_levels.replace("relu", "")
    if name.startswith("vgg16") and args.vgg_crop is not None:
        label += f" crop {args.vgg_crop}"
    if args.min_quality is not None:
        label += f" q>={args.min_quality:g}"
    if args.keyframe_overlap is not None:
        label += f" kf<{args.keyframe_overlap:g}"
    return label


def border_crop(name: str, args: argparse.Namespace) -> int:
    """Level pixels cropped for a method: ``--vgg-crop`` for VGG-16 (the tracker's default when not given)."""
    if not name.startswith("vgg16"):
        return 0
    return CNN_BORDER_CROP if args.vgg_crop is None else args.vgg_crop


@dataclass
class Track:
    """One tracking run: per-frame records and timings."""

    method: str
    lighting: str
    name: str = ""
    recovery: str = "budget"
    rotations: list[list[list[float]]] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)
    tracked: list[bool] = field(default_factory=list)
    keyframe: list[bool] = field(default_factory=list)
    quality: list[float] = field(default_factory=list)
    attempts: list[int] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    frame_seconds: list[float] = field(default_factory=list)
    frame_cpu_seconds: list[float] = field(default_factory=list)
    feature_seconds: list[float] = field(default_factory=list)


def track(
    method: str,
    sequence: Sequence,
    lighting: str,
    args: argparse.Namespace,
    frames: int | None = None,
    recovery: str = "budget",
) -> Track:
    """Track the first ``frames`` frames (all by default) with a fresh tracker under the ``recovery`` setting
    (:data:`RECOVERY`); time each frame and its features."""
    device = torch.device(args.device)
    pyramid = make_pyramid(method, args)
    timer = PyramidTimer(pyramid)
    options = dict(RECOVERY[recovery])
    if args.min_quality is not None:
        options["min_quality"] = args.min_quality
    if args.keyframe_overlap is not None:
        options["keyframe_overlap"] = args.keyframe_overlap
    options["border_crop"] = border_crop(method, args)  # --vgg-crop, or the tracker's default
    channels = method_channels(method, args)
    tracker = RotationTracker(pyramid=pyramid, K=sequence.K, device=device, channels=channels, **options)
    run = Track(method_label(method, args, recovery), lighting, method, recovery)
    count = sequence.frames.shape[0] if frames is None else frames
    bar = tqdm(range(count), desc=f"{method}, {lighting} lighting", unit="frame", leave=False)
    for index in bar:
        frame = sequence.frames[index : index + 1].to(device)
        calls = len(timer.seconds)
        synchronize(device)
        start, cpu_start = time.perf_counter(), time.process_time()
        result = tracker.track(frame)
        synchronize(device)
        run.frame_seconds.append(time.perf_counter() - start)
        run.frame_cpu_seconds.append(time.process_time() - cpu_start)
        run.feature_seconds.append(sum(timer.seconds[calls:]))
        run.rotations.append(result.rotation.cpu().double().tolist())
        run.errors.append(rotation_angle(result.rotation.cpu(), sequence.truth[index]))
        run.tracked.append(bool(result.tracked))
        run.keyframe.append(bool(result.keyframe))
        run.quality.append(float(result.quality))
        run.attempts.append(int(result.attempts))
        run.status.append(Status(int(result.status)).name if int(result.status) >= 0 else "NONE")
        bar.set_postfix(error=f"{run.errors[-1]:.2f}", lost=run.tracked.count(False), refresh=False)
    bar.close()
    return run


def sequence_fps(run: Track) -> float:
    """Frames after the first over their wall time (the first frame only starts the map)."""
    seconds = sum(run.frame_seconds[1:])
    return (len(run.frame_seconds) - 1) / seconds if seconds > 0 else math.nan


def sequence_cpu_fps(run: Track) -> float:
    """Frames after the first over the process's CPU time for them (less sensitive than wall time to other jobs on
    a shared machine, with one thread)."""
    seconds = sum(run.frame_cpu_seconds[1:])
    return (len(run.frame_cpu_seconds) - 1) / seconds if seconds > 0 else math.nan


def error_stats(run: Track) -> tuple[int, object, float, float, float]:
    """Lost frames, the first lost (``-`` for none), and the median and max error over tracked frames and the final
    error, in degrees."""
    lost = [i for i, ok in enumerate(run.tracked) if not ok]
    tracked_errors = [e for e, ok in zip(run.errors, run.tracked, strict=True) if ok]
    median = statistics.median(tracked_errors) if tracked_errors else math.nan
    largest = max(tracked_errors) if tracked_errors else math.nan
    return len(lost), lost[0] if lost else "-", median, largest, run.errors[-1]


def summary_row(run: Track) -> list[object]:
    """The part-1 table row of a run."""
    lost = [i for i, ok in enumerate(run.tracked) if not ok]
    tracked_errors = [e for e, ok in zip(run.errors, run.tracked, strict=True) if ok]
    return [
        run.method,
        run.lighting,
        len(run.errors),
        len(run.errors) - len(lost),
        len(lost),
        lost[0] if lost else "-",
        sum(run.keyframe),
        statistics.median(tracked_errors) if tracked_errors else math.nan,
        max(tracked_errors) if tracked_errors else math.nan,
        run.errors[-1],
        "met" if run.errors[-1] < 0.5 else "missed",
        sum(run.attempts),
        max(run.attempts),
        sequence_fps(run),
    ]


# ---------------------------------------------------------------------------------------------------------------------
# figure
# ---------------------------------------------------------------------------------------------------------------------
def save_plot(runs: list[Track], path: Path, title: str) -> None:
    """Error against frame index, one panel per lighting, one line per method; lost frames marked with x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lightings = list(dict.fromkeys(run.lighting for run in runs))
    figure, axes = plt.subplots(
        1, len(lightings), figsize=(4.2 * len(lightings), 3.0), squeeze=False, sharey=True, layout="constrained"
    )
    colours = {"rgb": "tab:red", "vgg16": "tab:blue"}
    for axis, lighting in zip(axes[0], lightings, strict=True):
        for run in (r for r in runs if r.lighting == lighting):
            colour = colours.get(run.method.split()[0], "gray")
            style = ":" if run.recovery != "budget" else "--" if "bf16" in run.method else "-"
            style = "-." if run.name.endswith(SELECTED) else style
            errors = [max(e, 1e-3) for e in run.errors]
            axis.plot(range(len(errors)), errors, color=colour, linestyle=style, linewidth=1.2, label=run.method)
            lost = [i for i, ok in enumerate(run.tracked) if not ok]
            axis.scatter(lost, [errors[i] for i in lost], marker="x", s=12, color=colour, linewidths=0.8)
            keys = [i for i, key in enumerate(run.keyframe) if key]
            axis.scatter(keys, [errors[i] for i in keys], marker="o", s=14, facecolors="none", edgecolors=colour)
        axis.axhline(0.5, color="black", linewidth=0.6, linestyle="--")
        axis.set_yscale("log")
        axis.set_xlabel("frame", fontsize=8)
        axis.set_title(f"{lighting} lighting", fontsize=9)
        axis.tick_params(labelsize=7)
        axis.grid(True, which="major", alpha=0.3)
        axis.legend(fontsize=7)
    axes[0][0].set_ylabel("rotation error (degrees)", fontsize=8)
    legend = "(o keyframe, x lost, dashed 0.5 degree; errors below 0.001 drawn at 0.001)"
    figure.suptitle(wrap_title(f"{title}  {legend}", 0.95 * figure.get_figwidth(), 8), fontsize=8)
    figure.savefig(path, dpi=80)
    plt.close(figure)


# ---------------------------------------------------------------------------------------------------------------------
# parts
# ---------------------------------------------------------------------------------------------------------------------
def tracker_settings(args: argparse.Namespace) -> str:
    """The RotationTracker settings in use: :class:`~kornia_lk.mosaic.TrackerConfig`'s defaults and the options."""
    config = TrackerConfig()
    quality = config.min_quality if args.min_quality is None else args.min_quality
    overlap = config.keyframe_overlap if args.keyframe_overlap is None else args.keyframe_overlap
    return (
        f"RotationTracker: {config.iterations} iterations per level, keyframe_overlap {overlap:g}, refresh_ratio "
        f"{config.refresh_ratio}, keyframe_quality {config.keyframe_quality:g}, min_view_overlap "
        f"{config.min_view_overlap:g}, min_quality {quality:g} (quality_source {config.quality_source!r}, level "
        f"{config.quality_level}), require_convergence {config.require_convergence}, {config.motion_model} "
        f"prediction, recovery_budget {config.recovery_budget}, recovery_batch {config.recovery_batch}."
    )


def frame_cell(run: Track, index: int) -> str:
    """One cell of the per-frame table: the error, and for a lost frame its quality and LK status."""
    if run.tracked[index]:
        return f"{run.errors[index]:.3f}"
    status = STATUS_SHORT.get(run.status[index], run.status[index].lower())
    return f"{run.errors[index]:.3f} lost q {run.quality[index]:.2f} {status}"


def part_truth(args: argparse.Namespace, sources: Tensor, names: list[str], report: Report) -> list[Track]:
    """Part 1: every pyramid under every lighting and recovery setting, ``--rounds`` times in turn (the tracker is
    deterministic: the poses of every round are the same; each frame's time is its median over the rounds)."""
    sequences = {lighting: render(args, sources, names, lighting) for lighting in args.lighting}
    keys = [
        (lighting, recovery, method)
        for lighting in args.lighting
        for recovery in args.recovery
        for method in methods(args)
    ]
    rounds: dict[tuple[str, str, str], list[Track]] = {key: [] for key in keys}
    for _ in range(args.rounds):
        for lighting, recovery, method in keys:
            rounds[lighting, recovery, method].append(
                track(method, sequences[lighting], lighting, args, recovery=recovery)
            )
    runs = [median_times(rounds[key]) for key in keys]
    sequence = next(iter(sequences.values()))
    report.line(
        f"Scene webcam/{args.scene}: {len(names)} source frames {sources.shape[-1]}x{sources.shape[-2]} "
        f"(focal {args.source_focal:g} px); {args.frames} frames {SIZE[1]}x{SIZE[0]}, fov {FOV:g} degrees (focal "
        f"{float(sequence.K[0, 0]):.1f} px), pan {args.pan:g} degrees ({args.pan / (args.frames - 1):.2f} per frame), "
        f"tilt +-{args.tilt:g} degrees; smallest fraction of a frame inside the source: {sequence.valid_fraction:.3f}."
    )
    report.table(
        "Part 1: rotation tracking against ground truth (errors in degrees; median and max over tracked frames; "
        "final: last frame, as reported; target: final < 0.5)",
        [
            "pyramid",
            "lighting",
            "frames",
            "tracked",
            "lost",
            "first lost",
            "keyframes",
            "median",
            "max",
            "final",
            "target",
            "alignments",
            "max/frame",
            "fps",
        ],
        [summary_row(run) for run in runs],
    )
    report.note(
        "sweep lighting blends, and steps lighting shows in turn: "
        + ", ".join(sequences.get("sweep", sequences.get("steps", sequence)).sources),
        f"pyramids: rgb = ImagePyramid(mode='rgb'), 5 levels; vgg16 = VGG16Pyramid(levels={args.vgg_levels}, "
        "weights='hed'), raw activations"
        + f", {border_crop('vgg16', args)} level pixels cropped on every side"
        + "; vgg16 bf16: the same with precision='bf16'. "
        + tracker_settings(args),
        "alignments: LK alignments run over the sequence (one per frame, more where recovery ran); max/frame: the most "
        "in one frame; fps: frames 2.. over their wall time, recovery included. exhaustive: recovery_budget=8, "
        "recovery_batch=None (every candidate in one batch, the best kept: the search of earlier versions).",
    )
    per_frame = [[index, *(frame_cell(run, index) for run in runs)] for index in range(len(runs[0].errors))]
    report.table(
        "Part 1: error per frame (degrees; 'lost': the tracker reported the frame lost, with the quality and the LK "
        "status of its best attempt: conv = converged, max = iteration cap, left = left the image)",
        ["frame", *(f"{run.method} {run.lighting}" for run in runs)],
        per_frame,
    )
    if args.plot is not None:
        save_plot(runs, args.plot, f"webcam/{args.scene}, {args.frames} frames, pan {args.pan:g} deg")
        report.line(f"figure: {args.plot}")
    part_target(runs, args, report)
    return runs


def median_times(rounds: list[Track]) -> Track:
    """The first round's run with each frame's wall, CPU and feature times the median over ``rounds``."""
    run = rounds[0]
    for name in ("frame_seconds", "frame_cpu_seconds", "feature_seconds"):
        setattr(
            run, name, [statistics.median(times) for times in zip(*(getattr(r, name) for r in rounds), strict=True)]
        )
    return run


def pose_difference(run: Track, reference: Track) -> float:
    """Largest angle in degrees between the poses two runs report for the same frames."""
    return max(
        rotation_angle(torch.tensor(a), torch.tensor(b))
        for a, b in zip(run.rotations, reference.rotations, strict=True)
    )


def sibling(runs: list[Track], run: Track, name: str) -> Track | None:
    """The run of method ``name`` on the same sequence (lighting) with the same recovery setting, if any."""
    return next((r for r in runs if r.name == name and (r.lighting, r.recovery) == (run.lighting, run.recovery)), None)


def part_target(runs: list[Track], args: argparse.Namespace, report: Report) -> None:
    """Part 3: fps, alignments, lost frames and errors of every run of part 1, bf16 poses against fp32 and selected
    channels' poses against all channels'."""
    rows = []
    for run in runs:
        lost, _, median, largest, final = error_stats(run)
        fp32 = sibling(runs, run, "vgg16") if run.name.startswith("vgg16-") else None
        full = sibling(runs, run, run.name.removesuffix(SELECTED)) if run.name.endswith(SELECTED) else None
        difference = pose_difference(run, fp32) if fp32 is not None else math.nan
        fps = sequence_fps(run)
        if run.name.startswith("vgg16"):
            met = fps >= TARGET_FPS and (fp32 is None or difference <= TARGET_POSE)
            target = "met" if met else "missed"
        else:
            target = "-"
        attempts = run.attempts[1:]
        rows.append(
            [
                run.method,
                run.lighting,
                fps,
                sequence_cpu_fps(run),
                statistics.median(run.frame_seconds[1:]) * 1e3,
                max(run.frame_seconds[1:]) * 1e3,
                sum(attempts) / len(attempts),
                max(attempts),
                lost,
                median,
                largest,
                final,
                difference if fp32 is not None else "-",
                *([pose_difference(run, full) if full is not None else "-"] if args.selection is not None else []),
                target,
            ]
        )
    report.table(
        f"Part 3: speed target, {SIZE[1]}x{SIZE[0]}, {args.device}, {torch.get_num_threads()} threads (fps: frames "
        f"2..{args.frames} over their wall time, recovery included; target: VGG-16 >= {TARGET_FPS:g} fps with poses "
        f"within {TARGET_POSE:g} degree of fp32)",
        [
            "pyramid",
            "lighting",
            "fps",
            "cpu fps",
            "median ms",
            "max ms",
            "alignments/frame",
            "max/frame",
            "lost",
            "median",
            "max",
            "final",
            "vs fp32",
            *(["vs all ch."] if args.selection is not None else []),
            "target",
        ],
        rows,
    )
    report.note(
        "cpu fps: the same frames over the process's CPU time (with one thread, what other jobs on the machine "
        "change least); median / max ms: wall time of one frame; alignments/frame: mean over frames 2..; errors in "
        "degrees (median and max over tracked frames, final frame as reported); vs fp32: largest angle between this "
        "run's pose and the fp32 run's on the same frame."
        + (
            " vs all ch.: largest angle between a selected run's pose and the same precision's all-channel run's."
            if args.selection is not None
            else ""
        )
    )
    if args.selection is not None:
        report.note(channels_note(args))


def channels_note(args: argparse.Namespace) -> str:
    """What ``--channels`` selected: the file, its rule, the channels per level and the frames it was scored on."""
    selection = args.selection
    counts = ", ".join(
        f"{name} {chosen.numel()}/{total}"
        for name, chosen, total in zip(selection.level_names, selection.channels, selection.level_channels, strict=True)
    )
    frames = sum(len(names) for names in selection.frames)
    return (
        f"selected runs: --channels {args.channels} ({selection.rule or 'no rule recorded'}; {counts}; scored on "
        f"{frames} frames), tracked with RotationTracker(channels=...)."
    )


def part_speed(args: argparse.Namespace, sources: Tensor, names: list[str], report: Report) -> list[dict]:
    """Part 2: frames per second with and without feature extraction, and the pyramid alone."""
    sequence = render(args, sources, names, "constant")
    frames = min(args.speed_frames, args.frames)
    device = torch.device(args.device)
    rows = []
    for method in methods(args):
        run = track(method, sequence, "constant", args, frames=frames)
        timed = run.frame_seconds[1:]  # the first frame only starts the map
        features = run.feature_seconds[1:]
        rest = [total - feature for total, feature in zip(timed, features, strict=True)]
        pyramid = make_pyramid(method, args)
        channels = method_channels(method, args)
        pyramid = (pyramid if channels is None else SelectedPyramid(pyramid, channels)).to(device).eval()
        frame = sequence.frames[:1].to(device)
        with torch.no_grad():
            alone_ms, _ = time_call(lambda p=pyramid, f=frame: p(f), args.repeats, device, warmup=1)
        total_ms, feature_ms, rest_ms = (statistics.median(v) * 1e3 for v in (timed, features, rest))
        rows.append(
            {
                "method": run.method,
                "frames": len(timed),
                "tracked": sum(run.tracked[1:]),
                "total_ms": total_ms,
                "feature_ms": feature_ms,
                "rest_ms": rest_ms,
                "pyramid_alone_ms": alone_ms,
                "fps": 1e3 / total_ms,
                "fps_without_features": 1e3 / rest_ms,
            }
        )
    report.table(
        f"Part 2: tracker speed, {SIZE[1]}x{SIZE[0]} frames, {args.device}, {torch.get_num_threads()} threads "
        f"(median over frames 2..{frames} of the constant-lighting sequence)",
        [
            "pyramid",
            "frames",
            "tracked",
            "ms/frame",
            "features ms",
            "rest ms",
            "pyramid alone ms",
            "fps",
            "fps w/o features",
        ],
        [
            [
                r["method"],
                r["frames"],
                r["tracked"],
                r["total_ms"],
                r["feature_ms"],
                r["rest_ms"],
                r["pyramid_alone_ms"],
                r["fps"],
                r["fps_without_features"],
            ]
            for r in rows
        ],
    )
    report.note(
        "features ms: the tracker's own pyramid calls on each frame (one per frame), timed by hooks on the pyramid "
        "module; rest: overlaps, alignment and checks. pyramid alone: one frame, median of --repeats calls after a "
        "warm-up.",
        "The paper reports 15-20 fps on a 2017 GPU with the whole VGG pyramid.",
    )
    return rows


# ---------------------------------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------------------------------
def _names(text: str, allowed: tuple[str, ...]) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names or any(name not in allowed for name in names):
        raise argparse.ArgumentTypeError(f"expected a comma-separated subset of {', '.join(allowed)}, got {text!r}")
    return names


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The benchmark's options."""
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--scene", choices=tuple(SCENES), default="panorama", help="webcam scene of the sources")
    parser.add_argument("--frames", type=int, default=40, help="frames of the sequence (default: 40)")
    parser.add_argument("--pan", type=float, default=None, help="pan in degrees (default: 50 panorama, 40 courbevoie)")
    parser.add_argument("--tilt", type=float, default=3.0, help="tilt amplitude in degrees (default: 3)")
    parser.add_argument("--source-focal", type=float, default=None, help="focal length of the sources in pixels")
    parser.add_argument("--pyramids", type=lambda s: _names(s, ("rgb", "vgg16")), default=["rgb", "vgg16"])
    parser.add_argument("--vgg-levels", default=DEFAULT_VGG_LEVELS, help="VGG-16 levels (default: %(default)s)")
    parser.add_argument(
        "--precisions",
        type=lambda s: _names(s, PRECISIONS),
        default=list(PRECISIONS),
        help="VGG-16 feature precisions to run (default: fp32,bf16)",
    )
    parser.add_argument(
        "--recovery",
        type=lambda s: _names(s, tuple(RECOVERY)),
        default=["budget"],
        help="recovery settings to run: budget (the tracker's defaults), exhaustive (the former search), nosearch "
        "(budget without the global search); default: budget",
    )
    parser.add_argument(
        "--lighting",
        type=lambda s: _names(s, LIGHTINGS),
        default=list(LIGHTINGS),
        help="lightings (default: constant,sweep,relight,steps)",
    )
    parser.add_argument(
        "--channels",
        type=Path,
        default=None,
        help="a channel selection (JSON with chosen channels): every VGG-16 run is repeated on its channels",
    )
    parser.add_argument("--sources", type=int, default=None, help="use this many source frames, spread evenly")
    parser.add_argument("--min-quality", type=float, default=None, help="RotationTracker min_quality (default: its)")
    parser.add_argument("--keyframe-overlap", type=float, default=None, help="RotationTracker keyframe_overlap")
    parser.add_argument(
        "--vgg-crop", type=int, default=None, help="crop VGG-16 levels by this many level pixels (default: tracker's)"
    )
    parser.add_argument(
        "--rounds", type=int, default=1, help="part 1: track every sequence this many times in turn, median times"
    )
    parser.add_argument("--speed-frames", type=int, default=20, help="frames timed in part 2 (default: 20)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls of the pyramid alone (default: 5)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="device (default: cpu)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--plot", type=Path, default=None, help="write the error-per-frame figure to this PNG")
    parser.add_argument("--json", type=Path, default=None, help="write every measured number to this JSON file")
    parser.add_argument("--markdown", type=Path, default=None, help="write the printed tables to this Markdown file")
    parser.add_argument("--only", choices=("truth", "speed"), default=None, help="run one part only")
    args = parser.parse_args(argv)
    default_pan, default_focal = SCENES[args.scene]
    args.pan = default_pan if args.pan is None else args.pan
    args.source_focal = default_focal if args.source_focal is None else args.source_focal
    if args.frames < 2 or args.speed_frames < 2:
        parser.error("--frames and --speed-frames must be >= 2")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    if args.sources is not None and args.sources < 1:
        parser.error("--sources must be >= 1")
    args.selection = None if args.channels is None else load_selection(parser, args)
    return args


def load_selection(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ChannelSelection:
    """The ``--channels`` selection, checked: chosen channels, scored on VGG-16 (hed) and covering ``--vgg-levels``
    (the parser's error, naming the option, otherwise)."""
    if "vgg16" not in args.pyramids:
        parser.error("--channels selects VGG-16 channels: --pyramids must include vgg16")
    try:
        selection = ChannelSelection.load(args.channels)
        selection.subsets()
        selection.check_pyramid("vgg16", "hed", [level.strip() for level in args.vgg_levels.split(",")])
    except ValueError as error:
        parser.error(f"--channels: {error}")
    return selection


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its tables; returns the exit status."""
    args = parse_args(argv)
    scene = DATA_ROOT / "webcam" / args.scene
    if not scene.is_dir():
        print(f"SKIPPED: webcam scene not found under {scene.resolve()} (the shared data folder is absent)")
        return 0
    if args.device == "cuda" and not torch.cuda.is_available():
        print("SKIPPED: --device cuda requested but torch.cuda.is_available() is False")
        return 0
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    meta = environment(args.device)
    load = meta["load_average_at_start"]
    report = Report()
    report.heading("kornia_lk mosaic benchmark: rotation tracking")
    report.note(
        f"kornia_lk {kornia_lk.__version__}, torch {meta['torch']}, python {meta['python']}",
        f"device {meta['device']}, {meta['cpu_count']} CPU cores, torch threads {meta['torch_threads']}, load "
        f"average at start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)",
    )
    sources, names = load_sources(args.scene, args.sources)
    settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items() if k != "selection"}
    output: dict = {"settings": settings, "meta": meta}
    if args.selection is not None:
        output["channels"] = {
            "rule": args.selection.rule,
            "subsets": {k: v.tolist() for k, v in args.selection.subsets().items()},
        }
    try:
        with torch.no_grad():
            if args.only in (None, "truth"):
                output["truth"] = [run.__dict__ for run in part_truth(args, sources, names, report)]
            if args.only in (None, "speed"):
                output["speed"] = part_speed(args, sources, names, report)
    except KeyboardInterrupt:
        print("interrupted: the tables printed above are complete; no JSON or Markdown written", file=sys.stderr)
        return 130
    end_load = load_average()
    output["seconds"] = time.perf_counter() - started
    report.line(f"total {output['seconds']:.0f} s; load average at end {end_load[0]:.2f} / {end_load[1]:.2f}")
    write_outputs(output, report, args.json, args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
