"""The keyframe map of a rotation tracker: keyframe images, their pyramids (computed once) and rotations, and the
view overlaps by which keyframes are chosen."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import torch
from kornia.geometry.liegroup import So3
from torch import Tensor

from kornia_lk.lk import LucasKanade
from kornia_lk.mosaic.checks import check_intrinsics, check_rotations, check_size
from kornia_lk.mosaic.projection import camera_rays, pixel_coordinates, pixels_inside
from kornia_lk.prepared import PreparedTemplate
from kornia_lk.pyramids import PyramidLevel
from kornia_lk.quality import warped_gradient_ncc
from kornia_lk.result import AlignmentResult
from kornia_lk.warps import Rotation

__all__ = ["Keyframe", "KeyframeMap", "view_overlap"]


def view_overlap(
    K: Tensor, rotation: Tensor, rotations: Tensor, size: tuple[int, int], grid: int = 16, K_other: Tensor | None = None
) -> Tensor:
    """Fraction of a view that the other views see, for all pairs at once.

    A ``grid x grid`` set of points tiling the view's image is cast to the sphere with ``rotation`` and projected
    into every view of ``rotations``; a point counts where it lies in front of that camera and inside its image
    (``[-0.5, W - 0.5] x [-0.5, H - 0.5]``). All views share the image size.

    Args:
        K: ``(3, 3)`` intrinsics of the view.
        rotation: ``(3, 3)`` or ``(B, 3, 3)`` world-from-camera rotations of the views to measure.
        rotations: ``(N, 3, 3)`` world-from-camera rotations of the other views.
        size: ``(H, W)`` of the images.
        grid: points per side.
        K_other: intrinsics of the other views (default ``K``).

    Returns:
        ``(B, N)`` overlaps in ``[0, 1]`` (``(N,)`` for a single ``(3, 3)`` rotation).

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> K = torch.tensor([[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]])
        >>> view_overlap(K, torch.eye(3), pan_tilt_rotation(torch.tensor([0.0, 0.32, 3.14])), (64, 64))
        tensor([1.0000, 0.6641, 0.0000])
    """
    single = isinstance(rotation, Tensor) and rotation.ndim == 2
    rotation = check_rotations(rotation, "rotation")
    rotations = check_rotations(rotations, "rotations")
    K = check_intrinsics(K)
    K_other = K if K_other is None else check_intrinsics(K_other, "K_other")
    height, width = check_size(size)
    _, rays = camera_rays(K, (height, width), grid=(grid, grid))  # (1, P, 3)
    dtype = rotations.dtype if rotations.dtype == torch.float64 else rays.dtype
    world = rays.to(dtype) @ rotation.to(dtype).transpose(-1, -2)  # (B, P, 3): R_f r
    # Rays in each other camera: R_k^T d, for every (view, other) pair: (B, N, P, 3).
    local = torch.einsum("bpi,nij->bnpj", world, rotations.to(dtype))
    pixels, in_front = pixel_coordinates(local.flatten(0, 1), K_other.to(dtype))
    inside = in_front & pixels_inside(pixels, height, width, 0.5)
    overlap = inside.to(dtype).mean(-1).view(rotation.shape[0], rotations.shape[0])
    return overlap[0] if single else overlap


@dataclass
class Keyframe:
    """A frame kept as an alignment template.

    Attributes:
        image: ``(1, 3, H, W)`` the frame (on the canvas, with a tracker's ``canvas``: :mod:`~kornia_lk.mosaic.canvas`).
        levels: its pyramid levels (finest first), computed once when the frame was tracked.
        rotation: ``(3, 3)`` world-from-camera rotation ``R_wk`` (camera rays to world rays).
        frame_index: index of the frame in the tracked sequence.
        score_level: the level on which alignments to this keyframe are scored (``None`` if none is kept).
        best_quality: highest quality of a frame tracked against this keyframe so far (0 before the first).
        last_quality: quality of the last frame tracked against this keyframe (1 before the first: the keyframe
            scores 1 against itself); recovery tries keyframes of high overlap and high last quality first.
        prepared: its levels prepared as an LK template (gradients and their products,
            :meth:`~kornia_lk.lk.LucasKanade.prepare`), kept so that alignments to this keyframe do not recompute
            them; ``None`` if not kept.
        region: ``(x, y, w, h)`` of the frame on the canvas, ``None`` when the frame is the whole image.
    """

    image: Tensor
    levels: list[PyramidLevel]
    rotation: Tensor
    frame_index: int
    score_level: PyramidLevel | None = None
    best_quality: float = 0.0
    last_quality: float = 1.0
    prepared: PreparedTemplate | None = None
    region: tuple[int, int, int, int] | None = None

    @property
    def frame(self) -> Tensor:
        """``(1, 3, h, w)`` the frame itself: ``image`` cropped to ``region``."""
        if self.region is None:
            return self.image
        x, y, width, height = self.region
        return self.image[..., y : y + height, x : x + width]


class KeyframeMap(Sequence[Keyframe]):
    """An ordered list of :class:`Keyframe` objects sharing one camera, with batched overlap queries.

    Args:
        K: ``(3, 3)`` intrinsics of the frames.
        size: ``(H, W)`` of the frames.
        grid: points per side of the grid on which overlaps are measured (:func:`view_overlap`).
    """

    def __init__(self, K: Tensor, size: tuple[int, int], grid: int = 16) -> None:
        self.K = K
        self.size = size
        self.grid = grid
        self._keyframes: list[Keyframe] = []
        self._rotations: Tensor | None = None

    def __len__(self) -> int:
        return len(self._keyframes)

    def __getitem__(self, index):  # type: ignore[override]
        return self._keyframes[index]

    def __iter__(self) -> Iterator[Keyframe]:
        return iter(self._keyframes)

    @property
    def rotations(self) -> Tensor:
        """``(N, 3, 3)`` world-from-camera rotations of the keyframes."""
        if self._rotations is None:
            if not self._keyframes:
                return self.K.new_zeros(0, 3, 3)
            self._rotations = torch.stack([keyframe.rotation for keyframe in self._keyframes])
        return self._rotations

    @property
    def images(self) -> Tensor:
        """``(N, 3, H, W)`` keyframe images."""
        return torch.cat([keyframe.image for keyframe in self._keyframes])

    def add(self, keyframe: Keyframe) -> int:
        """Append a keyframe; returns its index."""
        self._keyframes.append(keyframe)
        self._rotations = None
        return len(self._keyframes) - 1

    def set_rotations(self, rotations: Tensor) -> None:
        """Replace the keyframes' rotations by ``(N, 3, 3)`` ones (a refined map), in order."""
        rotations = check_rotations(rotations, "rotations", batch=len(self._keyframes))
        for keyframe, rotation in zip(self._keyframes, rotations, strict=True):
            keyframe.rotation = rotation.to(keyframe.rotation).clone()
        self._rotations = None

    def overlaps(self, rotation: Tensor) -> Tensor:
        """Fraction of a view of rotation ``(3, 3)`` (or ``(B, 3, 3)``) seen by each keyframe: ``(N,)`` (``(B, N)``)."""
        if not self._keyframes:
            return rotation.new_zeros(*rotation.shape[:-2], 0)
        return view_overlap(self.K, rotation, self.rotations, self.size, self.grid)

    def fractions(self, indices: Sequence[int], fraction: Callable[[tuple | None], float]) -> Tensor:
        """``(len(indices),)`` ``fraction(region)`` of keyframes ``indices`` (the canvas they cover)."""
        return self.K.new_tensor([fraction(self._keyframes[i].region) for i in indices])

    def templates(self, indices: Sequence[int]) -> PreparedTemplate | list[PyramidLevel]:
        """The templates of keyframes ``indices`` as one batch (batch ``len(indices)``, in order): their prepared
        templates stacked (:meth:`~kornia_lk.prepared.PreparedTemplate.cat`) when every one keeps one, else their
        pyramids batched level by level."""
        keyframes = [self._keyframes[i] for i in indices]
        prepared = [keyframe.prepared for keyframe in keyframes]
        if all(p is not None for p in prepared):
            return PreparedTemplate.cat(prepared)
        depth = len(keyframes[0].levels)
        return [_batched([keyframe.levels[index] for keyframe in keyframes]) for index in range(depth)]

    def score_levels(self, indices: Sequence[int]) -> PyramidLevel:
        """The score levels of keyframes ``indices`` as one batched level."""
        levels = [self._keyframes[i].score_level for i in indices]
        if any(level is None for level in levels):
            raise ValueError("these keyframes keep no score level")
        return _batched(levels)

    def align(
        self,
        lk: LucasKanade,
        levels: list[PyramidLevel],
        score_level: PyramidLevel,
        indices: Sequence[int],
        inits: Sequence[Tensor],
        fraction: Callable[[tuple | None], float],
    ) -> tuple[AlignmentResult, Tensor, Tensor]:
        """Align a frame to keyframes ``indices`` from its poses ``inits`` (``(3, 3)`` world-from-camera each), as
        one batch with the rotation warp of this map's ``K``.

        Args:
            lk: the tracker's LK layer.
            levels: the frame's pyramid, batch 1.
            score_level: the frame's score level (:class:`~kornia_lk.mosaic.quality.QualityLevel`), batch 1.
            indices: keyframe indices, one per alignment.
            inits: starting world-from-camera rotations, one per alignment.
            fraction: the canvas fraction of a region (:meth:`~kornia_lk.mosaic.canvas.FrameCanvas.fraction`): the
                result's ``overlap`` is made a fraction of each keyframe's own pixels.

        Returns:
            The :class:`~kornia_lk.result.AlignmentResult`, the ``(B, 3, 3)`` world-from-camera rotations of the
            frame it gives and their ``(B,)`` :func:`~kornia_lk.quality.warped_gradient_ncc` scores.
        """
        keyframe_rotations = self.rotations[list(indices)]  # (B, 3, 3)
        predicted = torch.stack(list(inits))  # (B, 3, 3) R_wf
        init = Rotation(self.K).from_rotation_matrix(predicted.transpose(-1, -2) @ keyframe_rotations)
        references = [level.with_features(level.features.expand(len(indices), -1, -1, -1)) for level in levels]
        result = lk.align_levels(self.templates(indices), references, init)
        result.overlap = result.overlap / self.fractions(indices, fraction).to(result.overlap)
        relative = So3.exp(result.params).matrix()  # R = R_wf^T R_wk
        rotations = keyframe_rotations @ relative.transpose(-1, -2)  # R_wf = R_wk R^T
        quality, _ = warped_gradient_ncc(self.score_levels(indices), score_level, result.matrix)
        return result, rotations, quality


def _batched(levels: list[PyramidLevel]) -> PyramidLevel:
    """Levels of the same geometry as one level whose batch is theirs in order."""
    if len(levels) == 1:
        return levels[0]
    return levels[0].with_features(torch.cat([level.features for level in levels]))
