"""Pure camera rotation warp ``x' ~ K R(w) K^-1 x``, 3 parameters (axis-angle)."""

from __future__ import annotations

import math
from numbers import Integral, Real

import torch
from kornia.geometry.liegroup import So3
from torch import Tensor

from kornia_lk.warps import so3
from kornia_lk.warps.base import Warp

__all__ = ["Rotation", "check_intrinsics", "intrinsics_from_fov", "scale_intrinsics"]


def intrinsics_from_fov(
    fov_degrees: float, height: int, width: int, device: torch.device | None = None, dtype: torch.dtype | None = None
) -> Tensor:
    """Pinhole intrinsics with a horizontal field of view, square pixels and the principal point at the centre.

    The centre is ``((width - 1) / 2, (height - 1) / 2)`` in kornia-lk's pixel-centre convention.

    Args:
        fov_degrees: horizontal field of view in degrees, in ``(0, 180)``.
        height: image height in pixels (a positive int).
        width: image width in pixels (a positive int).
        device: device of ``K``.
        dtype: dtype of ``K``.

    Returns:
        ``(3, 3)`` matrix ``K``.

    Raises:
        ValueError: ``fov_degrees`` is not in ``(0, 180)`` (NaN and inf included), or a side is not a positive int.
        TypeError: ``fov_degrees`` is not a number.

    Example:
        >>> intrinsics_from_fov(90.0, 3, 5)
        tensor([[2.5000, 0.0000, 2.0000],
                [0.0000, 2.5000, 1.0000],
                [0.0000, 0.0000, 1.0000]])
    """
    if isinstance(fov_degrees, bool) or not isinstance(fov_degrees, (Real, Tensor)):
        raise TypeError(f"fov_degrees (horizontal field of view) must be a number, got {type(fov_degrees).__name__}")
    fov = float(fov_degrees)
    if not 0.0 < fov < 180.0:  # NaN fails too
        raise ValueError(f"fov_degrees (horizontal field of view) must be a finite number in (0, 180), got {fov:g}")
    for name, side in (("height", height), ("width", width)):
        if isinstance(side, bool) or not isinstance(side, Integral) or side < 1:
            raise ValueError(f"{name} must be a positive int (pixels), got {side!r}")
    focal = 0.5 * width / math.tan(math.radians(fov) / 2.0)
    return torch.tensor(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]], device=device, dtype=dtype
    )


def scale_intrinsics(K: Tensor, size_from: tuple[int, int], size_to: tuple[int, int]) -> Tensor:
    """Intrinsics of images resized from ``size_from`` to ``size_to`` (``(height, width)``, pixel centres at integers).

    A pixel ``x`` of the original lands at ``x' = s x + (s - 1) / 2`` with ``s = width_to / width_from`` (and the same
    with the heights for ``y``; ``align_corners=False`` resizing, as :func:`~kornia_lk.pyramids.resize_images`), so
    ``K' = A K`` with ``A`` that affine map.

    Shape:
        - K: ``(3, 3)`` or ``(B, 3, 3)``.
        - Output: the shape of ``K``, same dtype and device.

    Example:
        >>> K = torch.tensor([[100.0, 0.0, 99.5], [0.0, 100.0, 49.5], [0.0, 0.0, 1.0]])
        >>> scale_intrinsics(K, (100, 200), (50, 100))
        tensor([[50.0000,  0.0000, 49.5000],
                [ 0.0000, 50.0000, 24.5000],
                [ 0.0000,  0.0000,  1.0000]])
    """
    if not isinstance(K, Tensor) or K.ndim not in (2, 3) or K.shape[-2:] != (3, 3):
        shape = tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__
        raise ValueError(f"K must be a (3, 3) or (B, 3, 3) intrinsics tensor, got {shape}")
    for name, size in (("size_from", size_from), ("size_to", size_to)):
        if (
            not isinstance(size, (tuple, list))
            or len(size) != 2
            or not all(isinstance(side, Integral) and not isinstance(side, bool) and side > 0 for side in size)
        ):
            raise ValueError(f"{name} must be a (height, width) pair of positive ints, got {size!r}")
    sy, sx = size_to[0] / size_from[0], size_to[1] / size_from[1]
    affine = K.new_tensor([[sx, 0.0, (sx - 1.0) / 2.0], [0.0, sy, (sy - 1.0) / 2.0], [0.0, 0.0, 1.0]])
    return affine @ K


def check_intrinsics(K: Tensor, name: str = "K") -> None:
    """Pinhole intrinsics ``(3, 3)`` or ``(B, 3, 3)`` (float): finite, positive focal lengths ``K[0, 0]`` and
    ``K[1, 1]``, last row ``0 0 1``, invertible; a ``ValueError`` naming ``name`` and the rule otherwise.

    The rules are tested together and read back once (one device sync).

    Example:
        >>> check_intrinsics(torch.tensor([[-100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]]))
        Traceback (most recent call last):
        ...
        ValueError: K must have positive focal lengths K[0, 0] and K[1, 1], got -100 and 100
    """
    matrices = K.reshape(-1, 3, 3)
    last = matrices[:, 2]
    flags = torch.stack(
        [
            torch.isfinite(matrices).all(),
            ((last[:, :2].abs() <= 1e-6).all(dim=1) & ((last[:, 2] - 1.0).abs() <= 1e-6)).all(),
            ((matrices[:, 0, 0] > 0) & (matrices[:, 1, 1] > 0)).all(),
            (torch.det(matrices).abs() >= 1e-12).all(),
        ]
    ).tolist()
    if not flags[0]:
        raise ValueError(f"{name} must be finite")
    index = 0 if matrices.shape[0] == 1 else None
    if not flags[2]:
        bad = int(((matrices[:, 0, 0] <= 0) | (matrices[:, 1, 1] <= 0)).nonzero()[0])
        where = "" if index == 0 else f" (sample {bad})"
        raise ValueError(
            f"{name} must have positive focal lengths K[0, 0] and K[1, 1]{where}, got "
            f"{float(matrices[bad, 0, 0]):g} and {float(matrices[bad, 1, 1]):g}"
        )
    if not flags[1]:
        rows = matrices[:, 2].tolist()
        raise ValueError(
            f"{name} must have the last row 0 0 1 (pixel intrinsics), got {rows[0] if index == 0 else rows}"
        )
    if not flags[3]:
        raise ValueError(f"{name} must be invertible")


def _project_to_rotation(matrix: Tensor) -> Tensor:
    """Nearest rotation (Frobenius) to each of ``(B, 3, 3)`` matrices known up to a positive scale."""
    u, _, vh = torch.linalg.svd(matrix)
    det = torch.det(u @ vh)
    fix = torch.ones_like(matrix[:, 0])
    fix[:, 2] = torch.sign(det) + (det == 0).to(det.dtype)
    return u @ torch.diag_embed(fix) @ vh


class Rotation(Warp):
    """Camera rotating about its centre: ``x_r ~ K R(w) K^-1 x_t`` with ``R(w) = exp([w]_x)``.

    ``R`` maps rays of the template camera to rays of the reference camera (``r_ref = R r_tpl``); ``w`` is its
    axis-angle vector in radians. ``K`` is ``(3, 3)`` or ``(B, 3, 3)``, in pixels of the images being aligned.
    :meth:`error` returns the rotation angle (radians) between the estimate and a target given as axis-angle
    ``(B, 3)`` or as rotation matrices ``R`` ``(B, 3, 3)`` (3-D; not pixel matrices). ``K`` must pass
    :func:`check_intrinsics` (finite, last row ``0 0 1``, positive focal lengths, invertible).

    Example:
        >>> w = Rotation(intrinsics_from_fov(60.0, 224, 224))
        >>> w.matrix(w.identity(1)).allclose(torch.eye(3))
        True
    """

    name = "rotation"

    def __init__(self, K: Tensor) -> None:
        if not isinstance(K, Tensor) or K.shape[-2:] != (3, 3) or K.ndim not in (2, 3):
            shape = tuple(K.shape) if isinstance(K, Tensor) else type(K).__name__
            raise ValueError(f"K must be a (3, 3) or (B, 3, 3) intrinsics tensor, got {shape}")
        if not K.is_floating_point():
            raise ValueError(f"K must be a floating-point tensor, got {K.dtype}")
        check_intrinsics(K)
        self.K = K

    @classmethod
    def _unchecked(cls, K: Tensor) -> Rotation:
        """A rotation on intrinsics derived from checked ones (moved, a batch subset, another frame): the public
        constructor's checks (a GPU sync for ``isfinite`` and ``det``) run once, at the boundary, not per call."""
        warp = cls.__new__(cls)
        warp.K = K
        return warp

    @classmethod
    def from_fov(cls, fov_degrees: float, height: int, width: int, **kwargs) -> Rotation:
        """Rotation warp with :func:`intrinsics_from_fov` intrinsics."""
        return cls(intrinsics_from_fov(fov_degrees, height, width, **kwargs))

    @property
    def num_params(self) -> int:
        return 3

    def _k(self, like: Tensor) -> Tensor:
        return self.K.to(device=like.device, dtype=like.dtype).reshape(-1, 3, 3)

    def rotation_matrix(self, params: Tensor) -> Tensor:
        """Rotation matrices ``R(w)`` ``(B, 3, 3)`` of axis-angle parameters ``(B, 3)`` (``So3.exp(w).matrix()``,
        in closed form: :mod:`kornia_lk.warps.so3`)."""
        return so3.rotation_matrix(params)

    def matrix(self, params: Tensor) -> Tensor:
        k, k_inverse = self._k_and_inverse(params)
        return k @ self.rotation_matrix(params) @ k_inverse

    def _k_and_inverse(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``K`` and ``K^-1`` ``(Bk, 3, 3)`` in ``like``'s dtype and device, inverted once while ``K`` stays the same
        tensor with the same contents (the solver calls :meth:`matrix` a few times per iteration)."""
        # A learnt K is part of each call's graph, and an inference tensor has no version counter: not cached.
        if (self.K.requires_grad and torch.is_grad_enabled()) or self.K.is_inference():
            k = self._k(like)
            return k, torch.linalg.inv(k)
        key = (like.dtype, like.device, id(self.K), self.K._version)  # a K assigned or edited in place: new key
        cached = self.__dict__.get("_inverse_cache")
        if cached is None or cached[0] != key:
            k = self._k(like)
            cached = self.__dict__["_inverse_cache"] = (key, k, torch.linalg.inv(k))
        return cached[1], cached[2]

    def from_rotation_matrix(self, rotation: Tensor) -> Tensor:
        """Axis-angle ``(B, 3)`` of rotation matrices ``(B, 3, 3)`` (projected onto SO(3) first)."""
        return So3.from_matrix(_project_to_rotation(rotation)).log()

    def from_matrix(self, matrix: Tensor) -> Tensor:
        k = self._k(matrix)
        ray_matrix = torch.linalg.inv(k) @ matrix @ k
        scale = torch.det(ray_matrix).sign() * torch.det(ray_matrix).abs().clamp_min(1e-30) ** (1.0 / 3.0)
        return self.from_rotation_matrix(ray_matrix / scale[:, None, None])

    def jacobian(self, points: Tensor) -> Tensor:
        k = self._k(points)  # (Bk, 3, 3)
        homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=-1)  # (N, 3)
        rays = homogeneous @ torch.linalg.inv(k).transpose(-1, -2)  # (Bk, N, 3), last coordinate 1
        rays = rays / rays[..., 2:]
        a, b = rays[..., 0], rays[..., 1]
        zero, one = torch.zeros_like(a), torch.ones_like(a)
        # d(ray')/dw = -[r]_x at the identity, r = (a, b, 1).
        neg_hat = torch.stack(
            [
                torch.stack([zero, one, -b], dim=-1),
                torch.stack([-one, zero, a], dim=-1),
                torch.stack([b, -a, zero], dim=-1),
            ],
            dim=-2,
        )  # (Bk, N, 3, 3)
        # d(pixel)/d(ray') at r' = r (third coordinate 1): K[:2, :] - x e3^T.
        x = points.expand(k.shape[0], -1, -1)
        e3 = torch.zeros(3, device=points.device, dtype=points.dtype)
        e3[2] = 1.0
        projection = k[:, None, :2, :] - x[..., :, None] * e3
        return projection @ neg_hat

    def jacobian_key(self) -> tuple | None:
        """The intrinsics' shape and values (read from the device: one transfer per level solver, in place of a
        least-squares fit), or ``None`` while ``K`` is part of a graph (a learnt ``K``)."""
        if self.K.requires_grad and torch.is_grad_enabled():
            return None
        return tuple(self.K.shape), tuple(self.K.detach().reshape(-1).tolist())

    def compose_inverse(self, params: Tensor, delta: Tensor) -> Tensor:
        """``(So3.exp(params) * So3.exp(delta).inverse()).log()``, in closed form (:mod:`kornia_lk.warps.so3`)."""
        return so3.compose_inverse(params, delta)

    def in_frame(self, input_from_frame: Tensor) -> Rotation:
        return Rotation._unchecked(torch.linalg.inv(input_from_frame).to(self.K) @ self.K)

    def params_to_frame(self, params: Tensor, input_from_frame: Tensor) -> Tensor:
        return params

    def params_from_frame(self, params: Tensor, input_from_frame: Tensor) -> Tensor:
        return params

    def error(self, params: Tensor, target: Tensor, height: int = 0, width: int = 0) -> Tensor:
        """Rotation angle (radians) between estimates ``(B, 3)`` and targets: axis-angle ``(B, 3)`` (2-D) or
        rotation matrices ``(B, 3, 3)`` (3-D)."""
        target_rotation = target if target.ndim == 3 else self.rotation_matrix(target)
        relative = self.rotation_matrix(params) @ target_rotation.to(params).transpose(-1, -2)
        cos = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
        # atan2 of |vee(R - R^T)| / 2 and cos keeps precision for small angles where acos does not.
        skew = relative - relative.transpose(-1, -2)
        sin = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1).norm(dim=-1) / 2.0
        return torch.atan2(sin, cos)

    def select(self, index: Tensor) -> Rotation:
        if self.K.ndim == 2 or self.K.shape[0] == 1:
            return self
        return Rotation._unchecked(self.K.index_select(0, index.to(self.K.device)))

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Rotation:
        return Rotation._unchecked(self.K.to(device=device, dtype=dtype))

    def __repr__(self) -> str:
        return f"Rotation(K={self.K.tolist()})"
