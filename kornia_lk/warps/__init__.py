"""Warp models: parameters <-> pixel matrices, Jacobians at the identity, inverse composition."""

from __future__ import annotations

from torch import Tensor

from kornia_lk.checks import check_number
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
    "resolve_warp",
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


def resolve_warp(warp: str | Warp, height: int, width: int, K: Tensor | None = None, fov: float | None = None) -> Warp:
    """A warp model from a name or instance; ``"rotation"`` takes ``K`` (pixels of the input images) or a
    horizontal field of view ``fov`` in degrees (principal point at the image centre)."""
    rotation = warp == "rotation" if isinstance(warp, str) else False
    if (K is not None or fov is not None) and not rotation:
        given = "K" if K is not None else "fov"
        what = f"warp={warp!r}" if isinstance(warp, str) else f"a {type(warp).__name__} instance (it holds its own K)"
        raise ValueError(f"{given} applies to warp='rotation' only, not to {what}")
    if K is not None and fov is not None:
        raise ValueError("pass K or fov, not both: fov builds K (principal point at the image centre)")
    if rotation and K is None:
        if fov is None:
            raise ValueError("warp='rotation' needs intrinsics: pass K=(3, 3) or (B, 3, 3) tensor, or fov=degrees")
        K = intrinsics_from_fov(
            check_number(fov, "fov", minimum=0.0, maximum=180.0, above=True, below=True), height, width
        )
    return make_warp(warp, K)
