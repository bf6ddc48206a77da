"""Pose prediction of a rotation tracker: the last tracked pose and the rate of turn measured between strong
alignments."""

from __future__ import annotations

from kornia.geometry.liegroup import So3
from torch import Tensor

from kornia_lk.mosaic.config import MOTION_MODELS

__all__ = ["PosePredictor"]


class PosePredictor:
    """Predicts the next frame's world-from-camera rotation ``R_wf`` from the frames tracked so far.

    ``"constant_velocity"`` applies the last inter-frame rotation again, ``R_pred = R_t-1 (R_t-2^T R_t-1)``
    (a camera-frame increment); after lost frames it goes on turning at that rate from the last tracked pose,
    ``R_pred = R_t0 exp(v)^(t - t0)``, for at most ``coast_frames`` frames, then keeps the last pose. The rate is
    measured between strong alignments only. ``"constant_pose"`` always keeps the last pose.

    Args:
        motion_model: one of :data:`~kornia_lk.mosaic.MOTION_MODELS`.
        coast_frames: lost frames in a row over which the rate of turn is still applied.

    Example:
        >>> from kornia_lk.mosaic import pan_tilt_rotation
        >>> predictor = PosePredictor()
        >>> predictor.accept(pan_tilt_rotation(torch.tensor([0.0]))[0])
        >>> predictor.accept(pan_tilt_rotation(torch.tensor([0.1]))[0])
        >>> torch.allclose(predictor.predict(), pan_tilt_rotation(torch.tensor([0.2]))[0], atol=1e-6)
        True
    """

    def __init__(self, motion_model: str = "constant_velocity", coast_frames: int = 5) -> None:
        if motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {MOTION_MODELS}, got {motion_model!r}")
        self.motion_model = motion_model
        self.coast_frames = coast_frames
        self.reset()

    def reset(self) -> None:
        """Forget the poses and the rate of turn."""
        #: ``(3, 3)`` last tracked rotation, ``None`` before the first.
        self.last: Tensor | None = None
        self._velocity: Tensor | None = None  # camera-frame axis-angle increment per frame
        #: frames lost since the last tracked one.
        self.missed = 0

    def predict(self) -> Tensor:
        """``(3, 3)`` predicted rotation of the next frame (after at least one :meth:`accept`)."""
        if self.last is None:
            raise ValueError("no pose to predict from: accept a tracked pose first")
        coasting = self.missed <= self.coast_frames
        if self.motion_model == "constant_velocity" and coasting and self._velocity is not None:
            return self.last @ So3.exp((self.missed + 1) * self._velocity[None]).matrix()[0]
        return self.last

    def accept(self, rotation: Tensor, strong: bool = True) -> None:
        """Take ``rotation`` as the last tracked pose; a strong alignment also updates the rate of turn (averaged
        over the lost frames since the last tracked one, forgotten after more than ``coast_frames``)."""
        if strong:
            if self.last is not None and self.missed <= self.coast_frames:
                step = So3.from_matrix(self.last.T @ rotation).log()
                self._velocity = step / (self.missed + 1)
            else:
                self._velocity = None
        self.last = rotation
        self.missed = 0

    def miss(self) -> None:
        """Count a lost frame."""
        self.missed += 1
