"""The boundary checks of the LK layer: inputs are checked here, once, and trusted below."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from numbers import Integral, Real
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from kornia_lk.pyramids import PyramidLevel
    from kornia_lk.warps import Warp

__all__ = [
    "all_finite",
    "channel_subsets",
    "check_count",
    "check_images",
    "check_init_matrices",
    "check_level_pair",
    "check_mask",
    "check_number",
    "check_pair",
    "check_unit_range",
    "initial_params",
    "training_mode_layers",
    "warn_training_mode",
]


def check_number(
    value: object,
    name: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    above: bool = False,
    below: bool = False,
    finite: bool = True,
) -> float:
    """A real number (not a bool), finite unless ``finite=False``, in ``[minimum, maximum]`` (open ends with
    ``above`` / ``below``); a ``TypeError`` or ``ValueError`` naming ``name`` otherwise.

    Example:
        >>> check_number(0.5, "tol", minimum=0.0)
        0.5
        >>> check_number(float("inf"), "tol", minimum=0.0)
        Traceback (most recent call last):
        ...
        ValueError: tol must be a finite number >= 0, got inf
    """
    rule = "a finite number" if finite else "a number"
    if minimum is not None:
        rule += f" {'>' if above else '>='} {minimum:g}"
    if maximum is not None:
        rule += f"{' and' if minimum is not None else ''} {'<' if below else '<='} {maximum:g}"
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be {rule}, got {value!r} ({type(value).__name__})")
    number = float(value)
    ok = not math.isnan(number) and (not finite or math.isfinite(number))
    if ok and minimum is not None:
        ok = number > minimum if above else number >= minimum
    if ok and maximum is not None:
        ok = number < maximum if below else number <= maximum
    if not ok:
        raise ValueError(f"{name} must be {rule}, got {value!r}")
    return number


def check_count(value: object, name: str, minimum: int = 0) -> int:
    """An integer (not a bool, not a float) ``>= minimum``; a ``TypeError`` or ``ValueError`` naming ``name``.

    Example:
        >>> check_count(3, "iterations")
        3
        >>> check_count(2.5, "iterations")
        Traceback (most recent call last):
        ...
        TypeError: iterations must be an integer >= 0, got 2.5 (float)
    """
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")
    return int(value)


def channel_subsets(channels: Sequence[Tensor | Sequence[int] | None] | None) -> list[Tensor | None] | None:
    """Per-level channel subsets as ``(C',)`` int64 CPU tensors (checked once, here)."""
    if channels is None:
        return None
    subsets: list[Tensor | None] = []
    for index, subset in enumerate(channels):
        if subset is None:
            subsets.append(None)
            continue
        values = torch.as_tensor(subset).detach().cpu()
        if values.ndim != 1 or values.numel() == 0 or values.is_floating_point() or values.dtype == torch.bool:
            raise ValueError(f"channels[{index}] must be a non-empty 1-D integer index tensor, got {subset!r}")
        if int(values.min()) < 0:
            raise ValueError(f"channels[{index}] must hold channel indices >= 0, got {values.tolist()}")
        subsets.append(values.to(torch.long))
    return subsets


def check_level_pair(
    template: PyramidLevel, reference: PyramidLevel, tpl: Tensor, ref: Tensor, level: int, batch: int
) -> None:
    """The template and reference features ``tpl``, ``ref`` of one level have the same channels and come from the
    same layer of a pyramid, and their batches are 1 or ``batch``; errors name the level.

    The two levels may have different sizes and offsets (images of different sizes, a region of the template):
    each level's geometry places it in its own image. Their strides must agree within 25% per axis, the rounding
    of odd image sides (a 97-pixel side halved to 48 has stride 2.02); a factor of 2 means levels of two different
    layers were paired.
    """
    name = template.name or f"level{level}"
    if tpl.shape[1] != ref.shape[1]:
        raise ValueError(
            f"level {name}: template features {tuple(tpl.shape)} and reference features {tuple(ref.shape)} must "
            "have the same number of channels (B, C, H, W: C equal, H and W may differ)"
        )
    if any(abs(math.log(t / r)) > math.log(1.25) for t, r in zip(template.stride, reference.stride, strict=True)):
        raise ValueError(
            f"level {name}: template stride {template.stride} and reference stride {reference.stride} differ: the "
            "levels must come from the same layer of one pyramid (strides equal up to the rounding of odd image "
            "sides, within 25%; offsets may differ)"
        )
    if tpl.shape[0] not in (1, batch):
        raise ValueError(
            f"level {name}: the template batch ({tpl.shape[0]}) must be 1 or the number of alignments ({batch})"
        )
    if ref.shape[0] not in (1, batch):
        raise ValueError(
            f"level {name}: the reference batch ({ref.shape[0]}) must be 1 or the number of alignments ({batch})"
        )


def check_images(
    images: object,
    name: str = "images",
    *,
    min_side: int = 2,
    channels: Sequence[int] | None = None,
    floating: bool = True,
) -> None:
    """Boundary check of images: a ``(B, C, H, W)`` tensor with ``B, C >= 1`` and sides of at least ``min_side``
    pixels, floating-point unless ``floating=False``, with ``C`` one of ``channels`` where given; a ``ValueError``
    naming ``name`` otherwise. Shapes and dtype only: no device sync."""
    if not isinstance(images, Tensor):
        raise ValueError(f"{name} must be a (B, C, H, W) tensor, got {type(images).__name__}")
    if images.ndim != 4:
        raise ValueError(f"{name} must be a (B, C, H, W) tensor, got shape {tuple(images.shape)}")
    if floating and not images.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor with values in [0, 1], got {images.dtype}")
    if min(images.shape[-2:]) < min_side:
        raise ValueError(f"{name} must be at least {min_side}x{min_side} pixels, got {tuple(images.shape[-2:])}")
    if images.shape[0] == 0 or images.shape[1] == 0:
        raise ValueError(f"{name} must hold at least one image of at least one channel, got {tuple(images.shape)}")
    if channels is not None and images.shape[1] not in channels:
        expected = " or ".join(str(c) for c in channels)
        raise ValueError(f"{name} must have {expected} channels, got shape {tuple(images.shape)}")


def all_finite(values: Tensor) -> bool:
    """Whether every entry of ``values`` is finite: one reduction (the sum of values with a NaN or an infinity is
    not finite), and an elementwise test only where that sum is not finite (a NaN, or finite values that overflow).

    Example:
        >>> all_finite(torch.ones(3)), all_finite(torch.tensor([1.0, float("nan")]))
        (True, False)
    """
    return bool(torch.isfinite(values.sum())) or bool(torch.isfinite(values).all())


def check_pair(template: Tensor, reference: Tensor) -> None:
    """Boundary check of an image pair: both pass :func:`check_images` and :func:`check_unit_range`, with the same
    channels (their sizes may differ), and a template batch of 1 or that of the reference."""
    check_images(template, "template")
    check_images(reference, "reference")
    if template.dtype != reference.dtype or template.device != reference.device:
        raise ValueError(
            f"template and reference must have one dtype and device, got {template.dtype} on {template.device} and "
            f"{reference.dtype} on {reference.device}"
        )
    if template.shape[1] != reference.shape[1]:
        raise ValueError(
            f"template and reference must have the same number of channels, got {template.shape[1]} and "
            f"{reference.shape[1]}"
        )
    if template.shape[0] not in (1, reference.shape[0]):
        raise ValueError(
            f"template batch size must be 1 or that of reference ({reference.shape[0]}), got {template.shape[0]}"
        )
    check_unit_range(template, "template")
    check_unit_range(reference, "reference")


def check_mask(mask: object, size: tuple[int, int] | None, batch: int, like: Tensor) -> Tensor | None:
    """Boundary check of a template mask: ``None``, or a ``(1|batch, 1, H, W)`` bool tensor or floating-point
    tensor with values in ``[0, 1]`` on the template's ``size = (H, W)`` (any size where ``size`` is ``None``;
    1 = use the pixel, 0 = ignore it).

    Returns:
        ``None``, or the mask as ``(1|batch, 1, H, W)`` float weights on ``like``'s device, in its dtype.

    Example:
        >>> check_mask(torch.ones(1, 1, 4, 6, dtype=torch.bool), (4, 6), 2, torch.zeros(1)).shape
        torch.Size([1, 1, 4, 6])
        >>> check_mask(torch.full((1, 1, 4, 6), 2.0), (4, 6), 1, torch.zeros(1))
        Traceback (most recent call last):
        ...
        ValueError: mask values must lie in [0, 1] (1 = use, 0 = ignore), got range [2, 2]
    """
    if mask is None:
        return None
    sides = "H, W" if size is None else f"{size[0]}, {size[1]}"
    expected = f"(1 or {batch}, 1, {sides})" if batch > 1 else f"(1, 1, {sides})"
    if not isinstance(mask, Tensor):
        raise ValueError(f"mask must be a {expected} tensor on the template, got {type(mask).__name__}")
    if mask.ndim != 4 or mask.shape[1] != 1 or (size is not None and tuple(mask.shape[-2:]) != tuple(size)):
        raise ValueError(
            f"mask must be a {expected} tensor on the template (its height and width), got {tuple(mask.shape)}"
        )
    if mask.shape[0] not in (1, batch):
        raise ValueError(f"mask batch must be 1 or the number of alignments ({batch}), got shape {tuple(mask.shape)}")
    if mask.dtype != torch.bool and not mask.is_floating_point():
        raise ValueError(
            f"mask must be a bool tensor or floating-point weights in [0, 1], got {mask.dtype} (use mask > 0)"
        )
    dtype = like.dtype if like.is_floating_point() else torch.float32
    weights = mask.to(device=like.device, dtype=dtype)
    if mask.dtype != torch.bool:
        low, high = weights.amin(), weights.amax()  # NaN propagates into both
        if not (bool(low >= 0.0) and bool(high <= 1.0)):
            raise ValueError(
                f"mask values must lie in [0, 1] (1 = use, 0 = ignore), got range [{float(low):.3g}, {float(high):.3g}]"
            )
    return weights


def check_unit_range(images: Tensor, name: str) -> None:
    """Finite values of float images lie in ``[0, 1]`` (a small tolerance); errors name ``name``."""
    low, high = torch.aminmax(images)  # one pass; a NaN or an infinity makes it inconclusive
    if not (bool(low >= -1e-3) and bool(high <= 1.0 + 1e-3)):
        finite = torch.isfinite(images)
        low = torch.where(finite, images, torch.ones_like(images)).amin()
        high = torch.where(finite, images, torch.zeros_like(images)).amax()
    if low < -1e-3 or high > 1.0 + 1e-3:
        raise ValueError(
            f"{name} values must lie in [0, 1] (float images), got range [{float(low):.3g}, {float(high):.3g}]"
        )


def check_init_matrices(matrices: Tensor, name: str) -> None:
    """``(B, 3, 3)`` starting warps are finite and invertible; errors name ``name`` and the first offending sample.

    A matrix is singular when its determinant is below ``1e-12`` after dividing it by its largest unitless entry
    (the linear part and ``M[2, 2]``; the translation and projective entries carry pixel units), so that a large
    translation is a valid, if far, warp and a collapsing one is not.
    """
    finite = torch.isfinite(matrices).flatten(1).all(dim=1)
    if not bool(finite.all()):
        raise ValueError(f"{name}: matrix {int((~finite).nonzero()[0])} is not finite")
    unitless = torch.cat([matrices[:, :2, :2].flatten(1), matrices[:, 2, 2:]], dim=1)
    scale = unitless.abs().amax(dim=1).clamp_min(torch.finfo(matrices.dtype).tiny)
    determinant = torch.linalg.det((matrices / scale[:, None, None]).double())
    singular = determinant.abs() < 1e-12
    if bool(singular.any()):
        raise ValueError(f"{name}: matrix {int(singular.nonzero()[0])} is singular (not an invertible warp)")


def initial_params(warp: Warp, init: Tensor | None, batch_size: int, like: Tensor) -> Tensor:
    """Starting parameters ``(batch_size, P)`` of ``warp`` from ``init`` on ``like``'s device and dtype.

    Args:
        warp: the warp model.
        init: ``None`` (the identity), ``(B|1, P)`` finite parameters or ``(B|1, 3, 3)`` finite, invertible pixel
            matrices (template -> reference; :func:`check_init_matrices`).
        batch_size: the number of alignments.
        like: a tensor of the device and dtype wanted.
    """
    if init is None:
        return warp.identity(batch_size, device=like.device, dtype=like.dtype)
    if not isinstance(init, Tensor):
        raise ValueError(f"init must be a tensor, got {type(init).__name__}")
    init = init.to(device=like.device, dtype=like.dtype)
    if not init.is_floating_point():
        raise TypeError(f"init must be a floating-point tensor, got {init.dtype}")
    if init.ndim == 3 and init.shape[-2:] == (3, 3):
        check_init_matrices(init, "init")
        params = warp.from_matrix(init)
    elif init.ndim == 2 and init.shape[-1] == warp.num_params:
        params = init
        if not torch.isfinite(params).all():
            raise ValueError("init parameters must be finite")
        check_init_matrices(warp.matrix(params), "init parameters")
    else:
        raise ValueError(
            f"init must be (B, {warp.num_params}) parameters or (B, 3, 3) pixel matrices for the {warp.name} "
            f"warp, got {tuple(init.shape)}"
        )
    if params.shape[0] not in (1, batch_size):
        raise ValueError(f"init has batch size {params.shape[0]}, expected 1 or {batch_size}")
    if not torch.isfinite(params).all():
        raise ValueError(f"init is not a {warp.name} warp: its parameters are not finite")
    return params.expand(batch_size, -1).clone()


def training_mode_layers(pyramid: object) -> list[str]:
    """The batch-norm, dropout and stochastic-depth layers of ``pyramid`` (an ``nn.Module``; anything else has
    none) that are in training mode, by their names in ``pyramid.named_modules()`` (``""`` for the pyramid itself).

    Example:
        >>> pyramid = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3), torch.nn.BatchNorm2d(8))
        >>> training_mode_layers(pyramid), training_mode_layers(pyramid.eval())
        (['1'], [])
    """
    if not isinstance(pyramid, nn.Module):
        return []
    from torchvision.ops import StochasticDepth  # EfficientNet's and ConvNeXt's random depth in training mode

    kinds = (nn.modules.batchnorm._BatchNorm, nn.modules.dropout._DropoutNd, StochasticDepth)
    return [name for name, module in pyramid.named_modules() if isinstance(module, kinds) and module.training]


def warn_training_mode(pyramid: object, stacklevel: int = 2) -> None:
    """Warn (``UserWarning``) where an alignment that builds no graph, i.e. inference, runs ``pyramid`` with
    batch-norm or dropout layers in training mode (:func:`training_mode_layers`): batch-norm would normalise with
    each batch's own statistics (and update its running ones), dropout would zero features at random, so the
    features, and the alignment, would depend on the batch and change from call to call.

    Args:
        pyramid: the pyramid of the alignment.
        stacklevel: the frame the warning names, counted as :func:`warnings.warn` counts from the function
            calling this one: 1 is the line calling it, 2 (default) that function's caller.
    """
    layers = training_mode_layers(pyramid)
    if layers:
        shown = ", ".join(repr(name) for name in layers[:3]) + (
            f" and {len(layers) - 3} more" if len(layers) > 3 else ""
        )
        warnings.warn(
            f"the pyramid's batch-norm/dropout layers are in training mode ({shown}): in an alignment that builds no "
            "graph (inference) they normalise with the batch's statistics and drop features at random; call "
            "pyramid.eval() for inference",
            UserWarning,
            stacklevel=stacklevel + 1,
        )
