"""Freezing a module: no gradients *and* no batch-norm statistics updates.

``freeze(module)`` sets ``requires_grad=False`` on every parameter and puts the module in eval
mode, so batch-norm layers use (and stop updating) their running statistics and dropout is off.
It also pins eval mode: a later ``parent.train()`` (which a training loop calls on the whole
policy) leaves a frozen module in eval mode. ``unfreeze(module)`` undoes both. A frozen module's
outputs are still differentiable with respect to its *inputs*, and gradients still flow through it
to anything upstream.

Reference:
    Paper B §3 / §5.2 ("frozen" representation: train the policy on a fixed encoder).
"""
from __future__ import annotations

from torch import nn

__all__ = ["freeze", "is_frozen", "unfreeze"]

_FLAG = "_torchrl_skills_frozen"


class _PinnedEval:
    """Replaces a frozen module's ``train`` method: any ``train(mode)`` keeps it in eval mode.

    A small class (not a bound function) so that frozen modules still pickle and deep-copy.
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module

    def __call__(self, mode: bool = True) -> nn.Module:
        return nn.Module.train(self.module, False)


def freeze(module: nn.Module) -> nn.Module:
    """Stops training ``module``: parameters get ``requires_grad=False``; eval mode is pinned.

    Returns the module (modified in place).

    Examples:
        >>> net = nn.Sequential(nn.Linear(2, 2), nn.BatchNorm1d(2))
        >>> _ = freeze(net)
        >>> _ = nn.Sequential(net).train()  # a parent's train() does not unfreeze it
        >>> net.training, net[1].training, any(p.requires_grad for p in net.parameters())
        (False, False, False)
        >>> _ = unfreeze(net)
        >>> net.training, all(p.requires_grad for p in net.parameters())
        (True, True)
    """
    if not isinstance(module, nn.Module):
        raise TypeError(f"freeze expects an nn.Module, got {type(module).__name__}")
    for p in module.parameters():
        p.requires_grad_(False)
    for m in module.modules():
        m.train = _PinnedEval(m)
        setattr(m, _FLAG, True)
    nn.Module.train(module, False)
    return module


def unfreeze(module: nn.Module, *, train: bool = True) -> nn.Module:
    """Undoes :func:`freeze`: parameters get ``requires_grad=True``, ``train()`` works again.

    Keyword Args:
        train (bool): mode to put the module in afterwards. Defaults to True.
    """
    if not isinstance(module, nn.Module):
        raise TypeError(f"unfreeze expects an nn.Module, got {type(module).__name__}")
    for m in module.modules():
        if "train" in m.__dict__:
            del m.__dict__["train"]
        m.__dict__.pop(_FLAG, None)
    for p in module.parameters():
        p.requires_grad_(True)
    module.train(train)
    return module


def is_frozen(module: nn.Module) -> bool:
    """Whether :func:`freeze` was applied to ``module`` (and not undone)."""
    return bool(module.__dict__.get(_FLAG, False))
