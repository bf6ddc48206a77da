"""Warp models: parameters <-> pixel matrices, Jacobians at the identity, inverse composition."""

from __future__ import annotations

from torch import Tensor

from kornia_lk.warps.affine import Affine
from kornia_lk.warps.base import Warp
from kornia_lk.warps.homography import Homography
from kornia_lk.warps.rotation import Rotation, check_intrinsics, intrinsics_from_fov, scale_intrinsics
from kornia_lk.warps.translation import Translation

__all__ = [
    "WARP_NAMES",
    "Affine",
    "Homography",
    "Rotation",
    "Translation",
    "Warp",
    "check_intrinsics",
    "intrinsics_from_fov",
    "make_warp",
    "scale_intrinsics",
]

#: Names accepted by :func:`make_warp`, the functional API and the command line.
WARP_NAMES = ("translation", "affine", "homography", "rotation")


def make_warp(warp: str | Warp, K: Tensor | None = None) -> Warp:
    """Build a warp model from its name (``K`` is required for ``"rotation"``) or pass an instance through."""
    if isinstance(warp, Warp):
        return warp
    if warp == "translation":
        return Translation()
    if warp == "affine":
        return Affine()
    if warp == "homography":
        return Homography()
    if warp == "rotation":
        if K is None:
            raise ValueError("warp='rotation' needs intrinsics: pass K (3, 3) or (B, 3, 3), or a field of view")
        return Rotation(K)
    raise ValueError(f"warp must be one of {WARP_NAMES} or a Warp instance, got {warp!r}")
