"""Demo collection: roll scripted experts out in the simulators and write the episodes to disk.

Two levels:

* :func:`rollout_episode` / :func:`collect_episodes` work on any TorchRL env + policy you built
  (one seeded episode; N episodes with a success filter and an attempt budget).
* :func:`collect_dataset` builds the env and the expert of each registry task itself and writes a
  :class:`~torchrl_skills.data.DemoWriter` dataset with full metadata. It is what
  ``torchrl-skills collect-demos`` runs, and what other recipes call to build datasets in-process.

**Seeds.** Attempt ``k`` of task ``j`` resets the env and the expert with
``episode_seed(seed, j, k)``, so any episode can be regenerated on its own and a resumed collection
writes exactly the episodes an uninterrupted one would have. Task j's env is built with the seed
``episode_seed(seed, j)`` (and the global Python / NumPy / torch generators are seeded with it):
robosuite samples some object sizes (Lift's cube) from the env's generator when it builds the model,
once per env with ``hard_reset=False``, and from fresh OS entropy when the env has no seed.

**Episode ends.** An episode stops at the first successful step (``stop_on_success``, default) or
when the env is done / ``max_steps`` is reached. The stored last step always has
``("next", "done")`` True: ``terminated`` at success, ``truncated`` otherwise.

**Interruptions.** :func:`collect_dataset` writes each episode to disk as soon as it is done and keeps
a small progress file (``collect_state.json``: attempts and successes per task). A killed collection
leaves a dataset marked ``complete: false`` (``DemoDataset.open`` refuses it unless
``allow_incomplete=True``); running the same collection again with ``resume=True`` continues where it
stopped and closes the dataset.

**Object state.** ``object_state_layout="slots"`` (default) stores the task-agnostic 23-d layout of
:data:`~torchrl_skills.envs.robosuite.OBJECT_STATE_SLOTS` (the same in every task, no padding);
``"raw"`` stores each task's own simulator vector, zero-padded to a common ``object_state_dim``.
The metadata records ``object_state_layout`` (and ``object_state_slots`` for ``"slots"``).

**Expert phases.** Scripted experts with a state machine (robosuite) record the phase in which each
step's action was chosen under :data:`EXPERT_PHASE` (``("expert", "phase")``, int64, shape ``[T]`` per
episode); ``metadata["expert_phases"]`` lists the phase names it indexes (None for experts without
phases, e.g. MetaWorld's, whose datasets have no such entry).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDictBase

from torchrl_skills import keys

from ._common import OBJECT_STATE_DIM, OBJECT_STATE_SLOTS, check_object_state_layout
from .experts.base import EXPERT_PHASE, episode_seed

__all__ = ["rollout_episode", "collect_episodes", "collect_dataset", "CollectResult", "STATE_FILE", "EXPERT_PHASE"]

log = logging.getLogger(__name__)

#: progress file of :func:`collect_dataset`, next to ``metadata.json``
STATE_FILE = "collect_state.json"


def _seed_parts(seed) -> tuple[int, ...]:
    if isinstance(seed, (tuple, list)):
        return tuple(int(s) for s in seed)
    return (int(seed),)


def rollout_episode(
    env,
    policy: Callable,
    *,
    seed: int | None = None,
    max_steps: int | None = None,
    stop_on_success: bool = True,
) -> TensorDictBase:
    """One episode of ``policy`` in ``env``, as a ``[T]`` TensorDict (what ``env.rollout`` returns).

    The env is seeded with ``env.set_seed(seed)`` and the policy restarted with ``policy.reset(seed)``
    (when it has one) before the reset, so the episode depends on ``seed`` only.

    Args:
        env: an unbatched TorchRL env.
        policy: ``policy(td) -> td`` writing ``"action"`` (e.g. a scripted expert).

    Keyword Args:
        seed: the episode seed (None: leave the env and policy generators as they are).
        max_steps: step budget (default ``env.horizon``, else 1000).
        stop_on_success: stop after the first step whose ``("next", "success")`` is True.

    Returns:
        The episode; its last step has ``("next", "done")`` True (``terminated`` at success,
        ``truncated`` otherwise).

    Raises:
        ValueError: a batched env or a non-positive ``max_steps``.
    """
    if tuple(env.batch_size) != ():
        raise ValueError(f"rollout_episode needs an unbatched env, got batch_size {tuple(env.batch_size)}")
    if max_steps is None:
        max_steps = int(getattr(env, "horizon", None) or 1000)
    if max_steps <= 0:
        raise ValueError(f"max_steps must be > 0, got {max_steps}")
    from torchrl.envs.utils import step_mdp

    if seed is not None:
        env.set_seed(int(seed))
        if hasattr(policy, "reset"):
            policy.reset(int(seed))
    td = env.reset()
    steps = []
    success_key = (keys.NEXT, keys.SUCCESS)
    for _ in range(max_steps):
        td = policy(td)
        td = env.step(td)
        steps.append(td)
        nxt = td.get(keys.NEXT)
        done = bool(nxt.get(keys.DONE).any())
        success = bool(nxt.get(keys.SUCCESS, torch.zeros(1, dtype=torch.bool)).any())
        if done or (stop_on_success and success):
            break
        td = step_mdp(td, keep_other=True, exclude_action=True, exclude_reward=True)
    episode = torch.stack(steps, 0).contiguous()
    last = episode[-1]
    success = bool(last.get(success_key, torch.zeros(1, dtype=torch.bool)).any())
    nxt = episode.get(keys.NEXT)
    if not bool(nxt.get(keys.DONE)[-1].any()):
        flag = keys.TERMINATED if success else keys.TRUNCATED
        if flag in nxt.keys():
            nxt.get(flag)[-1] = True
        nxt.get(keys.DONE)[-1] = True
    return episode


@dataclass
class CollectResult:
    """What :func:`collect_episodes` did.

    Attributes:
        episodes: the kept episodes (empty when a ``callback`` consumed them).
        attempts: episodes rolled out (kept or not).
        successes: successful attempts.
        kept: episodes kept (all attempts, or the successful ones with ``success_only``).
        lengths: length of every attempt.
        success: success flag of every attempt.
        seeds: seed of every attempt.
        steps_per_second: env steps per second over the whole collection.
    """

    episodes: list = field(default_factory=list)
    attempts: int = 0
    successes: int = 0
    kept: int = 0
    lengths: list = field(default_factory=list)
    success: list = field(default_factory=list)
    seeds: list = field(default_factory=list)
    steps_per_second: float = 0.0

    @property
    def success_rate(self) -> float:
        """Successes / attempts (0 when nothing was attempted)."""
        return self.successes / self.attempts if self.attempts else 0.0

    def summary(self) -> dict:
        """JSON-friendly counts (no episodes)."""
        ok = [n for n, s in zip(self.lengths, self.success) if s]
        return {
            "attempts": self.attempts,
            "successes": self.successes,
            "kept": self.kept,
            "success_rate": round(self.success_rate, 4),
            "mean_length": round(sum(self.lengths) / len(self.lengths), 1) if self.lengths else None,
            "mean_success_length": round(sum(ok) / len(ok), 1) if ok else None,
            "steps_per_second": round(self.steps_per_second, 1),
        }


def collect_episodes(
    env,
    policy: Callable,
    num_episodes: int,
    *,
    success_only: bool = False,
    seed: int | Sequence[int] = 0,
    max_attempts: int | None = None,
    max_steps: int | None = None,
    stop_on_success: bool = True,
    start_attempt: int = 0,
    callback: Callable[[TensorDictBase, dict], None] | None = None,
    on_attempt: Callable[[dict], None] | None = None,
    progress_bar=None,
    warn_short: bool = True,
) -> CollectResult:
    """Roll out ``policy`` until ``num_episodes`` episodes are kept or ``max_attempts`` are spent.

    Attempt ``k`` uses the seed ``episode_seed(*seed, k)`` (``seed`` an int or a tuple of ints).

    Args:
        env: an unbatched TorchRL env.
        policy: ``policy(td) -> td`` writing ``"action"``; restarted with ``policy.reset(seed)`` per attempt if it can.
        num_episodes: episodes to keep.

    Keyword Args:
        success_only: keep only successful attempts.
        seed: base seed (int or tuple of ints).
        max_attempts: attempt budget (default: ``num_episodes`` without ``success_only``, else ``3 * num_episodes``).
        max_steps: per-episode step budget (default ``env.horizon``).
        stop_on_success: end an episode at its first successful step.
        start_attempt: first attempt index (to continue an interrupted collection).
        callback: ``callback(episode_td, info)`` for each kept episode (``info``: attempt, seed, success,
            length, style = the expert's operator style); when given, episodes are not kept in memory.
        on_attempt: ``on_attempt(info)`` after every attempt, kept or not (``info`` also has ``kept``).
        progress_bar: a tqdm bar to advance by one per kept episode (optional).
        warn_short: log a warning when the attempt budget runs out before ``num_episodes`` are kept.

    Returns:
        A :class:`CollectResult`. It may hold fewer than ``num_episodes`` episodes if the attempt budget
        ran out (a warning is logged).

    Raises:
        ValueError: ``num_episodes`` < 0 or ``max_attempts`` < 1.

    Examples:
        >>> from torchrl.envs import ToyVLAEnv  # a MuJoCo-free env with the VLA schema
        >>> env = ToyVLAEnv()  # doctest: +SKIP
        >>> res = collect_episodes(env, lambda td: td.set("action", env.action_spec.rand()), 2, max_steps=5)  # doctest: +SKIP
        >>> res.kept, res.episodes[0].batch_dims  # doctest: +SKIP
        (2, 1)
    """
    if num_episodes < 0:
        raise ValueError(f"num_episodes must be >= 0, got {num_episodes}")
    if max_attempts is None:
        max_attempts = 3 * num_episodes if success_only else num_episodes
    if max_attempts < 1 and num_episodes > 0:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    parts = _seed_parts(seed)
    result = CollectResult()
    t0, steps = time.perf_counter(), 0
    attempt = int(start_attempt)
    while result.kept < num_episodes and result.attempts < max_attempts:
        s = episode_seed(*parts, attempt)
        episode = rollout_episode(env, policy, seed=s, max_steps=max_steps, stop_on_success=stop_on_success)
        ok = bool(episode.get((keys.NEXT, keys.SUCCESS), torch.zeros(1, dtype=torch.bool)).any())
        T = episode.batch_size[0]
        steps += T
        result.attempts += 1
        result.successes += int(ok)
        result.lengths.append(T)
        result.success.append(ok)
        result.seeds.append(s)
        keep = ok or not success_only
        style = getattr(getattr(policy, "variation", None), "style", None)
        info = {"attempt": attempt, "seed": s, "success": ok, "length": T, "style": style, "kept": keep}
        if keep:
            result.kept += 1
            if callback is not None:
                callback(episode, info)
            else:
                result.episodes.append(episode)
            if progress_bar is not None:
                progress_bar.update(1)
        if on_attempt is not None:
            on_attempt(info)
        attempt += 1
        result.steps_per_second = steps / max(time.perf_counter() - t0, 1e-9)
        if progress_bar is not None:
            progress_bar.set_postfix(steps_s=f"{result.steps_per_second:.0f}", success=f"{result.successes}/{result.attempts}")
    if result.kept < num_episodes and warn_short:
        log.warning("collected %d/%d episodes in %d attempts (%d successes); raise max_attempts", result.kept,
                    num_episodes, result.attempts, result.successes)
    return result


# ----------------------------------------------------------------------------- datasets
def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("robosuite", "metaworld", "mujoco", "gymnasium", "numpy", "torch", "torchrl", "tensordict"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _pad_last(td: TensorDictBase, key, dim: int) -> None:
    """Zero-pad (or reject) the last dim of ``td[key]`` and ``td["next", key]`` to ``dim``."""
    for k in (key, (keys.NEXT,) + (key if isinstance(key, tuple) else (key,))):
        value = td.get(k, None)
        if value is None:
            continue
        n = value.shape[-1]
        if n > dim:
            raise ValueError(f"{k!r} has {n} dims, more than object_state_dim={dim}; raise object_state_dim")
        if n < dim:
            pad = torch.zeros(*value.shape[:-1], dim - n, dtype=value.dtype)
            td.set(k, torch.cat([value, pad], -1))


def collect_dataset(
    root: str | os.PathLike,
    tasks: Sequence[str],
    episodes_per_task: int,
    *,
    robot: str = "Panda",
    cameras: Sequence[str] = ("agentview", "robot0_eye_in_hand"),
    metaworld_cameras: Sequence[str] = ("corner",),
    image_size: int = 84,
    noise: float = 0.0,
    variation: str | None = None,
    success_only: bool = True,
    max_attempts: int | None = None,
    seed: int = 0,
    render_quality: str = "fast",
    horizon: int | None = None,
    object_state_layout: str = "slots",
    object_state_dim: int | None = None,
    resume: bool = True,
    progress: bool | None = None,
    env_kwargs: dict | None = None,
    extra_metadata: dict | None = None,
) -> dict:
    """Collect expert demos of registry tasks into a :class:`~torchrl_skills.data.DemoWriter` dataset.

    Args:
        root: dataset directory.
        tasks: registry names (``"robosuite/Lift"``, ``"metaworld/reach-v3"``; bare robosuite names work);
            all from one suite.
        episodes_per_task: episodes to keep per task.

    Keyword Args:
        robot: robosuite robot.
        cameras: robosuite cameras (``()`` for a state-only dataset).
        metaworld_cameras: MetaWorld cameras.
        image_size: square image size.
        noise: action-noise std of the expert (recorded actions are the noisy ones).
        variation: None, ``"diverse"`` or an operator style (see :mod:`~torchrl_skills.envs.experts.variations`).
        success_only: keep only successful episodes.
        max_attempts: per-task attempt budget (default: ``3 * episodes_per_task`` with ``success_only``).
        seed: base seed; attempt k of task j uses ``episode_seed(seed, j, k)``.
        render_quality: ``"fast"`` or ``"default"``.
        horizon: episode step budget (default: the task's registry horizon).
        object_state_layout: ``"slots"`` (default: the task-agnostic 23-d layout) or ``"raw"`` (robosuite's
            per-task vector; MetaWorld's envs have one layout).
        object_state_dim: ``"raw"`` only: pad ``("observation", "object_state")`` to this many dims (tasks
            differ); default the largest of the tasks' dims when they differ. ``"slots"`` is always 23 dims.
        resume: continue an interrupted collection at ``root`` (otherwise an existing dataset raises).
        progress: show a progress bar (default: unless ``TORCHRL_SKILLS_NO_PROGRESS=1``).
        env_kwargs: extra env constructor arguments.
        extra_metadata: extra JSON entries for ``metadata.json``.

    Returns:
        Metrics: per-task expert success (attempts, successes, rate, mean length), episodes, steps,
        wall time, dataset path and size in bytes, whether it was resumed.

    Raises:
        ValueError: unknown tasks, tasks of several suites, a finished dataset with other settings, an unknown
            ``object_state_layout`` or an ``object_state_dim`` other than 23 with ``"slots"``.
    """
    from torchrl_skills.data import DemoWriter

    from . import registry
    from .experts import make_expert

    root = Path(root)
    # a collection that fails before its first episode (a typo'd robot or camera) leaves nothing behind, so that
    # the corrected rerun starts clean
    fresh_root = not root.exists() or (root.is_dir() and not any(root.iterdir()))
    check_object_state_layout(object_state_layout)
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    specs = [registry.get_task(t) for t in tasks]
    if not specs:
        raise ValueError("tasks is empty; give at least one registry task name, e.g. ['robosuite/Lift']")
    suites = sorted({s.suite for s in specs})
    if len(suites) > 1:
        raise ValueError(f"tasks {list(tasks)} mix suites {suites}; collect each suite into its own dataset")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"tasks {names} has duplicates")
    suite = suites[0]
    slots = suite == "robosuite" and object_state_layout == "slots"
    if slots and object_state_dim not in (None, OBJECT_STATE_DIM):
        raise ValueError(f"object_state_dim={object_state_dim} pads the 'raw' layout; the 'slots' layout has "
                         f"{OBJECT_STATE_DIM} dims: pass object_state_dim=None (or {OBJECT_STATE_DIM}), or object_state_layout='raw'")
    settings = {
        "tasks": names, "episodes_per_task": episodes_per_task, "suite": suite, "robot": robot if suite == "robosuite" else None,
        "cameras": list(cameras if suite == "robosuite" else metaworld_cameras), "image_size": image_size,
        "noise": noise, "variation": variation, "success_only": success_only, "seed": seed,
        "render_quality": render_quality, "horizon": horizon, "object_state_layout": object_state_layout,
    }
    state_path = root / STATE_FILE
    state = None
    if (root / "metadata.json").is_file():
        if not resume:
            raise ValueError(f"{root}: a dataset exists; pass resume=True to continue it or choose another root")
        state = json.loads(state_path.read_text()) if state_path.is_file() else None
        if state is None:
            raise ValueError(f"{root}: a dataset exists but has no {STATE_FILE}; it was not written by collect_dataset")
        if state["settings"] != json.loads(json.dumps(settings)):
            diff = {k: (state["settings"].get(k), v) for k, v in json.loads(json.dumps(settings)).items()
                    if state["settings"].get(k) != v}
            raise ValueError(f"{root}: the dataset was collected with other settings {diff} (stored, given); "
                             "use the same settings to resume, or another root")
        if state.get("complete"):
            from torchrl_skills.data.writer import read_metadata

            meta = read_metadata(root)
            log.info("%s is already complete (%d episodes)", root, meta["num_episodes"])
            return {**state["metrics"], "resumed": True}
    if state is None:
        state = {"settings": settings, "complete": False, "episodes": [],
                 "tasks": {n: {"attempts": 0, "successes": 0, "kept": 0, "lengths": [], "success": []} for n in names}}
    resumed = any(v["attempts"] for v in state["tasks"].values())

    env_kwargs = dict(env_kwargs or {})
    make_kwargs = []
    for spec in specs:
        kw = dict(image_size=image_size, render_quality=render_quality, terminate_on_success=True, **env_kwargs)
        if suite == "robosuite":
            kw.update(cameras=tuple(cameras), robot=robot, object_state_layout=object_state_layout)
        else:
            kw.update(cameras=tuple(metaworld_cameras))
        if horizon is not None:
            kw["horizon"] = horizon
        make_kwargs.append(kw)

    from .experts import RobosuiteExpert

    phase_names = list(RobosuiteExpert.phase_names) if suite == "robosuite" else None
    metadata = {
        "collection": {**settings, "expert": "torchrl_skills.envs.experts.make_expert"},
        "object_state_layout": object_state_layout if suite == "robosuite" else "raw",
        **({"object_state_slots": {k: [v.start, v.stop] for k, v in OBJECT_STATE_SLOTS.items()}} if slots else {}),
        "expert_phases": phase_names,
        "env": {"suite": suite, "robot": settings["robot"], "cameras": settings["cameras"], "image_size": image_size,
                "render_quality": render_quality},
        "package_versions": _package_versions(),
        **(extra_metadata or {}),
    }
    writer = DemoWriter(root, metadata=metadata, resume=resumed or (root / "metadata.json").is_file())
    _write_json_atomic(state_path, state)
    # reconcile: an episode written just before a kill, whose attempt the state file missed
    on_disk = {}
    for e in writer.metadata["episodes"]:
        task_name = writer.metadata["tasks"][e["task_id"]]["name"]
        on_disk[task_name] = on_disk.get(task_name, 0) + 1
    for n in names:
        t = state["tasks"][n]
        extra = on_disk.get(n, 0) - t["kept"]
        if extra == 1:
            t["attempts"] += 1
            t["kept"] += 1
            e = [e for e in writer.metadata["episodes"]
                 if writer.metadata["tasks"][e["task_id"]]["name"] == n][-1]
            t["successes"] += int(bool(e["success"]))
            t["lengths"].append(e["length"])
            t["success"].append(bool(e["success"]))
            state["episodes"].append({"episode": e["episode"], "task": n, "attempt": t["attempts"] - 1, "seed": None,
                                      "style": None, "success": e["success"]})
        elif extra != 0:
            raise ValueError(f"{root}: {on_disk.get(n, 0)} episodes of {n} on disk but {STATE_FILE} lists {t['kept']}; "
                             "the dataset is inconsistent, collect into another root")
    _write_json_atomic(state_path, state)

    from torchrl_skills.utils import progress as progress_bar_fn
    from torchrl_skills.utils import seed_everything

    total = episodes_per_task * len(names)
    done = sum(state["tasks"][n]["kept"] for n in names)
    bar = progress_bar_fn(total=total, desc=f"collect-demos ({suite})", disable=None if progress is None else not progress,
                          initial=done, unit="ep")
    t0 = time.perf_counter()
    steps_total = 0
    pad_dim = None if slots else object_state_dim
    try:
        for j, (name, spec, kw) in enumerate(zip(names, specs, make_kwargs)):
            t = state["tasks"][name]
            budget = max_attempts if max_attempts is not None else (3 * episodes_per_task if success_only else episodes_per_task)
            if t["kept"] >= episodes_per_task or t["attempts"] >= budget:
                continue
            # robosuite draws some object sizes (Lift's cube) when it builds the model, from the env's generator
            # (fresh OS entropy unless seeded): the env is built with a seed, and the global generators seeded too
            seed_everything(episode_seed(seed, j))
            env = registry.make_env(name, seed=episode_seed(seed, j), **kw)
            try:
                if pad_dim is None and len(names) > 1 and not slots:
                    pad_dim = _max_object_dim(registry, names, make_kwargs, suite, env)
                expert = make_expert(env, variation=variation, seed=episode_seed(seed, j), noise=noise, record_phase=True)
                language = getattr(env, "language_instruction", None) or spec.language_instruction

                def write(episode, info, name=name, t=t, language=language):
                    if pad_dim is not None:
                        _pad_last(episode, keys.OBJECT_STATE, pad_dim)
                    eid = writer.add_episode(episode, task=name, language=language)
                    t["kept"] += 1
                    state["episodes"].append({"episode": eid, "task": name, "attempt": info["attempt"],
                                              "seed": info["seed"], "style": info["style"], "success": info["success"]})

                def record(info, t=t):
                    t["attempts"] += 1
                    t["successes"] += int(info["success"])
                    t["lengths"].append(info["length"])
                    t["success"].append(info["success"])
                    _write_json_atomic(state_path, state)

                bar.set_description(f"collect-demos {name}")
                res = collect_episodes(
                    env, expert, episodes_per_task - t["kept"], success_only=success_only, seed=(seed, j),
                    max_attempts=budget - t["attempts"], start_attempt=t["attempts"], callback=write,
                    on_attempt=record, progress_bar=bar,
                )
                steps_total += sum(res.lengths)
            finally:
                env.close()
    except BaseException:
        if fresh_root and writer.num_episodes == 0:
            shutil.rmtree(root, ignore_errors=True)
        raise
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    per_task = {}
    for n in names:
        t = state["tasks"][n]
        lengths = [x for x, ok in zip(t["lengths"], t["success"]) if ok and x is not None]
        per_task[n] = {
            "attempts": t["attempts"], "successes": t["successes"], "kept": t["kept"],
            "success_rate": round(t["successes"] / t["attempts"], 4) if t["attempts"] else None,
            "mean_success_length": round(sum(lengths) / len(lengths), 1) if lengths else None,
        }
    short = {n: v["kept"] for n, v in per_task.items() if v["kept"] < episodes_per_task}
    if short:
        log.warning("%s: attempt budget ran out for %s (kept / %d wanted); raise max_attempts", root, short,
                    episodes_per_task)
    writer.close(extra_metadata={"expert_success": per_task, "object_state_dim": OBJECT_STATE_DIM if slots else pad_dim,
                                 "short_tasks": short,
                                 "episode_info": state["episodes"]})
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    metrics = {
        "root": str(root), "episodes": writer.num_episodes, "steps": writer.metadata["num_steps"],
        "wall_time_s": round(wall, 1), "steps_per_second": round(steps_total / wall, 1) if wall > 0 else None,
        "dataset_bytes": size, "expert_success": per_task, "short_tasks": short, "resumed": resumed,
    }
    state["complete"] = True
    state["metrics"] = {k: v for k, v in metrics.items() if k != "resumed"}
    _write_json_atomic(state_path, state)
    return metrics


def _max_object_dim(registry, names, make_kwargs, suite, current_env) -> int:
    """Largest ``object_state`` dim over the tasks (state-only envs are built to read the others' specs)."""
    dims = []
    for name, kw in zip(names, make_kwargs):
        if current_env is not None and getattr(current_env, "task", None) == registry.get_task(name).env_name:
            env, own = current_env, False
        else:
            env, own = registry.make_env(name, **{**kw, "cameras": ()}), True
        try:
            dims.append(int(env.observation_spec[keys.OBJECT_STATE].shape[-1]))
        finally:
            if own:
                env.close()
    return max(dims)
