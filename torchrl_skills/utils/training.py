"""The offline training loop shared by the skill and BC recipes: epochs, progress bar, checkpoints, resume, eval hook.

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
import json
import logging
import math
import os
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterable, Mapping

import torch
from tensordict import TensorDictBase

from torchrl_skills import keys
from torchrl_skills.utils import distributed
from torchrl_skills.utils.checkpoint import (check_device, latest_checkpoint, apply_checkpoint, read_checkpoint,
                                            resume_checkpoint, save_checkpoint, set_rng_state)
from torchrl_skills.utils.config import check_numbers, config_to_dict, save_config
from torchrl_skills.utils.run import NullLogger, progress, seed_everything

__all__ = [
    "fit", "checkpoint_path", "sum_losses", "log_metrics",
    "DataConfig", "OptimConfig", "LogConfig", "EvalConfig", "open_demos", "open_validation_demos",
    "validation_loader", "validation_metrics", "epoch_batches",
    "recurrent_env_transforms", "make_eval_env", "PadObservation", "evaluation_hook", "results_from_history", "epoch_lines",
    "resolve_checkpoint", "start_run", "fit_model", "load_model_checkpoint",
    "model_config_from", "ActingConfig", "demo_step_cap", "acting_tasks", "closed_loop_success", "acting_report", "format_acting",
]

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


# ====================================================================== recipe building blocks
# Shared by the pretrain-skills, finetune-skills, train-bc and skills-pipeline recipes (Paper A).

import dataclasses  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402


@dataclass
class DataConfig:
    """Which demos to train on."""

    root: str = "runs/skills/demos"
    """Demo dataset directory (written by collect-demos / DemoWriter)."""
    tasks: list[str] = field(default_factory=list)
    """Task names of the dataset's task table to use (empty = all tasks)."""
    num_demos: int = 0
    """Use the first N demos of each task (0 = all)."""
    val_demos: int = 0
    """Hold out the next N demos of each task (after the first num_demos) as a validation set: its loss is
    computed after every epoch and logged as val/* (Paper A's LIBERO split: num_demos=45 val_demos=5; 0 = none)."""
    batch_size: int = 3
    """Whole episodes per batch (paper: 3 in pretraining, 2 in finetuning)."""

    def __post_init__(self):
        if self.num_demos < 0:
            raise ValueError(f"data.num_demos must be >= 0 (0 = all), got {self.num_demos}")
        if self.val_demos < 0:
            raise ValueError(f"data.val_demos must be >= 0 (0 = no validation), got {self.val_demos}")
        if self.val_demos and not self.num_demos:
            raise ValueError(f"data.val_demos={self.val_demos} needs data.num_demos > 0: the validation demos are "
                             "the ones after the first num_demos of each task (e.g. num_demos=45 val_demos=5)")
        if self.batch_size < 1:
            raise ValueError(f"data.batch_size must be >= 1, got {self.batch_size}")
        self.tasks = list(self.tasks)


@dataclass
class OptimConfig:
    """Optimisation, checkpoints and seed."""

    epochs: int = 20
    """Passes over the demos (paper: 20 pretraining, 20 finetuning)."""
    lr: float = 3e-4
    """Adam learning rate (paper: 3e-4)."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    grad_clip: float = 0.0
    """Max gradient norm (0 = no clipping)."""
    checkpoint_every: int = 5
    """Save a checkpoint every N epochs (paper: 5); the last epoch is always saved."""
    seed: int = 95
    """Seed of the model init and the data order (paper: 95, 96, 97)."""
    device: str = "cpu"
    """Torch device ("cpu", "cuda"; under torchrun "cuda" is each rank's own GPU)."""
    num_threads: int = 0
    """torch CPU threads (0 = torch's default). 1 is ~8x faster than 2 on a 2-core CPU shared with other jobs."""
    bf16: bool = False
    """Run the loss's forward under bf16 autocast (backward and the optimizer stay float32)."""
    compile: bool = False
    """Run the loss's forward through torch.compile (the first batches are slow while it compiles)."""
    early_stop_patience: int = 0
    """With validation demos (data.val_demos): stop after this many epochs without a lower validation loss; the
    stopping epoch is evaluated as the last (0 = run every epoch)."""
    early_stop_min_delta: float = 0.0
    """The validation-loss improvement that counts for early_stop_patience (absolute)."""

    def __post_init__(self):
        if self.num_threads < 0:
            raise ValueError(f"optim.num_threads must be >= 0 (0 = default), got {self.num_threads}")
        if self.epochs < 0:
            raise ValueError(f"optim.epochs must be >= 0, got {self.epochs}")
        if not self.lr > 0 or not math.isfinite(self.lr):
            raise ValueError(f"optim.lr must be a finite number > 0, got {self.lr}")
        for name in ("weight_decay", "grad_clip", "early_stop_min_delta"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                raise ValueError(f"optim.{name} must be a finite number >= 0, got {getattr(self, name)}")
        if self.early_stop_patience < 0:
            raise ValueError(f"optim.early_stop_patience must be >= 0 (0 = off), got {self.early_stop_patience}")
        if self.checkpoint_every < 1:
            raise ValueError(f"optim.checkpoint_every must be >= 1, got {self.checkpoint_every}")


@dataclass
class LogConfig:
    """Where the run writes and how it logs."""

    run_dir: str = "runs/skills/run"
    """Run directory: config.json, checkpoints/, results.csv, figures."""
    backend: str = "wandb"
    """Logger: "wandb" (offline unless WANDB_MODE=online), "csv" or "none"."""
    project: str = "torchrl_skills"
    """wandb project."""
    fresh: bool = False
    """Start this run over: delete run_dir's checkpoints first (needed to rerun a run directory with a changed config)."""

    def __post_init__(self):
        if self.backend not in ("wandb", "csv", "none"):
            raise ValueError(f"log.backend must be 'wandb', 'csv' or 'none', got {self.backend!r}")


@dataclass
class EvalConfig:
    """Closed-loop evaluation of a finetuned policy in the real env."""

    task: str = "robosuite/Lift"
    """Registry name of the env to evaluate in (torchrl_skills.envs.registry)."""
    dataset_task: str = ""
    """The task's name in the dataset's task table, for its task_id (empty = same as `task`)."""
    num_rollouts: int = 20
    """R rollouts per evaluation (paper: 20)."""
    every: int = 1
    """Evaluate after every N finetuning epochs (paper: 1); the last epoch is always evaluated; 0 = never."""
    max_steps: int = 600
    """Step limit per rollout (paper: 600)."""
    cameras: list[str] = field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    """Cameras the env renders (must match what the model reads; empty = state only)."""
    image_size: int = 84
    """Rendered image size (must match the demos)."""
    object_state_dim: int = 0
    """Zero-pad the env's object_state to this size, as the demos were (0 = leave it)."""
    seed: int = 1000
    """Env seed of the evaluation episodes (the same initial states at every epoch)."""
    deterministic: bool = True
    """Act with the mode of each distribution (argmax k, mean z, GMM mode) instead of sampling."""
    workers: int = 1
    """Processes that run the rollouts (1 = this process); rollout i starts from a seed of (seed, i), so any
    number of workers gives the same episodes (torchrl_skills.evaluation.distributed)."""
    backend: str = "process"
    """Where workers > 1 run: 'process' (local processes) or 'ray' (a local Ray instance, or ray_address)."""
    ray_address: str = ""
    """The Ray cluster to join with backend=ray ('' = start a local one)."""
    seeding: str = "hashed"
    """Rollout i's seed: 'hashed' (a hash of (seed, i)) or 'offset' (seed + i: LIBERO's init state i mod 50)."""
    step_margin: float = 0.0
    """Where a job knows the task's demos (skills-pipeline): cap max_steps at this x the task's longest demo
    (a failing policy runs to the cap, so it bounds what failures cost); 0 = no cap."""

    def __post_init__(self):
        from torchrl_skills.evaluation.distributed import SEEDINGS

        if not (self.step_margin == 0 or self.step_margin >= 1) or not math.isfinite(self.step_margin):
            raise ValueError(f"eval.step_margin must be 0 (no cap) or >= 1, got {self.step_margin}")

        if self.seeding not in SEEDINGS:
            raise ValueError(f"eval.seeding must be one of {SEEDINGS}, got {self.seeding!r}")
        if self.num_rollouts < 1:
            raise ValueError(f"eval.num_rollouts must be >= 1, got {self.num_rollouts}")
        if self.workers < 1 or self.backend not in ("process", "ray"):
            raise ValueError(f"eval.workers must be >= 1 and eval.backend 'process' or 'ray', got {self.workers}, "
                             f"{self.backend!r}")
        if self.every < 0 or self.max_steps < 1:
            raise ValueError(f"eval.every must be >= 0 and eval.max_steps >= 1, got {self.every}, {self.max_steps}")
        self.cameras = list(self.cameras)


@dataclass
class ActingConfig:
    """Closed-loop competence in distribution: rollouts of a pretrained policy on its own pretraining tasks.

    The mechanism checks score q and z; they were all healthy on a skill model that succeeded 0/10 on its own
    pretraining task where BC succeeded 7/10. So a pretraining run also acts on the tasks it was trained on."""

    tasks: list[str] = field(default_factory=list)
    """Pretraining tasks (registry names) to roll out after pretraining; empty = teacher-forced scores only."""
    num_rollouts: int = 20
    """Rollouts per task."""
    max_steps: int = 0
    """Step limit of a rollout; 0 = ``step_margin`` x the task's longest demo, at most the task's horizon."""
    step_margin: float = 1.5
    """With max_steps 0: the step limit in units of the task's longest training demo (0 = the task's horizon)."""
    cameras: list[str] = field(default_factory=list)
    """Cameras the env renders (as the demos; empty = state only)."""
    image_size: int = 84
    """Rendered image size (as the demos)."""
    object_state_dim: int = 0
    """Zero-pad the env's object_state to this size, as the demos were (0 = leave it)."""
    seed: int = 1000
    """Seed of the rollouts (rollout i from a seed of (seed, i): every policy meets the same initial states)."""
    deterministic: bool = True
    """Act with the mode of each distribution (as the held-out evaluation does)."""
    skill_action: str = ""
    """Skills only: pin the action choice whatever ``deterministic`` says: "sample" (the reference code acts with
    π^Z's mean z and a sampled action) or "mode"; "" = follow ``deterministic``."""
    workers: int = 1
    """Processes that run the rollouts."""
    bc: str = ""
    """A train-bc pretraining run (or checkpoint) to roll out on the same tasks and initial states, with its
    teacher-forced scores: the reference (empty = none)."""

    def __post_init__(self):
        self.tasks, self.cameras = list(self.tasks), list(self.cameras)
        if self.num_rollouts < 1 or self.max_steps < 0 or self.workers < 1:
            raise ValueError(f"acting.num_rollouts and acting.workers must be >= 1 and acting.max_steps >= 0, got "
                             f"{self.num_rollouts}, {self.workers}, {self.max_steps}")
        if not (self.step_margin == 0 or self.step_margin >= 1) or not math.isfinite(self.step_margin):
            raise ValueError(f"acting.step_margin must be 0 (the task's horizon) or >= 1, got {self.step_margin}")
        if self.skill_action not in ("", "sample", "mode"):
            raise ValueError(f"acting.skill_action must be '', 'sample' or 'mode', got {self.skill_action!r}")

    def eval_config(self, task: str, max_steps: int) -> "EvalConfig":
        """The :class:`EvalConfig` of one task's rollouts."""
        return EvalConfig(task=task, dataset_task=task, num_rollouts=self.num_rollouts, every=1, max_steps=max_steps,
                          cameras=list(self.cameras), image_size=self.image_size,
                          object_state_dim=self.object_state_dim, seed=self.seed, deterministic=self.deterministic,
                          workers=self.workers)


@dataclass
class FinetuneRunConfig:
    """The fields every finetuning recipe shares (finetune-skills, finetune-prise): a pretrained run, the demos of
    one held-out task, optimisation, closed-loop evaluation, logging and the method's name in results.csv.
    Subclasses add their ``loss`` and may change the defaults; ``_job`` names the recipe in errors."""

    _job: ClassVar[str] = "finetune"

    pretrained: str = "runs/skills/pretrain"
    """Pretraining checkpoint file or run directory."""
    pretrained_epoch: int = 0
    """Which pretraining checkpoint (the PT of Table 1); 0 = the latest."""
    data: DataConfig = field(default_factory=lambda: DataConfig(tasks=["robosuite/Lift"], batch_size=2))
    """Demos of the held-out task (paper: 50 demos, batch 2)."""
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, checkpoint_every=5))
    """Epochs (paper: 20), lr, seed."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Rollouts after each epoch."""
    log: LogConfig = field(default_factory=lambda: LogConfig(run_dir="runs/skills/finetune"))
    """Run directory and logger."""
    method: str = "skills"
    """Name of this method in results.csv."""

    def __post_init__(self):
        if not self.data.tasks:
            raise ValueError(f"{self._job}: set data.tasks=[<held-out task>] (the task to finetune on)")
        if self.pretrained_epoch < 0:
            raise ValueError(f"pretrained_epoch must be >= 0, got {self.pretrained_epoch}")


def open_demos(cfg: DataConfig, *, tasks: list[str] | None = None):
    """The :class:`~torchrl_skills.data.DemoDataset` subset a recipe trains on.

    Raises:
        FileNotFoundError: no dataset at ``cfg.root`` (run ``torchrl-skills collect-demos`` first).
    """
    from torchrl_skills.data import DemoDataset

    root = Path(cfg.root)
    if not root.exists():
        raise FileNotFoundError(
            f"no demo dataset at {root}; collect one with `torchrl-skills collect-demos` or set data.root=..."
        )
    ds = DemoDataset.open(root)
    tasks = list(tasks if tasks is not None else cfg.tasks)
    if tasks:
        ds = ds.filter(tasks=tasks)
    if cfg.num_demos:
        ds = ds.first_n(cfg.num_demos)  # the first N of each task left in the subset
    if ds.num_episodes == 0:
        raise ValueError(
            f"{root}: no episodes left for tasks={tasks or 'all'} "
            f"(tasks here: {[t['name'] for t in ds.metadata['tasks']]})"
        )
    return ds


def open_validation_demos(cfg: DataConfig, *, tasks: list[str] | None = None):
    """The validation demos of ``cfg``: episodes ``num_demos .. num_demos + val_demos - 1`` of each task (None when
    ``cfg.val_demos`` is 0). They never overlap :func:`open_demos`'s training set.

    Raises:
        ValueError: a task has fewer than ``num_demos + val_demos`` demos (the message names the task).
    """
    if not cfg.val_demos:
        return None
    from torchrl_skills.data import DemoDataset

    ds = DemoDataset.open(Path(cfg.root))
    tasks = list(tasks if tasks is not None else cfg.tasks)
    if tasks:
        ds = ds.filter(tasks=tasks)
    try:
        return ds.demo_range(cfg.num_demos, cfg.num_demos + cfg.val_demos)
    except ValueError as e:
        raise ValueError(f"{e}; data.num_demos={cfg.num_demos} + data.val_demos={cfg.val_demos} demos per task are "
                         "needed (lower data.val_demos, or 0 for no validation)") from None


def validation_loader(cfg: DataConfig, batch_size: int | None = None):
    """An unshuffled EpisodeLoader over :func:`open_validation_demos` (None without validation demos), for
    :func:`fit_model`'s ``val_loader``."""
    ds = open_validation_demos(cfg)
    return None if ds is None else ds.episode_loader(batch_size or cfg.batch_size, shuffle=False)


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


def recurrent_env_transforms(actor) -> list:
    """The env transforms a recurrent actor needs (InitTracker + the primers of its recurrent states)."""
    from torchrl.envs import InitTracker

    make = getattr(actor, "make_primers", None)
    if make is not None:
        return [make()]
    from torchrl.modules.utils import get_primers_from_module

    primer = get_primers_from_module(actor, warn=False)
    return [InitTracker()] + ([primer] if primer is not None else [])


def make_eval_env(cfg: EvalConfig, actor, *, task_id: int | None = None):
    """The evaluation env of ``cfg.task`` with the actor's recurrent transforms appended.

    robosuite / MetaWorld: success terminates the episode (``terminate_on_success=True``), so successful rollouts
    stop early. LIBERO (``libero/<suite>/<task>``, in the LIBERO profile): :class:`~torchrl_skills.envs.libero.LiberoEnv`
    with the protocol's settle steps, ``cfg.max_steps`` and the task id (the wrist camera when ``cfg.cameras`` holds
    ``robot0_eye_in_hand``); seed its episodes with ``eval.seeding=offset`` for init state i mod 50.
    """
    from torchrl.envs import TransformedEnv

    from torchrl_skills.envs.registry import get_task, make_env

    if get_task(cfg.task).suite == "libero":
        if cfg.object_state_dim:
            raise ValueError(f"{cfg.task}: LIBERO envs have no object_state, but eval.object_state_dim="
                             f"{cfg.object_state_dim}; set it to 0")
        wrist = "robot0_eye_in_hand" if "robot0_eye_in_hand" in cfg.cameras else None
        env = TransformedEnv(make_env(cfg.task, image_size=cfg.image_size, wrist_camera=wrist,
                                      max_episode_steps=cfg.max_steps, task_id_value=task_id))
    else:
        env = TransformedEnv(make_env(
            cfg.task, cameras=tuple(cfg.cameras), image_size=cfg.image_size, horizon=cfg.max_steps,
            terminate_on_success=True, task_id=task_id, seed=cfg.seed,
        ))
    if cfg.object_state_dim:
        env.append_transform(PadObservation(keys.OBJECT_STATE, cfg.object_state_dim))
    for t in recurrent_env_transforms(actor):
        env.append_transform(t)
    return env


from torchrl.envs.transforms import Transform  # noqa: E402


class PadObservation(Transform):
    """Zero-pad a 1-d observation entry to ``size`` (e.g. object states of different tasks to one width).

    Multitask demos need one schema: robosuite's ``object-state`` is 10-d in Lift, 14-d in PickPlace* and 23-d in
    Stack, so collection and evaluation envs both pad it to the largest.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> t = PadObservation(keys.OBJECT_STATE, 5)
        >>> t(TensorDict({keys.OBJECT_STATE: torch.ones(2, 3)}, [2]))[keys.OBJECT_STATE].tolist()
        [[1.0, 1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 0.0, 0.0]]
    """

    def __init__(self, key=keys.OBJECT_STATE, size: int = 0):
        if size < 1:
            raise ValueError(f"PadObservation: size must be >= 1, got {size}")
        super().__init__(in_keys=[key], out_keys=[key])
        self.size = int(size)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        n = obs.shape[-1]
        if n > self.size:
            raise ValueError(f"PadObservation: {self.in_keys[0]!r} has {n} dims, more than size={self.size}; raise the size")
        if n == self.size:
            return obs
        return torch.cat([obs, obs.new_zeros(*obs.shape[:-1], self.size - n)], -1)

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        from torchrl.data.tensor_specs import Unbounded

        key = self.in_keys[0]
        spec = observation_spec[key]
        observation_spec[key] = Unbounded(shape=(*spec.shape[:-1], self.size), dtype=spec.dtype, device=spec.device)
        return observation_spec


def evaluation_hook(eval_cfg: EvalConfig, make_actor: Callable[[], torch.nn.Module], *, epochs: int, task_id: int | None,
                    env_factory: Callable | None = None, record_key=None, records: list | None = None):
    """An ``on_epoch_end`` hook for :func:`fit` that rolls the current policy out ``eval_cfg.num_rollouts`` times.

    Returns ``(hook, close)``. Rollouts run on a :class:`~torchrl_skills.evaluation.distributed.ShardedEvaluator`
    with ``eval_cfg.workers`` workers; rollout i starts from a seed of ``(eval_cfg.seed, i)`` (the same initial states
    at every evaluation, whatever the number of workers) and each worker builds its env once. ``env_factory(actor)``
    replaces :func:`make_eval_env` (it must pickle when ``workers > 1``). The hook returns ``success_rate`` and
    ``mean_length`` on evaluated epochs. With ``record_key`` (e.g. ``keys.SKILL_INDEX``), ``records`` is refilled
    at each evaluation with that entry's per-step values of every rollout (flattened 1-d tensors).
    """
    from functools import partial

    from torchrl_skills.evaluation.distributed import ShardedEvaluator

    state: dict = {}

    def hook(epoch: int, metrics: dict) -> dict:
        due = eval_cfg.every > 0 and (epoch % eval_cfg.every == 0 or epoch == epochs or bool(metrics.get("last_epoch")))
        if not due:
            return {}
        actor = make_actor()
        if "evaluator" not in state:
            make = env_factory if env_factory is not None else partial(make_eval_env, eval_cfg, task_id=task_id)
            state["evaluator"] = ShardedEvaluator(make, workers=eval_cfg.workers, backend=eval_cfg.backend,
                                                  address=eval_cfg.ray_address)
        res = state["evaluator"].evaluate(
            actor, eval_cfg.num_rollouts, seed=eval_cfg.seed, max_steps=eval_cfg.max_steps,
            deterministic=eval_cfg.deterministic, keep_key=record_key, seeding=eval_cfg.seeding,
        )
        if record_key is not None and records is not None:
            records.clear()
            for td in res.data:
                if td is None:  # an episode a fault ended (res.failure says why)
                    continue
                value = td.get(record_key, None)
                if value is not None:
                    records.append(value.reshape(td.shape[0], -1)[:, 0].cpu())
        out = {"success_rate": res.success_rate, "mean_length": res.mean_length, "num_rollouts": eval_cfg.num_rollouts}
        if res.faults:
            out["faults"] = res.faults
        return out

    def close():
        evaluator = state.pop("evaluator", None)
        if evaluator is not None:
            evaluator.close()

    return hook, close


def results_from_history(history: list[dict], *, method: str, task: str, seed: int, pretrain_epochs: int = -1):
    """The evaluated epochs of a :func:`fit` history as a :class:`~torchrl_skills.evaluation.ResultsTable`."""
    from torchrl_skills.evaluation.metrics import ResultsTable

    table = ResultsTable()
    for h in history:
        if "success_rate" in h:
            table.add(method=method, task=task, seed=seed, epoch=int(h["epoch"]), success=float(h["success_rate"]),
                      num_rollouts=int(h.get("num_rollouts", 0)), pretrain_epochs=pretrain_epochs)
    return table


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


def demo_step_cap(ds, task: str, margin: float, horizon: int) -> int:
    """A rollout step limit for ``task``: ``ceil(margin x`` its longest demo in ``ds``), at most ``horizon`` (the
    task's own); ``margin`` 0, or a task without demos in ``ds``, gives ``horizon``. A failing policy runs to the
    limit, so a cap near the demos' length is what keeps failures from dominating the evaluation time."""
    if not margin:
        return int(horizon)
    try:
        tid = ds.task_id(task)
    except KeyError:
        return int(horizon)
    lengths = [n for n, t in zip(ds.episode_lengths, ds.episode_task_ids) if t == tid]
    return int(min(horizon, math.ceil(margin * max(lengths)))) if lengths else int(horizon)


def acting_tasks(acting: ActingConfig, train_ds, *, task_ids: bool = True) -> tuple[list, list]:
    """``([(registry task, task id or None)], [EvalConfig])`` of ``acting.tasks`` on the training demos
    ``train_ds``: each task's id from the demos' task table, its step limit from ``acting`` (or
    :func:`demo_step_cap`).

    Raises:
        ValueError: a task the demos do not train on (the in-distribution check rolls out pretraining tasks).
    """
    from torchrl_skills.envs.registry import dataset_task_name, get_task

    names = {t["name"] for t in train_ds.metadata["tasks"]}
    trained = {train_ds.tasks[i]["name"] for i in set(train_ds.episode_task_ids)}
    tasks, evs = [], []
    for t in acting.tasks:
        name = dataset_task_name(t, names)
        if name not in trained:
            raise ValueError(f"acting.tasks: {t!r} is not one of this run's pretraining tasks ({sorted(trained)}); "
                             "the in-distribution check rolls out tasks the model was trained on")
        spec = get_task(t)
        tasks.append((spec.name, train_ds.task_id(name) if task_ids else None))
        evs.append(acting.eval_config(spec.name, acting.max_steps or demo_step_cap(train_ds, name, acting.step_margin,
                                                                                   spec.horizon)))
    return tasks, evs


def closed_loop_success(make_actor: Callable[[], torch.nn.Module], tasks, eval_cfgs) -> dict:
    """Closed-loop success of ``make_actor()`` on each ``(registry task, task id)`` of ``tasks``, with the
    :class:`EvalConfig` of the same index in ``eval_cfgs`` (rollout i from a seed of (seed, i): two policies
    evaluated with the same configs meet the same initial states).

    Returns:
        ``{"tasks": {task: {"successes", "rollouts", "success", "ci": [low, high], "mean_length", "max_steps",
        "faults"}}, "pooled": {"successes", "rollouts", "success", "ci"}}`` with Wilson 95 % intervals.
    """
    from torchrl_skills.evaluation.stats import wilson_interval

    per_task, total, wins = {}, 0, 0
    for (task, task_id), ev in zip(tasks, eval_cfgs):
        hook, close = evaluation_hook(ev, make_actor, epochs=1, task_id=task_id)
        try:
            res = hook(1, {})
        finally:
            close()
        n = ev.num_rollouts
        k = int(round(res["success_rate"] * n))
        per_task[task] = {"successes": k, "rollouts": n, "success": k / n, "ci": list(wilson_interval(k, n)),
                          "mean_length": res["mean_length"], "max_steps": ev.max_steps, "faults": res.get("faults", {})}
        total, wins = total + n, wins + k
    pooled = {"successes": wins, "rollouts": total, "success": wins / total if total else math.nan,
              "ci": list(wilson_interval(wins, total)) if total else [math.nan, math.nan]}
    return {"tasks": per_task, "pooled": pooled}


def acting_report(model, acting: ActingConfig, train_ds, val_ds=None, *, bc_actor=None, label: str = "skills") -> dict:
    """What a pretrained skill model (and, with ``bc_actor``, the pretrained BC) does as a policy.

    * ``"teacher_forced"``: :func:`~torchrl_skills.evaluation.acting.skill_acting_diagnostics` (and BC's) on the
      validation demos ``val_ds`` (the training demos when there are none; ``"teacher_forced_on"`` says which),
      with :func:`~torchrl_skills.evaluation.acting.state_use_checks`;
    * ``"closed_loop"``: with ``acting.tasks``, :func:`closed_loop_success` of the skill actor and of BC on those
      pretraining tasks, from the same initial states, and ``"ratio"``: skills' pooled success over BC's.
    """
    from torchrl_skills.evaluation.acting import bc_acting_diagnostics, skill_acting_diagnostics, state_use_checks
    from torchrl_skills.modules.skills import make_skill_actor

    ds = val_ds if val_ds is not None and val_ds.num_episodes else train_ds
    cfg = model.config
    out: dict = {"teacher_forced_on": "validation demos" if ds is not train_ds else "training demos"}
    diag = skill_acting_diagnostics(model, ds.episode_loader(8, shuffle=False))
    out["teacher_forced"] = {label: diag}
    out["state_use"] = state_use_checks(diag)
    if bc_actor is not None:
        out["teacher_forced"]["bc"] = bc_acting_diagnostics(bc_actor, ds.episode_loader(8, shuffle=False),
                                                             arm_dim=cfg.arm_dim, gripper=cfg.gripper)
    if acting.tasks:
        tasks, evs = acting_tasks(acting, train_ds, task_ids=bool(cfg.num_tasks))
        actors = {label: lambda: make_skill_actor(model, deterministic=acting.deterministic,
                                                  action=acting.skill_action or None)}
        if bc_actor is not None:
            actors["bc"] = lambda: bc_actor
        out["closed_loop"] = {}
        for name, make in actors.items():
            policy = model if name == label else bc_actor
            was = policy.training
            policy.eval()
            try:
                res = closed_loop_success(make, tasks, evs)
            finally:
                policy.train(was)
            out["closed_loop"][name] = res
            for t, r in res["tasks"].items():
                log.info("acting in distribution: %s on %s %d/%d (Wilson 95%% [%.2f, %.2f]), <= %d steps", name, t,
                         r["successes"], r["rollouts"], *r["ci"], r["max_steps"])
        if bc_actor is not None:
            s, b = out["closed_loop"][label]["pooled"]["success"], out["closed_loop"]["bc"]["pooled"]["success"]
            out["ratio"] = s / b if b else math.nan
    return out


def format_acting(report: dict) -> str:
    """The acting diagnostics as plain-text lines (closed loop per task with Wilson intervals, then the
    teacher-forced scores and π^A's use of the state)."""
    lines = []
    cl = report.get("closed_loop") or {}
    if cl:
        names = list(cl)
        tasks = list(next(iter(cl.values()))["tasks"])
        lines.append("closed loop on pretraining tasks (in distribution; successes/rollouts [Wilson 95%]):")
        for name in names:
            cells = [f"{t.rsplit('/', 1)[-1]} {r['successes']}/{r['rollouts']} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}]"
                     for t, r in ((t, cl[name]["tasks"][t]) for t in tasks)]
            p = cl[name]["pooled"]
            lines.append(f"  {name:<8} " + "  ".join(cells) + f"  pooled {p['successes']}/{p['rollouts']} "
                         f"{p['success']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}]")
        if "ratio" in report:
            lines.append(f"  skills / BC pooled success: {report['ratio']:.2f} (issue 24 asks >= 0.9)")
    tf = report.get("teacher_forced") or {}
    if tf:
        lines.append(f"teacher-forced on the {report.get('teacher_forced_on', 'demos')}:")
        for name, d in tf.items():
            if "q_arm_mse" in d:
                lines.append(
                    f"  {name:<8} q path: arm MSE {d['q_arm_mse']:.4f}, gripper agreement {d['q_gripper_agreement']:.3f}; "
                    f"prior path: arm MSE {d['prior_arm_mse']:.4f}, gripper {d['prior_gripper_agreement']:.3f} "
                    f"(always-open {d['gripper_open_fraction']:.3f})")
                lines.append(
                    f"  {'':<8} pi^A's use of the state: |c| > 0.99 on {100 * d['c_saturated']:.1f} % of entries, c std "
                    f"within q segments {d['c_segment_std']:.3f}, action std within segments {d['action_segment_std']:.3f} "
                    f"(demos {d['demo_action_segment_std']:.3f})")
            else:
                lines.append(f"  {name:<8} arm MSE {d['arm_mse']:.4f}, gripper agreement {d.get('gripper_agreement', math.nan):.3f}")
    if "state_use" in report:
        lines.append("  state-use checks: " + ", ".join(f"{k}: {'pass' if v else 'FAIL'}" for k, v in report["state_use"].items()))
    return "\n".join(lines)
