"""Checkpoints that survive being killed: model, optimizer and RNG state, written atomically.

Examples:
    >>> import torch, tempfile, os
    >>> net = torch.nn.Linear(2, 2); opt = torch.optim.Adam(net.parameters())
    >>> d = tempfile.mkdtemp()
    >>> p = save_checkpoint(os.path.join(d, "ckpt.pt"), {"net": net}, {"opt": opt}, step=3)
    >>> state = load_checkpoint(p, {"net": net}, {"opt": opt})
    >>> state["step"]
    3
"""
from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

__all__ = ["save_checkpoint", "load_checkpoint", "latest_checkpoint", "get_rng_state", "set_rng_state"]


def get_rng_state() -> dict:
    """Python, NumPy and torch (CPU and CUDA) RNG states."""
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(
    path: str | os.PathLike,
    modules: Mapping[str, torch.nn.Module],
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    **extra: Any,
) -> Path:
    """Save modules, optimizers, RNG state and ``extra`` (epoch, step, metrics...) to ``path``.

    The file is written to ``path.tmp`` and renamed, so a kill never leaves a half-written checkpoint.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "modules": {k: m.state_dict() for k, m in modules.items()},
        "optimizers": {k: o.state_dict() for k, o in (optimizers or {}).items()},
        "rng": get_rng_state(),
        **extra,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | os.PathLike,
    modules: Mapping[str, torch.nn.Module] | None = None,
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    *,
    restore_rng: bool = True,
    map_location: str | torch.device = "cpu",
) -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` into ``modules`` / ``optimizers``.

    Returns the whole payload (``extra`` entries included).

    Raises:
        FileNotFoundError: no file at ``path``.
        KeyError: a module or optimizer name that the checkpoint does not hold.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location=map_location, weights_only=False)
    for name, mod in (modules or {}).items():
        if name not in payload["modules"]:
            raise KeyError(f"{path}: no module {name!r} in checkpoint (found: {sorted(payload['modules'])})")
        mod.load_state_dict(payload["modules"][name])
    for name, opt in (optimizers or {}).items():
        if name not in payload["optimizers"]:
            raise KeyError(f"{path}: no optimizer {name!r} in checkpoint (found: {sorted(payload['optimizers'])})")
        opt.load_state_dict(payload["optimizers"][name])
    if restore_rng:
        set_rng_state(payload["rng"])
    return payload


def latest_checkpoint(directory: str | os.PathLike, pattern: str = "ckpt_*.pt") -> Path | None:
    """The most recently numbered checkpoint in ``directory`` (``ckpt_0005.pt`` > ``ckpt_0004.pt``), or None."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    found = sorted(directory.glob(pattern), key=lambda p: (len(p.stem), p.stem))
    return found[-1] if found else None
