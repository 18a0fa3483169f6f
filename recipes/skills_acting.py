"""Can parameterized skills act on the tasks they were pretrained on? A study of skill-model variants against BC.

``torchrl-skills skills-acting --preset cpu`` (about 2 h on 2 cores; resumable by cell)

Collects (or reads) demos of the pretraining tasks, with ``train_demos`` training and ``val_demos`` validation
demos per task. Then, for each seed, it pretrains multitask BC (the reference) and every skill-model variant on
the training demos, and measures each one as a policy (:func:`~torchrl_skills.training.acting_report`):

* closed-loop success on the ``acting.tasks`` (pretraining tasks, in distribution), ``acting.num_rollouts`` rollouts
  per task from the same initial states for every method;
* teacher-forced action error and gripper agreement on the validation demos, π^A's use of the state (saturation
  of c, spreads within q's segments) and the mechanism scores of the pretrained q.

A variant is ``"name: key=value, key=value"`` over :class:`Variant`'s fields (``model.*``, ``loss.*``,
``pretrain.*``, ``deterministic``), e.g. ``"markov3: model.markov_dim=3"``. Each (method, seed) is one cell:
its result is written atomically to ``<run_dir>/cells/<method>__seed<seed>.json`` and a rerun skips it, so a
killed study resumes where it stopped, and several processes can share the cells (``methods=[...]`` /
``seeds=[...]``) before ``report_only=true`` aggregates.

Outputs: ``acting.csv`` (one row per method, seed and task), ``acting.md`` (the ablation table: success per task
pooled over seeds with its Wilson 95 % interval, the mean over seeds with a bootstrap interval over seeds, the
ratio to BC with its bootstrap interval and the paired test over (seed, task) cells, the teacher-forced scores) and
``acting.png``.

Choose defaults here, on the pretraining tasks and the validation demos, never on the held-out tasks' success.
"""
from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from torchrl_skills.modules.bc import BCModelConfig
from torchrl_skills.recipes.pretrain_skills import SkillLossConfig, _cpu_model, _model_config, _smoke_model
from torchrl_skills.utils.config import apply_overrides, json_safe, save_config
from torchrl_skills.evaluation.report import acting_study_summary, format_acting_study, plot_acting_study
from torchrl_skills.training import ActingConfig, DataConfig, LogConfig, OptimConfig

log = logging.getLogger(__name__)


def _suite_train() -> list[str]:
    from torchrl_skills.envs.registry import PAPER_A_SUITE

    return list(PAPER_A_SUITE["train"])


@dataclass
class Variant:
    """What a variant may change: the skill model, its loss, its pretraining, and how it acts."""

    model: object = field(default_factory=_model_config)
    """SkillModelConfig."""
    loss: SkillLossConfig = field(default_factory=SkillLossConfig)
    """Pretraining loss weights."""
    pretrain: OptimConfig = field(default_factory=OptimConfig)
    """Pretraining epochs, lr, ..."""
    deterministic: bool = True
    """Act with the mode of each distribution (False: sample k, z and the action)."""
    action: str = ""
    """Pin the action choice: "sample" (the reference code: π^Z's mean z, a sampled action, with
    deterministic=true) or "mode"; "" = follow deterministic."""

    def __post_init__(self):
        if self.action not in ("", "sample", "mode"):
            raise ValueError(f"variant action must be '', 'sample' or 'mode', got {self.action!r}")


def parse_variant(spec: str, base: Variant) -> tuple[str, Variant]:
    """``"name: key=value, key=value"`` → ``(name, base with the overrides)``.

    Examples:
        >>> name, v = parse_variant("m3: model.markov_dim=3, deterministic=false", Variant())
        >>> name, v.model.markov_dim, v.deterministic
        ('m3', 3, False)
    """
    name, sep, rest = spec.partition(":")
    name = name.strip()
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"variant {spec!r}: give it a name of letters, digits, '_' or '-' before ':' "
                         "(e.g. 'markov3: model.markov_dim=3')")
    if name == "bc":
        raise ValueError("variant name 'bc' is taken by the BC reference")
    overrides = [o.strip() for o in rest.split(",") if o.strip()] if sep else []
    return name, apply_overrides(copy.deepcopy(base), overrides)


@dataclass
class SkillsActingConfig:
    """skills-acting: demos of the pretraining tasks in, the closed-loop competence of skill variants against BC out."""

    run_dir: str = "runs/skills-acting"
    """Everything goes under this directory (demos/, cells/, one run directory per cell, the tables)."""
    demos: str = ""
    """An existing demo dataset of the pretraining tasks (empty = collect into <run_dir>/demos)."""
    tasks: list[str] = field(default_factory=_suite_train)
    """The pretraining tasks (registry names)."""
    demos_per_task: int = 12
    """Scripted demos collected per task: the first train_demos train, the next val_demos validate."""
    collect_seed: int = 0
    """Seed of the collection."""
    collect_horizon: int = 400
    """Step limit of a collection episode."""
    train_demos: int = 10
    """Training demos per task."""
    val_demos: int = 2
    """Validation demos per task (teacher-forced scores; the validation loss of every epoch)."""
    batch_size: int = 4
    """Episodes per pretraining batch."""
    base: Variant = field(default_factory=Variant)
    """The skill model, loss and pretraining every variant starts from."""
    variants: list[str] = field(default_factory=lambda: ["default:"])
    """The skill variants, ``"name: key=value, ..."`` over the fields of ``base`` (e.g. ``"m3: model.markov_dim=3"``)."""
    bc_model: BCModelConfig = field(default_factory=BCModelConfig)
    """The BC reference's model."""
    bc_pretrain: OptimConfig = field(default_factory=OptimConfig)
    """The BC reference's pretraining."""
    seeds: list[int] = field(default_factory=lambda: [95, 96, 97])
    """Seeds: every method is pretrained and evaluated once per seed."""
    methods: list[str] = field(default_factory=list)
    """Run only these methods ("bc" or variant names; empty = all)."""
    acting: ActingConfig = field(default_factory=lambda: ActingConfig(
        tasks=["robosuite/Lift", "robosuite/PickPlaceCan"], num_rollouts=40))
    """The closed-loop evaluation on pretraining tasks (the same initial states for every method)."""
    reference: str = "bc"
    """The method every variant is compared with."""
    target_ratio: float = 0.9
    """A variant "reaches BC" when its pooled success is at least this fraction of BC's."""
    bootstrap: int = 2000
    """Bootstrap resamples (seeds with replacement, then rollouts within each seed and task)."""
    report_only: bool = False
    """Train and evaluate nothing: aggregate the cells that exist (the missing ones are listed)."""
    log_backend: str = "none"
    """Logger of every pretraining run: "wandb" (offline), "csv" or "none"."""

    def __post_init__(self):
        self.tasks, self.seeds, self.variants, self.methods = (list(self.tasks), [int(s) for s in self.seeds],
                                                                list(self.variants), list(self.methods))
        if not self.tasks or not self.seeds or not self.variants:
            raise ValueError("tasks, seeds and variants must not be empty")
        if self.train_demos < 1 or self.val_demos < 0 or self.train_demos + self.val_demos > self.demos_per_task:
            raise ValueError(f"need 1 <= train_demos and train_demos + val_demos <= demos_per_task, got "
                             f"{self.train_demos} + {self.val_demos} > {self.demos_per_task}")
        names = [parse_variant(v, self.base)[0] for v in self.variants]
        if len(set(names)) != len(names):
            raise ValueError(f"variant names must be unique, got {names}")
        unknown = sorted(set(self.methods) - set(names) - {"bc"})
        if unknown:
            raise ValueError(f"methods {unknown} are neither 'bc' nor a variant ({names})")
        if self.reference not in {"bc", *names}:
            raise ValueError(f"reference must be 'bc' or a variant name, got {self.reference!r}")
        if not self.acting.tasks:
            raise ValueError("acting.tasks is empty: name the pretraining tasks to roll out (e.g. robosuite/Lift)")
        missing = sorted(set(self.acting.tasks) - set(self.tasks))
        if missing:
            raise ValueError(f"acting.tasks {missing} are not pretraining tasks ({self.tasks})")
        if self.log_backend not in ("wandb", "csv", "none"):
            raise ValueError(f"log_backend must be 'wandb', 'csv' or 'none', got {self.log_backend!r}")
        if not 0 < self.target_ratio <= 1:
            raise ValueError(f"target_ratio must be in (0, 1], got {self.target_ratio}")


def _cpu_base(num_tasks: int) -> Variant:
    """The ablation's base: the cpu model with DEPS's Markov π^A and Z = 2 (the library's default before the
    ablation chose the LSTM π^A and Z = 8), so that each variant names what it changes."""
    model = _cpu_model(num_tasks=num_tasks, object_state_dim=23)
    model.subpolicy, model.param_dim = "markov", 2
    return Variant(model=model,
                   pretrain=OptimConfig(epochs=150, lr=2e-3, checkpoint_every=50, grad_clip=1.0, num_threads=1))


#: the ablation of docs/results-skills.md ("Acting in distribution") on 10 demos per task: each variant changes
#: one thing of the base (DEPS's Markov π^A with normalised inputs), except lstm_z4, which combines two
CPU_VARIANTS = [
    "raw: model.normalize_inputs=false",
    "default:",
    "markov3: model.markov_dim=3",
    "lstm: model.subpolicy=lstm",
    "z4: model.param_dim=4",
    "lstm_z4: model.subpolicy=lstm, model.param_dim=4",
    "sets3: model.n_param_sets=3",
    "k10: model.num_skills=10",
    "switch: loss.switch_weight=0.1",
    "nomemory: model.prior_memory=false",
]
#: the same question on 30 demos per task and 200 epochs; the acting variants reuse lstm_z4's pretraining
CPU30_VARIANTS = [
    "default:",
    "lstm_z4: model.subpolicy=lstm, model.param_dim=4",
    "lstm_z8: model.subpolicy=lstm, model.param_dim=8",
    "lstm_z4_k10: model.subpolicy=lstm, model.param_dim=4, model.num_skills=10",
    "lstm_z4_sampled: model.subpolicy=lstm, model.param_dim=4, deterministic=false",
    "lstm_z4_refcode: model.subpolicy=lstm, model.param_dim=4, action=sample",
    # a deviation from the paper's information constraint (π^A sees the object state), for the diagnosis only
    "lstm_z8_cue: model.subpolicy=lstm, model.param_dim=8, model.subpolicy_object_cue=true",
]


def cpu() -> SkillsActingConfig:
    """The ablation on the cpu preset's pretraining data (the suite's 8 tasks, 10 training + 2 validation demos
    each, state features), 150 pretraining epochs, 3 seeds, 40 rollouts on Lift and on PickPlaceCan per method and
    seed; BC with the pipeline's cpu sizes as the reference."""
    train = _suite_train()
    base = _cpu_base(len(train))
    return SkillsActingConfig(
        tasks=train, base=base, variants=list(CPU_VARIANTS), bc_model=BCModelConfig.like(base.model),
        bc_pretrain=copy.deepcopy(base.pretrain),
        acting=ActingConfig(tasks=["robosuite/Lift", "robosuite/PickPlaceCan"], num_rollouts=40))


def cpu30() -> SkillsActingConfig:
    """The cpu ablation on 30 training demos per task (+ 2 validation), 200 pretraining epochs (skills and BC)."""
    cfg = cpu()
    cfg.run_dir = "runs/skills-acting-30"
    cfg.demos_per_task, cfg.train_demos = 32, 30
    cfg.variants = list(CPU30_VARIANTS)
    cfg.base.pretrain.epochs = cfg.bc_pretrain.epochs = 200
    return cfg


def smoke() -> SkillsActingConfig:
    """Seconds: Lift and Stack, 3 demos each (2 train + 1 validation), tiny models, 2 epochs, one seed, 2 variants,
    1 rollout of at most 8 steps on Lift."""
    model = _smoke_model(num_tasks=2)
    base = Variant(model=model, pretrain=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=2, num_threads=1))
    return SkillsActingConfig(
        run_dir="runs/smoke/skills-acting", tasks=["robosuite/Lift", "robosuite/Stack"], demos_per_task=3,
        train_demos=2, val_demos=1, batch_size=2, collect_horizon=200, base=base,
        variants=["default:", "markov3: model.markov_dim=3"], bc_model=BCModelConfig.like(model),
        bc_pretrain=copy.deepcopy(base.pretrain), seeds=[95],
        acting=ActingConfig(tasks=["robosuite/Lift"], num_rollouts=1, max_steps=8), bootstrap=100)


PRESETS = {"smoke": smoke, "cpu": cpu, "cpu30": cpu30}


# ----------------------------------------------------------------------------- cells
def _atomic_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(json_safe(obj), indent=1))
    os.replace(tmp, path)


def _demos(cfg: SkillsActingConfig) -> Path:
    if cfg.demos:
        return Path(cfg.demos)
    from torchrl_skills.envs.collect import collect_dataset

    root = Path(cfg.run_dir) / "demos"
    if not cfg.report_only:
        log.info("skills-acting: collecting %d demos of each of %d tasks into %s", cfg.demos_per_task, len(cfg.tasks), root)
        collect_dataset(root, cfg.tasks, cfg.demos_per_task, cameras=(), seed=cfg.collect_seed,
                        horizon=cfg.collect_horizon, resume=True)
    return root


def _run_cell(cfg: SkillsActingConfig, method: str, variant: Variant | None, seed: int, demos: Path) -> dict:
    """Pretrain one method with one seed, then measure it as a policy."""
    from torchrl_skills.data import DemoDataset
    from torchrl_skills.envs.registry import dataset_task_name
    from torchrl_skills.evaluation.acting import bc_acting_diagnostics
    from torchrl_skills.recipes import finetune_skills, pretrain_skills, train_bc
    from torchrl_skills.training import (
        acting_report, acting_tasks, closed_loop_success, open_demos, open_validation_demos,
    )

    start = time.time()
    names = {t["name"] for t in DemoDataset.open(demos).metadata["tasks"]}
    tasks = [dataset_task_name(t, names) or t for t in cfg.tasks]
    data = DataConfig(root=str(demos), tasks=tasks, num_demos=cfg.train_demos, val_demos=cfg.val_demos,
                      batch_size=cfg.batch_size)
    run_dir = Path(cfg.run_dir) / "train" / _training_id(cfg, method, variant) / f"seed{seed}"
    logcfg = LogConfig(run_dir=str(run_dir), backend=cfg.log_backend)
    acting = copy.deepcopy(cfg.acting)
    if method == "bc":
        tc = train_bc.TrainBCConfig(stage="pretrain", data=data, model=copy.deepcopy(cfg.bc_model),
                                    optim=dataclasses.replace(cfg.bc_pretrain, seed=seed), log=logcfg)
        train_bc.main(tc)
        actor, _ = train_bc.load_bc_model(run_dir)
        ds, val = open_demos(data), open_validation_demos(data)
        report = {"teacher_forced": {"bc": bc_acting_diagnostics(
            actor, (val if val is not None else ds).episode_loader(8, shuffle=False),
            arm_dim=cfg.bc_model.arm_dim, gripper=cfg.bc_model.gripper)}}
        tasks, evs = acting_tasks(acting, ds, task_ids=bool(cfg.bc_model.num_tasks))
        actor.eval()
        report["closed_loop"] = {"bc": closed_loop_success(lambda: actor, tasks, evs)}
    else:
        pc = pretrain_skills.PretrainSkillsConfig(
            data=data, model=copy.deepcopy(variant.model), loss=copy.deepcopy(variant.loss),
            optim=dataclasses.replace(variant.pretrain, seed=seed), log=logcfg, segmentation_demos=0,
            acting=ActingConfig(tasks=[]))
        out = pretrain_skills.main(pc)
        model, _ = finetune_skills.load_skill_model(run_dir)
        acting.deterministic, acting.skill_action = variant.deterministic, variant.action
        report = acting_report(model, acting, open_demos(data), open_validation_demos(data), label=method)
        report["mechanism"] = out["segments"].get("mechanism", {})
        report["vs_phases"] = {k: v for k, v in out["segments"].get("vs_phases", {}).items()
                               if isinstance(v, (int, float))}
    history = _history(run_dir)
    report.update(method=method, seed=seed, wall_time_s=round(time.time() - start, 1), val_loss=history)
    return report


def _training_id(cfg: SkillsActingConfig, method: str, variant: Variant | None) -> str:
    """The run directory name of what a method trains: variants that differ only in how they act share one
    pretraining (a rerun of pretrain-skills on a finished run directory just loads it)."""
    import hashlib

    from torchrl_skills.utils.config import config_to_dict

    if method == "bc":
        what = {"model": config_to_dict(cfg.bc_model), "pretrain": config_to_dict(cfg.bc_pretrain)}
    else:
        what = {k: config_to_dict(getattr(variant, k)) for k in ("model", "loss", "pretrain")}
    what.update(demos=cfg.demos or "collected", train=cfg.train_demos, val=cfg.val_demos, batch=cfg.batch_size)
    digest = hashlib.sha1(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{'bc' if method == 'bc' else 'skills'}-{digest}"


def _history(run_dir: Path) -> list:
    """(epoch, train loss, validation loss) of the run's last checkpoint."""
    import torch

    from torchrl_skills.utils.checkpoint import latest_checkpoint

    last = latest_checkpoint(run_dir / "checkpoints")
    if last is None:
        return []
    hist = torch.load(last, map_location="cpu", weights_only=False).get("history", [])
    return [[h["epoch"], h.get("loss"), h.get("val_loss")] for h in hist]


# ----------------------------------------------------------------------------- aggregation
CSV_COLUMNS = ("method", "seed", "task", "successes", "rollouts", "success", "ci_low", "ci_high", "max_steps",
               "mean_length", "arm_mse", "gripper_agreement", "c_saturated", "action_segment_std",
               "demo_action_segment_std", "final_val_loss")


def _rows(cells: list[dict]) -> list[dict]:
    rows = []
    for c in cells:
        m = c["method"]
        tf = c["teacher_forced"][m]
        # the acting path: the prior (π^K, π^Z) for skills, the policy itself for BC
        arm = tf.get("prior_arm_mse", tf.get("arm_mse"))
        grip = tf.get("prior_gripper_agreement", tf.get("gripper_agreement"))
        val = c.get("val_loss") or [[None, None, None]]
        for task, r in c["closed_loop"][m]["tasks"].items():
            rows.append({"method": m, "seed": c["seed"], "task": task, "successes": r["successes"],
                         "rollouts": r["rollouts"], "success": r["success"], "ci_low": r["ci"][0], "ci_high": r["ci"][1],
                         "max_steps": r["max_steps"], "mean_length": r["mean_length"], "arm_mse": arm,
                         "gripper_agreement": grip, "c_saturated": tf.get("c_saturated"),
                         "action_segment_std": tf.get("prior_action_segment_std"),
                         "demo_action_segment_std": tf.get("demo_action_segment_std"), "final_val_loss": val[-1][2]})
    return rows


# the ablation's statistics, table and figure live in torchrl_skills.evaluation.report
summarize = acting_study_summary
format_table = format_acting_study
plot = plot_acting_study


def main(cfg: SkillsActingConfig) -> dict:
    """Run the missing cells, then write the tables and the figure; returns the summary per method."""
    from torchrl_skills.utils.run import progress

    start = time.time()
    run = Path(cfg.run_dir)
    save_config(cfg, run / "config.json")
    demos = _demos(cfg)
    variants = dict(parse_variant(v, cfg.base) for v in cfg.variants)
    methods = cfg.methods or ["bc"] + list(variants)
    cells_dir = run / "cells"
    todo = [(m, s) for s in cfg.seeds for m in methods]
    missing = []
    bar = progress(todo, desc="skills-acting cells", leave=False)
    for i, (method, seed) in enumerate(bar):
        path = cells_dir / f"{method}__seed{seed}.json"
        if path.is_file():
            continue
        if cfg.report_only:
            missing.append(path.stem)
            continue
        t0 = time.time()
        cell = _run_cell(cfg, method, variants.get(method), seed, demos)
        _atomic_json(path, cell)
        res = cell["closed_loop"][method]["pooled"]
        log.info("skills-acting cell %d/%d %s seed %d: %d/%d in distribution (%.0f s)", i + 1, len(todo), method, seed,
                 res["successes"], res["rollouts"], time.time() - t0)
    cells = [json.loads(p.read_text()) for p in sorted(cells_dir.glob("*.json"))] if cells_dir.is_dir() else []
    known = {"bc", *variants}
    cells = [c for c in cells if c["method"] in known and int(c["seed"]) in cfg.seeds]
    rows = _rows(cells)
    summary = summarize(rows, reference=cfg.reference, n_boot=cfg.bootstrap) if rows else {}
    out = {"summary": summary, "missing_cells": missing, "outputs": {}}
    if rows:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k) for k in CSV_COLUMNS})
        tmp = run / ".acting.csv.tmp"
        tmp.write_text(buf.getvalue())
        os.replace(tmp, run / "acting.csv")
        text = format_table(summary, rows, reference=cfg.reference, target=cfg.target_ratio)
        md = ["# skills-acting: closed loop on the pretraining tasks", "",
              f"Tasks rolled out: {', '.join(cfg.acting.tasks)}; {cfg.acting.num_rollouts} rollouts per task and "
              f"seed; seeds {cfg.seeds}; demos `{demos}` ({cfg.train_demos} training + {cfg.val_demos} validation per "
              "task).", "",
              format_table(summary, rows, reference=cfg.reference, target=cfg.target_ratio, markdown=True), ""]
        variants_md = [f"- `{name}`: {spec.partition(':')[2].strip() or '(the base)'}"
                       for name, spec in ((parse_variant(v, cfg.base)[0], v) for v in cfg.variants)]
        md += ["Variants (overrides of the base):", ""] + variants_md + [""]
        if missing:
            md += [f"**Partial**: {len(missing)} cells missing: {', '.join(missing)}.", ""]
        tmp = run / ".acting.md.tmp"
        tmp.write_text("\n".join(md))
        os.replace(tmp, run / "acting.md")
        plot(summary, run / "acting.png", reference=cfg.reference)
        log.info("skills-acting:\n%s", text)
        out["table"] = text
        out["outputs"] = {n: str(run / n) for n in ("acting.csv", "acting.md", "acting.png")}
    if missing:
        log.info("skills-acting: %d cells missing: %s", len(missing), ", ".join(missing))
    out["wall_time_s"] = round(time.time() - start, 1)
    return out
