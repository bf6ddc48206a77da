"""Test helpers: bundled sample images, the optional shared data folder, synthetic renderings."""

from __future__ import annotations

import urllib.error
from pathlib import Path

import kornia
import pytest
import torch

from kornia_lk.geometry import apply_matrix
from kornia_lk.io import load_image, load_matrix

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "data"
SHARED = ROOT.parent / "shared" / "data"


def fail_downloads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Make torch.hub's download fail as it does without a network; the returned list records the URLs asked for."""
    asked: list[str] = []

    def fail(url: str, *args, **kwargs) -> None:
        asked.append(url)
        raise urllib.error.URLError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(torch.hub, "download_url_to_file", fail)
    return asked


def bundled_image(name: str) -> torch.Tensor:
    """A bundled sample image, ``(1, 3, H, W)`` in [0, 1]."""
    return load_image(BUNDLED / name)


def bundled_matrix(name: str) -> torch.Tensor:
    return load_matrix(BUNDLED / name).float()


def shared_path(*parts: str) -> Path:
    """A path under ``../shared/data``; skips the test with the reason when the folder is absent."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"extended test: {path} not found (the shared data folder beside the checkout is absent)")
    return path


def render(image: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """Reference images with ``reference(M x) = image(x)``: ``(1|B, C, H, W)`` and ``(B, 3, 3)`` -> ``(B, C, H, W)``."""
    batch = matrix.shape[0]
    source = image.expand(batch, -1, -1, -1)
    return kornia.geometry.warp_perspective(source, matrix, tuple(image.shape[-2:]), align_corners=True)


def perturbed_corners(matrix: torch.Tensor, height: int, width: int, pixels: float, seed: int) -> torch.Tensor:
    """``matrix`` ``(B, 3, 3)`` with the images of the four corners moved by up to ``pixels`` (seeded)."""
    generator = torch.Generator().manual_seed(seed)
    corners = torch.tensor([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])
    corners = corners.expand(matrix.shape[0], 4, 2)
    moved = (
        apply_matrix(matrix.float(), corners)
        + (torch.rand(matrix.shape[0], 4, 2, generator=generator) * 2 - 1) * pixels
    )
    return kornia.geometry.get_perspective_transform(corners, moved)
