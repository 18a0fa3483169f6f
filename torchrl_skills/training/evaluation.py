"""Closed-loop evaluation inside training jobs: the evaluation env, the per-epoch hook, success tables, and the
acting diagnostics of a pretrained model on its own pretraining tasks."""
from __future__ import annotations

import logging
import math
from typing import Callable

import torch

from torchrl_skills import keys
from torchrl_skills.envs.transforms import PadObservation
from torchrl_skills.training.configs import ActingConfig, EvalConfig

__all__ = ["recurrent_env_transforms", "make_eval_env", "evaluation_hook", "results_from_history", "demo_step_cap",
           "acting_tasks", "closed_loop_success", "acting_report"]

log = logging.getLogger(__name__)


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
