"""The warp-model interface used by the inverse-compositional solver."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Hashable

import torch
from torch import Tensor

from kornia_lk.geometry import apply_matrix, corner_error

__all__ = ["Warp"]


class Warp(ABC):
    """A parametric warp ``W(x; p)`` whose action on pixels is a 3x3 projective matrix.

    Parameters ``p`` are ``(B, P)`` tensors. ``matrix(p)`` maps template pixels to reference pixels
    (``x_r ~ M x_t``) in the coordinates of the frame the model is expressed in: the input image's pixels for a
    model built by the user, a pyramid level's normalised coordinates for the models the solver derives with
    :meth:`in_frame`.

    To add a warp model, implement :attr:`num_params`, :meth:`identity`, :meth:`matrix`, :meth:`from_matrix` and
    :meth:`jacobian`. The defaults of :meth:`compose_inverse`, :meth:`in_frame`, :meth:`params_to_frame`,
    :meth:`params_from_frame` and :meth:`error` then work through matrices; override them where the model has a
    cheaper or exact closed form (as :class:`~kornia_lk.warps.Rotation` does).
    """

    #: Name used by the functional API and the command line.
    name: str = "warp"

    @property
    @abstractmethod
    def num_params(self) -> int:
        """Number of parameters ``P``."""

    def identity(self, batch_size: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> Tensor:
        """Parameters of the identity warp, ``(B, P)``: all zeros, the convention of every model (override where a
        model's identity is not zero)."""
        return torch.zeros(batch_size, self.num_params, device=device, dtype=dtype)

    @abstractmethod
    def matrix(self, params: Tensor) -> Tensor:
        """Pixel matrices ``(B, 3, 3)`` of parameters ``(B, P)``."""

    @abstractmethod
    def from_matrix(self, matrix: Tensor) -> Tensor:
        """Parameters ``(B, P)`` of pixel matrices ``(B, 3, 3)`` (projected onto the model where it is smaller)."""

    @abstractmethod
    def jacobian(self, points: Tensor) -> Tensor:
        """Analytic Jacobian ``dW/dp`` at the identity.

        Args:
            points: ``(N, 2)`` points ``(x, y)``.

        Returns:
            ``(B, N, 2, P)``, with ``B = 1`` unless the model itself is batched (a batch of intrinsics).
        """

    def jacobian_key(self) -> Hashable | None:
        """What :meth:`jacobian` depends on besides the model's class, as a hashable value, so that the solver
        reuses its fit of the Jacobian for every level solver of an equal model; ``None`` where that cannot be told
        (then it is fitted anew each time). The default: ``()`` for a model without attributes of its own, else
        ``None``; a model with state overrides it (:class:`~kornia_lk.warps.Rotation`: its intrinsics)."""
        return () if not vars(self) else None

    def compose_inverse(self, params: Tensor, delta: Tensor) -> Tensor:
        """Inverse-compositional update ``W(x; p) <- W(x; p) o W(x; dp)^-1``.

        Args:
            params: ``(B, P)`` current parameters.
            delta: ``(B, P)`` update parameters.

        Returns:
            ``(B, P)`` parameters of ``M(p) @ M(dp)^-1`` (non-finite where ``M(dp)`` is singular: solved without a
            check that would wait for the device).
        """
        return self.from_matrix(torch.linalg.solve_ex(self.matrix(delta), self.matrix(params), left=False)[0])

    def in_frame(self, input_from_frame: Tensor) -> Warp:
        """The same model expressed in other coordinates ``u`` (``x_input = F u``); matrix models are independent
        of the coordinates.

        Internal (the solver calls it on a model already checked): it checks nothing.

        Args:
            input_from_frame: ``(3, 3)`` matrix ``F`` from the new coordinates to this model's.
        """
        return self

    def params_to_frame(self, params: Tensor, input_from_frame: Tensor) -> Tensor:
        """Re-express parameters of this model in the coordinates ``u`` of ``F``: the matrix becomes ``F^-1 M F``.

        Args:
            params: ``(B, P)`` parameters in this model's coordinates.
            input_from_frame: ``(3, 3)`` matrix ``F`` (``x_input = F u``).

        Returns:
            ``(B, P)`` parameters of ``self.in_frame(input_from_frame)``.
        """
        framed = self.in_frame(input_from_frame)
        return framed.from_matrix(torch.linalg.inv(input_from_frame) @ self.matrix(params) @ input_from_frame)

    def params_from_frame(self, params: Tensor, input_from_frame: Tensor) -> Tensor:
        """Inverse of :meth:`params_to_frame`: ``F M_u F^-1`` back in this model's coordinates."""
        framed = self.in_frame(input_from_frame)
        return self.from_matrix(input_from_frame @ framed.matrix(params) @ torch.linalg.inv(input_from_frame))

    def apply(self, params: Tensor, points: Tensor) -> Tensor:
        """Warp points: ``(B, P)`` parameters and ``(N, 2)`` or ``(B, N, 2)`` points -> ``(B, N, 2)``."""
        return apply_matrix(self.matrix(params), points)

    def error(self, params: Tensor, target: Tensor, height: int, width: int) -> Tensor:
        """Distance to a ground truth: mean corner error in pixels.

        Args:
            params: ``(B, P)`` estimated parameters.
            target: ``(B, P)`` parameters, or ``(B, 3, 3)`` pixel matrices (a single ``(3, 3)`` matrix is
                accepted where ``P != 3``; for 3-parameter models a 2-D target is always parameters).
            height: template height in pixels.
            width: template width in pixels.

        Returns:
            ``(B,)`` errors (pixels; :class:`~kornia_lk.warps.Rotation` returns radians).
        """
        is_matrix = target.ndim == 3 or (target.shape == (3, 3) and self.num_params != 3)
        target_matrix = target if is_matrix else self.matrix(target)
        return corner_error(self.matrix(params), target_matrix, height, width)

    def select(self, index: Tensor) -> Warp:
        """The model for a subset ``index`` of the batch; models that hold no per-sample tensors return ``self``."""
        return self

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Warp:
        """Move any tensors the model holds (intrinsics) to a device/dtype; parameter-free models return ``self``."""
        return self

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"
