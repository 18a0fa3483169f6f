"""Sharded closed-loop evaluation: the episodes of one evaluation spread over local processes or a Ray cluster.

Episode ``i`` of an evaluation with seed ``s`` starts from ``episode_seed(s, i)`` (the env's ``set_seed`` and
torch's RNG, see :func:`~torchrl_skills.evaluation.rollout_episodes`'s ``episode_seeds``), so it depends on its
index only: any split of the indices over workers gives exactly the serial results, episode for episode.

Three backends run the shards:

- ``"serial"``: in this process (what ``workers=1`` uses);
- ``"process"``: local worker processes from the standard library's
  :class:`concurrent.futures.ProcessPoolExecutor` (``spawn``);
- ``"ray"``: Ray tasks, on a local Ray instance (``ray.init(num_cpus=workers)``) or on the cluster at ``address``.
  Ray reruns a task whose worker process died (``max_retries``).

Each worker builds its env once, with ``make_env(policy)`` (so the env can append the policy's recurrent
transforms; the env is kept per ``make_env`` and policy architecture) and reuses it for every later shard.
``make_env`` and the policy must pickle (module-level functions, :func:`functools.partial`, ``nn.Module``\\ s).

A worker that dies mid-evaluation loses the shards in flight, which are rerun (Ray: by Ray; process: on a fresh
pool, since the standard library's pool breaks as a whole); the finished shards are kept.

torchrl's :class:`~torchrl.collectors.Evaluator` is the other engine we looked at: its ``process`` / ``ray``
backends run one worker each and return aggregated ``reward`` / ``episode_length`` metrics, and its per-episode
seeding (``evaluate_episodes``) needs the ``thread`` backend, so it cannot give per-episode success with index
seeds across processes.

Examples:
    >>> from functools import partial
    >>> from torchrl.envs import ToyVLAEnv
    >>> make = partial(ignore_policy, partial(ToyVLAEnv, action_dim=2, state_dim=4, success_steps=2))
    >>> with ShardedEvaluator(make, workers=1) as ev:
    ...     res = ev.evaluate(None, 4, seed=0, max_steps=5)
    >>> res.success.shape, len(res.seeds)
    (torch.Size([4]), 4)
"""
from __future__ import annotations

import atexit
import hashlib
import logging
import math
import multiprocessing
import os
import pickle
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Sequence

import torch

from torchrl_skills import keys
from torchrl_skills.evaluation.rollout import RolloutResult, rollout_episodes

__all__ = ["ShardedEvaluator", "BACKENDS", "SEEDINGS", "episode_seeds", "ignore_policy", "shard_indices", "merge_shards"]

log = logging.getLogger(__name__)

#: Where the shards run.
BACKENDS = ("serial", "process", "ray")


#: How episode i's seed derives from the evaluation's seed s.
SEEDINGS = ("hashed", "offset")


def episode_seeds(seed: int, indices: Sequence[int], seeding: str = "hashed") -> list[int]:
    """The start seed of each episode index of an evaluation seeded ``seed`` (independent of the split).

    ``"hashed"``: ``episode_seed(seed, i)`` (unrelated seeds for nearby indices); ``"offset"``: ``seed + i``, for envs
    whose seed *is* the episode's index, e.g. LIBERO's protocol (``set_seed(s)`` starts from init state s mod 50).
    """
    from torchrl_skills.envs.experts.base import episode_seed

    if seeding == "offset":
        return [int(seed) + int(i) for i in indices]
    if seeding != "hashed":
        raise ValueError(f"seeding must be one of {SEEDINGS}, got {seeding!r}")
    return [episode_seed(int(seed), int(i)) for i in indices]


def ignore_policy(make_env: Callable[[], Any], policy=None):
    """``make_env()``, for a factory that does not need the policy (``partial(ignore_policy, make_env)`` pickles)."""
    return make_env()


def shard_indices(num_episodes: int, workers: int, per_worker: int = 4) -> list[list[int]]:
    """Episode indices ``0..N-1`` in contiguous shards, about ``per_worker`` shards per worker (load balance:
    episodes that succeed stop early, so shards differ in length)."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    size = max(1, math.ceil(num_episodes / (max(1, workers) * per_worker)))
    return [list(range(i, min(i + size, num_episodes))) for i in range(0, num_episodes, size)]


def merge_shards(parts: Sequence[dict], num_episodes: int, keep_key=None) -> RolloutResult:
    """The shards' episode records in index order, as one :class:`RolloutResult` (every index exactly once).

    With ``keep_key``, ``data`` holds one ``TensorDict({keep_key: values})`` per episode (None for a faulty one).
    """
    records = sorted((r for p in parts for r in p["episodes"]), key=lambda r: r["index"])
    got = [r["index"] for r in records]
    if got != list(range(num_episodes)):
        raise RuntimeError(f"sharded evaluation: got episode indices {got}, expected 0..{num_episodes - 1}")
    data = [_kept_td(r.get("kept"), keep_key) for r in records] if keep_key is not None else []
    return RolloutResult(data=data,
        success=torch.tensor([r["success"] for r in records], dtype=torch.bool),
        length=torch.tensor([r["length"] for r in records], dtype=torch.int64),
        failure=[r["failure"] for r in records], failure_message=[r["message"] for r in records],
        seeds=[r["seed"] for r in records], returns=torch.tensor([r["return"] for r in records], dtype=torch.float64),
    )


# ---------------------------------------------------------------------------- worker side
_WORKER_ENVS: dict = {}
_WORKER_POLICIES: dict = {}


def _worker_init() -> None:
    torch.set_num_threads(1)


def _architecture(policy) -> str:
    if not isinstance(policy, torch.nn.Module):
        return type(policy).__qualname__
    return type(policy).__qualname__ + repr([(k, tuple(v.shape)) for k, v in policy.state_dict().items()])


def _run_shard(env_blob: bytes, env_key: str, policy_blob: bytes, policy_key: str, indices: Sequence[int],
               seed: int, options: dict) -> dict:
    """Run the episodes ``indices`` in this process's env for ``env_key`` (built at first use); one record each."""
    torch.set_num_threads(1)  # the workers share the machine's cores (Ray's workers get no initializer)
    policy = _WORKER_POLICIES.get(policy_key)
    if policy is None:
        _WORKER_POLICIES.clear()  # one policy at a time: the previous evaluation's is done
        policy = _WORKER_POLICIES[policy_key] = pickle.loads(policy_blob)
    make_env = pickle.loads(env_blob)
    key = (env_key, _architecture(policy))
    env = _WORKER_ENVS.get(key)
    if env is None or getattr(env, "is_closed", False):
        env = _WORKER_ENVS[key] = make_env(policy)
    options = dict(options)
    keep_key = options.pop("keep_key", None)
    seeds = episode_seeds(seed, indices, options.pop("seeding", "hashed"))
    res = rollout_episodes(env, policy, len(indices), episode_seeds=seeds, make_env=lambda: make_env(policy),
                           keep_data=keep_key is not None, **options)
    return {"pid": os.getpid(), "episodes": [
        {"index": int(i), "seed": int(s), "success": bool(res.success[j]), "length": int(res.length[j]),
         "return": float(res.returns[j]), "failure": res.failure[j], "message": res.failure_message[j],
         "kept": _kept(res.data[j], keep_key) if keep_key is not None else None}
        for j, (i, s) in enumerate(zip(indices, seeds))]}


def _kept_td(values, key):
    """``TensorDict({key: values})`` over the episode's steps, or None (a faulty episode)."""
    from tensordict import TensorDict

    return None if values is None else TensorDict({key: values}, [len(values)])


def _kept(td, key):
    """The per-step values of ``key`` in one episode (first element of each step's entry), or None."""
    if td is None:
        return None
    value = td.get(key, None)
    return None if value is None else value.reshape(td.shape[0], -1)[:, 0].cpu()


# ---------------------------------------------------------------------------- driver side
_POOLS: dict = {}


def _process_pool(workers: int, fresh: bool = False) -> ProcessPoolExecutor:
    pool = _POOLS.get(workers)
    if fresh and pool is not None:
        pool.shutdown(wait=False, cancel_futures=True)
        pool = None
    if pool is None:
        pool = _POOLS[workers] = ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init)
    return pool


def _shutdown_pools() -> None:
    for pool in _POOLS.values():
        pool.shutdown(wait=False, cancel_futures=True)
    _POOLS.clear()


atexit.register(_shutdown_pools)


class ShardedEvaluator:
    """Closed-loop evaluation of a policy over episode indices ``0..N-1``, sharded over ``workers``.

    Args:
        make_env: ``make_env(policy) -> env`` (unbatched TorchRL env); picklable for the process / Ray backends.

    Keyword Args:
        workers: how many processes run episodes (1: in this process).
        backend: ``"process"`` or ``"ray"`` for ``workers > 1`` (``"serial"`` runs everything here).
        address: the Ray cluster to join (``""``: a local Ray instance with ``num_cpus=workers``).
        max_retries: how often a shard whose worker died is rerun before the evaluation fails.
        per_worker: shards per worker (smaller shards balance better, larger ones cost fewer round trips).

    The process pool is shared by every evaluator with the same ``workers`` in this process and lives until exit
    (workers keep their envs between evaluations); :meth:`close` frees this evaluator's serial env.
    """

    def __init__(self, make_env: Callable[[Any], Any], *, workers: int = 1, backend: str = "process",
                 address: str = "", max_retries: int = 2, per_worker: int = 4):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.make_env, self.workers, self.address = make_env, int(workers), address
        self.backend = "serial" if workers == 1 else backend
        self.max_retries, self.per_worker = int(max_retries), int(per_worker)
        self._env = None
        self._env_key = None
        #: ``{pid: episodes}`` of the last evaluation (which worker ran how much).
        self.last_workers: dict = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        """Close the serial env (the worker pools stay up for other evaluators; they go at exit)."""
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._env = None

    def evaluate(self, policy, num_episodes: int, *, seed: int, max_steps: int, deterministic: bool = True,
                 success_key=keys.SUCCESS, max_consecutive_faults: int = 5, progress_bar: bool = False,
                 keep_key=None, seeding: str = "hashed") -> RolloutResult:
        """Run episodes ``0..num_episodes-1`` (episode i from ``episode_seed(seed, i)``); results in index order.

        ``keep_key``: also return that entry's per-step values (e.g. ``keys.SKILL_INDEX``), as ``data``.
        ``seeding``: how episode i's seed derives from ``seed`` (:func:`episode_seeds`; ``"offset"`` = ``seed + i``).

        Returns:
            :class:`RolloutResult` with ``seeds`` filled (no frames: keep those with :func:`rollout_episodes` in
            one process; ``data`` only with ``keep_key``).

        Raises:
            RuntimeError: a shard failed ``max_retries + 1`` times (the message names its episodes).
        """
        options = {"max_steps": int(max_steps), "deterministic": bool(deterministic), "success_key": success_key,
                   "max_consecutive_faults": int(max_consecutive_faults)}
        if self.backend == "serial":
            if self._env is None or self._env.is_closed or self._env_key != _architecture(policy):
                self.close()
                self._env, self._env_key = self.make_env(policy), _architecture(policy)
            seeds = episode_seeds(seed, range(num_episodes), seeding)
            res = rollout_episodes(self._env, policy, num_episodes, episode_seeds=seeds, progress_bar=progress_bar,
                                   make_env=lambda: self.make_env(policy), keep_data=keep_key is not None, **options)
            self.last_workers = {os.getpid(): num_episodes}
            if keep_key is not None:
                res.data = [_kept_td(_kept(td, keep_key), keep_key) for td in res.data]
            return res
        env_blob = pickle.dumps(self.make_env)
        policy_blob = pickle.dumps(policy)
        env_key = hashlib.sha1(env_blob).hexdigest()
        policy_key = hashlib.sha1(policy_blob).hexdigest()
        shards = shard_indices(num_episodes, self.workers, self.per_worker)
        start = time.perf_counter()
        run = self._run_ray if self.backend == "ray" else self._run_processes
        episode_seeds(seed, [], seeding)  # validates the name here, not in a worker
        parts = run(shards, env_blob, env_key, policy_blob, policy_key, int(seed),
                    dict(options, keep_key=keep_key, seeding=seeding))
        self.last_workers = {}
        for p in parts:
            self.last_workers[p["pid"]] = self.last_workers.get(p["pid"], 0) + len(p["episodes"])
        log.debug("sharded evaluation: %d episodes in %d shards on %s in %.1fs", num_episodes, len(shards),
                  self.last_workers, time.perf_counter() - start)
        return merge_shards(parts, num_episodes, keep_key)

    def _run_processes(self, shards, env_blob, env_key, policy_blob, policy_key, seed, options) -> list[dict]:
        done: dict[int, dict] = {}
        tries = {i: 0 for i in range(len(shards))}
        fresh = False
        while len(done) < len(shards):
            pool = _process_pool(self.workers, fresh=fresh)
            futures = {pool.submit(_run_shard, env_blob, env_key, policy_blob, policy_key, shards[i], seed, options): i
                       for i in range(len(shards)) if i not in done}
            broken = False
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    done[i] = fut.result()
                except BrokenProcessPool:
                    broken = True
            if broken:
                lost = [i for i in futures.values() if i not in done]
                for i in lost:
                    tries[i] += 1
                    if tries[i] > self.max_retries:
                        raise RuntimeError(f"sharded evaluation: the shard of episodes {shards[i]} lost its worker "
                                           f"{tries[i]} times (max_retries={self.max_retries})")
                log.warning("sharded evaluation: a worker died; rerunning %d shard(s) (episodes %s) on a fresh pool",
                            len(lost), sorted(e for i in lost for e in shards[i]))
            fresh = broken
        return [done[i] for i in range(len(shards))]

    def _run_ray(self, shards, env_blob, env_key, policy_blob, policy_key, seed, options) -> list[dict]:
        try:
            import ray
        except ImportError as err:  # pragma: no cover - ray is a test dependency
            from torchrl_skills.utils.errors import MissingDependencyError

            raise MissingDependencyError("backend='ray' needs ray: pip install 'ray>=2.9' (or pip install -e '.[distributed]')") from err
        if not ray.is_initialized():
            if self.address:
                ray.init(address=self.address, log_to_driver=False)
            else:
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(_run_shard)
        env_ref, policy_ref = ray.put(env_blob), ray.put(policy_blob)
        refs = [remote.remote(env_ref, env_key, policy_ref, policy_key, s, seed, options) for s in shards]
        try:
            return ray.get(refs)
        except ray.exceptions.WorkerCrashedError as err:
            raise RuntimeError(f"sharded evaluation: a shard's worker died more than max_retries={self.max_retries} "
                               f"times: {err}") from err
