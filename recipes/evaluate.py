"""Evaluate a checkpoint of ours (skills, BC or PRISE) closed loop on a list of registry tasks.

``torchrl-skills eval --preset cpu checkpoint=runs/skills/finetune tasks=[robosuite/Lift]``
``scripts/with_libero.sh torchrl-skills eval --preset libero90 checkpoint=runs/libero90/finetune/<task>``

The checkpoint (a file, or a run directory: its latest checkpoint or ``checkpoint_epoch``) says what it holds
(``kind``: a pretrain-/finetune-skills, train-bc or finetune-prise checkpoint); the job rebuilds the model and its
actor (skills: encoder → π^K → k → π^Z → z → π^A; BC: the LSTM policy; PRISE: the token policy + decoder) and runs
``num_rollouts`` episodes per task on a :class:`~torchrl_skills.evaluation.distributed.ShardedEvaluator`
(``workers`` processes; any number gives the same episodes). A model with a task input gets each task's id from the
task table of the demos it was trained on (``dataset``, default the checkpoint run's ``data.root``).

``protocol=libero`` is Paper A's LIBERO protocol: 20 rollouts of at most 600 steps, rollout i from the task's init
state i mod 50 (seeds ``seed + i``, ``seed`` 0), 5 settle steps of the zero action (done by the env), 128² images;
the fields left at 0 / -1 take the protocol's values. ``protocol=none`` seeds rollout i with a hash of (seed, i),
as the finetuning jobs' own evaluations do, so the same checkpoint and seed give their numbers.

Writes ``<run_dir>/eval.csv`` (one row per task: success, its rollout count and Wilson 95 % interval, mean length,
faults) and ``<run_dir>/eval.json`` (the same plus per-rollout outcomes), both atomically.
"""
from __future__ import annotations

import csv
import io
import json
import logging
import os
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from torchrl_skills import keys
from torchrl_skills.utils.config import json_safe

log = logging.getLogger(__name__)

#: the protocols ``protocol=`` accepts, with the values of the fields left at 0 / -1
PROTOCOLS = {
    "none": {"num_rollouts": 20, "max_steps": 600, "image_size": 84, "seed": 1000, "seeding": "hashed"},
    "libero": {"num_rollouts": 20, "max_steps": 600, "image_size": 128, "seed": 0, "seeding": "offset"},
}
#: the checkpoint kinds this job evaluates (what ``fit_model(kind=...)`` wrote) and the jobs that write them
KINDS = {"skills": "pretrain-skills / finetune-skills", "bc": "train-bc", "prise": "finetune-prise"}
#: the columns of eval.csv
CSV_COLUMNS = ("task", "kind", "checkpoint", "epoch", "protocol", "seed", "num_rollouts", "successes", "success",
               "ci_low", "ci_high", "mean_length", "faults", "wall_time_s")


@dataclass
class EvaluateConfig:
    """eval: a checkpoint + registry tasks in, success per task (with its Wilson 95 % interval) out."""

    checkpoint: str = "runs/skills/finetune"
    """Checkpoint file or run directory (its latest checkpoint, or checkpoint_epoch's)."""
    checkpoint_epoch: int = 0
    """Which checkpoint of a run directory (0 = the latest)."""
    kind: str = ""
    """What the checkpoint must hold: "skills", "bc" or "prise" ("" = whatever it holds)."""
    tasks: list[str] = field(default_factory=lambda: ["robosuite/Lift"])
    """Registry names of the tasks to evaluate on (e.g. robosuite/Lift, libero/libero_90/<task>)."""
    dataset: str = ""
    """Demo dataset whose task table gives each task's id to a model with a task input ("" = the checkpoint run's
    data.root)."""
    protocol: str = "none"
    """"libero" (Paper A: 20 rollouts, <= 600 steps, init state i mod 50, 128² images) or "none" (hashed seeds,
    as the finetuning jobs evaluate)."""
    num_rollouts: int = 0
    """Rollouts per task (0 = the protocol's: 20)."""
    max_steps: int = 0
    """Step limit per rollout (0 = the protocol's: 600)."""
    cameras: list[str] = field(default_factory=list)
    """Cameras the env renders (must match what the model reads; empty = state only; LIBERO always renders
    agentview, and robot0_eye_in_hand when listed)."""
    image_size: int = 0
    """Rendered image size (0 = the protocol's: 128 for libero, 84 otherwise)."""
    object_state_dim: int = -1
    """Zero-pad the env's object_state to this size (-1 = the model's object_state_dim; 0 = leave it)."""
    seed: int = -1
    """Seed of the evaluation's episodes (-1 = the protocol's: 0 for libero, i.e. init states 0, 1, ...; 1000,
    the finetuning jobs' eval.seed, otherwise)."""
    deterministic: bool = True
    """Act with the mode of each distribution (argmax k, mean z, GMM mode) instead of sampling."""
    workers: int = 1
    """Processes that run the rollouts (1 = this process); any number gives the same episodes."""
    backend: str = "process"
    """Where workers > 1 run: 'process' (local processes) or 'ray' (a local Ray instance, or ray_address)."""
    ray_address: str = ""
    """The Ray cluster to join with backend=ray ('' = start a local one)."""
    device: str = "cpu"
    """Torch device of the policy."""
    num_threads: int = 1
    """torch CPU threads of this process (0 = torch's default)."""
    run_dir: str = "runs/eval"
    """Where eval.csv, eval.json, config.json and the log go."""

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {sorted(PROTOCOLS)}, got {self.protocol!r}")
        if self.kind not in ("", *KINDS):
            raise ValueError(f"kind must be '' (any) or one of {sorted(KINDS)}, got {self.kind!r}")
        self.tasks = list(self.tasks)
        self.cameras = list(self.cameras)
        if not self.tasks:
            raise ValueError("eval: set tasks=[<registry task>, ...] (e.g. tasks=[robosuite/Lift])")
        for name in ("checkpoint_epoch", "num_rollouts", "max_steps", "image_size", "num_threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.object_state_dim < -1 or self.seed < -1:
            raise ValueError(f"object_state_dim and seed must be >= -1 (-1 = default), got {self.object_state_dim}, "
                             f"{self.seed}")
        if self.workers < 1 or self.backend not in ("process", "ray"):
            raise ValueError(f"workers must be >= 1 and backend 'process' or 'ray', got {self.workers}, {self.backend!r}")
        if not self.checkpoint:
            raise ValueError("eval: set checkpoint=<checkpoint file or run directory>")

    def protocol_value(self, name: str):
        """The field's value, or the protocol's where the field is left at its default (seed -1, the others 0)."""
        value = getattr(self, name)
        return PROTOCOLS[self.protocol][name] if value == (-1 if name == "seed" else 0) else value


def smoke() -> EvaluateConfig:
    """Seconds: the finetune-skills smoke checkpoint, 2 rollouts of <= 10 steps in a state-only Lift."""
    return EvaluateConfig(checkpoint="runs/smoke/finetune-skills", tasks=["robosuite/Lift"], num_rollouts=2,
                          max_steps=10, cameras=[], run_dir="runs/smoke/eval")


def cpu() -> EvaluateConfig:
    """Minutes on a 2-core CPU: the finetune-skills cpu checkpoint, 20 rollouts of <= 100 steps in a state-only
    Lift (the finetuning's own evaluation uses 6)."""
    return EvaluateConfig(checkpoint="runs/skills/finetune", tasks=["robosuite/Lift"], num_rollouts=20, max_steps=100,
                          cameras=[], run_dir="runs/skills/eval")


def paper() -> EvaluateConfig:
    """Paper A's numbers on a robosuite task: 20 rollouts of <= 600 steps, two 128-px cameras."""
    return EvaluateConfig(checkpoint="runs/skills/finetune", tasks=["robosuite/Lift"], num_rollouts=20, max_steps=600,
                          cameras=["agentview", "robot0_eye_in_hand"], image_size=128, run_dir="runs/skills/eval")


def libero90() -> EvaluateConfig:
    """Paper A's Table-1 protocol on its 10 held-out LIBERO-90 tasks (run in the LIBERO profile): 20 rollouts of
    <= 600 steps from init states 0..19, two 128² cameras; point checkpoint= at a model finetuned on the task."""
    from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT

    return EvaluateConfig(checkpoint="runs/libero90/finetune", tasks=[f"libero/libero_90/{t}" for t in PAPER_A_LIBERO_HELDOUT],
                          dataset="runs/libero90/demos", protocol="libero",
                          cameras=["agentview", "robot0_eye_in_hand"], workers=1, run_dir="runs/libero90/eval")


def libero_smoke() -> EvaluateConfig:
    """Minutes on CPU in the LIBERO profile: the pretrain-skills libero-smoke checkpoint on the first held-out task,
    Paper A's protocol (20 rollouts of <= 600 steps; tests shorten both)."""
    from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT

    return EvaluateConfig(checkpoint="runs/libero-smoke/pretrain-skills",
                          tasks=[f"libero/libero_90/{PAPER_A_LIBERO_HELDOUT[0]}"], dataset="runs/libero-smoke/demos",
                          protocol="libero", cameras=["agentview", "robot0_eye_in_hand"],
                          run_dir="runs/libero-smoke/eval")


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper, "libero90": libero90, "libero-smoke": libero_smoke}


def resolved(cfg: EvaluateConfig) -> dict:
    """What the run derives from the config (``--show`` prints it): the protocol's values."""
    return {name: cfg.protocol_value(name) for name in ("num_rollouts", "max_steps", "image_size", "seed")} | {
        "seeding": PROTOCOLS[cfg.protocol]["seeding"]}


# ---------------------------------------------------------------------------- the model and its actor
def checkpoint_kind(path, epoch: int = 0) -> tuple[str, Path]:
    """``(kind, file)`` of a checkpoint file or run directory (the ``kind`` that ``fit_model`` stored).

    Raises:
        FileNotFoundError: no checkpoint there.
        ValueError: a checkpoint of no kind this job evaluates.
    """
    from torchrl_skills.utils.checkpoint import read_checkpoint
    from torchrl_skills.training import resolve_checkpoint

    ckpt = resolve_checkpoint(path, epoch)
    kind = read_checkpoint(ckpt, map_location="cpu", mmap=True).get("kind")  # the loader reads the weights once
    if kind not in KINDS:
        raise ValueError(f"{ckpt}: a checkpoint of kind {kind!r}; eval reads the kinds {sorted(KINDS)} "
                         f"(written by {', '.join(KINDS.values())})")
    return kind, ckpt


def load_policy(cfg: EvaluateConfig):
    """The actor of ``cfg.checkpoint`` and what it needs: ``(actor, kind, model_config, payload, record_key)``.

    Raises:
        ValueError: the checkpoint is not of ``cfg.kind``, or a PRISE checkpoint without a token policy.
    """
    kind, ckpt = checkpoint_kind(cfg.checkpoint, cfg.checkpoint_epoch)
    if cfg.kind and kind != cfg.kind:
        raise ValueError(f"{ckpt} holds a {kind!r} model ({KINDS[kind]}), not kind={cfg.kind!r}; drop kind= or point "
                         f"checkpoint= at a {KINDS[cfg.kind]} run")
    if kind == "skills":
        from torchrl_skills.modules.skills import make_skill_actor
        from torchrl_skills.recipes.finetune_skills import load_skill_model

        model, payload = load_skill_model(ckpt, device=cfg.device)
        model.eval()
        return make_skill_actor(model, deterministic=cfg.deterministic), kind, model.config, payload, keys.SKILL_INDEX
    if kind == "bc":
        from torchrl_skills.modules.bc import BCModelConfig
        from torchrl_skills.recipes.train_bc import load_bc_model

        actor, payload = load_bc_model(ckpt, device=cfg.device)
        actor.eval()
        return actor, kind, BCModelConfig(**payload["model_config"]), payload, None
    from torchrl_skills.modules.prise import PRISE_REFILL, make_prise_actor
    from torchrl_skills.recipes.finetune_prise import load_prise_model

    model, payload, _ = load_prise_model(ckpt, device=cfg.device)
    if model.token_policy is None:
        raise ValueError(f"{ckpt} is a pretrain-prise checkpoint without a token policy; evaluate a finetune-prise "
                         "checkpoint (torchrl-skills finetune-prise pretrained=...)")
    model.eval()
    return make_prise_actor(model, deterministic=cfg.deterministic), kind, model.config, payload, PRISE_REFILL


def task_ids(cfg: EvaluateConfig, model_config, payload: dict) -> dict[str, int | None]:
    """Each task's id for a model with a task input (``num_tasks > 0``), from the task table of its demos: the
    registry name, or the env's own name (a LIBERO task's name in an imported dataset); None for a model without.

    Raises:
        FileNotFoundError: no dataset to read the table from.
        ValueError: a task not in the table.
    """
    if int(getattr(model_config, "num_tasks", 0) or 0) <= 0:
        return {t: None for t in cfg.tasks}
    from torchrl_skills.data import DemoDataset
    from torchrl_skills.envs.registry import dataset_task_name

    root = cfg.dataset
    if not root:
        saved = Path(payload["path"]).parent.parent / "config.json"
        try:
            root = json.loads(saved.read_text())["data"]["root"]
        except (OSError, KeyError, TypeError, json.JSONDecodeError):
            raise FileNotFoundError(f"the model reads a task id, and {saved} names no data.root to read the ids "
                                    "from; pass dataset=<its demo dataset>") from None
    if not Path(root, "metadata.json").is_file():
        raise FileNotFoundError(f"the model reads a task id, but there is no demo dataset at {root} to read the ids "
                                "from; pass dataset=<the demo dataset it was trained on>")
    table = {t["name"]: t["task_id"] for t in DemoDataset.open(root).metadata["tasks"]}
    out = {}
    for task in cfg.tasks:
        name = dataset_task_name(task, table)
        if name is None:
            raise ValueError(f"task {task!r} is not in the task table of {root} (tasks: {sorted(table)}), so the "
                             "model has no task id for it; pass dataset=<a dataset with it>")
        hit = table[name]
        if hit >= model_config.num_tasks:
            raise ValueError(f"task {task!r} has id {hit} in {root}, but the model knows {model_config.num_tasks} tasks")
        out[task] = int(hit)
    return out


# ---------------------------------------------------------------------------- the env
def make_task_env(task: str, cameras: tuple, image_size: int, max_steps: int, object_state_dim: int,
                  task_id: int | None, seed: int, policy):
    """The evaluation env of one registry task with the policy's recurrent transforms (picklable through
    :func:`functools.partial`). robosuite / MetaWorld: :func:`~torchrl_skills.training.make_eval_env`; LIBERO:
    :class:`~torchrl_skills.envs.libero.LiberoEnv` with the protocol's settle steps, ``max_steps`` and the task id."""
    from torchrl_skills.training import EvalConfig, make_eval_env

    ev = EvalConfig(task=task, num_rollouts=1, max_steps=max_steps, cameras=list(cameras), image_size=image_size,
                    object_state_dim=object_state_dim, seed=seed)
    return make_eval_env(ev, policy, task_id=task_id)


# ---------------------------------------------------------------------------- the job
def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({c: (json.dumps(r[c], sort_keys=True) if isinstance(r[c], dict) else r[c]) for c in CSV_COLUMNS})
    return buf.getvalue()


def main(cfg: EvaluateConfig) -> dict:
    """Evaluate; returns per-task success with rollout counts, Wilson intervals, mean lengths and faults."""
    from torchrl_skills.envs.registry import get_task
    from torchrl_skills.evaluation.distributed import ShardedEvaluator
    from torchrl_skills.evaluation.metrics import segment_statistics
    from torchrl_skills.evaluation.stats import wilson_interval
    from torchrl_skills.training import OptimConfig, start_run

    start = time.time()
    for task in cfg.tasks:  # every name before any work
        get_task(task)
    run_dir = start_run(cfg, optim=OptimConfig(num_threads=cfg.num_threads, device=cfg.device), run_dir=cfg.run_dir)
    actor, kind, model_config, payload, record_key = load_policy(cfg)
    ids = task_ids(cfg, model_config, payload)
    n, max_steps, seed = (cfg.protocol_value(k) for k in ("num_rollouts", "max_steps", "seed"))
    image_size, seeding = cfg.protocol_value("image_size"), PROTOCOLS[cfg.protocol]["seeding"]
    obj = int(getattr(model_config, "object_state_dim", 0)) if cfg.object_state_dim == -1 else cfg.object_state_dim
    rows, details = [], {}
    for task in cfg.tasks:
        t0 = time.time()
        make = partial(make_task_env, task, tuple(cfg.cameras), image_size, max_steps, obj, ids[task], seed)
        with ShardedEvaluator(make, workers=cfg.workers, backend=cfg.backend, address=cfg.ray_address) as ev:
            res = ev.evaluate(actor, n, seed=seed, max_steps=max_steps, deterministic=cfg.deterministic,
                              keep_key=record_key, seeding=seeding)
            ran_on = {"backend": ev.backend, "processes": len(ev.last_workers)}
        k = int(res.success.sum())
        low, high = wilson_interval(k, n)
        row = {"task": task, "kind": kind, "checkpoint": payload["path"], "epoch": int(payload.get("epoch", -1)),
               "protocol": cfg.protocol, "seed": seed, "num_rollouts": n, "successes": k, "success": k / n,
               "ci_low": low, "ci_high": high, "mean_length": res.mean_length, "faults": res.faults,
               "wall_time_s": round(time.time() - t0, 1)}
        rows.append(row)
        detail = {"rollout_success": res.success.tolist(), "rollout_length": res.length.tolist(),
                  "rollout_seeds": list(res.seeds), "task_id": ids[task], "ran_on": ran_on}
        if record_key == keys.SKILL_INDEX:
            seqs = [td[record_key] for td in res.data if td is not None]
            detail["rollout_segments"] = segment_statistics(seqs, num_skills=model_config.num_skills) if seqs else {}
        elif kind == "prise":
            from torchrl_skills.modules.prise import codes_per_token

            detail["rollout_codes_per_token"] = codes_per_token(td[record_key] for td in res.data if td is not None)
        details[task] = detail
        log.info("eval %s: %d/%d successes (%.2f, 95%% CI %.2f-%.2f), mean length %.1f%s", task, k, n, k / n, low,
                 high, res.mean_length, f", faults {res.faults}" if res.faults else "")
    mean = sum(r["success"] for r in rows) / len(rows)
    summary = {
        "kind": kind, "checkpoint": payload["path"], "epoch": int(payload.get("epoch", -1)), "protocol": cfg.protocol,
        "num_rollouts": n, "max_steps": max_steps, "seed": seed, "seeding": seeding, "image_size": image_size,
        "workers": cfg.workers, "mean_success": mean,
        "tasks": {r["task"]: {c: r[c] for c in ("num_rollouts", "successes", "success", "ci_low", "ci_high",
                                                "mean_length", "faults", "wall_time_s")} | details[r["task"]]
                  for r in rows},
        "eval_csv": str(run_dir / "eval.csv"), "eval_json": str(run_dir / "eval.json"),
        "wall_time_s": round(time.time() - start, 1),
    }
    _atomic_write(run_dir / "eval.csv", _csv(rows))
    _atomic_write(run_dir / "eval.json", json.dumps(json_safe(summary), indent=2, sort_keys=True) + "\n")
    return summary
