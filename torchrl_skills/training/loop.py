"""The offline training loop shared by every job: epochs, progress bar, checkpoints, resume, evaluation hook.

:func:`fit` trains a :class:`~torchrl.objectives.LossModule` (its ``loss_*`` entries are summed for backward, the
other scalar entries are averaged as metrics) over ``batches(epoch)`` for ``epochs`` epochs. Every
``checkpoint_every`` epochs (and after the last one) it writes ``<ckpt_dir>/ckpt_<epoch>.pt`` holding the modules,
the optimizer, the RNG state and the per-epoch history; all of them are kept, because Paper A finetunes from the
checkpoints of several pretraining amounts. Called again with the same directory it resumes from the latest
checkpoint, so a killed run loses at most ``checkpoint_every`` epochs. ``batches`` receives the epoch so its
shuffling can be seeded per epoch: resumed and uninterrupted runs then see the same batches.

Under torchrun (:mod:`torchrl_skills.utils.distributed`) the same call trains in every process: the loss runs in
``DistributedDataParallel``, ``batches(epoch)`` yields each rank's own shard (:func:`fit_model` shards its
EpisodeLoader), the epoch metrics are averaged over the ranks, ``on_epoch_end`` runs on rank 0 and its metrics are
shared, and only rank 0 writes checkpoints (holding every rank's RNG state) and logs.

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

import contextlib
import contextvars
import dataclasses
import logging
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch
from tensordict import TensorDictBase

from torchrl_skills.training.configs import OptimConfig
from torchrl_skills.utils import distributed
from torchrl_skills.utils.checkpoint import check_device, resume_checkpoint, save_checkpoint, set_rng_state
from torchrl_skills.utils.run import NullLogger, progress

__all__ = ["fit", "fit_model", "checkpoint_path", "sum_losses", "log_metrics", "epoch_lines", "validation_metrics",
           "epoch_batches"]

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


def _add_metrics(sums: dict[str, float], loss: torch.Tensor, out) -> None:
    """Add a batch's summed loss and the scalar entries of its loss output to ``sums`` (an epoch's running sums)."""
    sums["loss"] = sums.get("loss", 0.0) + float(loss.detach())
    for name, value in out.items():
        if isinstance(name, str) and isinstance(value, torch.Tensor) and value.numel() == 1:
            sums[name] = sums.get(name, 0.0) + float(value.detach())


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


_EPOCH_LINES = contextvars.ContextVar("torchrl_skills_epoch_lines", default=True)


@contextlib.contextmanager
def epoch_lines(enabled: bool):
    """Within the block, :func:`fit` logs its epoch metrics at INFO (``True``, the default) or only at DEBUG, i.e.
    only to the run's log file (``False``: a pipeline's finetuning cells, which print one line per cell)."""
    token = _EPOCH_LINES.set(bool(enabled))
    try:
        yield
    finally:
        _EPOCH_LINES.reset(token)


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
    log_every: int | None = None,
    bf16: bool = False,
    compile: bool = False,
    val_batches: Iterable[TensorDictBase] | None = None,
    early_stop_patience: int = 0,
    early_stop_min_delta: float = 0.0,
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
        on_epoch_end: ``hook(epoch, train_metrics) -> eval metrics`` (e.g. rollouts); merged into the history.
            The epoch's checkpoint is written *before* the hook runs, so a crash in the evaluation never loses the
            epoch just trained; when the hook returns metrics the checkpoint is rewritten with them.
        resume: start from the latest checkpoint in ``ckpt_dir`` when there is one.
        desc: progress-bar label.
        log_prefix: prefix of the logged training metrics.
        device: moves each batch there (None: leave it); from pinned memory, without blocking, when CUDA. Under
            torchrun ``cuda`` means this rank's GPU.
        extra_state: saved in every checkpoint (e.g. the resolved config).
        log_every: the epoch metrics go to the log at INFO every N epochs, at the last epoch and after every
            evaluation, at DEBUG otherwise (default: a tenth of ``epochs``).
        bf16: run the loss's forward under bf16 autocast (backward and the optimizer stay float32).
        compile: run the loss's forward through ``torch.compile``.
        val_batches: validation batches (re-iterated every epoch, e.g. an unshuffled EpisodeLoader): after each
            epoch :func:`validation_metrics` computes the loss on them, logged as ``val/*`` and kept in the history
            as ``val_<name>`` (``val_loss``, ...). The training RNG stream is untouched.
        early_stop_patience: with ``val_batches``, stop after this many epochs without a validation loss below the
            best so far by more than ``early_stop_min_delta`` (0 = train every epoch). The stopping epoch is saved and
            evaluated as the last one (``on_epoch_end`` sees ``metrics["last_epoch"] = True``), the checkpoint
            records ``early_stopped``, and a rerun returns it instead of training on.
        early_stop_min_delta: the improvement of the validation loss that counts (absolute).

    Raises:
        ValueError: ``epochs`` < 0 or ``checkpoint_every`` < 1.
    """
    if epochs < 0:
        raise ValueError(f"fit: epochs must be >= 0, got {epochs}")
    if checkpoint_every < 1:
        raise ValueError(f"fit: checkpoint_every must be >= 1, got {checkpoint_every}")
    if device is not None:
        check_device(device)  # a CUDA device on a machine without one: a one-line ValueError that names it
    world = distributed.init_distributed(device)  # 1 (nothing to do) outside torchrun
    device = distributed.device_for_rank(device)
    main = distributed.is_main()
    logger = logger if logger is not None and main else NullLogger()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    history: list[dict] = []
    start = 0
    last, state = resume_checkpoint(ckpt_dir, modules, {"optimizer": optimizer}) if resume else (None, None)
    if last is not None:
        start = int(state["epoch"])
        history = list(state.get("history", []))
        log.info("%s: resumed from %s (epoch %d of %d)", desc, last, start, epochs)
        if state.get("early_stopped"):
            log.info("%s: %s ended the run early (validation loss levelled off); nothing to train", desc, last)
            return {"history": history, "epoch": start, "resumed_from": start, "ckpt": last, "early_stopped": True}
    if early_stop_patience < 0 or not math.isfinite(early_stop_min_delta) or early_stop_min_delta < 0:
        raise ValueError(f"fit: early_stop_patience must be >= 0 and early_stop_min_delta finite and >= 0, got "
                         f"{early_stop_patience}, {early_stop_min_delta}")
    stopping = early_stop_patience > 0 and val_batches is not None
    best_val, since_best = math.inf, 0
    for h in history:  # a resumed run counts from where the killed one was
        if "val_loss" in h:
            if h["val_loss"] < best_val - early_stop_min_delta:
                best_val, since_best = h["val_loss"], 0
            else:
                since_best += 1
    rng_ranks = (state or {}).get("rng_ranks")
    if world > 1 and rng_ranks is not None and len(rng_ranks) == world:
        set_rng_state(rng_ranks[distributed.rank()])  # each rank's stream continues where the killed run left it
    elif world > 1:
        if last is not None:
            log.warning("%s: %s was written by %s process(es), not %d; the ranks' random streams start afresh",
                        desc, last, len(rng_ranks) if rng_ranks else 1, world)
        distributed.seed_rank_streams()
    forward = distributed.wrap_ddp(loss_module, device)
    if compile:
        forward = torch.compile(forward)
    autocast_type = device.type if device is not None else "cpu"
    resumed_from = start
    ckpt = last
    step = sum(int(h.get("num_batches", 0)) for h in history)
    for epoch in range(start + 1, epochs + 1):
        loss_module.train()
        sums: dict[str, float] = {}
        count = 0
        bar = progress(batches(epoch), desc=f"{desc} {epoch}/{epochs}", leave=False)
        for batch in bar:
            if device is not None and device.type == "cuda":  # uint8 pixels cross as uint8; encoders make floats
                batch = batch.pin_memory().to(device, non_blocking=True)
            elif device is not None:
                batch = batch.to(device)
            with torch.autocast(autocast_type, dtype=torch.bfloat16, enabled=bf16):
                out = forward(batch)
            loss = sum_losses(out)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(params, grad_clip)
            optimizer.step()
            count += 1
            step += 1
            _add_metrics(sums, loss, out)
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if count == 0:
            raise ValueError(f"fit: batches({epoch}) yielded no batch; is the dataset empty?")
        metrics: dict[str, Any] = distributed.all_reduce_mean({k: v / count for k, v in sums.items()})
        metrics["epoch"] = epoch
        metrics["num_batches"] = count
        log_metrics(logger, {k: v for k, v in metrics.items() if k != "epoch"}, step=epoch, prefix=log_prefix)
        if val_batches is not None:  # every rank computes the same figure (the whole set, a fixed seed)
            val = validation_metrics(loss_module, val_batches, seed=epoch, device=device)
            log_metrics(logger, val, step=epoch, prefix="val/")
            metrics.update({f"val_{k}": v for k, v in val.items()})
        history.append(metrics)
        stop = False
        if stopping:
            if metrics["val_loss"] < best_val - early_stop_min_delta:
                best_val, since_best = metrics["val_loss"], 0
            else:
                since_best += 1
            stop = since_best >= early_stop_patience and epoch < epochs
            if stop:
                log.info("%s: validation loss has not improved for %d epochs (best %.4f): stopping at epoch %d of %d",
                         desc, since_best, best_val, epoch, epochs)
        saving = epoch % checkpoint_every == 0 or epoch == epochs or stop

        def save():
            rngs = distributed.gather_rng_states()  # every rank's (a collective); None in one process
            path = checkpoint_path(ckpt_dir, epoch)
            if main:
                save_checkpoint(path, modules, {"optimizer": optimizer}, epoch=epoch, history=history,
                                **({"rng_ranks": rngs} if rngs is not None else {}),
                                **({"early_stopped": True} if stop else {}), **dict(extra_state or {}))
            return path

        if saving:  # before the evaluation: a crash there must not lose the epoch just trained
            ckpt = save()
        extra = {}
        if on_epoch_end is not None:
            loss_module.eval()
            if main:  # evaluations, figures, files: rank 0's; the others wait for its metrics
                extra = on_epoch_end(epoch, dict(metrics, last_epoch=epoch == epochs or stop)) or {}
            extra = distributed.broadcast_object(extra)
            log_metrics(logger, extra, step=epoch, prefix="eval/")
            metrics.update(extra)
            if saving and extra:
                ckpt = save()
        every = log_every or max(1, math.ceil(epochs / 10))
        shown = _EPOCH_LINES.get() and (epoch % every == 0 or epoch == epochs or extra)
        level = logging.INFO if shown else logging.DEBUG
        log.log(level, "%s epoch %d/%d: %s", desc, epoch, epochs,
                {k: round(v, 4) if isinstance(v, float) else v for k, v in metrics.items()})
        if stop:
            return {"history": history, "epoch": epoch, "resumed_from": resumed_from, "ckpt": ckpt,
                    "early_stopped": True}
    return {"history": history, "epoch": max(start, epochs), "resumed_from": resumed_from, "ckpt": ckpt}


def validation_metrics(loss_module: torch.nn.Module, batches: Iterable[TensorDictBase], *, seed: int,
                       device: torch.device | None = None) -> dict:
    """Mean of the loss and of its scalar metrics over ``batches``, without gradients, in eval mode, under a fixed
    seed (a stochastic loss gives the same validation figure for the same weights), with the caller's RNG state
    restored afterwards so that training draws the same numbers with or without validation."""
    sums: dict[str, float] = {}
    count = 0
    was_training = loss_module.training
    loss_module.eval()
    devices = [device] if device is not None and device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices), torch.no_grad():
        torch.manual_seed(seed)
        for batch in batches:
            if device is not None:
                batch = batch.to(device)
            out = loss_module(batch)
            count += 1
            _add_metrics(sums, sum_losses(out), out)
    loss_module.train(was_training)
    if count == 0:
        raise ValueError("validation_metrics: the validation batches are empty")
    return {k: v / count for k, v in sums.items()}


def epoch_batches(loader) -> Callable[[int], Iterable[TensorDictBase]]:
    """``batches(epoch)`` for :func:`fit` from an EpisodeLoader: epoch e uses the shuffle seeded with seed + e."""

    def batches(epoch: int):
        loader.set_epoch(epoch)
        return loader

    return batches


def fit_model(loss_module: torch.nn.Module, model: torch.nn.Module, loader, optim: OptimConfig,
              run_dir: str | os.PathLike, *, kind: str, model_config, logger=None,
              on_epoch_end: Callable[[int, dict], Mapping[str, Any] | None] | None = None, desc: str = "train",
              val_loader=None) -> dict:
    """:func:`fit` a recipe's ``model`` with Adam over ``loss_module``'s parameters, as ``optim`` says.

    Checkpoints go to ``<run_dir>/checkpoints`` and carry ``model_config`` (a dataclass, stored as a dict) and
    ``kind``, which :func:`load_model_checkpoint` reads back to rebuild the model.

    Args:
        loss_module: the loss (its parameters are optimised).
        model: saved as ``"model"`` in each checkpoint.
        loader: an EpisodeLoader (epoch e uses the shuffle seeded with seed + e, see :func:`epoch_batches`); under
            torchrun it yields this rank's shard of each global batch of ``loader.batch_size`` episodes.
        optim: epochs, lr, weight decay, gradient clipping, checkpoint period, device, bf16, compile.
        run_dir: the run directory.

    Keyword Args:
        kind: what the checkpoint holds (e.g. ``"skills"``, ``"bc"``).
        model_config: the dataclass the model was built from.
        logger, on_epoch_end, desc: as in :func:`fit`.
        val_loader: validation batches (:func:`validation_loader`), :func:`fit`'s ``val_batches``.

    Returns:
        What :func:`fit` returns.
    """
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=optim.lr, weight_decay=optim.weight_decay)
    if distributed.init_distributed(optim.device) > 1 and hasattr(loader, "set_shard"):
        loader.set_shard(distributed.rank(), distributed.world_size())
    return fit(
        loss_module, optimizer, epoch_batches(loader), epochs=optim.epochs, ckpt_dir=Path(run_dir) / "checkpoints",
        modules={"model": model}, checkpoint_every=optim.checkpoint_every, logger=logger,
        grad_clip=optim.grad_clip or None, on_epoch_end=on_epoch_end, desc=desc, device=optim.device,
        extra_state={"model_config": dataclasses.asdict(model_config), "kind": kind}, bf16=optim.bf16,
        compile=optim.compile, val_batches=val_loader, early_stop_patience=optim.early_stop_patience,
        early_stop_min_delta=optim.early_stop_min_delta,
    )
