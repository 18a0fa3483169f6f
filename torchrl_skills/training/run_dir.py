"""Run directories: starting a run (threads, seed, lock, config.json), the rerun checks, and reading checkpoints back."""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Callable, Mapping

import torch

from torchrl_skills.training.configs import OptimConfig
from torchrl_skills.training.loop import checkpoint_path
from torchrl_skills.utils import distributed
from torchrl_skills.utils.checkpoint import apply_checkpoint, check_device, latest_checkpoint, read_checkpoint
from torchrl_skills.utils.config import check_numbers, config_to_dict, save_config
from torchrl_skills.utils.run import seed_everything

__all__ = ["start_run", "check_config_devices", "check_rerun_config", "RERUN_MAY_CHANGE", "resolve_checkpoint",
           "load_model_checkpoint", "model_config_from", "LEGACY_MODEL_DEFAULTS"]

log = logging.getLogger(__name__)


def resolve_checkpoint(path: str | os.PathLike, epoch: int = 0) -> Path:
    """A checkpoint file from a file path, or from a run/checkpoint directory (its ``ckpt_<epoch>.pt``, or the latest).

    Raises:
        FileNotFoundError: nothing matching.
    """
    path = Path(path)
    if path.is_file():
        return path
    for d in (path / "checkpoints", path):
        if d.is_dir():
            if epoch:
                p = checkpoint_path(d, epoch)
                if p.is_file():
                    return p
                raise FileNotFoundError(
                    f"no checkpoint of epoch {epoch} in {d} (found: {sorted(x.name for x in d.glob('ckpt_*.pt'))})"
                )
            last = latest_checkpoint(d)
            if last is not None:
                return last
    raise FileNotFoundError(f"no checkpoint at {path} (expected a .pt file or a directory with ckpt_*.pt)")


def start_run(cfg, *, optim: OptimConfig | None = None, run_dir: str | os.PathLike | None = None) -> Path:
    """The start of every recipe's ``main``: torch threads, seed, run directory with the resolved ``config.json``.

    Args:
        cfg: the recipe config (saved to ``<run_dir>/config.json``).

    Keyword Args:
        optim: its :class:`OptimConfig` (default ``cfg.optim``): ``num_threads`` (0 leaves torch's default) and ``seed``.
        run_dir: the run directory (default ``cfg.log.run_dir``).

    Returns:
        The run directory.
    """
    optim = optim if optim is not None else cfg.optim
    run_dir = Path(run_dir if run_dir is not None else cfg.log.run_dir)
    if run_dir.is_file():
        raise ValueError(f"run directory {run_dir} is a file; pass log.run_dir=<a directory>")
    fresh = bool(getattr(getattr(cfg, "log", None), "fresh", False))
    check_numbers(cfg)  # a NaN in any field (used by this model or not) is a mistake, not a setting
    check_config_devices(cfg)
    distributed.init_distributed(optim.device)  # under torchrun: join the process group; rank 0 writes below
    if distributed.is_main():  # one process per run directory (a second one is refused before it writes anything)
        from torchrl_skills.utils.lock import lock_run_dir

        lock_run_dir(run_dir)
    if fresh and (run_dir / "checkpoints").is_dir() and distributed.is_main():
        import shutil

        log.warning("log.fresh=true: deleting the checkpoints of %s and starting over", run_dir)
        shutil.rmtree(run_dir / "checkpoints")
    distributed.barrier()
    check_rerun_config(cfg, run_dir)
    if optim.num_threads:
        torch.set_num_threads(optim.num_threads)
    seed_everything(optim.seed)
    if distributed.is_main():
        save_config(cfg, run_dir / "config.json")
    distributed.barrier()
    return run_dir


def check_config_devices(cfg, prefix: str = "") -> None:
    """Refuse, in one line, a config whose ``device`` fields (at any depth) this machine cannot use.

    Raises:
        ValueError: e.g. ``optim.device='cuda'`` on a machine without CUDA.
    """
    import dataclasses

    if not dataclasses.is_dataclass(cfg):
        return
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if f.name == "device" and isinstance(value, str):
            check_device(value, prefix + f.name)
        elif dataclasses.is_dataclass(value):
            check_config_devices(value, f"{prefix}{f.name}.")


#: config fields a rerun may change without starting over: where and how it logs, threads, the run directory's
#: own path (a copied or moved run directory resumes), and (upwards only) the number of epochs, which extends the run
RERUN_MAY_CHANGE = ("log.backend", "log.project", "log.fresh", "log.run_dir", "optim.num_threads", "optim.epochs")


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_rerun_config(cfg, run_dir: str | os.PathLike) -> None:
    """Refuse to resume a run directory whose checkpoints were made with a different config.

    A rerun resumes from the latest checkpoint; with other settings it would silently return the old weights.
    Fields of :data:`RERUN_MAY_CHANGE` may differ (``optim.epochs`` only upwards).

    Raises:
        ValueError: the run has checkpoints and its ``config.json`` differs; the message lists every difference and
            says how to start over (``log.fresh=true``) or where else to run (``log.run_dir=...``).
    """
    run_dir = Path(run_dir)
    saved = run_dir / "config.json"
    ckpts = run_dir / "checkpoints"
    if not ckpts.is_dir() or not any(ckpts.glob("ckpt_*.pt")):
        return
    try:
        raw = json.loads(saved.read_text())
    except (OSError, json.JSONDecodeError) as err:
        what = "is missing" if not saved.exists() else f"cannot be read ({type(err).__name__})"
        raise ValueError(
            f"{run_dir} holds checkpoints but its config.json {what}, so a rerun cannot tell whether they were made "
            "with this config (it would resume the old weights under the new settings). Restore config.json, pass "
            "log.fresh=true to start over, or use another log.run_dir=...") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{saved} is not a config (a JSON object); restore it, pass log.fresh=true to start over, or "
                         "use another log.run_dir=...")
    old = _flatten(raw)
    new = _flatten(config_to_dict(cfg))
    diffs = []
    for key in sorted(set(old) & set(new)):  # a field added or removed since then is not a change of the run
        a, b = old[key], new[key]
        if a == b or key in RERUN_MAY_CHANGE and key != "optim.epochs":
            continue
        if key == "optim.epochs" and isinstance(a, int) and isinstance(b, int) and b >= a:
            continue
        diffs.append(f"{key}: {a!r} -> {b!r}")
    if diffs:
        raise ValueError(
            f"{run_dir} holds checkpoints of a run with another config ({saved}); a rerun would resume it with "
            f"the old weights. Differences: {'; '.join(diffs)}. Pass log.fresh=true to start over, or another "
            "log.run_dir=...")


#: model-config fields added after checkpoints were written, with the value that rebuilds those checkpoints' models
#: (a checkpoint from before input normalisation holds raw-input weights and no statistics; one from before the
#: PRISE EMA codebook has a gradient-trained codebook and no EMA buffers)
LEGACY_MODEL_DEFAULTS = {"normalize_inputs": False, "vq_ema_decay": 0.0, "vq_restart_dead": 0.0}


def model_config_from(cls, stored: Mapping):
    """The ``cls`` model config of a checkpoint's stored dict; fields it lacks that :data:`LEGACY_MODEL_DEFAULTS`
    names take their legacy values (not today's defaults), so an older checkpoint rebuilds the model it holds.

    Examples:
        >>> from torchrl_skills.modules.bc import BCModelConfig
        >>> model_config_from(BCModelConfig, {"lstm_hidden": 8}).normalize_inputs
        False
    """
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{**{k: v for k, v in LEGACY_MODEL_DEFAULTS.items() if k in names}, **stored})


def load_model_checkpoint(path: str | os.PathLike, kind: str, build_fn: Callable[[dict], torch.nn.Module], *,
                          epoch: int = 0, device: torch.device | str = "cpu", recipe: str | None = None):
    """Rebuild the model of a checkpoint written by :func:`fit_model`; returns ``(model, payload)``.

    Args:
        path: a checkpoint file, or a run / checkpoint directory (see :func:`resolve_checkpoint`).
        kind: the ``kind`` the checkpoint must hold.
        build_fn: ``build_fn(model_config_dict) -> model`` (e.g. ``lambda c: make_bc_model(BCModelConfig(**c))``).

    Keyword Args:
        epoch: which epoch's checkpoint in a directory (0 = the latest).
        device: where the model and tensors go.
        recipe: the recipe that writes such checkpoints, for the error message (default: ``kind``).

    Returns:
        The model with the checkpoint's weights (the RNG state is not restored) and the checkpoint payload with
        ``"path"`` added.

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        ValueError: the checkpoint is of another kind or holds no ``model_config``.
    """
    ckpt = resolve_checkpoint(path, epoch)
    payload = read_checkpoint(ckpt, map_location=device)
    if payload.get("kind") != kind or "model_config" not in payload:
        raise ValueError(f"{ckpt} is not a {recipe or kind} checkpoint (kind={payload.get('kind')!r})")
    model = build_fn(payload["model_config"]).to(device)
    apply_checkpoint(payload, ckpt, {"model": model}, restore_rng=False)  # the file is read once
    return model, payload | {"path": str(ckpt)}
