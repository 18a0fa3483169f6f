"""Run several jobs' ``main(cfg)`` side by side in worker processes (a pipeline's pretraining runs and cells).

Each job is a ``(job name, config)`` pair, e.g. ``("pretrain-skills", cfg)``. With one worker they run here, one
after the other; with more, each runs in a fresh (spawned) process, with its full log in its own run directory
(``<run dir>/torchrl-skills.log``, as the CLI writes it) and INFO lines on the terminal. Jobs are independent: each
writes only its own run directory, and a rerun reuses what finished. A job that fails re-raises here, naming it.
"""
from __future__ import annotations

import logging
import time
from typing import Iterable, Iterator

log = logging.getLogger(__name__)

__all__ = ["run_jobs"]


def _call(job: str, cfg, epoch_lines: bool):
    from torchrl_skills.recipes.cli import _run_log, load_job
    from torchrl_skills.training import epoch_lines as _epoch_lines
    from torchrl_skills.utils.config import json_safe

    t0 = time.time()
    with _run_log(cfg, job), _epoch_lines(epoch_lines):
        out = load_job(job).main(cfg)
    return json_safe(out), time.time() - t0


def _worker_init(level: int) -> None:
    from torchrl_skills.recipes.cli import _FORMAT

    logging.basicConfig(level=level, format="%(process)d " + _FORMAT)


def run_jobs(jobs: Iterable[tuple[str, object]], workers: int = 1, *, epoch_lines: bool = True,
             names: Iterable[str] | None = None) -> Iterator[tuple[int, dict, float]]:
    """Runs the jobs; yields ``(index, job's summary, seconds)`` as each one finishes (in order with one worker).

    Args:
        jobs: ``(job name, config)`` pairs.
        workers (int): processes at once (1 = here, sequentially).

    Keyword Args:
        epoch_lines (bool): whether each fit's epoch lines go to the terminal (else only to the job's log file).
        names: a label per job for errors (default: the job names).

    Raises:
        RuntimeError: a job failed (from its exception, which names the job).
    """
    jobs = list(jobs)
    labels = list(names) if names is not None else [j for j, _ in jobs]
    if workers <= 1 or len(jobs) <= 1:
        from torchrl_skills.recipes.cli import load_job
        from torchrl_skills.training import epoch_lines as _epoch_lines

        for i, (job, cfg) in enumerate(jobs):
            t0 = time.time()
            with _epoch_lines(epoch_lines):
                out = load_job(job).main(cfg)
            yield i, out, time.time() - t0
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # no fork of a process holding MuJoCo / GL / torch threads
    level = logging.getLogger("torchrl_skills").getEffectiveLevel()
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init,
                             initargs=(max(level, logging.INFO),)) as pool:
        futures = {pool.submit(_call, job, cfg, epoch_lines): i for i, (job, cfg) in enumerate(jobs)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)  # each result as it comes: per-cell progress
            for fut in done:
                i = futures[fut]
                try:
                    out, seconds = fut.result()
                except BaseException as err:
                    for other in pending:
                        other.cancel()
                    raise RuntimeError(f"{labels[i]} failed in its worker process: {type(err).__name__}: {err} "
                                       f"(its log: the run directory's torchrl-skills.log)") from err
                yield i, out, seconds
