"""Seams of real-photo panoramas: exposure compensation and blending, measured from ``kornia-lk mosaic`` poses.

Reads the ``--poses`` JSON of a ``kornia-lk mosaic`` run (the frames, their rotations and ``K``), renders the tracked
frames with every exposure (none, gain, gain-rgb: one gain per channel) and blend (feather, multiband) of
:func:`kornia_lk.mosaic.render_panorama` and reports, for each:

- ``overlap``: the mean absolute difference (images in [0, 1], channels averaged) between two frames over the
  panorama pixels both see, after the gains: what an exposure difference leaves for the blend to hide;
- ``seam``: the mean absolute difference between the panorama's mean over the 8 pixels left and right of each seam
  pixel (where the frame of highest feather weight changes along a row), beside the same statistic over every
  covered pixel (``texture``): a visible seam has ``seam`` well above ``texture``.

Writes ``OUT/<name>_<exposure>_<blend>.png``. Run: ``python benchmarks/bench_seams.py POSES.json [POSES.json ...]
[--out out/seams] [--band 8]``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
import torch.nn.functional as F

from kornia_lk.io import load_image, save_image
from kornia_lk.mosaic import render_panorama
from kornia_lk.mosaic.compositing import feather_weights
from kornia_lk.mosaic.projection import equirectangular_rays, project_to_panorama
from kornia_lk.pyramids.resize import resize_images


def load_run(path: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """Tracked frames ``(N, 3, H, W)`` at the tracked size, rotations ``(N, 3, 3)``, ``K`` and the document."""
    document = json.loads(path.read_text())
    size = tuple(document["size"])
    frames, rotations = [], []
    for record in document["frames"]:
        if record["tracked"]:
            image = load_image(record["file"])
            if tuple(image.shape[-2:]) != size:
                image = resize_images(image, size).clamp(0, 1)
            frames.append(image)
            rotations.append(torch.tensor(record["rotation"]))
    return torch.cat(frames), torch.stack(rotations), torch.tensor(document["K"], dtype=torch.float32), document


def measure(frames: torch.Tensor, rotations: torch.Tensor, K: torch.Tensor, pano, band: int) -> dict[str, float]:
    """The module docstring's ``overlap``, ``seam`` and ``texture`` of one rendered panorama."""
    size = pano.size
    rays = equirectangular_rays(pano.extent, size)
    images = frames if pano.gains is None else frames * pano.gains[:, :, None, None]
    feather = feather_weights(*frames.shape[-2:]).expand(len(frames), -1, -1, -1)
    values, valid = project_to_panorama(torch.cat([images, feather], 1), rotations, K, rays)
    weights = values[:, -1:] * valid
    gray, covered = values[:, :-1].mean(1), valid[:, 0]
    differences, areas = [], []
    for i in range(len(frames)):
        for j in range(i + 1, len(frames)):
            both = covered[i] & covered[j]
            if both.sum() > 100:
                differences.append((gray[i] - gray[j])[both].abs().sum())
                areas.append(both.sum())
    overlap = float(sum(differences) / sum(areas)) if areas else float("nan")
    owner = weights.argmax(0)[0]
    inside = pano.weight[0] > 0
    seam = (owner[:, 1:] != owner[:, :-1]) & inside[:, 1:] & inside[:, :-1]
    image = pano.image.mean(0, keepdim=True)[None]
    box = torch.ones(1, 1, 1, band) / band
    mean_left = F.conv2d(F.pad(image, (band - 1, 0, 0, 0), mode="replicate"), box)[0, 0]  # mean of [j - band + 1, j]
    step = (mean_left[:, band:] - mean_left[:, :-band]).abs()  # right box [j+1, j+band] minus left box, at j
    seam = seam[:, : step.shape[1]]
    # at least band pixels inside on both sides
    whole = F.max_pool2d((~inside).float()[None, None], (1, 2 * band + 1), 1, (0, band))[0, 0] == 0
    keep = whole[:, : step.shape[1]]
    return {
        "overlap": overlap,
        "seam": float(step[seam & keep].mean()) if bool((seam & keep).any()) else float("nan"),
        "texture": float(step[keep].mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("poses", nargs="+", type=Path, help="--poses JSON files of kornia-lk mosaic runs")
    parser.add_argument("--out", type=Path, default=Path("out/seams"), help="folder of the panoramas")
    parser.add_argument("--band", type=int, default=8, help="pixels averaged on each side of a seam (default: 8)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.set_grad_enabled(False)
    print(f"{'set':24s} {'exposure':8s} {'blend':9s} {'overlap':>8s} {'seam':>8s} {'texture':>8s}  gains")
    for path in args.poses:
        frames, rotations, K, document = load_run(path)
        size = tuple(document["panorama"]["size"]) if document.get("panorama") else None
        for exposure in ("none", "gain", "gain-rgb"):
            for blend in ("feather", "multiband"):
                options = {"exposure": exposure[:4], "per_channel": exposure == "gain-rgb", "blend": blend}
                pano = render_panorama(frames, rotations, K, size=size, **options)
                save_image(args.out / f"{path.stem}_{exposure}_{blend}.png", pano.image.clamp(0, 1))
                m = measure(frames, rotations, K, pano, args.band)
                gains = "" if pano.gains is None else " ".join(f"{g:.3f}" for g in pano.gains.flatten().tolist())
                print(
                    f"{path.stem:24s} {exposure:8s} {blend:9s} {m['overlap']:8.4f} {m['seam']:8.4f} "
                    f"{m['texture']:8.4f}  {gains}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
