"""Assembly of the Gauss-Newton normal equations ``H dp = b`` from per-pixel weights.

Given per-pixel weights ``w_xx, w_xy, w_yy`` (the template's structure tensor times validity and IRLS weights) and
``r_x, r_y`` (the weighted ``sum_c g e``), and the warp Jacobian ``D = [J_u; J_v]`` at the identity:

``H = sum_x J_u^T w_xx J_u + J_u^T w_xy J_v + J_v^T w_xy J_u + J_v^T w_yy J_v``, ``b = sum_x J_u^T r_x + J_v^T r_y``.

Two interchangeable assemblers:

- :class:`DenseAssembler` works for any warp: a few passes over ``(N, P)`` Jacobian arrays.
- :class:`MomentAssembler` works when the Jacobian is a polynomial of degree <= 2 in the (normalised) pixel
  coordinates, as for translations, affine maps, homographies and camera rotations: then ``H`` and ``b`` are fixed
  linear maps of the image moments ``sum_x w(x) x^a y^b`` (``a, b <= 4``), and the moments of an image on a pixel
  grid separate into two small matrix products. The cost per iteration is one pass over five weight images,
  independent of ``P``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["DenseAssembler", "MomentAssembler", "grid_points", "make_assembler", "moment_maps", "select_samples"]

#: Monomials ``x^a y^b`` of degree <= 2, in the order of the fitted coefficients.
_EXPONENTS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))


def select_samples(tensor: Tensor, index: Tensor | None) -> Tensor:
    """Rows ``index`` of a batched tensor; batch-1 tensors broadcast and are returned as they are."""
    if index is None or tensor.shape[0] == 1:
        return tensor
    return tensor.index_select(0, index)


class DenseAssembler:
    """Normal equations from the Jacobian at every pixel.

    Args:
        jacobian: ``(Bk, N, 2, P)`` warp Jacobian at the template pixels.
        width: template pixels per row (``N = H W``, row-major), needed for the sums of a band of rows
            (:meth:`partial`); ``None``: whole images only.
    """

    def __init__(self, jacobian: Tensor, width: int | None = None) -> None:
        self.jx = jacobian[:, :, 0, :].contiguous()  # (Bk, N, P)
        self.jy = jacobian[:, :, 1, :].contiguous()
        self.width = width

    def __call__(self, weights: Tensor, rhs: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor]:
        """``H (b, P, P)`` and ``b (b, P)`` from ``weights (b, 3, N)`` (xx, xy, yy) and ``rhs (b, 2, N)``."""
        return self._normal(weights, rhs, index, None)

    def sums(self, images: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """``H``, ``b`` and the plain sums ``(b, K)`` of further rows, from ``images (b, 5 + K, N)``: the weights
        (xx, xy, yy), the right-hand sides (x, y), then ``K`` rows that are only summed."""
        return self.finish(self.partial(images, index, None), index)

    def partial(self, images: Tensor, index: Tensor | None, rows: slice | None) -> Tensor:
        """The additive part of :meth:`sums` of the template rows ``rows`` (``None``: all), from their images
        ``(b, 5 + K, N_rows)``: ``(b, P^2 + P + K)``, to be summed over the rows' bands and given to :meth:`finish`."""
        hessian, vector = self._normal(images[:, :3], images[:, 3:5], index, rows)
        return torch.cat([hessian.flatten(1), vector, images[:, 5:].sum(dim=-1)], dim=1)

    def finish(self, partial: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """``H``, ``b`` and the plain sums of the summed :meth:`partial` (``index``: unused, as in the moment path)."""
        p = self.jx.shape[-1]
        return partial[:, : p * p].view(-1, p, p), partial[:, p * p : p * p + p], partial[:, p * p + p :]

    def _normal(self, weights: Tensor, rhs: Tensor, index: Tensor | None, rows: slice | None) -> tuple[Tensor, Tensor]:
        """:meth:`__call__` over the pixels of the template rows ``rows`` (``None``: all)."""
        jx, jy = select_samples(self.jx, index), select_samples(self.jy, index)
        if rows is not None:
            if self.width is None:
                raise ValueError("the sums of a band of rows need the assembler's width (pixels per row)")
            first, count = rows.start * self.width, weights.shape[-1]
            jx, jy = jx.narrow(1, first, count), jy.narrow(1, first, count)
        wxx, wxy, wyy = weights[:, 0, :, None], weights[:, 1, :, None], weights[:, 2, :, None]
        upper = torch.addcmul(wxy * jy, wxx, jx)  # w_xx J_u + w_xy J_v, (b, N, P)
        lower = torch.addcmul(wyy * jy, wxy, jx)  # w_xy J_u + w_yy J_v
        hessian = jx.transpose(1, 2) @ upper + jy.transpose(1, 2) @ lower
        vector = (jx.transpose(1, 2) @ rhs[:, 0, :, None] + jy.transpose(1, 2) @ rhs[:, 1, :, None]).squeeze(-1)
        return hessian, vector


class MomentAssembler:
    """Normal equations from separable image moments, for Jacobians polynomial (degree <= 2) in ``x, y``.

    Args:
        coefficients: ``(Bk, 2, 6, P)``: ``J_k(x, y) = sum_i coefficients[:, k, i] m_i(x, y)`` with the monomials
            ``m = (1, x, y, x^2, xy, y^2)``.
        xs: ``(W,)`` normalised column coordinates of the template pixels.
        ys: ``(H,)`` normalised row coordinates.
    """

    def __init__(self, coefficients: Tensor, xs: Tensor, ys: Tensor, maps: tuple[Tensor, Tensor] | None = None) -> None:
        self.coefficients = coefficients
        powers = torch.arange(5, device=xs.device, dtype=xs.dtype)
        self.x_powers_t = (xs[:, None] ** powers).T.contiguous()  # (5, W)
        self.y_powers = ys[:, None] ** powers  # (H, 5)
        self.height, self.width = ys.shape[0], xs.shape[0]
        self.gather_index, self.normal_map = moment_maps(coefficients) if maps is None else maps
        self.num_params = coefficients.shape[-1]

    def __call__(self, weights: Tensor, rhs: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor]:
        """``H (b, P, P)`` and ``b (b, P)`` from ``weights (b, 3, N)`` (xx, xy, yy) and ``rhs (b, 2, N)``."""
        return self.sums(torch.cat([weights, rhs], dim=1), index)[:2]

    def sums(self, images: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """``H``, ``b`` and the plain sums ``(b, K)`` of further rows, from ``images (b, 5 + K, N)``: the weights
        (xx, xy, yy), the right-hand sides (x, y), then ``K`` rows that are only summed (their zeroth moments, from
        the same matrix product)."""
        return self.finish(self.partial(images, index, None), index)

    def partial(self, images: Tensor, index: Tensor | None, rows: slice | None) -> Tensor:
        """The moments ``(b, (5 + K) 25)`` of the template rows ``rows`` (``None``: all) from their images
        ``(b, 5 + K, N_rows)``; moments add over bands of rows, and :meth:`finish` maps their sum."""
        batch, num_rows = images.shape[:2]
        y_powers = self.y_powers if rows is None else self.y_powers[rows]
        height = y_powers.shape[0]
        # Sums over x first, as (5, W) @ (W, b rows H): a product with 5 output columns is several times slower
        # on the CPU than this one with 5 output rows. Then over y: (5 b rows, H) @ (H, 5).
        over_x = self.x_powers_t @ images.reshape(batch * num_rows * height, self.width).t()  # (5, b rows H)
        over_y = over_x.view(-1, height) @ y_powers  # (5 b rows, 5): [x power, sample-row, y power]
        return over_y.view(5, batch * num_rows, 5).permute(1, 2, 0).reshape(batch, num_rows * 25)  # sum w y^i x^j

    def finish(self, partial: Tensor, index: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """``H``, ``b`` and the plain sums of the summed :meth:`partial` moments (25 per image row)."""
        gathered = partial.index_select(1, self.gather_index)  # (b, 156)
        normal = (gathered.unsqueeze(1) @ select_samples(self.normal_map, index)).squeeze(1)  # (b, P^2 + P)
        p = self.num_params
        extra = partial.view(partial.shape[0], -1, 25)[:, 5:, 0]
        return normal[:, : p * p].view(-1, p, p), normal[:, p * p :], extra


def moment_maps(coefficients: Tensor) -> tuple[Tensor, Tensor]:
    """The gather index ``(156,)`` into a flattened ``(rows, 25)`` moment table and the map ``(Bk, 156, P^2 + P)``
    from the gathered moments to ``[vec H; b]``, for Jacobian coefficients ``(Bk, 2, 6, P)``.

    ``H = C^T M C`` and ``b = C^T s`` with ``C = [c_u; c_v]`` (``12 x P``), ``M = [[M_xx, M_xy], [M_xy, M_yy]]`` the
    weight moments of ``m_i m_j`` and ``s = [s_x; s_y]`` the right-hand sides' moments of ``m_i``: both are fixed
    linear maps of the gathered moments ``[vec M; s]``, so one matrix product gives them.
    """
    device = coefficients.device
    a = torch.tensor([e[0] for e in _EXPONENTS], device=device)
    b = torch.tensor([e[1] for e in _EXPONENTS], device=device)
    # Moment index of m_i m_j, and of m_i, in a flattened 5x5 (row: power of y, column: power of x) table.
    pair = (b[:, None] + b[None, :]) * 5 + (a[:, None] + a[None, :])  # (6, 6)
    single = b * 5 + a
    block = torch.cat([torch.cat([pair, pair + 25], 1), torch.cat([pair + 25, pair + 50], 1)], 0)  # (12, 12)
    gather_index = torch.cat([block.reshape(-1), single + 75, single + 100])  # rows 0-2 (pairs), 3-4 (singles)
    stacked = torch.cat([coefficients[:, 0], coefficients[:, 1]], dim=1)  # (Bk, 12, P)
    batch, num_params = stacked.shape[0], stacked.shape[-1]
    hessian_map = torch.einsum("kip,kjq->kpqij", stacked, stacked).reshape(batch, num_params**2, 144)
    normal_map = torch.cat(
        [
            torch.cat([hessian_map, stacked.new_zeros(batch, num_params**2, 12)], 2),
            torch.cat([stacked.new_zeros(batch, num_params, 144), stacked.transpose(1, 2)], 2),
        ],
        1,
    ).transpose(1, 2)  # (Bk, 156, P^2 + P)
    return gather_index, normal_map.contiguous()


#: Coefficients and moment maps of the polynomial fits of warp Jacobians, by class, :meth:`Warp.jacobian_key
#: <kornia_lk.warps.base.Warp.jacobian_key>`, dtype and device (``None`` for a Jacobian that is not polynomial); at
#: most :data:`_FIT_CACHE_SIZE` of them, the oldest dropped first.
_FITS: dict[tuple, tuple[Tensor, tuple[Tensor, Tensor]] | None] = {}
_FIT_CACHE_SIZE = 256


def _fit_polynomial(jacobian_fn, like: Tensor) -> Tensor | None:
    """Coefficients ``(Bk, 2, 6, P)`` of a degree-2 polynomial fit of the Jacobian, or ``None`` if it is not one."""
    grid = torch.linspace(-1.0, 1.0, 5, dtype=torch.float64, device=like.device)
    ys, xs = torch.meshgrid(grid, grid, indexing="ij")
    points = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # (25, 2)
    jacobian = jacobian_fn(points)  # (Bk, 25, 2, P), float64
    design = torch.stack([points[:, 0] ** a * points[:, 1] ** b for a, b in _EXPONENTS], dim=-1)  # (25, 6)
    flat = jacobian.reshape(jacobian.shape[0], 25, -1)  # (Bk, 25, 2P)
    solution = torch.linalg.lstsq(design.expand(flat.shape[0], -1, -1), flat).solution  # (Bk, 6, 2P)
    residual = (design @ solution - flat).abs().amax()
    if not torch.isfinite(residual) or residual > 1e-9 * (1.0 + flat.abs().amax()):
        return None
    num_params = jacobian.shape[-1]
    coefficients = solution.view(flat.shape[0], 6, 2, num_params).permute(0, 2, 1, 3)  # (Bk, 2, 6, P)
    return coefficients.to(like.dtype).contiguous()


def make_assembler(warp, points: Tensor | None, xs: Tensor, ys: Tensor) -> DenseAssembler | MomentAssembler:
    """The fastest assembler for ``warp`` (a model in the solver's normalised frame) on a pixel grid.

    Args:
        warp: the warp model.
        points: ``(N, 2)`` template points, row-major over the ``ys x xs`` grid, or ``None``: made from ``xs`` and
            ``ys`` where the dense assembler needs them (the moment assembler does not).
        xs: ``(W,)`` normalised column coordinates.
        ys: ``(H,)`` normalised row coordinates.
    """
    state = warp.jacobian_key()  # None: not known to equal another model's, fitted anew
    key = None if state is None else (type(warp), state, xs.dtype, xs.device)
    if key is not None and key in _FITS:
        cached = _FITS[key]
    else:
        coefficients = _fit_polynomial(warp.to(dtype=torch.float64).jacobian, xs)
        cached = None if coefficients is None else (coefficients, moment_maps(coefficients))
        if key is not None:
            if len(_FITS) >= _FIT_CACHE_SIZE:
                del _FITS[next(iter(_FITS))]
            _FITS[key] = cached
    if cached is None:
        return DenseAssembler(warp.jacobian(grid_points(xs, ys) if points is None else points), xs.shape[0])
    return MomentAssembler(cached[0], xs, ys, cached[1])


def grid_points(xs: Tensor, ys: Tensor) -> Tensor:
    """The ``(H W, 2)`` points ``(x, y)`` of the ``ys x xs`` grid, row-major."""
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)
