"""Paper A end to end on robosuite: collect demos → pretrain skills → finetune on a held-out task → BC baselines.

``torchrl-skills skills-pipeline --preset cpu``

1. Collects scripted-expert demos (torchrl_skills.envs.experts) of the pretraining tasks and of one held-out task
   into one :class:`~torchrl_skills.data.DemoDataset` (skipped when the dataset is already there).
2. Pretrains the skill model and the multitask BC policy on the pretraining tasks (once, or once per seed).
3. For each seed, finetunes on the held-out task: parameterized skills, BC from its pretraining, and BC without
   pretraining ("BC (untrained)"), evaluating R closed-loop rollouts in the real env every ``eval.every`` epochs.
4. Writes ``results.csv`` (method × task × seed × epoch), ``results.md`` (Table-1-style: mean success over seeds
   and evaluated epochs, T-CV where there are several held-out tasks, S-CV across seeds), ``success_curve.png``
   (Figure 1) and ``segmentation.png`` (Figure 2: argmax q(k_t) over demos of every task).

Every stage resumes from its own checkpoints, so re-running a killed pipeline continues where it stopped.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §4 (protocol), Table 1,
    Figures 1 and 2.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchrl_skills import keys
from torchrl_skills.modules.bc import BCModelConfig
from torchrl_skills.recipes import finetune_skills, pretrain_skills, train_bc
from torchrl_skills.recipes.pretrain_skills import SkillLossConfig, _cpu_model, _model_config, _smoke_model
from torchrl_skills.utils import save_config
from torchrl_skills.utils.training import DataConfig, EvalConfig, LogConfig, OptimConfig, PadObservation

log = logging.getLogger(__name__)


@dataclass
class CollectConfig:
    """Scripted-expert demo collection."""

    train_tasks: list[str] = field(default_factory=lambda: ["Stack", "PickPlaceCan", "PickPlaceMilk"])
    """robosuite pretraining tasks (names in torchrl_skills.envs.registry)."""
    heldout_task: str = "Lift"
    """The unseen task to finetune and evaluate on."""
    demos_per_task: int = 10
    """Successful expert demos collected per task (pretraining tasks and the held-out task)."""
    heldout_demos: int = 0
    """Finetune on the first N demos of the held-out task (0 = all of them)."""
    horizon: int = 300
    """Step limit of a collection episode (failed ones are dropped)."""
    cameras: list[str] = field(default_factory=list)
    """Cameras rendered into the demos (empty = state only)."""
    image_size: int = 48
    """Rendered image size."""
    object_state_dim: int = 23
    """object_state zero-padded to this width (Lift 10, PickPlace* 14, Stack 23)."""
    variation: str = "default"
    """Expert variation: "default", "diverse" or a style name (torchrl_skills.envs.experts.variations)."""
    noise: float = 0.0
    """Std of the expert's action noise."""
    seed: int = 0
    """Collection seed (env placements and expert)."""

    def __post_init__(self):
        self.train_tasks = list(self.train_tasks)
        self.cameras = list(self.cameras)
        if not self.train_tasks:
            raise ValueError("collect.train_tasks is empty; give at least one pretraining task")
        if self.heldout_task in self.train_tasks:
            raise ValueError(f"collect.heldout_task {self.heldout_task!r} is also a pretraining task")
        if self.demos_per_task < 1:
            raise ValueError(f"collect.demos_per_task must be >= 1, got {self.demos_per_task}")
        if not 0 <= self.heldout_demos <= self.demos_per_task:
            raise ValueError(
                f"collect.heldout_demos must be in [0, demos_per_task={self.demos_per_task}], got {self.heldout_demos}"
            )


@dataclass
class SkillsPipelineConfig:
    """skills-pipeline: demos → skills vs BC on a held-out task, over seeds."""

    run_dir: str = "runs/skills-pipeline"
    """Everything goes under this directory (demos/, stage run dirs, results)."""
    demos: str = ""
    """Use this existing demo dataset instead of collecting one into <run_dir>/demos (task names = registry names)."""
    collect: CollectConfig = field(default_factory=CollectConfig)
    """Demo collection."""
    skill_model: object = field(default_factory=_model_config)
    """SkillModelConfig."""
    bc_model: BCModelConfig = field(default_factory=BCModelConfig)
    """BC policy config (same encoder inputs as the skill model)."""
    skill_loss: SkillLossConfig = field(default_factory=SkillLossConfig)
    """Pretraining loss weights."""
    finetune_loss: SkillLossConfig = field(default_factory=lambda: SkillLossConfig(kl_k_weight=0.0, kl_z_weight=0.0))
    """Finetuning loss weights (DEPS: KL weights 0)."""
    pretrain: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, checkpoint_every=5))
    """Pretraining epochs/lr (both methods)."""
    finetune: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, checkpoint_every=5))
    """Finetuning epochs/lr (all methods)."""
    pretrain_batch_size: int = 3
    """Episodes per pretraining batch (paper: 3)."""
    finetune_batch_size: int = 2
    """Episodes per finetuning batch (paper: 2)."""
    seeds: list[int] = field(default_factory=lambda: [95, 96, 97])
    """Seeds (paper: 95, 96, 97)."""
    pretrain_per_seed: bool = True
    """Pretrain once per seed (paper); False pretrains once with the first seed and varies only finetuning."""
    methods: list[str] = field(default_factory=lambda: ["skills", "bc", "bc_untrained"])
    """Which methods to run."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Closed-loop evaluation (task is set to the held-out task)."""
    log_backend: str = "wandb"
    """Logger of every stage: "wandb" (offline), "csv" or "none"."""

    def __post_init__(self):
        self.seeds = [int(s) for s in self.seeds]
        self.methods = list(self.methods)
        if not self.seeds:
            raise ValueError("seeds is empty")
        bad = sorted(set(self.methods) - {"skills", "bc", "bc_untrained"})
        if bad:
            raise ValueError(f"unknown methods {bad}; valid: skills, bc, bc_untrained")
        if self.log_backend not in ("wandb", "csv", "none"):
            raise ValueError(f"log_backend must be 'wandb', 'csv' or 'none', got {self.log_backend!r}")


def _cpu_sizes(num_tasks: int, obj: int):
    skill = _cpu_model(num_tasks=num_tasks, object_state_dim=obj)
    return skill, BCModelConfig.like(skill)


def smoke() -> SkillsPipelineConfig:
    """About a minute: 2 tiny tasks' demos, 1 seed... for tests (real robosuite collection, state only)."""
    skill = _smoke_model(num_tasks=2)
    return SkillsPipelineConfig(
        run_dir="runs/smoke/skills-pipeline",
        collect=CollectConfig(train_tasks=["Stack"], heldout_task="Lift", demos_per_task=1, horizon=200),
        skill_model=skill, bc_model=BCModelConfig.like(skill),
        pretrain=OptimConfig(epochs=1, lr=1e-3, checkpoint_every=1), finetune=OptimConfig(epochs=1, lr=1e-3, checkpoint_every=1),
        pretrain_batch_size=2, finetune_batch_size=1, seeds=[95], pretrain_per_seed=False,
        eval=EvalConfig(num_rollouts=1, max_steps=5, cameras=[], object_state_dim=23, every=1),
        log_backend="none",
    )


def cpu() -> SkillsPipelineConfig:
    """10-20 min on a 2-core CPU (8.5 min measured at load 5, 19 min at load 11): state features (proprio + padded object state + task id), Lift held out.

    Collect 12 demos each of Stack / PickPlaceCan / PickPlaceMilk (pretraining) and Lift (held out); pretrain each
    method once (30 epochs), finetune on Lift with 3 seeds (150 epochs = 900 steps of batch 2), 6 rollouts
    (<= 100 steps) after finetuning epochs 50, 100 and 150. GMM std floor 0.05 (see BCModelConfig.min_scale).
    """
    skill, bc = _cpu_sizes(num_tasks=4, obj=23)
    return SkillsPipelineConfig(
        run_dir="runs/skills-pipeline",
        collect=CollectConfig(demos_per_task=12, horizon=300),
        skill_model=skill, bc_model=bc,
        pretrain=OptimConfig(epochs=30, lr=2e-3, checkpoint_every=10, grad_clip=1.0, num_threads=1),
        finetune=OptimConfig(epochs=150, lr=3e-3, checkpoint_every=50, grad_clip=1.0, num_threads=1),
        pretrain_batch_size=4, finetune_batch_size=2, seeds=[95, 96, 97], pretrain_per_seed=False,
        eval=EvalConfig(num_rollouts=6, max_steps=100, cameras=[], object_state_dim=23, every=50),
    )


def paper() -> SkillsPipelineConfig:
    """Paper A's sizes and protocol (GPU): two 128-px cameras, ResNet-18, 1024-wide nets, 50 demos per task,
    20 + 20 epochs, 3 seeds pretrained separately, 20 rollouts of <= 600 steps after every finetuning epoch."""
    return SkillsPipelineConfig(
        collect=CollectConfig(demos_per_task=50, horizon=600, cameras=["agentview", "robot0_eye_in_hand"],
                              image_size=128, variation="diverse"),
        skill_model=_model_config(num_tasks=4), bc_model=BCModelConfig(num_tasks=4),
        pretrain=OptimConfig(epochs=20, lr=3e-4, checkpoint_every=5, device="cuda"),
        finetune=OptimConfig(epochs=20, lr=3e-4, checkpoint_every=5, device="cuda"),
        eval=EvalConfig(num_rollouts=20, max_steps=600, image_size=128, every=1),
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


# ----------------------------------------------------------------------------- stage 1: demos
def collect_demos(cfg: CollectConfig, root: Path) -> dict:
    """Collect the demos of every task into ``root`` with :func:`torchrl_skills.envs.collect.collect_dataset`.

    One dataset (one task table, task names = registry names such as ``"robosuite/Lift"``), ``demos_per_task``
    successful expert episodes of each pretraining task and of the held-out task. A finished collection with the
    same settings is reused; an interrupted one is resumed.
    """
    from torchrl_skills.envs.collect import collect_dataset

    tasks = [_registry_name(t) for t in cfg.train_tasks + [cfg.heldout_task]]
    start = time.time()
    out = collect_dataset(
        root, tasks, cfg.demos_per_task, cameras=tuple(cfg.cameras), image_size=cfg.image_size, noise=cfg.noise,
        variation=None if cfg.variation == "default" else cfg.variation, seed=cfg.seed, horizon=cfg.horizon,
        object_state_dim=cfg.object_state_dim, resume=True,
    )
    out["wall_time_s"] = round(time.time() - start, 1)
    return out


def _registry_name(task: str) -> str:
    from torchrl_skills.envs.registry import get_task

    return get_task(task).name


# ----------------------------------------------------------------------------- stages 2-4
def _eval_cfg(cfg: SkillsPipelineConfig) -> EvalConfig:
    from torchrl_skills.envs.registry import get_task

    ev = copy.deepcopy(cfg.eval)
    ev.task = get_task(cfg.collect.heldout_task).name
    ev.dataset_task = ev.task
    ev.cameras = list(cfg.collect.cameras)
    ev.image_size = cfg.collect.image_size
    ev.object_state_dim = cfg.collect.object_state_dim
    return ev


def _optim(o: OptimConfig, seed: int) -> OptimConfig:
    o = copy.deepcopy(o)
    o.seed = seed
    return o


def main(cfg: SkillsPipelineConfig) -> dict:
    """Run the whole pipeline; returns the Table-1-style summary per method and the paths of the outputs."""
    from torchrl_skills.evaluation.metrics import ResultsTable
    from torchrl_skills.evaluation.plots import plot_success_curve

    start = time.time()
    run = Path(cfg.run_dir)
    save_config(cfg, run / "config.json")
    timings: dict = {}
    t0 = time.time()
    if cfg.demos:
        demos = Path(cfg.demos)
        collected = {"root": str(demos), "collected": False}
    else:
        demos = run / "demos"
        collected = collect_demos(cfg.collect, demos)
        collected["collected"] = True
    timings["collect_s"] = round(time.time() - t0, 1)
    data = lambda tasks, bs, n=0: DataConfig(  # noqa: E731
        root=str(demos), tasks=[_registry_name(t) for t in tasks], batch_size=bs, num_demos=n)
    held = _registry_name(cfg.collect.heldout_task)
    ev = _eval_cfg(cfg)
    pre_seeds = cfg.seeds if cfg.pretrain_per_seed else cfg.seeds[:1]

    # --- pretraining
    pre = {"skills": {}, "bc": {}}
    t0 = time.time()
    for seed in pre_seeds:
        if "skills" in cfg.methods:
            pc = pretrain_skills.PretrainSkillsConfig(
                data=data(cfg.collect.train_tasks, cfg.pretrain_batch_size), model=copy.deepcopy(cfg.skill_model),
                loss=copy.deepcopy(cfg.skill_loss), optim=_optim(cfg.pretrain, seed),
                log=LogConfig(run_dir=str(run / "pretrain-skills" / f"seed{seed}"), backend=cfg.log_backend),
                segmentation_demos=0,
            )
            pre["skills"][seed] = pretrain_skills.main(pc)
        if "bc" in cfg.methods:
            bc = train_bc.TrainBCConfig(
                stage="pretrain", data=data(cfg.collect.train_tasks, cfg.pretrain_batch_size),
                model=copy.deepcopy(cfg.bc_model), optim=_optim(cfg.pretrain, seed),
                log=LogConfig(run_dir=str(run / "pretrain-bc" / f"seed{seed}"), backend=cfg.log_backend),
            )
            pre["bc"][seed] = train_bc.main(bc)
    timings["pretrain_s"] = round(time.time() - t0, 1)

    # --- finetuning + evaluation
    table = ResultsTable()
    finetune_out: dict = {m: {} for m in cfg.methods}
    t0 = time.time()
    for seed in cfg.seeds:
        pseed = seed if cfg.pretrain_per_seed else pre_seeds[0]
        if "skills" in cfg.methods:
            fc = finetune_skills.FinetuneSkillsConfig(
                pretrained=str(run / "pretrain-skills" / f"seed{pseed}"), data=data([held], cfg.finetune_batch_size, cfg.collect.heldout_demos),
                loss=copy.deepcopy(cfg.finetune_loss), optim=_optim(cfg.finetune, seed), eval=copy.deepcopy(ev),
                log=LogConfig(run_dir=str(run / "finetune" / "skills" / f"seed{seed}"), backend=cfg.log_backend),
            )
            finetune_out["skills"][seed] = finetune_skills.main(fc)
        for method in ("bc", "bc_untrained"):
            if method not in cfg.methods:
                continue
            tc = train_bc.TrainBCConfig(
                stage="finetune", init_from=str(run / "pretrain-bc" / f"seed{pseed}") if method == "bc" else "",
                data=data([held], cfg.finetune_batch_size, cfg.collect.heldout_demos), model=copy.deepcopy(cfg.bc_model),
                optim=_optim(cfg.finetune, seed), eval=copy.deepcopy(ev), method=method,
                log=LogConfig(run_dir=str(run / "finetune" / method / f"seed{seed}"), backend=cfg.log_backend),
            )
            finetune_out[method][seed] = train_bc.main(tc)
    timings["finetune_eval_s"] = round(time.time() - t0, 1)
    for method in cfg.methods:
        for seed, out in finetune_out[method].items():
            table.extend(ResultsTable.from_csv(out["results_csv"]))
    table.to_csv(run / "results.csv")

    # --- figures and table
    summary = {m: table.summary(m) for m in table.methods()} if len(table) else {}
    if len(table):
        plot_success_curve(table, run / "success_curve.png", title=f"Held-out {held}: success vs finetuning epoch")
    seg = {}
    if "skills" in cfg.methods:
        seg = _segmentation(run / "pretrain-skills" / f"seed{pre_seeds[0]}", demos, cfg, run / "segmentation.png")
    rollout_segments = {s: o.get("rollout_segments", {}) for s, o in finetune_out.get("skills", {}).items()}
    text = _results_markdown(cfg, table, summary, seg, rollout_segments, timings, collected)
    tmp = run / "results.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, run / "results.md")
    log.info("skills-pipeline results:\n%s", table.format_summary() if len(table) else "(no evaluations)")
    timings["total_s"] = round(time.time() - start, 1)
    return {
        "summary": {m: {k: v for k, v in s.items()} for m, s in summary.items()},
        "table": table.format_summary() if len(table) else "",
        "pretrain_segments": seg,
        "rollout_segments": rollout_segments,
        "timings": timings,
        "demos": collected,
        "outputs": {name: str(run / name) for name in ("results.csv", "results.md", "success_curve.png", "segmentation.png")},
    }


def _segmentation(pretrain_dir: Path, demos: Path, cfg: SkillsPipelineConfig, path: Path) -> dict:
    """Figure 2 from the pretrained skill model over demos of every task (held-out task included)."""
    from torchrl_skills.data import DemoDataset

    model, _ = finetune_skills.load_skill_model(pretrain_dir)
    ds = DemoDataset.open(demos)
    stats = pretrain_skills.segmentation_report(model, ds, path.parent, num_demos=len(cfg.collect.train_tasks) + 1,
                                                name=path.name)
    return stats


def _fmt(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _results_markdown(cfg, table, summary, seg, rollout_segments, timings, collected) -> str:
    held = cfg.collect.heldout_task
    lines = [
        f"# skills-pipeline results (held-out task: {held})", "",
        f"Pretraining tasks: {', '.join(cfg.collect.train_tasks)}; seeds: {cfg.seeds}; "
        f"{cfg.eval.num_rollouts} rollouts per evaluation.", "",
        "| method | mean success | S-CV | T-CV | final-epoch success (per seed) |", "|---|---|---|---|---|",
    ]
    for m, s in summary.items():
        rows = table.filter(method=m)
        last = max(r.epoch for r in rows.records)
        finals = [r.success for r in rows.records if r.epoch == last]
        lines.append(f"| {m} | {s['mean_success']:.2f} | {_fmt(s['s_cv'])} | {_fmt(s['t_cv'])} | "
                     f"{', '.join(f'{x:.2f}' for x in finals)} |")
    lines += ["", "Mean success averages seeds and evaluated finetuning epochs (Table 1's convention); T-CV needs "
              "several held-out tasks (n/a with one).", ""]
    if seg:
        lines += ["## Skill segmentation of the demos (pretrained q, argmax k)", "",
                  f"mean segment length {seg['mean_segment_length']:.1f} steps, {seg['segments_per_episode']:.1f} "
                  f"segments per demo, {seg['skills_used']} skills used, usage "
                  f"{[round(u, 2) for u in seg['usage']]}", ""]
    for s, st in rollout_segments.items():
        if st:
            lines.append(f"- closed-loop skills, seed {s}: mean segment length {st['mean_segment_length']:.1f}, "
                         f"{st['skills_used']} skills used")
    lines += ["", f"Timings (s): {json.dumps(timings)}", ""]
    return "\n".join(lines)
