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

import errno
import hashlib
import logging
import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

__all__ = ["save_checkpoint", "load_checkpoint", "apply_checkpoint", "latest_checkpoint", "resume_checkpoint", "get_rng_state",
           "set_rng_state", "CorruptCheckpointError", "check_device", "digest_path", "file_digest", "verify_digest"]

log = logging.getLogger(__name__)


class CorruptCheckpointError(ValueError):
    """A checkpoint file that cannot be read (truncated, overwritten, not a torch file)."""


def check_device(device: str | torch.device, field: str = "device") -> torch.device:
    """``torch.device(device)``, refused with a one-line reason when this machine cannot use it.

    Raises:
        ValueError: an unknown device string, or a CUDA / MPS device on a machine without one.

    Examples:
        >>> check_device("cpu")
        device(type='cpu')
        >>> check_device("gpu")
        Traceback (most recent call last):
        ...
        ValueError: device='gpu' is not a torch device (expected cpu, cuda, cuda:N, mps)
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"{field}={device!r} is not a torch device (expected cpu, cuda, cuda:N, mps)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{field}={device!r} but this machine has no usable CUDA device "
                             f"(torch {torch.__version__}, cuda available: False); pass {field}=cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{field}={device!r} but this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"{field}={device!r} but MPS is not available here; pass {field}=cpu")
    return dev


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
    side = digest_path(path)
    side_tmp = side.with_name(side.name + ".tmp")
    try:
        torch.save(payload, tmp)
        side_tmp.write_text(f"{file_digest(tmp)}  {path.name}\n")
        # the digest lands first: a kill between the two renames leaves an old checkpoint beside a digest that
        # does not match it, which load refuses (and resume falls back from) instead of loading unverified
        os.replace(side_tmp, side)
        os.replace(tmp, path)
    except OSError as err:
        for leftover in (tmp, side_tmp):
            leftover.unlink(missing_ok=True)
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise OSError(err.errno, f"no space left to write the checkpoint {path} (the partial file was removed; "
                                     "free some space and rerun: the run resumes from its last complete checkpoint)") from None
        raise
    return path


def digest_path(path: str | os.PathLike) -> Path:
    """``<checkpoint>.sha256``: the digest written with each checkpoint."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def file_digest(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def verify_digest(path: str | os.PathLike) -> bool | None:
    """Checks a checkpoint against its ``.sha256`` (True), or returns None when it has none (written before
    digests existed).

    Raises:
        CorruptCheckpointError: the bytes do not match the digest written with them.
    """
    path = Path(path)
    side = digest_path(path)
    if not side.is_file():
        return None
    expected = side.read_text().split()[0] if side.read_text().strip() else ""
    actual = file_digest(path)
    if actual != expected:
        raise CorruptCheckpointError(f"{path}: corrupt checkpoint, its sha256 ({actual[:12]}...) is not the one "
                                     f"written with it ({expected[:12] or 'empty'}... in {side.name}): the file was "
                                     "changed or damaged after it was saved; delete it to resume from the previous "
                                     "one, or start over with log.fresh=true")
    return True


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
        CorruptCheckpointError: the file cannot be read.
        KeyError: a module or optimizer name that the checkpoint does not hold.
        ValueError: a module whose parameters do not fit the checkpoint's (another architecture).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return apply_checkpoint(read_checkpoint(path, map_location=map_location), path, modules, optimizers,
                            restore_rng=restore_rng)


def apply_checkpoint(
    payload: dict,
    path: str | os.PathLike,
    modules: Mapping[str, torch.nn.Module] | None = None,
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    *,
    restore_rng: bool = True,
) -> dict:
    """:func:`load_checkpoint` on a payload already read (:func:`read_checkpoint`) from ``path`` (named in the
    errors), so a caller that inspects the payload first does not read the file twice. Returns ``payload``."""
    for name, mod in (modules or {}).items():
        if name not in payload["modules"]:
            raise KeyError(f"{path}: no module {name!r} in checkpoint (found: {sorted(payload['modules'])})")
        try:
            mod.load_state_dict(payload["modules"][name])
        except RuntimeError as err:  # size mismatch / missing keys: the model was built from another config
            first = str(err).strip().splitlines()
            detail = "; ".join(line.strip() for line in first[1:4]) or first[0]
            raise ValueError(f"{path}: module {name!r} does not fit this checkpoint (the architecture changed since "
                             f"it was written?): {detail}. Use the config it was trained with, another run_dir, "
                             "or log.fresh=true to start over") from err
    for name, opt in (optimizers or {}).items():
        if name not in payload["optimizers"]:
            raise KeyError(f"{path}: no optimizer {name!r} in checkpoint (found: {sorted(payload['optimizers'])})")
        opt.load_state_dict(payload["optimizers"][name])
    if restore_rng:
        set_rng_state(payload["rng"])
    return payload


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu", *, mmap: bool = False) -> dict:
    """``torch.load`` of a checkpoint; a file that cannot be read raises :class:`CorruptCheckpointError`.

    ``mmap=True`` maps the tensors instead of reading them (``torch.load(mmap=True)``): for a look at the payload's
    other entries (``kind``, ``epoch``, ``model_config``) without reading every weight (0.02 s against 0.4-1.2 s for a
    735 MB paper-size checkpoint here)."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=False, mmap=mmap)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as err:
        raise CorruptCheckpointError(f"{path}: corrupt checkpoint, cannot be read ({type(err).__name__}: "
                                     f"{str(err).splitlines()[0] if str(err) else ''}); delete it to resume from "
                                     "the previous one, or start over with log.fresh=true") from err
    if not isinstance(payload, dict) or "modules" not in payload:
        raise CorruptCheckpointError(f"{path}: not a torchrl_skills checkpoint (no 'modules' entry)")
    if not mmap:  # torch does not check the zip CRCs: a flipped byte in a tensor loads silently, the digest does not
        verify_digest(path)
    return payload


def resume_checkpoint(
    directory: str | os.PathLike,
    modules: Mapping[str, torch.nn.Module],
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    pattern: str = "ckpt_*.pt",
) -> tuple[Path | None, dict | None]:
    """Load the newest readable checkpoint of ``directory``: a corrupt one is skipped with a warning.

    Returns:
        ``(path, payload)``, or ``(None, None)`` when there is none (or none readable).
    """
    bad = []
    for path in reversed(_numbered(directory, pattern)):
        try:
            payload = load_checkpoint(path, modules, optimizers)
        except CorruptCheckpointError as err:
            bad.append(path)
            log.warning("%s", err)
            continue
        if bad:
            log.warning("falling back to %s: the newest checkpoint %s is damaged (%d skipped)", path, bad[0], len(bad))
        return path, payload
    if bad:
        log.warning("no readable checkpoint in %s (%d damaged): starting from scratch", directory, len(bad))
    return None, None


def latest_checkpoint(directory: str | os.PathLike, pattern: str = "ckpt_*.pt") -> Path | None:
    """The most recently numbered checkpoint in ``directory`` (``ckpt_0005.pt`` > ``ckpt_0004.pt``), or None."""
    found = _numbered(directory, pattern)
    return found[-1] if found else None


def _numbered(directory: str | os.PathLike, pattern: str) -> list[Path]:
    """The checkpoints of ``directory`` matching ``pattern``, oldest first (``ckpt_0004.pt`` < ``ckpt_0005.pt``)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(directory.glob(pattern), key=lambda p: (len(p.stem), p.stem))
