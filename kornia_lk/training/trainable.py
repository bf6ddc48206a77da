"""Which parameters of a pyramid train, and the mode of its batch-norm layers."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

__all__ = ["freeze_parameters", "set_batchnorm_mode"]


def freeze_parameters(module: nn.Module, frozen: Sequence[str]) -> list[str]:
    """Stop gradients to the parameters whose names start with one of ``frozen``; the others train.

    Args:
        module: the pyramid.
        frozen: parameter-name prefixes as in ``module.named_parameters()`` (e.g. ``"convs.conv1_"``).

    Returns:
        The names of the parameters that train.

    Raises:
        ValueError: a prefix matches no parameter (a typo would silently train everything), or nothing is left to
            train.

    Example:
        >>> net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.Conv2d(4, 4, 3))
        >>> freeze_parameters(net, ["0."])
        ['1.weight', '1.bias']
    """
    if isinstance(frozen, str):
        raise ValueError(f"freeze must be a list of parameter-name prefixes, got the string {frozen!r}")
    names = [name for name, _ in module.named_parameters()]
    for prefix in frozen:
        if not any(name.startswith(prefix) for name in names):
            shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
            raise ValueError(f"freeze entry {prefix!r} matches no parameter of the pyramid (its parameters: {shown})")
    trainable = []
    for name, parameter in module.named_parameters():
        parameter.requires_grad_(not any(name.startswith(prefix) for prefix in frozen))
        if parameter.requires_grad:
            trainable.append(name)
    if not trainable:
        raise ValueError(
            "nothing to train: the pyramid has no parameters or freeze covers them all"
            + (f" (freeze={list(frozen)})" if frozen else "")
        )
    return trainable


def set_batchnorm_mode(module: nn.Module, training: bool) -> None:
    """Put every batch-norm layer of ``module`` in train (``True``) or eval (``False``) mode, leaving the rest."""
    for child in module.modules():
        if isinstance(child, nn.modules.batchnorm._BatchNorm):
            child.train(training)
