"""The offline training loop shared by the skill and BC recipes: epochs, progress bar, checkpoints, resume, eval hook.

:func:`fit` trains a :class:`~torchrl.objectives.LossModule` (its ``loss_*`` entries are summed for backward, the
other scalar entries are averaged as metrics) over ``batches(epoch)`` for ``epochs`` epochs. Every
``checkpoint_every`` epochs (and after the last one) it writes ``<ckpt_dir>/ckpt_<epoch>.pt`` holding the modules,
the optimizer, the RNG state and the per-epoch history; all of them are kept, because Paper A finetunes from the
checkpoints of several pretraining amounts. Called again with the same directory it resumes from the latest
checkpoint, so a killed run loses at most ``checkpoint_every`` epochs. ``batches`` receives the epoch so its
shuffling can be seeded per epoch: resumed and uninterrupted runs then see the same batches.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> class L(torch.nn.Module):
    ...     def __init__(self):
    ...         super().__init__(); self.w = torch.nn.Parameter(torch.zeros(()))
    ...     def forward(self, td):
    ...         return TensorDict({"loss_sq": (self.w - td["x"]).pow(2).mean()}, [])
    >>> loss = L(); opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    >>> data = [TensorDict({"x": torch.ones(4)}, [4])] * 3
    >>> out = fit(loss, opt, lambda epoch: data, epochs=2, ckpt_dir=tempfile.mkdtemp(), modules={"loss": loss})
    >>> len(out["history"]), out["epoch"], out["resumed_from"]
    (2, 2, 0)
"""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch
from tensordict import TensorDictBase

from torchrl_skills.utils.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from torchrl_skills.utils.run import NullLogger, progress

__all__ = ["fit", "checkpoint_path", "sum_losses", "log_metrics"]

log = logging.getLogger(__name__)


def checkpoint_path(ckpt_dir: str | os.PathLike, epoch: int) -> Path:
    """``<ckpt_dir>/ckpt_<epoch:04d>.pt``."""
    return Path(ckpt_dir) / f"ckpt_{epoch:04d}.pt"


def sum_losses(out: TensorDictBase | Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Sum of the ``loss_*`` entries of a loss output.

    Raises:
        KeyError: the output has no ``loss_*`` entry.
    """
    names = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
    if not names:
        raise KeyError(f"the loss output has no 'loss_*' entry to optimise (found: {list(out.keys())})")
    return sum(out[k] for k in names)


def log_metrics(logger, metrics: Mapping[str, Any], step: int, prefix: str = "") -> None:
    """Log every finite scalar of ``metrics`` as ``prefix + name``."""
    for name, value in metrics.items():
        if isinstance(value, torch.Tensor):
            if value.numel() != 1:
                continue
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            continue
        logger.log_scalar(prefix + name, float(value), step=step)


def fit(
    loss_module: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batches: Callable[[int], Iterable[TensorDictBase]],
    *,
    epochs: int,
    ckpt_dir: str | os.PathLike,
    modules: Mapping[str, torch.nn.Module],
    checkpoint_every: int = 1,
    logger=None,
    grad_clip: float | None = None,
    on_epoch_end: Callable[[int, dict], Mapping[str, Any] | None] | None = None,
    resume: bool = True,
    desc: str = "train",
    log_prefix: str = "train/",
    device: torch.device | str | None = None,
    extra_state: Mapping[str, Any] | None = None,
) -> dict:
    """Train for ``epochs`` epochs with checkpoints and resume; returns ``{"history", "epoch", "resumed_from", "ckpt"}``.

    Args:
        loss_module: returns a TensorDict with ``loss_*`` entries (summed for backward) and scalar metrics.
        optimizer: over the parameters to train.
        batches: ``batches(epoch)`` yields the epoch's batches (epochs count from 1).

    Keyword Args:
        epochs: total epochs (a resumed run trains only the missing ones).
        ckpt_dir: where ``ckpt_<epoch>.pt`` files go / are resumed from.
        modules: what each checkpoint saves, by name (e.g. ``{"model": model}``).
        checkpoint_every: save every N epochs (the last epoch is always saved).
        logger: a torchrl logger (``log_scalar``); None drops the metrics.
        grad_clip: max gradient norm (None: no clipping).
        on_epoch_end: ``hook(epoch, train_metrics) -> eval metrics`` (e.g. rollouts); merged into the history
            before the checkpoint is written.
        resume: start from the latest checkpoint in ``ckpt_dir`` when there is one.
        desc: progress-bar label.
        log_prefix: prefix of the logged training metrics.
        device: moves each batch there (None: leave it).
        extra_state: saved in every checkpoint (e.g. the resolved config).

    Raises:
        ValueError: ``epochs`` < 0 or ``checkpoint_every`` < 1.
    """
    if epochs < 0:
        raise ValueError(f"fit: epochs must be >= 0, got {epochs}")
    if checkpoint_every < 1:
        raise ValueError(f"fit: checkpoint_every must be >= 1, got {checkpoint_every}")
    logger = logger if logger is not None else NullLogger()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    history: list[dict] = []
    start = 0
    last = latest_checkpoint(ckpt_dir) if resume else None
    if last is not None:
        state = load_checkpoint(last, modules, {"optimizer": optimizer})
        start = int(state["epoch"])
        history = list(state.get("history", []))
        log.info("%s: resumed from %s (epoch %d of %d)", desc, last, start, epochs)
    resumed_from = start
    ckpt = last
    step = sum(int(h.get("num_batches", 0)) for h in history)
    for epoch in range(start + 1, epochs + 1):
        loss_module.train()
        sums: dict[str, float] = {}
        count = 0
        bar = progress(batches(epoch), desc=f"{desc} {epoch}/{epochs}", leave=False)
        for batch in bar:
            if device is not None:
                batch = batch.to(device)
            out = loss_module(batch)
            loss = sum_losses(out)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optimizer.step()
            count += 1
            step += 1
            sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
            for name, value in out.items():
                if isinstance(name, str) and isinstance(value, torch.Tensor) and value.numel() == 1:
                    sums[name] = sums.get(name, 0.0) + float(value.detach())
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if count == 0:
            raise ValueError(f"fit: batches({epoch}) yielded no batch; is the dataset empty?")
        metrics: dict[str, Any] = {k: v / count for k, v in sums.items()}
        metrics["epoch"] = epoch
        metrics["num_batches"] = count
        log_metrics(logger, {k: v for k, v in metrics.items() if k != "epoch"}, step=epoch, prefix=log_prefix)
        if on_epoch_end is not None:
            loss_module.eval()
            extra = on_epoch_end(epoch, dict(metrics)) or {}
            log_metrics(logger, extra, step=epoch, prefix="eval/")
            metrics.update(extra)
        history.append(metrics)
        log.info("%s epoch %d/%d: %s", desc, epoch, epochs, {k: round(v, 4) if isinstance(v, float) else v for k, v in metrics.items()})
        if epoch % checkpoint_every == 0 or epoch == epochs:
            ckpt = save_checkpoint(
                checkpoint_path(ckpt_dir, epoch), modules, {"optimizer": optimizer}, epoch=epoch, history=history,
                **dict(extra_state or {}),
            )
    return {"history": history, "epoch": max(start, epochs), "resumed_from": resumed_from, "ckpt": ckpt}
