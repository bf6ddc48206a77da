"""Rotation tracking against a keyframe map with the inverse-compositional LK layer, with loss detection."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from kornia.filters import spatial_gradient
from kornia.geometry.liegroup import So3
from torch import Tensor, nn
from tqdm.auto import tqdm

from kornia_lk.lk import LucasKanade
from kornia_lk.mosaic.config import MOTION_MODELS, QUALITY_SOURCES, TrackerConfig
from kornia_lk.mosaic.keyframes import Keyframe, KeyframeMap
from kornia_lk.mosaic.projection import check_intrinsics, check_rotations
from kornia_lk.pyramids import (
    CroppedPyramid,
    ImagePyramid,
    PyramidLevel,
    TorchvisionPyramid,
    VGG16Pyramid,
    make_pyramid,
)
from kornia_lk.solver import Status
from kornia_lk.warps import Rotation, intrinsics_from_fov

__all__ = [
    "CNN_BORDER_CROP",
    "MOTION_MODELS",
    "OVERLAP_TIE",
    "QUALITY_SOURCES",
    "TRACKER_VGG16_LEVELS",
    "RotationTracker",
    "TrackedFrame",
    "warped_gradient_ncc",
]

#: Keyframes whose predicted overlap is within this of the largest count as equally good; the newest is used.
OVERLAP_TIE = 0.05

#: VGG-16 levels of ``pyramid="vgg16"`` when ``pyramid_options`` names none: relu2_2 (112x112 on a 224x224 frame)
#: makes the rotation precise, relu5_3 (14x14) gives the wide basin; the other levels are not computed.
TRACKER_VGG16_LEVELS = ("relu2_2", "relu3_3", "relu4_3", "relu5_3")

#: Level pixels cropped from every side of a convolutional backbone's levels when ``border_crop`` is ``None``.
CNN_BORDER_CROP = 2


@dataclass
class TrackedFrame:
    """What :meth:`RotationTracker.track` reports for one frame.

    Attributes:
        index: position of the frame in the tracked sequence (0-based, lost frames included).
        rotation: ``(3, 3)`` world-from-camera rotation ``R_wf`` (camera rays to world rays); for a lost frame the
            last tracked pose.
        tracked: the alignment passed every check (see :class:`RotationTracker`).
        keyframe: the frame was added to the map.
        keyframe_index: index in :attr:`RotationTracker.keyframes` of the keyframe the frame was aligned to (for a
            lost frame the best attempt's), -1 for a frame that started the map or had nothing to align to.
        cost: the alignment's final mean cost per valid pixel on the finest level (``nan`` without alignment).
        overlap: fraction of the frame seen by that keyframe at the final pose (:func:`view_overlap`).
        quality: the photometric score :func:`warped_gradient_ncc` of the alignment in ``[-1, 1]`` (0 without one).
        map_overlap: largest overlap of the final pose with any keyframe before this frame was added.
        status: the LK :class:`~kornia_lk.solver.Status` on the finest level of that alignment (-1 without one).
        attempts: alignments run for this frame (1 unless recovery ran).
        strong: the alignment converged and scored at least ``keyframe_quality`` (a tracked frame that is not
            strong was accepted on ``min_quality`` alone and may be off by a degree or more); the first keyframe
            counts as strong.
    """

    index: int
    rotation: Tensor
    tracked: bool
    keyframe: bool
    keyframe_index: int
    cost: float
    overlap: float
    quality: float
    map_overlap: float = 0.0
    status: int = -1
    attempts: int = 0
    strong: bool = False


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
    themselves it falls quickly with misregistration, so a warp that converged a few pixels off scores low too:
    measured on the bundled webcam scene (96x96 views, 30 degree field of view, RGB pyramid, level 1) it is
    0.998 at the true rotation, 0.53-0.78 with a pan or tilt one degree (3 pixels) off, 0.74 for the night frame
    of the same view, and at most 0.26 for LK alignments to the other bundled images. Samples overlapping less than
    ``min_valid``, or without texture (a flat image), score 0.

    Args:
        template: template level, features ``(1|B, C, h, w)``.
        reference: reference level of the same geometry, features ``(1|B, C, h', w')``.
        matrix: ``(B, 3, 3)`` pixel matrices mapping template pixels to reference pixels in **input-image**
            pixels (the ``matrix`` of an :class:`~kornia_lk.result.AlignmentResult`).
        min_valid: smallest fraction of template pixels inside the reference.

    Returns:
        scores ``(B,)`` in ``[-1, 1]`` and the fractions ``(B,)`` of template pixels used.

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


class RotationTracker:
    """Track the rotation of a camera turning in place against a map of keyframes.

    Conventions: rotations are world-from-camera (``R_wc`` takes camera rays to world rays; axes ``x`` right,
    ``y`` down, ``z`` forward, see :mod:`kornia_lk.mosaic.projection`); the world frame is the first keyframe's
    (unless :meth:`track` is given its pose). Each frame is aligned with
    :meth:`~kornia_lk.lk.LucasKanade.align_levels` and the :class:`~kornia_lk.warps.Rotation` warp,
    keyframe as template (its pyramid is computed once, when it joins the map) and frame as reference. That warp
    maps template pixels to reference pixels, ``x_f ~ K R K^-1 x_k`` with ``R = R_wf^T R_wk``, so the frame's pose
    is ``R_wf = R_wk R^T``.

    For every frame:

    1. Its pyramid is computed once. A frame that is not finite, or whose gray image has a standard deviation
       below ``min_texture`` (e.g. all black), is reported lost without alignment.
    2. Its pose is predicted from the last tracked frames: ``"constant_velocity"`` (default) applies the last
       inter-frame rotation again, ``R_pred = R_t-1 (R_t-2^T R_t-1)`` (camera-frame increment); after lost frames
       it goes on turning at that rate from the last tracked pose (``R_pred = R_t0 exp(v)^(t - t0)``) for at most
       ``coast_frames`` frames, then keeps the last pose. The rate is measured between strong alignments (step 5)
       only. ``"constant_pose"`` always keeps the last pose.
    3. The overlap of the predicted view with every keyframe is measured at once (:func:`view_overlap`) and the
       frame is aligned to the keyframe that overlaps most (of keyframes within ``OVERLAP_TIE`` of the largest
       overlap, the newest: its lighting is the closest), starting from the prediction.
    4. The alignment is accepted when its parameters are finite, its finest level did not stop on a failure
       (a singular system, the warp leaving the image; with ``require_convergence`` it must also have converged
       rather than run out of ``iterations``), at least ``min_overlap`` of the keyframe's pixels land inside the
       frame, and its :func:`warped_gradient_ncc` is at least ``min_quality``; by default
       (``quality_source="image"``) the score compares the RGB images themselves on level ``quality_level`` of
       their Gaussian pyramid, whatever pyramid the alignment used, so that one threshold means the same for every
       pyramid.
    5. Recovery: an alignment is *strong* when it was accepted, converged and scores at least
       ``keyframe_quality``. If the first is not, the frame is aligned again in one batch, at most
       ``max_candidates`` alignments: to the same keyframe from its own pose (and from the last tracked pose when
       the prediction moved away from it), to the other keyframes overlapping the prediction by ``min_overlap``
       from the prediction and from their own pose, and (at least one slot while ``max_candidates > 1``) to the
       remaining keyframes from their own pose, taken in turn from one recovery to the next so that a lost tracker
       tries the whole map over successive frames. The accepted attempt of highest quality wins. If none is
       accepted the frame is lost: it keeps the last tracked pose and is not added to the map.
    6. A tracked frame becomes a keyframe when its overlap with every keyframe is below ``keyframe_overlap``, or
       (``refresh_ratio``) when its quality fell below ``refresh_ratio`` times the best quality any frame scored
       against the same keyframe and the alignment is strong: the scene's appearance has drifted (lighting,
       exposure) and a fresh keyframe keeps the next frames well above ``min_quality``; a weak alignment is never
       built into the map that way.

    The first frame with texture becomes keyframe 0 with the identity rotation (or the pose passed with it).

    The defaults were set on the bundled webcam scene rendered as rotation sequences (96x96 frames, 30 degree field
    of view, RGB pyramid of 3 levels) and checked on 224x224 views of a second webcam scene (60 degree field of
    view) whose lighting changes along the sequence: tracked frames score 0.70-0.97 against a keyframe up to 8
    frames (8 degrees) away, frames of the other bundled scenes at most 0.26 after alignment; a pan or tilt one
    degree off the true pose scores 0.21-0.78, two degrees off at most 0.55 (a roll moves the image less: two
    degrees of roll still score 0.95). ``min_quality = 0.5`` rejects other scenes and gross misregistrations
    while accepting correct alignments under a lighting change; ``refresh_ratio = 0.85`` renews the keyframe
    before relit frames get near it. ``keyframe_overlap = 0.8`` adds a keyframe about every 20% of the field of
    view: aligning across 40% (0.6) lost a VGG-16 track for good under a strong relighting of a panorama, where
    0.8 tracked every frame (``benchmarks/bench_mosaic.py``).

    Attributes:
        K: ``(3, 3)`` intrinsics in use (``None`` before the first frame when built from ``fov``).
        size: ``(H, W)`` of the frames (set by the first frame).
        history: :class:`TrackedFrame` of every frame tracked since the last :meth:`reset`.
        map: the :class:`~kornia_lk.mosaic.keyframes.KeyframeMap` (``keyframes`` lists it).

    Args:
        pyramid: ``"rgb"``, ``"gray"``, ``"vgg16"``, ``"sift"`` (built with :func:`~kornia_lk.pyramids.make_pyramid`
            and ``pyramid_options``; ``"vgg16"`` with ``TRACKER_VGG16_LEVELS`` unless they name ``levels``) or a
            module mapping ``(B, 3, H, W)`` images to levels.
        K: ``(3, 3)`` intrinsics in pixels of the frames; or ``None`` with ``fov``.
        fov: horizontal field of view in degrees (principal point at the centre, square pixels), from which ``K``
            is built with :func:`~kornia_lk.warps.intrinsics_from_fov` once the first frame's size is known.
        iterations: LK iterations per level, one int or one per level (finest first).
        keyframe_overlap: a tracked frame overlapping every keyframe less than this becomes a keyframe.
        refresh_ratio: a tracked frame scoring below this fraction of its keyframe's best score becomes a keyframe
            (step 6); ``None`` adds keyframes on overlap alone.
        min_quality: smallest :func:`warped_gradient_ncc` score of an accepted alignment (see above).
        min_overlap: smallest fraction of the keyframe's pixels inside the frame for an accepted alignment.
        quality_level: level (0-based, finest first) on which the score is computed: of the RGB Gaussian pyramid
            (:class:`~kornia_lk.pyramids.ImagePyramid`) with ``quality_source="image"``, of the alignment pyramid
            (clamped to its depth) with ``"features"``.
        quality_source: ``"image"`` or ``"features"`` (see step 4).
        motion_model: ``"constant_velocity"`` or ``"constant_pose"``.
        coast_frames: lost frames in a row over which ``"constant_velocity"`` keeps predicting motion (step 2).
        max_candidates: alignments tried at most in one recovery batch.
        min_texture: smallest standard deviation of a frame's gray image (values in [0, 1]) for it to be tracked.
        overlap_grid: grid points per side for overlaps.
        tol: LK step tolerance in level pixels.
        require_convergence: accept only alignments whose finest level converged; with ``False`` (default) one
            that ran out of iterations is judged by its overlap and score alone (slowly converging features, e.g.
            VGG-16's, often still creep at the cap, well registered).
        border_crop: level pixels removed from every side of every level of at least 16 pixels before alignment
            (see :meth:`~kornia_lk.pyramids.PyramidLevel.cropped`); ``None``: ``CNN_BORDER_CROP`` for the convolutional
            backbones (:class:`~kornia_lk.pyramids.VGG16Pyramid`, :class:`~kornia_lk.pyramids.TorchvisionPyramid`),
            whose features near the edge depend on zero padding, else 0.
        cache_templates: keep each keyframe's solver state (:class:`~kornia_lk.solver.TemplateState`: gradients
            and their products, about twice the memory of its levels) so alignments to it skip computing them (a
            third of the alignment time with VGG-16 levels).
        device: device of the map; ``None`` for the first frame's.
        dtype: floating dtype of the computations; ``None`` for the first frame's.
        pyramid_options: constructor arguments of a named pyramid (e.g. ``{"levels": [...]}`` for VGG-16).
        **lk_options: further :class:`~kornia_lk.LucasKanade` options (``robust``, ``damping``, ``border``, ...).

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation, render_rotation_sequence
        >>> K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]])
        >>> source = torch.rand(1, 3, 128, 128)
        >>> source = torch.nn.functional.avg_pool2d(source, 5, 1, 2)  # smooth texture
        >>> frames, _ = render_rotation_sequence(source, K, K, pan_tilt_rotation(torch.tensor([0.0, 0.02])), (64, 64))
        >>> tracker = RotationTracker(K=K)
        >>> first, second = tracker.track(frames[0]), tracker.track(frames[1])
        >>> first.keyframe, second.tracked, second.keyframe_index
        (True, True, 0)
    """

    def __init__(
        self,
        K: Tensor | None = None,
        pyramid: str | nn.Module | Callable = "rgb",
        config: TrackerConfig | None = None,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        pyramid_options: dict | None = None,
        **overrides: Any,
    ) -> None:
        if config is None:
            config = TrackerConfig()
        elif not isinstance(config, TrackerConfig):
            raise TypeError(f"config must be a TrackerConfig, got {type(config).__name__}")
        if overrides:
            config = config.with_overrides(**overrides)
        self.config = config
        if K is None and config.fov is None:
            raise ValueError("RotationTracker needs intrinsics: pass K=(3, 3) tensor or fov=degrees")
        if K is not None and config.fov is not None:
            raise ValueError("pass one of K and fov, not both")
        if K is not None:
            K = check_intrinsics(K, batch=1)[0]
        if dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating-point dtype, got {dtype}")
        pyramid_options = dict(pyramid_options or {})
        if isinstance(pyramid, str) and pyramid == "vgg16":
            pyramid_options.setdefault("levels", list(TRACKER_VGG16_LEVELS))
        self.pyramid = make_pyramid(pyramid, **pyramid_options)
        if isinstance(self.pyramid, nn.Module):
            self.pyramid.eval()
        border_crop = config.border_crop
        if border_crop is None:
            border_crop = CNN_BORDER_CROP if isinstance(self.pyramid, (VGG16Pyramid, TorchvisionPyramid)) else 0
        #: level pixels cropped from every side of every level (``config.border_crop`` resolved)
        self.border_crop = border_crop
        self._cropped = CroppedPyramid(self.pyramid, border_crop)
        self._score_pyramid = ImagePyramid(config.quality_level + 1, mode="rgb", min_size=8)
        self._device = torch.device(device) if device is not None else None
        self._dtype = dtype
        self._K_given = K
        self._make_lk(torch.eye(3))  # checks the LK options now rather than at the first frame
        self.reset()

    # -- state --------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the map, the history and the motion state (the settings stay)."""
        self.K: Tensor | None = None
        self.size: tuple[int, int] | None = None
        self.device: torch.device | None = self._device
        self.dtype: torch.dtype | None = self._dtype
        self.map: KeyframeMap | None = None
        self.lk: LucasKanade | None = None
        self.history: list[TrackedFrame] = []
        self._last_rotation: Tensor | None = None
        self._velocity: Tensor | None = None  # camera-frame axis-angle increment per frame
        self._missed = 0  # frames lost since the last tracked one
        self._recovery_offset = 0

    @property
    def keyframes(self) -> list[Keyframe]:
        """The keyframes, in the order they joined the map."""
        return list(self.map) if self.map is not None else []

    @property
    def keyframe_images(self) -> Tensor:
        """``(N, 3, H, W)`` keyframe images (for :func:`~kornia_lk.mosaic.render_panorama`)."""
        if self.map is None or not len(self.map):
            raise ValueError("the map is empty: track a frame first")
        return self.map.images

    @property
    def keyframe_rotations(self) -> Tensor:
        """``(N, 3, 3)`` world-from-camera rotations of the keyframes."""
        if self.map is None or not len(self.map):
            raise ValueError("the map is empty: track a frame first")
        return self.map.rotations

    @property
    def rotations(self) -> Tensor:
        """``(T, 3, 3)`` rotations of every frame tracked so far (lost frames hold the last tracked pose)."""
        if not self.history:
            raise ValueError("no frame tracked yet")
        return torch.stack([frame.rotation for frame in self.history])

    def _make_lk(self, K: Tensor) -> LucasKanade:
        return LucasKanade(
            Rotation(K),
            pyramid=None,
            iterations=self.config.iterations,
            tol=self.config.tol,
            detach=True,
            **self.config.lk_options,
        )

    def _setup(self, frame: Tensor) -> None:
        self.device = self.device or frame.device
        self.dtype = self.dtype or frame.dtype
        height, width = frame.shape[-2:]
        self.size = (int(height), int(width))
        if self._K_given is not None:
            K = self._K_given
        else:
            K = intrinsics_from_fov(self.config.fov, height, width)
        self.K = K.to(self.device, self.dtype)
        self.map = KeyframeMap(self.K, self.size, self.config.overlap_grid)
        self.lk = self._make_lk(self.K)
        if isinstance(self.pyramid, nn.Module):
            self.pyramid.to(self.device)

    def _prepare(self, frame: Tensor) -> Tensor:
        if not isinstance(frame, Tensor):
            raise ValueError(f"frame must be a (1, 3, H, W) or (3, H, W) tensor, got {type(frame).__name__}")
        if frame.ndim == 3:
            frame = frame[None]
        if frame.ndim != 4 or frame.shape[:2] != (1, 3):
            raise ValueError(f"frame must be a (1, 3, H, W) or (3, H, W) RGB tensor, got {tuple(frame.shape)}")
        if not frame.is_floating_point():
            raise ValueError(f"frame must be a floating-point tensor with values in [0, 1], got {frame.dtype}")
        if min(frame.shape[-2:]) < 8:
            raise ValueError(f"frame must be at least 8x8 pixels, got {tuple(frame.shape[-2:])}")
        if self.size is None:
            self._setup(frame)
        elif tuple(frame.shape[-2:]) != self.size:
            raise ValueError(f"frame must be {self.size} (H, W) like the first frame, got {tuple(frame.shape[-2:])}")
        return frame.to(self.device, self.dtype)

    # -- tracking -----------------------------------------------------------------------------------------------
    def _levels(self, frame: Tensor) -> list[PyramidLevel]:
        return self._cropped(frame)

    def _textured(self, frame: Tensor) -> bool:
        if not bool(torch.isfinite(frame).all()):
            return False
        gray = frame.mean(1)
        return float(gray.std()) >= self.config.min_texture

    def _predict(self) -> Tensor:
        last = self._last_rotation
        coasting = self._missed <= self.config.coast_frames
        if self.config.motion_model == "constant_velocity" and coasting and self._velocity is not None:
            return last @ So3.exp((self._missed + 1) * self._velocity[None]).matrix()[0]
        return last

    @torch.no_grad()
    def track(self, frame: Tensor, rotation: Tensor | None = None) -> TrackedFrame:
        """Track one frame.

        Args:
            frame: ``(1, 3, H, W)`` or ``(3, H, W)`` RGB image, values in [0, 1], the size of the first frame.
            rotation: optional ``(3, 3)`` guess of the frame's world-from-camera rotation (e.g. from an IMU or a
                coarse global search), used instead of the motion model's prediction; recovery still tries the
                keyframes' own poses. For the frame that starts the map it is that keyframe's pose.

        Returns:
            :class:`TrackedFrame`; it is also appended to :attr:`history`.
        """
        guess = None
        if rotation is not None:
            guess = check_rotations(rotation, "rotation", batch=1)[0]
        frame = self._prepare(frame)
        if guess is not None:
            guess = guess.to(self.device, self.dtype)
        index = len(self.history)
        assert self.map is not None and self.K is not None
        if not self._textured(frame):
            return self._record_lost(index)
        levels = self._levels(frame)
        score_level = self._score_level(frame, levels)
        if not len(self.map):
            rotation = torch.eye(3, device=self.device, dtype=self.dtype) if guess is None else guess
            self.map.add(self._keyframe(frame, levels, rotation, index, score_level))
            result = TrackedFrame(
                index,
                rotation.clone(),
                tracked=True,
                keyframe=True,
                keyframe_index=-1,
                cost=0.0,
                overlap=1.0,
                quality=1.0,
                strong=True,
            )
            self._accept(rotation)
            self.history.append(result)
            return result

        prediction = self._predict() if guess is None else guess
        overlaps = self.map.overlaps(prediction)
        order = self._keyframe_order(overlaps)
        best = order[0]
        attempt = self._align(levels, score_level, [best], [prediction])
        attempts = 1
        if not bool(attempt["strong"][0]):
            indices, inits = self._recovery_candidates(order, overlaps, prediction)
            recovery = self._align(levels, score_level, indices, inits)
            attempts += len(indices)
            attempt = {
                key: value + recovery[key] if isinstance(value, list) else torch.cat([value, recovery[key]])
                for key, value in attempt.items()
            }
        # The accepted attempt of highest quality, else (lost) the best-scoring one for the report.
        score = torch.where(attempt["accepted"], attempt["quality"] + 10.0, attempt["quality"])
        k = int(score.argmax())
        keyframe_index = attempt["indices"][k]
        rotation = attempt["rotations"][k]
        status = int(attempt["status"][k])
        cost, quality = float(attempt["cost"][k]), float(attempt["quality"][k])
        chosen = bool(attempt["accepted"][k])
        if not chosen:
            return self._record_lost(index, keyframe_index, cost, quality, status, attempts)
        all_overlaps = self.map.overlaps(rotation)
        overlap = float(all_overlaps[keyframe_index])
        map_overlap = float(all_overlaps.max())
        aligned_to = self.map[keyframe_index]
        aligned_to.best_quality = max(aligned_to.best_quality, quality)
        faded = self.config.refresh_ratio is not None and quality < self.config.refresh_ratio * aligned_to.best_quality
        is_keyframe = map_overlap < self.config.keyframe_overlap or (faded and bool(attempt["strong"][k]))
        if is_keyframe:
            self.map.add(self._keyframe(frame, levels, rotation, index, score_level))
        strong = bool(attempt["strong"][k])
        self._accept(rotation, strong)
        result = TrackedFrame(
            index,
            rotation.clone(),
            tracked=True,
            keyframe=is_keyframe,
            keyframe_index=keyframe_index,
            cost=cost,
            overlap=overlap,
            quality=quality,
            map_overlap=map_overlap,
            status=status,
            attempts=attempts,
            strong=strong,
        )
        self.history.append(result)
        return result

    def _keyframe(
        self, frame: Tensor, levels: list[PyramidLevel], rotation: Tensor, index: int, score_level: PyramidLevel
    ) -> Keyframe:
        assert self.lk is not None
        prepared = self.lk.prepare(levels) if self.config.cache_templates else None
        return Keyframe(frame, levels, rotation, index, score_level, prepared=prepared)

    def _keyframe_order(self, overlaps: Tensor) -> list[int]:
        """Keyframe indices by decreasing overlap, the newest of those within ``OVERLAP_TIE`` of the best first."""
        order = torch.argsort(overlaps, descending=True).tolist()
        close = [j for j in order if float(overlaps[j]) >= float(overlaps[order[0]]) - OVERLAP_TIE]
        first = max(close)
        return [first] + [j for j in order if j != first]

    def _recovery_candidates(
        self, order: list[int], overlaps: Tensor, prediction: Tensor
    ) -> tuple[list[int], list[Tensor]]:
        """Keyframes and initial poses to try when the first alignment failed, at most ``max_candidates``.

        The keyframe tried first, now from its own pose; then the other keyframes overlapping the prediction (most
        overlap first), from the prediction and from their own pose; then the rest from their own pose, in an order
        that moves on with every recovery, so that a lost tracker tries every keyframe over successive frames.
        """
        assert self.map is not None
        best, others = order[0], order[1:]
        near = [j for j in others if float(overlaps[j]) >= self.config.min_view_overlap]
        far = sorted(j for j in others if float(overlaps[j]) < self.config.min_view_overlap)
        pairs = [(best, self.map[best].rotation)]  # the keyframe tried first, now from its own pose
        last = self._last_rotation
        if last is not None and not torch.equal(last, prediction):
            pairs.append((best, last))
        for j in near:
            pairs += [(j, prediction), (j, self.map[j].rotation)]
        # At least one slot for the keyframes away from the prediction, taken in turn.
        slots = min(len(far), max(1 if self.config.max_candidates > 1 else 0, self.config.max_candidates - len(pairs)))
        pairs = pairs[: self.config.max_candidates - slots]
        if slots:
            shift = self._recovery_offset % len(far)
            far = far[shift:] + far[:shift]
            self._recovery_offset += slots
            pairs += [(j, self.map[j].rotation) for j in far[:slots]]
        return [j for j, _ in pairs], [init for _, init in pairs]

    def _score_level(self, frame: Tensor, levels: list[PyramidLevel]) -> PyramidLevel:
        if self.config.quality_source == "features":
            return levels[min(self.config.quality_level, len(levels) - 1)]
        return self._score_pyramid(frame)[-1]

    def _align(
        self, levels: list[PyramidLevel], score_level: PyramidLevel, indices: list[int], inits: list[Tensor]
    ) -> dict:
        """Align the frame to keyframes ``indices`` from predicted poses ``inits`` (one batch)."""
        assert self.map is not None and self.lk is not None
        batch = len(indices)
        keyframe_rotations = self.map.rotations[indices]  # (B, 3, 3)
        predicted = torch.stack(inits)  # (B, 3, 3) R_wf
        init = Rotation(self.K).from_rotation_matrix(predicted.transpose(-1, -2) @ keyframe_rotations)
        templates = self.map.templates(indices)
        references = [level.with_features(level.features.expand(batch, -1, -1, -1)) for level in levels]
        result = self.lk.align_levels(templates, references, init)
        relative = So3.exp(result.params).matrix()  # R = R_wf^T R_wk
        rotations = keyframe_rotations @ relative.transpose(-1, -2)  # R_wf = R_wk R^T
        quality, _ = warped_gradient_ncc(self.map.score_levels(indices), score_level, result.matrix)
        finest = result.status[:, 0]
        ran = result.iterations[:, 0] > 0
        status_ok = finest == Status.CONVERGED
        if not self.config.require_convergence:
            status_ok = status_ok | (finest == Status.MAX_ITERATIONS)
        finite = torch.isfinite(result.params).all(-1) & torch.isfinite(result.cost)
        accepted = (
            status_ok
            & ran
            & finite
            & (result.overlap >= self.config.min_view_overlap)
            & (quality >= self.config.min_quality)
        )
        strong = accepted & (finest == Status.CONVERGED) & (quality >= self.config.keyframe_quality)
        return {
            "indices": indices,
            "rotations": rotations,
            "accepted": accepted,
            "strong": strong,
            "quality": torch.nan_to_num(quality, nan=0.0),
            "cost": result.cost,
            "status": finest,
        }

    def _accept(self, rotation: Tensor, strong: bool = True) -> None:
        """Take ``rotation`` as the last tracked pose; a strong alignment also updates the rate of turn (averaged
        over the lost frames since the last tracked one, forgotten after more than ``coast_frames``)."""
        if strong:
            if self._last_rotation is not None and self._missed <= self.config.coast_frames:
                step = So3.from_matrix(self._last_rotation.T @ rotation).log()
                self._velocity = step / (self._missed + 1)
            else:
                self._velocity = None
        self._last_rotation = rotation
        self._missed = 0

    def _record_lost(
        self,
        index: int,
        keyframe_index: int = -1,
        cost: float = float("nan"),
        quality: float = 0.0,
        status: int = -1,
        attempts: int = 0,
    ) -> TrackedFrame:
        if self._last_rotation is None:
            rotation = torch.eye(3, device=self.device, dtype=self.dtype)
        else:
            rotation = self._last_rotation.clone()
        self._missed += 1
        result = TrackedFrame(
            index,
            rotation,
            tracked=False,
            keyframe=False,
            keyframe_index=keyframe_index,
            cost=cost,
            overlap=0.0,
            quality=quality,
            status=status,
            attempts=attempts,
        )
        self.history.append(result)
        return result

    def track_sequence(self, frames: Iterable[Tensor], progress: bool = True) -> list[TrackedFrame]:
        """Track frames in order, with a progress bar.

        On ``KeyboardInterrupt`` the bar is closed and the exception propagates; the frames tracked so far are in
        :attr:`history`.

        Args:
            frames: iterable of ``(1, 3, H, W)`` or ``(3, H, W)`` frames, or a ``(T, 3, H, W)`` tensor.
            progress: show a ``tqdm`` bar (keyframes and lost frames in its postfix).

        Returns:
            The :class:`TrackedFrame` of each frame of this call.
        """
        total = len(frames) if hasattr(frames, "__len__") else None
        results: list[TrackedFrame] = []
        lost = 0
        bar = tqdm(frames, total=total, disable=not progress, desc="tracking", unit="frame")
        try:
            for frame in bar:
                tracked = self.track(frame)
                results.append(tracked)
                lost += not tracked.tracked
                if progress:
                    bar.set_postfix(keyframes=len(self.keyframes), lost=lost, refresh=False)
        finally:
            bar.close()
        return results
