"""What ``kornia-lk mosaic`` reports: the ``--poses`` JSON document (per frame its rotation, how it was found and
its quality), the summary printed after the run and the message of an interrupted run."""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from typing import Any

from torch import Tensor

from kornia_lk.cli.common import STDOUT, finite_or_none
from kornia_lk.cli.features import channels_summary
from kornia_lk.mosaic import RotationTracker, TrackedFrame, TrackerConfig
from kornia_lk.mosaic.consistency import refine_map
from kornia_lk.solver import Status

__all__ = ["MosaicRun", "document", "frame_record", "kept", "refine", "summary"]


@dataclass
class MosaicRun:
    """What the tracking loop produced so far."""

    records: list[dict[str, Any]] = field(default_factory=list)
    images: list[Tensor] = field(default_factory=list)
    seconds: float = 0.0
    channels: dict[str, Any] | None = None  #: the --channels record (channels_record)
    refinement: dict[str, Any] | None = None  #: MapRefinement.record() plus its seconds; None when not refined
    frame_sizes: list[list[int]] | None = None  #: [H, W] of every file when they differ (centred on a canvas)
    fov_search: dict[str, Any] | None = None  #: the --fov auto estimate (fov_search_record); None when given


def frame_record(path: str, tracked: TrackedFrame) -> dict[str, Any]:
    """The JSON entry of one tracked frame (``found``: ``tracked``, ``searched``, ``relocalised`` or ``lost``)."""
    return {
        "file": path,
        "index": int(tracked.index),
        "rotation": tracked.rotation.double().cpu().tolist(),
        "keyframe": bool(tracked.keyframe),
        "tracked": bool(tracked.tracked),
        "found": tracked.found,
        "cost": finite_or_none(float(tracked.cost)),
        "keyframe_index": int(tracked.keyframe_index),
        "overlap": finite_or_none(float(tracked.overlap)),
        "quality": finite_or_none(float(tracked.quality)),
        "status": Status(int(tracked.status)).name if int(tracked.status) >= 0 else None,
        "attempts": int(tracked.attempts),
        "strong": bool(tracked.strong),
    }


def refine(tracker: RotationTracker, run: MosaicRun) -> None:
    """Refine the map after tracking (unless the tracker's ``refine`` is off): the records take the refined
    rotations and ``run.refinement`` the before/after edge angles."""
    start = time.perf_counter()
    refinement = refine_map(tracker)
    if refinement is None:
        return
    for record, tracked in zip(run.records, tracker.history, strict=True):
        record["rotation"] = tracked.rotation.double().cpu().tolist()
    run.refinement = {**refinement.record(), "seconds": time.perf_counter() - start}
    run.refinement = {
        key: finite_or_none(value) if isinstance(value, float) else value for key, value in run.refinement.items()
    }


def document(
    args: argparse.Namespace,
    K: Tensor,
    size_in: tuple[int, int],
    size: tuple[int, int],
    run: MosaicRun,
    config: TrackerConfig,
) -> dict:
    """The ``--poses`` JSON document (``channels``: the ``--channels`` file, rule and channels kept, or ``null``;
    ``search``: the global search's settings, ``null`` when it was off; ``refinement``: the keyframe pairs aligned
    after tracking and the mean and largest angle (degrees) between the poses and those pairs' measured relative
    rotations before and after the joint refinement, ``null`` when it did not run)."""
    search = None
    if config.search:
        search = {"starts": config.search_starts, "spacing": config.search_spacing, "roll": config.search_roll}
        search["ratio"] = config.search_ratio  # acceptance on distinct evidence (None: off)
        search["wide_overlap"] = config.search_wide_overlap  # the second search's reach (None: none)
        search["wide_roll"] = config.search_wide_roll if config.search_wide_overlap is not None else None
    return {
        "convention": (
            "rotation: 3x3 world-from-camera (a ray r in the camera maps to R r in the world; world = the first "
            "tracked frame); "
            "K: intrinsics in the pixels of the tracked frames (size, height x width), pixel centres at integers; "
            "frames of different sizes (frame_sizes) are centred on a canvas of size, K its intrinsics"
        ),
        "K": K.double().cpu().tolist(),
        "fov": args.fov,
        "input_size": list(size_in),
        "size": list(size),
        "frame_sizes": run.frame_sizes,
        "fov_search": run.fov_search,
        "pyramid": args.pyramid,
        "channels": run.channels,
        "search": search,
        "refinement": run.refinement,
        "frames_total": len(args.frames),
        "frames": run.records,
        "keyframes": [record["index"] for record in run.records if record["keyframe"]],
        "tracking_seconds": run.seconds,
    }


def summary(document: dict, run: MosaicRun, panorama: Any, out: str) -> str:
    """The lines printed after a run: frames tracked (found by the search), lost, keyframes, speed, panorama."""
    frames = document["frames"]
    tracked = sum(record["tracked"] for record in frames)
    found = [record["found"] for record in frames]
    fps = len(frames) / run.seconds if run.seconds > 0 else math.nan
    by_search = ""
    if document["search"] is not None:
        by_search = f" (searched {found.count('searched')}, relocalised {found.count('relocalised')})"
    lines = [
        f"frames: {len(frames)}   tracked: {tracked}{by_search}   lost: {len(frames) - tracked}   "
        f"keyframes: {len(document['keyframes'])}   ({document['size'][1]}x{document['size'][0]} px, "
        f"{document['pyramid']} pyramid)",
        f"tracking: {run.seconds:.2f} s, {fps:.2f} frames/s (features included, loading excluded)",
    ]
    lines += [channels_summary(document["channels"])] if document["channels"] is not None else []
    refined = document.get("refinement")
    if refined is not None:
        lines.append(
            f"refinement: {refined['pairs_accepted']} of {refined['pairs_aligned']} keyframe pairs aligned "
            f"({refined['loop_edges']} besides the tracked ones), mean pair angle error "
            f"{_degrees(refined['mean_edge_degrees_before'])} -> {_degrees(refined['mean_edge_degrees_after'])}"
        )
    if panorama is None:
        lines.append(f"panorama: none written to {out} (no frame was tracked)")
    else:
        height, width = panorama.image.shape[-2:]
        covered = document.get("panorama", {}).get("coverage")
        seen = ""
        if covered is not None:
            seen = f" (covered {covered['covered']:.0%}, by two frames or more {covered['overlapped']:.0%})"
        lines.append(f"panorama: {width}x{height} px -> {out}{seen}")
        if covered is not None and covered["file"] is not None:
            lines.append(f"coverage: {covered['file']} (up to {covered['max_frames']} frames over a pixel)")
    return "\n".join(lines)


def _degrees(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f} deg"


def kept(args: argparse.Namespace, run: MosaicRun) -> str:
    """What an interrupted run kept of the poses."""
    count = len(run.records)
    frames = f"{count} frame{'' if count == 1 else 's'} tracked"
    if args.poses is None:
        return "no poses written"
    if args.poses == STDOUT:
        return f"the poses of the {frames} went to standard output"
    return f"{args.poses} holds the poses of the {frames}"
