"""Run plumbing shared by every recipe: seeding, loggers, progress bars.

Logging goes to wandb, offline unless the user set ``WANDB_MODE`` / logged in; local runs never
need an account. ``backend="csv"`` uses torchrl's CSVLogger and ``"none"`` disables logging.
"""
from __future__ import annotations

import logging
import os
import random
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import torch

__all__ = ["seed_everything", "make_logger", "progress", "NullLogger"]

log = logging.getLogger(__name__)
_WANDB_TOLD = False  # the offline message goes to the terminal once per process


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class NullLogger:
    """A logger that drops everything (``backend="none"``)."""

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:  # noqa: D102
        pass

    def log_hparams(self, cfg: Any) -> None:  # noqa: D102
        pass


def make_logger(backend: str, run_dir: str | os.PathLike, exp_name: str, project: str = "torchrl_skills", config: dict | None = None):
    """A torchrl logger: ``"wandb"`` (offline by default), ``"csv"`` or ``"none"``; a NullLogger on ranks > 0.

    Raises:
        ValueError: an unknown backend.
    """
    from torchrl_skills.utils.distributed import is_main

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if backend == "none" or (backend in ("csv", "wandb") and not is_main()):  # under torchrun only rank 0 logs
        return NullLogger()
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(run_dir / "logs"), video_format="pt")
    if backend == "wandb":
        from torchrl.record.loggers import WandbLogger

        import wandb

        offline = os.environ.get("WANDB_MODE", "offline") != "online"
        os.environ.setdefault("WANDB_SILENT", "true")
        if wandb.run is not None:  # wandb.init would hand back the run still open in this process (a pipeline's last job)
            wandb.finish()
        logger = WandbLogger(exp_name=exp_name, offline=offline, save_dir=str(run_dir), project=project, config=config)
        if offline:  # say where the files went and how to upload them
            where = getattr(getattr(getattr(logger, "experiment", None), "dir", None), "__str__", lambda: None)()
            global _WANDB_TOLD
            log.log(logging.DEBUG if _WANDB_TOLD else logging.INFO,  # said once per process, then in the log file
                    "wandb is offline: its run files are under %s; upload them with `wandb sync %s/wandb/offline-run-*`"
                    " (or set WANDB_MODE=online; log.backend=csv|none to skip wandb)", where or run_dir, run_dir)
            _WANDB_TOLD = True
        return logger
    raise ValueError(f"unknown logger backend {backend!r}; expected one of 'wandb', 'csv', 'none'")


def progress(iterable: Iterable | None = None, total: int | None = None, desc: str = "", disable: bool | None = None, **kw):
    """A tqdm progress bar (rate, ETA, postfix for the loss); quiet when not on a terminal unless forced."""
    from tqdm.auto import tqdm

    if disable is None:
        from torchrl_skills.utils.distributed import is_main

        # None: tqdm's own rule, no bar when stderr is not a terminal (a log file gets no bar frames)
        disable = True if os.environ.get("TORCHRL_SKILLS_NO_PROGRESS", "0") == "1" or not is_main() else None
    return tqdm(iterable, total=total, desc=desc, disable=disable, dynamic_ncols=True, **kw)
