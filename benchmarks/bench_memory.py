"""Peak memory of VGG-16 alignments: the default (no autograd graph for inference) against a graph kept.

Each case runs in a fresh process (so that one case's peak does not hide another's) and reports the peak resident
set size of that process (``ru_maxrss``), the resident size once the model, images and pyramid code are loaded,
and the difference, the alignment's own peak. Cases: the bundled courbevoie webcam pair (day -> night), resized to
224x224 and 480x640, the rotation warp (60 degree field of view) from 1 or 8 starts of 0.3-0.6 rad, VGG-16 with its
13 levels (``hed`` weights when installed, random weights otherwise: the memory is the same), 30 iterations per
level.

    python benchmarks/bench_memory.py [--sizes 224x224,480x640] [--starts 1,8] [--graph-cases 224x224:1]
        [--markdown out.md] [--json out.json]

``--graph-cases`` lists the cases also run with ``detach=False`` (a graph through every iteration, as a training
step builds): that graph grows with the iterations, so keep those cases small.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path

from _common import BUNDLED, Report, environment, parse_sizes, write_outputs
from tqdm import tqdm

PAIR = ("webcam_courbevoie_20140405_112704.jpg", "webcam_courbevoie_20140604_025707.jpg")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kilobytes on Linux


def run_case(size: tuple[int, int], starts: int, graph: bool, iterations: int) -> dict:
    """One case in this process: what :func:`main` runs in a child process per case."""
    import torch

    import kornia_lk
    from kornia_lk.io import load_image
    from kornia_lk.pyramids import VGG16Pyramid, resize_images
    from kornia_lk.warps import Rotation, intrinsics_from_fov

    torch.set_num_threads(1)
    template, reference = (resize_images(load_image(BUNDLED / name), size).clamp(0, 1) for name in PAIR)
    try:
        pyramid = VGG16Pyramid(weights="hed")
        weights = "hed"
    except (ImportError, OSError, ValueError):
        pyramid, weights = VGG16Pyramid(weights=None), "random"
    warp = Rotation(intrinsics_from_fov(60.0, *size))
    generator = torch.Generator().manual_seed(0)
    angle = 0.3 + 0.3 * torch.rand(starts, generator=generator)
    direction = torch.nn.functional.normalize(torch.randn(starts, 3, generator=generator), dim=1)
    init = direction * angle[:, None]
    # Load everything once at a tiny size, so the baseline holds the code and the model, not the alignment.
    kornia_lk.align(template[..., :32, :32], reference[..., :32, :32], warp="translation", pyramid="gray")
    baseline = _peak_mb()
    options = dict(detach=False) if graph else {}
    result = kornia_lk.align(
        template, reference, warp=warp, pyramid=pyramid, init=init, iterations=iterations, **options
    )
    peak = _peak_mb()
    return {
        "size": list(size),
        "starts": starts,
        "graph": graph,
        "weights": weights,
        "iterations": iterations,
        "baseline_mb": round(baseline, 1),
        "peak_mb": round(peak, 1),
        "alignment_mb": round(peak - baseline, 1),
        "kept_graph": bool(result.matrix.requires_grad),
    }


def _child(size: tuple[int, int], starts: int, graph: bool, iterations: int) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--case", f"{size[0]}x{size[1]}:{starts}:{int(graph)}"]
    command += ["--iterations", str(iterations)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        return {"size": list(size), "starts": starts, "graph": graph, "error": done.stderr.strip().splitlines()[-1:]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="224x224,480x640", help="HxW sizes (default: %(default)s)")
    parser.add_argument("--starts", default="1,8", help="numbers of starts (default: %(default)s)")
    parser.add_argument("--graph-cases", default="224x224:1", help="SIZE:STARTS run with a graph too, or 'none'")
    parser.add_argument("--iterations", type=int, default=30, help="iterations per level (default: %(default)s)")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case in this process
    parser.add_argument("--markdown", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if args.case:
        size_text, starts, graph = args.case.split(":")
        print(json.dumps(run_case(parse_sizes(size_text)[0], int(starts), graph == "1", args.iterations)))
        return 0
    sizes = parse_sizes(args.sizes)
    counts = [int(n) for n in args.starts.split(",")]
    graph_cases = set() if args.graph_cases == "none" else set(args.graph_cases.split(","))
    cases = [(size, n, False) for size in sizes for n in counts]
    cases += [(size, n, True) for size in sizes for n in counts if f"{size[0]}x{size[1]}:{n}" in graph_cases]
    rows, records = [], []
    for size, starts, graph in tqdm(cases, desc="memory cases", unit="case"):
        record = _child(size, starts, graph, args.iterations)
        records.append(record)
        if "error" in record:
            rows.append([f"{size[0]}x{size[1]}", starts, "graph" if graph else "default", "failed", "", "", ""])
            continue
        rows.append(
            [
                f"{size[0]}x{size[1]}",
                starts,
                "graph (detach=False)" if graph else "default (no graph)",
                record["peak_mb"],
                record["baseline_mb"],
                record["alignment_mb"],
                "yes" if record["kept_graph"] else "no",
            ]
        )
    report = Report()
    report.heading("Peak memory of VGG-16 alignments")
    report.table(
        f"VGG-16 (13 levels), rotation, {args.iterations} iterations per level, starts 0.3-0.6 rad; MB resident",
        ["size", "starts", "mode", "peak", "loaded", "alignment", "graph kept"],
        rows,
    )
    env = environment()
    report.note(f"machine: {env.get('cpu', '')}; torch {env.get('torch', '')}; one thread; peak = ru_maxrss")
    write_outputs({"cases": records, "environment": env}, report, args.json, args.markdown)
    return 0 if all("error" not in r for r in records) else 1


if __name__ == "__main__":
    raise SystemExit(main())
