"""Multi-process training on torchrun: the process group, ranks, per-rank episode shards, DDP, rank-0-only output.

A training job runs in N processes with
``torchrun --standalone --nproc_per_node=N -m torchrl_skills.recipes.cli <job> ...`` (or ``torchrl-skills <job>
--nproc N``, which launches that). Each process reads torchrun's environment (``WORLD_SIZE``, ``RANK``,
``LOCAL_RANK``, ``MASTER_ADDR`` / ``MASTER_PORT``) in :func:`init_distributed` and joins a process group: gloo on
CPU, nccl on CUDA (each rank on ``cuda:<LOCAL_RANK>``). Outside torchrun every helper here is a no-op, so one
process runs exactly as before.

The contract (DESIGN §8): ``data.batch_size`` stays the *global* batch. Every rank draws the same per-epoch
permutation of the episodes (seeded with ``seed + epoch``), cuts it into global batches and keeps its own part of
each (:func:`shard_batches`), so the ranks see disjoint episodes and the union of one step's shards is the global
batch one process would have used. :func:`wrap_ddp` wraps the loss in ``DistributedDataParallel``, which averages
the gradients over the ranks. One DDP step then equals one step of one process on the global batch when the loss
is a mean whose per-rank denominators are equal (the same number of episodes per rank and, for a masked mean over
steps, the same number of valid steps: e.g. fixed-length episodes); otherwise each rank's mean weighs equally
and the step is close to, not equal to, the one-process step. Batch norm uses each rank's local batch statistics.

Only rank 0 (:func:`is_main`) writes checkpoints, logs, configs and figures; :func:`all_reduce_mean` gives every
rank the same epoch metrics and :func:`broadcast_object` shares rank 0's evaluation, so every rank's history is
the same. Checkpoints hold every rank's RNG state (:func:`gather_rng_states`), so a resumed run continues each
rank's random stream where the killed one stopped.

Examples:
    >>> world_size(), rank(), is_main()  # one process: no process group
    (1, 0, True)
    >>> shard_batches(list(range(10)), batch_size=4, rank=1, world_size=2)  # global batches [0-3] [4-7] [8 9]
    [[2, 3], [6, 7], [9]]
"""
from __future__ import annotations

import datetime
import logging
import os
import random
import subprocess
import sys
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.distributed as dist

__all__ = ["init_distributed", "world_size", "rank", "local_rank", "is_main", "is_distributed", "barrier",
           "shard_batches", "wrap_ddp", "all_reduce_mean", "broadcast_object", "gather_rng_states",
           "seed_rank_streams", "device_for_rank", "shutdown", "launch"]

log = logging.getLogger(__name__)

#: How long a rank waits for the others at a collective (rank 0 alone runs the evaluations between epochs).
TIMEOUT = datetime.timedelta(hours=2)


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    try:
        return int(value) if value else default
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer (torchrun sets it)") from None


def is_distributed() -> bool:
    """True inside an initialised process group of more than one process."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    """Number of training processes (torchrun's ``WORLD_SIZE`` before the group is joined; 1 outside torchrun)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return _env_int("WORLD_SIZE", 1)


def rank() -> int:
    """This process's rank (torchrun's ``RANK`` before the group is joined; 0 outside torchrun)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return _env_int("RANK", 0)


def local_rank() -> int:
    """This process's rank on its machine (torchrun's ``LOCAL_RANK``; 0 outside torchrun)."""
    return _env_int("LOCAL_RANK", 0)


def is_main() -> bool:
    """Whether this process writes the run's files (rank 0, or the only process)."""
    return rank() == 0


def device_for_rank(device: str | torch.device | None) -> torch.device | None:
    """``device`` with a CUDA device resolved to this rank's GPU (``cuda`` -> ``cuda:<LOCAL_RANK>`` under torchrun)."""
    if device is None:
        return None
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is None and world_size() > 1:
        return torch.device("cuda", local_rank())
    return dev


def init_distributed(device: str | torch.device | None = "cpu") -> int:
    """Join the process group torchrun describes; returns the world size (1, doing nothing, outside torchrun).

    The backend is nccl for a CUDA ``device`` (the rank's GPU becomes the current device) and gloo otherwise.
    Calling it again is a no-op.

    Raises:
        ValueError: ``device`` is CUDA and this machine has fewer GPUs than ``LOCAL_RANK + 1``, or
            ``MASTER_ADDR`` / ``MASTER_PORT`` are missing (the process was not started by torchrun).
    """
    if dist.is_initialized():
        return dist.get_world_size()
    n = _env_int("WORLD_SIZE", 1)
    if n <= 1:
        return 1
    missing = [v for v in ("MASTER_ADDR", "MASTER_PORT", "RANK") if v not in os.environ]
    if missing:
        raise ValueError(f"WORLD_SIZE={n} but {missing} are not set; start multi-process training with "
                         "`torchrun --standalone --nproc_per_node=N -m torchrl_skills.recipes.cli <job> ...` "
                         "or `torchrl-skills <job> --nproc N`")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    backend = "gloo"
    if dev.type == "cuda":
        from torchrl_skills.utils.checkpoint import check_device

        check_device(f"cuda:{local_rank()}", "device (rank's GPU)")
        torch.cuda.set_device(local_rank())
        backend = "nccl"
    dist.init_process_group(backend, timeout=TIMEOUT)
    log.info("distributed: rank %d of %d (%s)", dist.get_rank(), dist.get_world_size(), backend)
    return dist.get_world_size()


def shutdown() -> None:
    """Leave the process group (after the job); a no-op outside one."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every rank (a no-op in one process)."""
    if is_distributed():
        dist.barrier()


def shard_batches(order: Sequence[int], batch_size: int, rank: int, world_size: int) -> list[list[int]]:
    """This rank's part of each global batch of ``order`` (a permutation every rank draws the same way).

    ``order`` is cut into global batches of ``batch_size`` (the last may be smaller); each is split into
    ``world_size`` contiguous parts whose sizes differ by at most one, and rank ``r`` keeps part ``r``. A global
    batch with fewer items than ranks is dropped, so every rank takes the same number of steps. The ranks' parts
    are disjoint and together hold every kept item once.

    Raises:
        ValueError: ``batch_size < world_size`` (a rank would have nothing to train on) or a bad rank.

    Examples:
        >>> [shard_batches(range(7), 3, r, 2) for r in (0, 1)]  # the trailing [6] has fewer items than ranks
        [[[0, 1], [3, 4]], [[2], [5]]]
    """
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
    if batch_size < world_size:
        raise ValueError(f"batch_size={batch_size} is the global batch and must be >= the number of processes "
                         f"({world_size}), so that every rank gets an episode; raise data.batch_size or use fewer "
                         "processes")
    order = list(order)
    out = []
    for start in range(0, len(order), batch_size):
        batch = order[start:start + batch_size]
        if len(batch) < world_size:
            continue
        base, extra = divmod(len(batch), world_size)
        lo = rank * base + min(rank, extra)
        out.append(batch[lo:lo + base + (1 if rank < extra else 0)])
    return out


class _LossOutputs(torch.nn.Module):
    """Runs a loss and returns its output as a ``dict`` of its entries, where DDP looks for the graph's outputs
    (it does not look inside a TensorDict)."""

    def __init__(self, loss: torch.nn.Module):
        super().__init__()
        self.loss = loss

    def forward(self, *args, **kwargs):
        out = self.loss(*args, **kwargs)
        return dict(out.items()) if hasattr(out, "items") and not isinstance(out, dict) else out


def wrap_ddp(loss_module: torch.nn.Module, device: str | torch.device | None = None) -> torch.nn.Module:
    """``loss_module`` in ``DistributedDataParallel`` (gradients averaged over the ranks); itself in one process.

    The wrapper returns the loss output as a ``dict``; the parameters and the checkpoints stay those of
    ``loss_module``. Parameters a step leaves unused (a frozen encoder, q while finetuning from the priors) are
    allowed (``find_unused_parameters=True``). Rank 0's parameters and buffers are broadcast at wrapping.
    """
    if not is_distributed():
        return loss_module
    from torch.nn.parallel import DistributedDataParallel

    dev = device_for_rank(device)
    ids = [dev.index] if dev is not None and dev.type == "cuda" else None
    return DistributedDataParallel(_LossOutputs(loss_module), device_ids=ids, output_device=ids[0] if ids else None,
                                   find_unused_parameters=True)


def all_reduce_mean(metrics: Mapping[str, float], *, sum_prefix: str = "num_") -> dict[str, float]:
    """The mean over the ranks of each metric, or the sum for counts (names starting with ``sum_prefix``, e.g.
    ``num_steps``), so the result reads as one process's on the global batch. Every rank must pass the same names.
    ``metrics`` itself in one process."""
    if not is_distributed():
        return dict(metrics)
    names = sorted(metrics)
    values = torch.tensor([float(metrics[k]) for k in names], dtype=torch.float64)
    if dist.get_backend() == "nccl":
        values = values.cuda()
    dist.all_reduce(values)
    n = dist.get_world_size()
    return {k: float(v) if sum_prefix and k.startswith(sum_prefix) else float(v) / n
            for k, v in zip(names, values.cpu().tolist())}


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank (picklable objects); ``obj`` itself in one process."""
    if not is_distributed():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def gather_rng_states() -> list[dict] | None:
    """Every rank's RNG state (Python, NumPy, torch), indexed by rank, on every rank; None in one process."""
    if not is_distributed():
        return None
    from torchrl_skills.utils.checkpoint import get_rng_state

    states: list = [None] * dist.get_world_size()
    dist.all_gather_object(states, get_rng_state())
    return states


def seed_rank_streams(seed: int | None = None) -> None:
    """Give ranks > 0 their own random streams (sampling noise, dropout), derived from ``seed`` and the rank.

    Rank 0 keeps its stream, so it draws what one process would. Model inits must come before this call (they
    are the same on every rank, and DDP broadcasts rank 0's anyway). A no-op in one process.
    """
    if not is_distributed() or rank() == 0:
        return
    base = torch.initial_seed() if seed is None else int(seed)
    derived = (base * 1_000_003 + rank()) % (2 ** 32)
    random.seed(derived)
    np.random.seed(derived)
    torch.manual_seed(derived)


def launch(nproc: int, argv: Sequence[str], module: str = "torchrl_skills.recipes.cli") -> int:
    """Run ``python -m <module> <argv>`` in ``nproc`` processes under torchrun (``--standalone``); its exit code."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={int(nproc)}",
           "-m", module, *argv]
    log.info("launching %d processes: %s", nproc, " ".join(cmd))
    return subprocess.call(cmd)
