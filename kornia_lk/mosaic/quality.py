"""How well an alignment explains the frame: the gradient correlation the tracker's checks threshold, and where
it is computed."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.filters import spatial_gradient
from torch import Tensor

from kornia_lk.mosaic.config import QUALITY_SOURCES
from kornia_lk.pyramids import ImagePyramid, PyramidLevel

__all__ = ["QualityLevel", "warped_gradient_ncc"]


def warped_gradient_ncc(
    template: PyramidLevel, reference: PyramidLevel, matrix: Tensor, min_valid: float = 0.1
) -> tuple[Tensor, Tensor]:
    """How well a warp explains the reference: normalised cross-correlation of template and warped reference
    gradients.

    The reference level is sampled (bilinearly) at the template level's pixels mapped by ``matrix``; both are
    differentiated (normalised Sobel), and over the template pixels whose 3x3 neighbourhood lands inside the
    reference (between its outermost pixel centres) every gradient channel of both is made zero-mean; the score is
    ``sum a b / sqrt(sum a^2 sum b^2)`` over pixels, channels and the two directions. It ignores a bias per image
    and channel, and a gain common to the channels (an exposure change). Unlike a correlation of the features
    themselves it falls quickly with misregistration, so a warp that converged a few pixels off scores low too
    (measured scores: ``docs/mosaic.md``). Samples overlapping less than ``min_valid``, or without texture (a flat
    image), score 0.

    Args:
        template: template level, features ``(1|B, C, h, w)``.
        reference: reference level of the same geometry, features ``(1|B, C, h', w')``.
        matrix: ``(B, 3, 3)`` pixel matrices mapping template pixels to reference pixels in **input-image**
            pixels (the ``matrix`` of an :class:`~kornia_lk.result.AlignmentResult`).
        min_valid: smallest fraction of template pixels inside the reference.

    Returns:
        scores ``(B,)`` in ``[-1, 1]`` and the fractions ``(B,)`` of template pixels used.

    Shape:
        - ``matrix``: ``(B, 3, 3)``; template and reference features broadcast their batch of 1 to ``B``.
        - Output: ``(B,)``, ``(B,)``, in ``matrix``'s dtype.

    Example:
        >>> level = PyramidLevel(torch.rand(1, 3, 16, 16))
        >>> scores, used = warped_gradient_ncc(level, level, torch.eye(3)[None])
        >>> round(float(scores), 4), round(float(used), 4)
        (1.0, 1.0)
    """
    tpl, ref = template.features, reference.features
    batch = matrix.shape[0]
    h, w = tpl.shape[-2:]
    like = dict(device=tpl.device, dtype=matrix.dtype)
    level_matrix = (
        torch.linalg.inv(reference.input_from_level().to(matrix)) @ matrix @ template.input_from_level().to(matrix)
    )
    ys, xs = torch.meshgrid(torch.arange(h, **like), torch.arange(w, **like), indexing="ij")
    points = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.ones(h * w, **like)])
    mapped = level_matrix @ points  # (B, 3, N): template level pixels -> reference level pixels
    z = mapped[:, 2]
    ahead = z > 1e-9
    safe = torch.where(ahead, z, torch.ones_like(z))
    x, y = mapped[:, 0] / safe, mapped[:, 1] / safe
    rh, rw = ref.shape[-2:]
    inside = ahead & (x >= 0) & (x <= rw - 1) & (y >= 0) & (y <= rh - 1) & torch.isfinite(x + y)
    grid = torch.stack([x * (2.0 / max(rw - 1, 1)) - 1.0, y * (2.0 / max(rh - 1, 1)) - 1.0], dim=-1)
    grid = grid.masked_fill(~inside[..., None], -2.0).view(batch, h, w, 2).to(ref.dtype)
    sampled = F.grid_sample(ref.expand(batch, -1, -1, -1), grid, mode="bilinear", align_corners=True)
    finite = torch.isfinite(sampled).all(1) & torch.isfinite(tpl).all(1)  # (B, h, w)
    valid = (inside.view(batch, 1, h, w) & finite[:, None]).to(ref.dtype)
    # Erode by the 3x3 gradient support where samples are missing (the template border is replicated for both).
    valid = -F.max_pool2d(-valid, 3, stride=1, padding=1)
    a = spatial_gradient(torch.nan_to_num(tpl)).flatten(1, 2).expand(batch, -1, -1, -1).flatten(2)  # (B, 2C, N)
    b = spatial_gradient(torch.nan_to_num(sampled)).flatten(1, 2).flatten(2)
    mask = valid.flatten(2)  # (B, 1, N)
    count = mask.sum(-1, keepdim=True).clamp_min(1.0)
    a = (a - (a * mask).sum(-1, keepdim=True) / count) * mask
    b = (b - (b * mask).sum(-1, keepdim=True) / count) * mask
    numerator = (a * b).sum((1, 2))
    energy_a, energy_b = (a * a).sum((1, 2)), (b * b).sum((1, 2))
    used = mask.mean((1, 2))
    # Flat: a gradient energy below float rounding of the features' own scale.
    scale = (tpl.detach().abs().amax() + 1.0) ** 2 * torch.finfo(ref.dtype).eps * count.squeeze((1, 2))
    flat = (energy_a <= scale) | (energy_b <= scale)
    denominator = (energy_a * energy_b).sqrt().clamp_min(torch.finfo(ref.dtype).tiny)
    scores = torch.where(flat | (used < min_valid), torch.zeros_like(numerator), numerator / denominator)
    return scores.to(matrix.dtype), used.to(matrix.dtype)


class QualityLevel:
    """The level on which a tracker scores its alignments, one per frame (and kept with each keyframe).

    With ``source="image"`` it is level ``level`` of the RGB Gaussian pyramid of the frame
    (:class:`~kornia_lk.pyramids.ImagePyramid`, at least 8 pixels a side), whatever pyramid the alignment used, so
    that one threshold means the same for every pyramid; with ``"features"`` it is level ``level`` of the
    alignment pyramid, clamped to its depth.

    Args:
        source: ``"image"`` or ``"features"`` (:data:`~kornia_lk.mosaic.QUALITY_SOURCES`).
        level: 0-based level index, 0 the finest.

    Example:
        >>> frame = torch.rand(1, 3, 32, 32)
        >>> QualityLevel("image", 1)(frame, []).features.shape
        torch.Size([1, 3, 16, 16])
    """

    def __init__(self, source: str = "image", level: int = 1) -> None:
        if source not in QUALITY_SOURCES:
            raise ValueError(f"quality_source must be one of {QUALITY_SOURCES}, got {source!r}")
        if level < 0:
            raise ValueError(f"quality_level must be >= 0 (a 0-based level index), got {level}")
        self.source = source
        self.level = level
        self._pyramid = ImagePyramid(level + 1, mode="rgb", min_size=8)

    def __call__(self, frame: Tensor, levels: list[PyramidLevel]) -> PyramidLevel:
        """The score level of ``frame`` ``(1, 3, H, W)`` whose alignment pyramid is ``levels`` (finest first)."""
        if self.source == "features":
            return levels[min(self.level, len(levels) - 1)]
        return self._pyramid(frame)[-1]
