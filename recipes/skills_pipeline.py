"""Paper A end to end: demos → pretrain skills and BC → finetune on held-out tasks → Table 1.

``torchrl-skills skills-pipeline --preset cpu`` (robosuite, about 25 min on 2 cores), ``--preset table1`` (the full
Table-1 protocol at CPU scale on robosuite, <= 150 min) or ``--preset libero90`` (Paper A's own benchmark and
protocol on LIBERO-90, for GPUs, run in the LIBERO profile: ``scripts/with_libero.sh``; ``--preset libero-smoke``
is its CPU-sized form).

1. Collects scripted-expert demos (torchrl_skills.envs.experts) of the pretraining tasks and of the held-out tasks
   into one :class:`~torchrl_skills.data.DemoDataset`, with the task-agnostic slot object state and the expert's
   phase per step (skipped when the dataset is already there). With ``libero_dir`` it imports the LIBERO HDF5 files
   of those tasks instead (:func:`~torchrl_skills.data.import_libero`).
2. Pretrains the skill model and the multitask BC policy on the pretraining tasks (once, or once per seed), with
   checkpoints at the pretraining sizes (PT) of ``pretrain_epochs``.
3. For each seed, held-out task and PT, finetunes: parameterized skills, BC from its pretraining, and BC without
   pretraining ("BC (untrained)"), evaluating R closed-loop rollouts in the real env every ``eval.every`` epochs.
   Each (seed, task, method, PT) cell has its own run directory and is reused when rerun.
4. Writes ``results.csv`` (method × task × seed × epoch), ``results.md`` (Table 1: per-task success, mean, T-CV,
   S-CV with bootstrap 95 % intervals, the paired test of skills against BC, the segmentation scores against the
   expert phases and the mechanism checks), ``success_curve.png`` (Figure 1) and ``segmentation.png`` (Figure 2:
   argmax q(k_t) over demos of every task, expert phases underneath).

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


from torchrl_skills import keys
from torchrl_skills.modules.bc import BCModelConfig
from torchrl_skills.recipes import finetune_prise, finetune_skills, pretrain_prise, pretrain_skills, train_bc
from torchrl_skills.recipes._jobs import run_jobs
from torchrl_skills.recipes.pretrain_skills import SkillLossConfig, _cpu_model, _model_config, _smoke_model, paper_optim
from torchrl_skills.utils import save_config
from torchrl_skills.training import ActingConfig, DataConfig, EvalConfig, LogConfig, OptimConfig
from torchrl_skills.evaluation.report import (
    compare_to_reference, format_acting, format_comparison, format_table1, paired_tests, results_markdown,
    table_summaries,
)

log = logging.getLogger(__name__)


def _prise_model_config(**kw):
    from torchrl_skills.modules.prise import PriseModelConfig

    return PriseModelConfig(**kw)


def _prise_loss_config(**kw):
    return pretrain_prise.PriseLossConfig(**kw)


def _prise_bpe_config(**kw):
    return pretrain_prise.BPEConfig(**kw)


def _suite(split: str) -> list[str]:
    from torchrl_skills.envs.registry import PAPER_A_SUITE

    return list(PAPER_A_SUITE[split])


@dataclass
class CollectConfig:
    """Scripted-expert demo collection."""

    train_tasks: list[str] = field(default_factory=lambda: _suite("train"))
    """robosuite pretraining tasks (names in torchrl_skills.envs.registry; default: the suite's 8 train tasks)."""
    heldout_tasks: list[str] = field(default_factory=lambda: _suite("test"))
    """The unseen tasks, finetuned and evaluated one at a time (default: the suite's 4 held-out variations)."""
    demos_per_task: int = 10
    """Successful expert demos collected per task (pretraining and held-out tasks)."""
    heldout_demos: int = 0
    """Finetune on the first N demos of each held-out task (0 = all of them)."""
    horizon: int = 300
    """Step limit of a collection episode (failed ones are dropped)."""
    cameras: list[str] = field(default_factory=list)
    """Cameras rendered into the demos (empty = state only)."""
    image_size: int = 48
    """Rendered image size."""
    object_state_layout: str = "slots"
    """"slots": the task-agnostic 23-d object state (same slot = same meaning in every task); "raw": robosuite's
    own per-task vector zero-padded to 23."""
    variation: str = "default"
    """Expert variation: "default", "diverse" or a style name (torchrl_skills.envs.experts.variations)."""
    noise: float = 0.0
    """Std of the expert's action noise."""
    seed: int = 0
    """Collection seed (env placements and expert)."""

    def __post_init__(self):
        self.train_tasks = list(self.train_tasks)
        self.heldout_tasks = list(self.heldout_tasks)
        self.cameras = list(self.cameras)
        if not self.train_tasks:
            raise ValueError("collect.train_tasks is empty; give at least one pretraining task")
        if not self.heldout_tasks:
            raise ValueError("collect.heldout_tasks is empty; give at least one held-out task")
        both = sorted(set(self.heldout_tasks) & set(self.train_tasks))
        if both:
            raise ValueError(f"collect.heldout_tasks {both} are also pretraining tasks")
        if self.demos_per_task < 1:
            raise ValueError(f"collect.demos_per_task must be >= 1, got {self.demos_per_task}")
        if not 0 <= self.heldout_demos <= self.demos_per_task:
            raise ValueError(
                f"collect.heldout_demos must be in [0, demos_per_task={self.demos_per_task}], got {self.heldout_demos}"
            )
        if self.object_state_layout not in ("slots", "raw"):
            raise ValueError(f"collect.object_state_layout must be 'slots' or 'raw', got {self.object_state_layout!r}")


METHODS = ("skills", "bc", "bc_untrained", "prise")


@dataclass
class SkillsPipelineConfig:
    """skills-pipeline: demos → skills vs BC on held-out tasks, over seeds (Paper A's Table-1 protocol)."""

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
    prise_model: object = field(default_factory=_prise_model_config)
    """PriseModelConfig (same encoder inputs as the skill model)."""
    prise_loss: object = field(default_factory=_prise_loss_config)
    """PRISE stage-I loss weights (PriseLossConfig)."""
    prise_bpe: object = field(default_factory=_prise_bpe_config)
    """PRISE stage-II vocabulary (BPEConfig)."""
    prise_pretrain: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5))
    """PRISE pretraining epochs/lr (its checkpoints must include the pretrain_epochs; PRISE: lr 1e-4)."""
    prise_finetune: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5))
    """PRISE token-policy finetuning epochs/lr."""
    skill_loss: SkillLossConfig = field(default_factory=SkillLossConfig)
    """Pretraining loss weights."""
    finetune_loss: SkillLossConfig = field(default_factory=lambda: SkillLossConfig(kl_k_weight=0.0, kl_z_weight=0.0, norm_weight=0.0))
    """Finetuning loss weights (DEPS: KL weights 0, no norm penalty)."""
    pretrain: OptimConfig = field(default_factory=lambda: OptimConfig(epochs=20, checkpoint_every=5))
    """Pretraining epochs/lr (both methods)."""
    pretrain_epochs: list[int] = field(default_factory=list)
    """Pretraining-set sizes of Table 1 (PT): finetune from the pretraining checkpoints of these epochs (each must
    be a checkpoint epoch); empty = the last checkpoint only."""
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
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    """Which methods to run."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Closed-loop evaluation (task set to each held-out task; max_steps capped by the task's horizon)."""
    compare: list[str] = field(default_factory=lambda: ["skills", "bc"])
    """The two methods of the paired test (over (task, seed) cells, at each PT)."""
    bootstrap: int = 2000
    """Bootstrap resamples of the 95 % intervals (seeds within task, rollouts within cell)."""
    log_backend: str = "wandb"
    """Logger of every stage: "wandb" (offline), "csv" or "none"."""
    libero_dir: str = ""
    """A directory of LIBERO HDF5 files (``<TASK>_demo.hdf5``, e.g. LIBERO's ``libero_90/``): stage 1 imports the
    files of collect.train_tasks and collect.heldout_tasks (``libero/<suite>/<TASK>``) into <run_dir>/demos
    instead of collecting robosuite demos (empty = collect)."""
    train_demos: int = 0
    """Pretrain on the first N demos of each pretraining task (0 = all; LIBERO: 45)."""
    val_demos: int = 0
    """The next N demos of each task after the training ones (train_demos, collect.heldout_demos) are validation
    demos: pretraining and finetuning log their loss after every epoch (val/*), and the segmentation figure and
    scores use them (LIBERO: 5, demos 45-49; 0 = none)."""
    prise_pretrain_epochs: list[int] = field(default_factory=list)
    """PRISE's pretraining sizes, matched by position to pretrain_epochs (e.g. the same fractions of a shorter
    pretraining); its rows are labelled with its own epochs. Empty = pretrain_epochs."""
    finetune_demos: list[int] = field(default_factory=list)
    """The demo-count curve: finetune every method also on the first N demos of each held-out task, for each N
    here (e.g. [1, 3, 5, 10]); rows ``<method>@<N>demos``, paired tests at each N and ``demo_curve.png``. N equal
    to collect.heldout_demos is the main table's cell (reused). Empty = no curve."""
    workers: int = 1
    """Processes that run the pretraining runs and the finetuning cells side by side (each single-threaded; 2 on a
    2-core machine). Results do not depend on it: each run seeds itself and writes only its own directory."""
    report_only: bool = False
    """Train and evaluate nothing: write the table from the cells that have finished (a progress report of a long
    run, e.g. while other processes run the missing cells); the missing cells are listed."""
    compare_to: str = ""
    """A reference run's results.csv (e.g. the docs' run on another machine): the rows of this run (method x task,
    and each method's mean) that fall outside the reference's 95 % intervals are listed in results.md and the
    log (empty = no comparison)."""
    acting: ActingConfig = field(default_factory=ActingConfig)
    """The acting diagnostics of the pretrained skills and BC (no finetuning), beside Table 1: closed loop on
    acting.tasks (pretraining tasks, in distribution, the same initial states for both), teacher-forced scores on
    the validation demos (else the training demos) and π^A's use of the state."""

    def __post_init__(self):
        self.seeds = [int(s) for s in self.seeds]
        self.methods = list(self.methods)
        self.pretrain_epochs = [int(e) for e in self.pretrain_epochs]
        self.prise_pretrain_epochs = [int(e) for e in self.prise_pretrain_epochs]
        self.compare = list(self.compare)
        self.finetune_demos = sorted({int(n) for n in self.finetune_demos})
        if not self.seeds:
            raise ValueError("seeds is empty")
        bad = sorted(set(self.methods) - set(METHODS))
        if bad:
            raise ValueError(f"unknown methods {bad}; valid: {', '.join(METHODS)}")
        if len(self.compare) != 2 or not set(self.compare) <= set(METHODS):
            raise ValueError(f"compare must name two of {METHODS}, got {self.compare}")
        if self.prise_pretrain_epochs and len(self.prise_pretrain_epochs) != len(self.pretrain_epochs):
            raise ValueError(f"prise_pretrain_epochs {self.prise_pretrain_epochs} must match pretrain_epochs "
                             f"{self.pretrain_epochs} one for one")
        checks = [("pretrain", self.pretrain, self.pretrain_epochs)]
        if "prise" in self.methods:
            checks.append(("prise_pretrain", self.prise_pretrain, self.prise_pretrain_epochs or self.pretrain_epochs))
        for name, o, epochs in checks:
            for e in epochs:
                if e < 1 or e > o.epochs or (e % o.checkpoint_every and e != o.epochs):
                    raise ValueError(
                        f"pretrain_epochs: {e} is not a {name} checkpoint (epochs {o.epochs}, "
                        f"checkpoint_every {o.checkpoint_every})"
                    )
        if self.log_backend not in ("wandb", "csv", "none"):
            raise ValueError(f"log_backend must be 'wandb', 'csv' or 'none', got {self.log_backend!r}")
        if self.train_demos < 0 or self.val_demos < 0:
            raise ValueError(f"train_demos and val_demos must be >= 0, got {self.train_demos}, {self.val_demos}")
        if self.val_demos and not (self.train_demos and self.collect.heldout_demos):
            raise ValueError(
                f"val_demos={self.val_demos} needs train_demos > 0 and collect.heldout_demos > 0 (got "
                f"{self.train_demos}, {self.collect.heldout_demos}): the validation demos are the ones after the "
                "training demos of each task (LIBERO: train_demos=45 collect.heldout_demos=45 val_demos=5)")
        if self.finetune_demos and (self.finetune_demos[0] < 1 or (self.collect.heldout_demos
                                                                   and self.finetune_demos[-1] > self.collect.heldout_demos)):
            raise ValueError(f"finetune_demos must be in [1, collect.heldout_demos={self.collect.heldout_demos}] (the "
                             f"validation demos come after them), got {self.finetune_demos}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.compare_to and not Path(self.compare_to).is_file():
            raise FileNotFoundError(f"compare_to={self.compare_to!r}: no such results.csv; give the results.csv of the "
                                    "reference run (e.g. runs/skills-pipeline/results.csv of another machine)")
        if self.libero_dir and self.demos:
            raise ValueError(f"give libero_dir (LIBERO files to import) or demos (an imported dataset), not both: "
                             f"libero_dir={self.libero_dir!r}, demos={self.demos!r}")


def _cpu_sizes(num_tasks: int):
    skill = _cpu_model(num_tasks=num_tasks, object_state_dim=23)
    return skill, BCModelConfig.like(skill)


def smoke() -> SkillsPipelineConfig:
    """About a minute: 1 demo of Stack, 1 of Lift held out, tiny models, 1 seed, 1 short rollout (for tests)."""
    skill = _smoke_model(num_tasks=2)
    return SkillsPipelineConfig(
        prise_model=pretrain_prise._smoke_model(2), prise_loss=_prise_loss_config(decoder_weight=1.0),
        prise_bpe=_prise_bpe_config(vocab_size=40, min_frequency=2, max_token_length=8),
        prise_pretrain=OptimConfig(epochs=1, lr=1e-3, checkpoint_every=1),
        prise_finetune=OptimConfig(epochs=1, lr=1e-3, checkpoint_every=1),
        run_dir="runs/smoke/skills-pipeline",
        collect=CollectConfig(train_tasks=["Stack"], heldout_tasks=["Lift"], demos_per_task=1, horizon=200),
        skill_model=skill, bc_model=BCModelConfig.like(skill),
        pretrain=OptimConfig(epochs=1, lr=1e-3, checkpoint_every=1), finetune=OptimConfig(epochs=1, lr=1e-3, checkpoint_every=1),
        pretrain_batch_size=2, finetune_batch_size=1, seeds=[95], pretrain_per_seed=False,
        eval=EvalConfig(num_rollouts=1, max_steps=5, cameras=[], object_state_dim=0, every=1),
        bootstrap=200, log_backend="none", acting=ActingConfig(tasks=["robosuite/Stack"], num_rollouts=1, max_steps=5),
    )


def cpu() -> SkillsPipelineConfig:
    """About 30 min on a 2-core CPU (two worker processes): state features (proprio + slot object state + task
    id), the suite's 8 pretraining tasks (30 training + 2 validation demos each) and 2 held-out variations
    (LiftHigh, PickPlaceCanToBreadBin; 10 finetuning + 2 validation demos each). Pretrain each method once (skills
    and BC 200 epochs, PRISE 40), then the acting diagnostics (20 rollouts on Lift and on PickPlaceCan), then
    finetune on each held-out task with 3 seeds (50 epochs of batch 2), 20 rollouts after the last epoch.
    GMM std floor 0.05 (see BCModelConfig.min_scale). The pretraining sizes were chosen on the pretraining tasks'
    closed-loop success (docs/results-skills.md, "Acting in distribution")."""
    train = _suite("train")
    held = ["robosuite/LiftHigh", "robosuite/PickPlaceCanToBreadBin"]
    skill, bc = _cpu_sizes(num_tasks=len(train) + len(held))
    return SkillsPipelineConfig(
        run_dir="runs/skills-pipeline",
        collect=CollectConfig(train_tasks=train, heldout_tasks=held, demos_per_task=32, heldout_demos=10, horizon=400),
        skill_model=skill, bc_model=bc, prise_model=pretrain_prise._cpu_model(len(train) + len(held), 23),
        prise_loss=_prise_loss_config(decoder_weight=1.0),
        prise_bpe=_prise_bpe_config(vocab_size=200, min_frequency=5, max_token_length=20),
        prise_pretrain=OptimConfig(epochs=40, lr=1e-3, checkpoint_every=10, grad_clip=1.0, num_threads=1),
        prise_finetune=OptimConfig(epochs=50, lr=1e-3, checkpoint_every=25, grad_clip=1.0, num_threads=1),
        pretrain=OptimConfig(epochs=200, lr=2e-3, checkpoint_every=50, grad_clip=1.0, num_threads=1),
        finetune=OptimConfig(epochs=50, lr=3e-3, checkpoint_every=25, grad_clip=1.0, num_threads=1),
        pretrain_batch_size=4, finetune_batch_size=2, seeds=[95, 96, 97], pretrain_per_seed=False,
        train_demos=30, val_demos=2, workers=2,
        eval=EvalConfig(num_rollouts=20, max_steps=400, cameras=[], object_state_dim=0, every=50),
        acting=ActingConfig(tasks=["robosuite/Lift", "robosuite/PickPlaceCan"], num_rollouts=20),
    )


def cpu_demos() -> SkillsPipelineConfig:
    """The cpu preset plus its demo-count curve: every method also finetuned on 1, 3 and 5 demos of each held-out
    task (10 is the cpu preset's own cell). Same run directory as ``--preset cpu``, whose pretraining and cells it
    reuses: run it after the cpu preset (about 40 more minutes)."""
    cfg = cpu()
    cfg.finetune_demos = [1, 3, 5, 10]
    return cfg


def table1() -> SkillsPipelineConfig:
    """Paper A's Table-1 protocol at CPU scale (budget <= 150 min on 2 cores): the 12-task suite (8 pretraining
    tasks x 30 + 2 demos, 4 held-out variations x 10 + 2 demos), 3 seeds each pretrained separately, two
    pretraining sizes (PT = 50 and 200 epochs for skills and BC; PRISE, which pretrains 40 epochs, at the same
    fractions: 10 and 40), finetuning per held-out task, 20 rollouts after finetuning epochs 40 and 80."""
    cfg = cpu()
    cfg.run_dir = "runs/skills-table1"
    cfg.collect.heldout_tasks = _suite("test")
    n = len(cfg.collect.train_tasks) + len(cfg.collect.heldout_tasks)
    cfg.skill_model, cfg.bc_model = _cpu_sizes(num_tasks=n)
    cfg.prise_model = pretrain_prise._cpu_model(n, 23)
    cfg.pretrain_per_seed = True
    cfg.pretrain_epochs, cfg.prise_pretrain_epochs = [50, 200], [10, 40]
    cfg.finetune = OptimConfig(epochs=80, lr=3e-3, checkpoint_every=40, grad_clip=1.0, num_threads=1)
    cfg.prise_finetune = OptimConfig(epochs=80, lr=1e-3, checkpoint_every=40, grad_clip=1.0, num_threads=1)
    cfg.eval.every = 40
    return cfg


def cpu_pixels() -> SkillsPipelineConfig:
    """The cpu preset with pixels: two 64-px cameras (agentview + wrist) through the small conv encoder, plus the
    proprio and task id (no object state): what pixels cost and score at CPU scale."""
    cfg = cpu()
    cfg.run_dir = "runs/skills-pipeline-pixels"
    # the sizes of the cpu preset before the acting study (rendering 64-px frames of 320 demos would take ~30 min)
    cfg.collect.demos_per_task, cfg.collect.heldout_demos, cfg.train_demos, cfg.val_demos = 10, 0, 0, 0
    cfg.pretrain = OptimConfig(epochs=40, lr=2e-3, checkpoint_every=10, grad_clip=1.0, num_threads=1)
    cfg.workers = 1
    cfg.collect.cameras = ["agentview", "robot0_eye_in_hand"]
    cfg.collect.image_size = 64
    cfg.skill_model = _model_config(**{**dataclasses.asdict(cfg.skill_model), "image_keys": (keys.IMAGE, keys.WRIST_IMAGE),
                                       "camera": "conv", "camera_dim": 32, "object_state_dim": 0})
    cfg.bc_model = BCModelConfig.like(cfg.skill_model)
    cfg.methods = ["skills", "bc", "bc_untrained"]  # PRISE's cpu model reads state features only
    cfg.eval.cameras = list(cfg.collect.cameras)
    cfg.eval.image_size = 64
    return cfg


def paper() -> SkillsPipelineConfig:
    """Paper A's sizes and protocol (GPU): two 128-px cameras, ResNet-18, 1024-wide nets, 50 demos per task,
    20 + 20 epochs (PT 5 and 20), 3 seeds pretrained separately, 20 rollouts of <= 600 steps after every
    finetuning epoch."""
    n = len(_suite("train")) + len(_suite("test"))
    return SkillsPipelineConfig(
        collect=CollectConfig(demos_per_task=50, horizon=600,
                              cameras=["agentview", "robot0_eye_in_hand"], image_size=128, variation="diverse"),
        skill_model=_model_config(num_tasks=n, object_state_dim=0, param_dim=2), bc_model=BCModelConfig(num_tasks=n),
        prise_model=_prise_model_config(num_tasks=n), prise_pretrain=OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5, device="cuda"),
        prise_finetune=OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5, device="cuda"),
        pretrain=paper_optim(), pretrain_epochs=[5, 20], finetune=paper_optim(),
        eval=EvalConfig(num_rollouts=20, max_steps=600, image_size=128, every=1),
        acting=ActingConfig(tasks=["robosuite/Lift", "robosuite/PickPlaceCan"], num_rollouts=20,
                            cameras=["agentview", "robot0_eye_in_hand"], image_size=128),
    )


def _libero_tasks(names) -> list[str]:
    return [f"libero/libero_90/{n}" for n in names]


def libero90() -> SkillsPipelineConfig:
    """Paper A's Table 1 on LIBERO-90, its protocol and sizes (GPU, in the LIBERO profile): the LIBERO-90 files in
    ``libero_90/`` imported once; pretraining on the 80 tasks outside Appendix B (demos 0-44, 45-49 validate), 20
    epochs with a checkpoint every 5 (PT = 5, 10, 15, 20), 3 seeds pretrained separately; for each of the 10
    held-out tasks of Appendix B, finetuning each method separately for 20 epochs of batch 2 (demos 0-44; the
    paper finetunes on all 50, `collect.heldout_demos=50 val_demos=0`), 20 rollouts after every epoch with
    LIBERO's protocol (<= 600 steps, rollout i from init state i mod 50, 5 settle steps, 128² images). That is
    3 seeds x 10 tasks x 13 cells x 20 epochs x 20 rollouts: raise eval.workers on a machine with cores to spare."""
    from torchrl_skills.envs.libero import paper_a_libero_split
    from torchrl_skills.recipes.pretrain_skills import LIBERO_90_TASKS, LIBERO_TRAIN_DEMOS, LIBERO_VAL_DEMOS

    train, held = paper_a_libero_split()
    return SkillsPipelineConfig(
        run_dir="runs/libero90", libero_dir="libero_90", train_demos=LIBERO_TRAIN_DEMOS, val_demos=LIBERO_VAL_DEMOS,
        collect=CollectConfig(train_tasks=_libero_tasks(train), heldout_tasks=_libero_tasks(held), demos_per_task=50,
                              heldout_demos=LIBERO_TRAIN_DEMOS, horizon=600,
                              cameras=["agentview", "robot0_eye_in_hand"], image_size=128),
        skill_model=_model_config(num_tasks=LIBERO_90_TASKS, param_dim=2), bc_model=BCModelConfig(num_tasks=LIBERO_90_TASKS),
        prise_model=_prise_model_config(num_tasks=LIBERO_90_TASKS),
        prise_pretrain=OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5, device="cuda"),
        prise_finetune=OptimConfig(epochs=20, lr=1e-4, checkpoint_every=5, device="cuda"),
        pretrain=paper_optim(), pretrain_epochs=[5, 10, 15, 20], finetune=paper_optim(),
        pretrain_batch_size=3, finetune_batch_size=2, seeds=[95, 96, 97], pretrain_per_seed=True,
        eval=EvalConfig(num_rollouts=20, max_steps=600, image_size=128, every=1, seed=0, seeding="offset"),
    )


def libero_smoke() -> SkillsPipelineConfig:
    """Minutes on CPU, in the LIBERO profile: libero90's chain on 2 tasks (the first pretraining task and the first
    held-out task of Paper A's split, their files in ``libero_90/``; 2 training + 1 validation demo each), tiny
    models on both 128² cameras, 2 + 1 epochs, 1 seed, 2 LIBERO-protocol rollouts of at most 10 steps per cell."""
    from torchrl_skills.envs.libero import paper_a_libero_split
    from torchrl_skills.modules.prise import PriseModelConfig
    from torchrl_skills.recipes.pretrain_skills import LIBERO_90_TASKS, _libero_smoke_model

    train, held = paper_a_libero_split()
    skill = _libero_smoke_model(LIBERO_90_TASKS)
    prise = PriseModelConfig(
        camera="conv", camera_dim=8, state_dim=9, object_state_dim=0, num_tasks=LIBERO_90_TASKS, task_embed_dim=4,
        latent_dim=16, history=4, transformer_layers=1, transformer_heads=2, transformer_ff=32, hidden_dim=32,
        num_codes=10, decoder_hidden=(32,), n_components=1, min_scale=0.05, token_hidden=(32,),
    )
    one = lambda epochs: OptimConfig(epochs=epochs, lr=1e-3, checkpoint_every=1, num_threads=1)  # noqa: E731
    return SkillsPipelineConfig(
        run_dir="runs/libero-smoke/skills-pipeline", libero_dir="libero_90", train_demos=2, val_demos=1,
        collect=CollectConfig(train_tasks=_libero_tasks(train[:1]), heldout_tasks=_libero_tasks(held[:1]),
                              demos_per_task=3, heldout_demos=2, horizon=600,
                              cameras=["agentview", "robot0_eye_in_hand"], image_size=128),
        skill_model=skill, bc_model=BCModelConfig.like(skill), prise_model=prise,
        prise_loss=_prise_loss_config(decoder_weight=1.0),
        prise_bpe=_prise_bpe_config(vocab_size=40, min_frequency=2, max_token_length=8),
        prise_pretrain=one(2), prise_finetune=one(1), pretrain=one(2), finetune=one(1),
        pretrain_batch_size=2, finetune_batch_size=1, seeds=[95], pretrain_per_seed=False,
        eval=EvalConfig(num_rollouts=2, max_steps=10, image_size=128, every=1, seed=0, seeding="offset"),
        bootstrap=200, log_backend="none",
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "cpu-demos": cpu_demos, "table1": table1, "cpu-pixels": cpu_pixels, "paper": paper,
           "libero90": libero90, "libero-smoke": libero_smoke}


# ----------------------------------------------------------------------------- stage 1: demos
def collect_demos(cfg: CollectConfig, root: Path) -> dict:
    """Collect the demos of every task into ``root`` with :func:`torchrl_skills.envs.collect.collect_dataset`.

    One dataset (one task table, task names = registry names such as ``"robosuite/Lift"``): ``demos_per_task``
    successful expert episodes of each task, with the expert's phase per step. A finished collection with the same settings is reused; an interrupted one is
    resumed.
    """
    from torchrl_skills.envs.collect import collect_dataset

    start = time.time()
    kw = dict(cameras=tuple(cfg.cameras), image_size=cfg.image_size, noise=cfg.noise,
              variation=None if cfg.variation == "default" else cfg.variation, seed=cfg.seed, horizon=cfg.horizon,
              object_state_layout=cfg.object_state_layout, object_state_dim=23 if cfg.object_state_layout == "raw" else None,
              resume=True)
    tasks = [_registry_name(t) for t in cfg.train_tasks + cfg.heldout_tasks]
    out = collect_dataset(root, tasks, cfg.demos_per_task, **kw)
    out["wall_time_s"] = round(time.time() - start, 1)
    return out


def import_libero_demos(cfg: SkillsPipelineConfig, root: Path) -> dict:
    """Import the LIBERO HDF5 files of every task of ``cfg.collect`` from ``cfg.libero_dir`` into ``root`` (once:
    a dataset already there with the same tasks is reused). A task ``libero/<suite>/<TASK>`` is read from
    ``<libero_dir>/<TASK>_demo.hdf5``; in the dataset it is named ``<TASK>``.

    Raises:
        FileNotFoundError: a task's file is missing (the message names the files and the directory).
        ValueError: a task is not a LIBERO task, or ``root`` holds a dataset of other tasks.
    """
    from torchrl_skills.data import DemoDataset, import_libero
    from torchrl_skills.envs.registry import get_task

    start = time.time()
    tasks = cfg.collect.train_tasks + cfg.collect.heldout_tasks
    specs = [get_task(t) for t in tasks]
    bad = [s.name for s in specs if s.suite != "libero"]
    if bad:
        raise ValueError(f"libero_dir={cfg.libero_dir!r} imports LIBERO files, but {bad} are not LIBERO tasks; "
                         "name the tasks libero/<suite>/<TASK>")
    names = [_short(s.name) for s in specs]
    directory = Path(cfg.libero_dir)
    files = [directory / f"{n}_demo.hdf5" for n in names]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(
            f"libero_dir={str(directory)!r}: {len(missing)} of {len(files)} LIBERO files are missing: "
            f"{', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''}; point libero_dir at the folder of "
            "LIBERO's <TASK>_demo.hdf5 files (e.g. LIBERO's datasets/libero_90)")
    if (root / "metadata.json").exists() or root.exists() and any(root.iterdir()):
        ds = DemoDataset.open(root)
        have = sorted(t["name"] for t in ds.metadata["tasks"])
        if have != sorted(names):
            raise ValueError(f"{root} holds a dataset of other tasks ({len(have)} tasks, e.g. {have[:2]}); remove it "
                             "or set run_dir=... to import these LIBERO files afresh")
        log.info("skills-pipeline stage 1/4: reusing the LIBERO import at %s (%d tasks)", root, len(names))
        return {"root": str(root), "imported": False, "files": len(files), "wall_time_s": 0.0}
    log.info("skills-pipeline stage 1/4: importing %d LIBERO files from %s into %s", len(files), directory, root)
    import_libero(files, root)
    return {"root": str(root), "imported": True, "files": len(files), "wall_time_s": round(time.time() - start, 1)}


def _registry_name(task: str) -> str:
    from torchrl_skills.envs.registry import get_task

    return get_task(task).name


def _short(task: str) -> str:
    return task.rsplit("/", 1)[-1]


def _dataset_name(task: str, names: set[str]) -> str:
    """``task``'s name in a dataset's task table ``names`` (:func:`~torchrl_skills.envs.registry.dataset_task_name`:
    its registry name, or its env name as imported LIBERO files are named)."""
    from torchrl_skills.envs.registry import dataset_task_name

    name = dataset_task_name(task, names)
    if name is not None:
        return name
    raise ValueError(f"task {task!r} is not in the demo dataset (its tasks: {sorted(names)[:5]}{' ...' if len(names) > 5 else ''})")


# ----------------------------------------------------------------------------- stages 2-4
def _eval_cfg(cfg: SkillsPipelineConfig, task: str, dataset_task: str = "", ds=None) -> EvalConfig:
    """The evaluation of one held-out task: max_steps capped by the task's horizon and, with ``ds`` (the demos) and
    ``eval.step_margin``, by that many times the task's longest demo."""
    from torchrl_skills.envs.registry import get_task
    from torchrl_skills.training import demo_step_cap

    spec = get_task(task)
    ev = copy.deepcopy(cfg.eval)
    ev.task = spec.name
    ev.dataset_task = dataset_task or spec.name
    ev.cameras = list(cfg.collect.cameras)
    ev.image_size = cfg.collect.image_size
    ev.object_state_dim = 23 if cfg.collect.object_state_layout == "raw" else 0
    ev.max_steps = min(ev.max_steps, spec.horizon)
    if ds is not None and ev.step_margin:
        ev.max_steps = demo_step_cap(ds, ev.dataset_task, ev.step_margin, ev.max_steps)
    return ev


def resolved(cfg: SkillsPipelineConfig) -> dict:
    """What the run derives from the config (``--show`` prints it): the evaluation of each held-out task."""
    out = {}
    for task in cfg.collect.heldout_tasks:
        ev = _eval_cfg(cfg, task)
        out[ev.task] = {"cameras": ev.cameras, "image_size": ev.image_size, "max_steps": ev.max_steps,
                        "object_state_dim": ev.object_state_dim, "rollouts": ev.num_rollouts}
    out = {"eval": out, "demos": cfg.demos or str(Path(cfg.run_dir) / "demos")}
    if cfg.libero_dir:
        out["import"] = {"libero_dir": cfg.libero_dir, "files": len(cfg.collect.train_tasks) + len(cfg.collect.heldout_tasks)}
    out["demos_per_task"] = {"pretrain": cfg.train_demos or "all", "finetune": cfg.collect.heldout_demos or "all",
                             "validation": cfg.val_demos}
    return out


def _optim(o: OptimConfig, seed: int) -> OptimConfig:
    o = copy.deepcopy(o)
    o.seed = seed
    return o


def _method_pt(cfg: SkillsPipelineConfig, method: str, pt: int, pts: list[int]) -> int:
    """The pretraining epoch ``method`` finetunes from at pretraining size ``pt``: PRISE's own with
    prise_pretrain_epochs, and its last checkpoint (``prise_pretrain.epochs``) when no pretrain_epochs are given
    (the last checkpoint of every method); ``pt`` otherwise.

    Examples:
        >>> cfg = cpu()  # skills and BC pretrain 200 epochs, PRISE 40
        >>> _method_pt(cfg, "skills", 200, [200]), _method_pt(cfg, "prise", 200, [200])
        (200, 40)
        >>> t1 = table1()
        >>> [_method_pt(t1, "prise", pt, [50, 200]) for pt in (50, 200)]
        [10, 40]
    """
    if method != "prise":
        return pt
    if cfg.prise_pretrain_epochs:
        return cfg.prise_pretrain_epochs[pts.index(pt)]
    if not cfg.pretrain_epochs:
        return cfg.prise_pretrain.epochs
    return pt


def _label(method: str, pt: int, pts: list[int]) -> str:
    return method if method == "bc_untrained" or len(pts) <= 1 else f"{method}@PT{pt}"


def main(cfg: SkillsPipelineConfig) -> dict:
    """Run the whole protocol; returns the Table-1 summary per method (with 95 % intervals), the paired test, the
    segmentation scores and the paths of the outputs."""
    from torchrl_skills.evaluation.plots import plot_success_curve
    from torchrl_skills.evaluation.metrics import ResultsTable

    start = time.time()
    run = Path(cfg.run_dir)
    save_config(cfg, run / "config.json")
    timings: dict = {}
    t0 = time.time()
    if cfg.demos or cfg.report_only:
        demos = Path(cfg.demos) if cfg.demos else run / "demos"
        collected = {"root": str(demos), "collected": False}
    elif cfg.libero_dir:
        demos = run / "demos"
        collected = import_libero_demos(cfg, demos)
        collected["collected"] = False
    else:
        demos = run / "demos"
        log.info("skills-pipeline stage 1/4: collecting demos into %s", demos)
        collected = collect_demos(cfg.collect, demos)
        collected["collected"] = True
    timings["collect_s"] = round(time.time() - t0, 1)
    spent = _SpentTime(run / "timings.json", record=not cfg.report_only)
    spent.add("collect_s", timings["collect_s"])
    from torchrl_skills.data import DemoDataset

    ds_all = DemoDataset.open(demos)
    collected["content_hash"] = ds_all.content_hash()
    collected["package_versions"] = ds_all.metadata.get("package_versions", {})
    log.info("skills-pipeline: demos %s (%d episodes, content hash %s)", demos, ds_all.num_episodes,
             collected["content_hash"])
    names = {t["name"] for t in ds_all.metadata["tasks"]}
    data = lambda tasks, bs, n=0: DataConfig(  # noqa: E731
        root=str(demos), tasks=[_dataset_name(t, names) for t in tasks], batch_size=bs, num_demos=n,
        val_demos=cfg.val_demos if n else 0)
    held = [_registry_name(t) for t in cfg.collect.heldout_tasks]
    pre_seeds = cfg.seeds if cfg.pretrain_per_seed else cfg.seeds[:1]
    pts = cfg.pretrain_epochs or [cfg.pretrain.epochs]

    # --- pretraining
    log.info("skills-pipeline stage 2/4: pretraining %s on %d tasks, seeds %s",
             [m for m in cfg.methods if m != "bc_untrained"], len(cfg.collect.train_tasks), pre_seeds)
    t0 = time.time()
    jobs, job_names = [], []
    for seed in ([] if cfg.report_only else pre_seeds):
        if "skills" in cfg.methods:
            jobs.append(("pretrain-skills", pretrain_skills.PretrainSkillsConfig(
                data=data(cfg.collect.train_tasks, cfg.pretrain_batch_size, cfg.train_demos), model=copy.deepcopy(cfg.skill_model),
                loss=copy.deepcopy(cfg.skill_loss), optim=_optim(cfg.pretrain, seed),
                log=LogConfig(run_dir=str(run / "pretrain-skills" / f"seed{seed}"), backend=cfg.log_backend),
                segmentation_demos=0,
            )))
            job_names.append(f"pretrain-skills seed {seed}")
        if "bc" in cfg.methods:
            jobs.append(("train-bc", train_bc.TrainBCConfig(
                stage="pretrain", data=data(cfg.collect.train_tasks, cfg.pretrain_batch_size, cfg.train_demos),
                model=copy.deepcopy(cfg.bc_model), optim=_optim(cfg.pretrain, seed),
                log=LogConfig(run_dir=str(run / "pretrain-bc" / f"seed{seed}"), backend=cfg.log_backend),
            )))
            job_names.append(f"pretrain-bc seed {seed}")
        if "prise" in cfg.methods:
            jobs.append(("pretrain-prise", pretrain_prise.PretrainPriseConfig(
                data=data(cfg.collect.train_tasks, cfg.pretrain_batch_size, cfg.train_demos), model=copy.deepcopy(cfg.prise_model),
                loss=copy.deepcopy(cfg.prise_loss), bpe=copy.deepcopy(cfg.prise_bpe), optim=_optim(cfg.prise_pretrain, seed),
                log=LogConfig(run_dir=str(run / "pretrain-prise" / f"seed{seed}"), backend=cfg.log_backend),
            )))
            job_names.append(f"pretrain-prise seed {seed}")
    for i, _, seconds in run_jobs(jobs, cfg.workers, names=job_names):
        log.info("skills-pipeline: %s done (%.0f s)", job_names[i], seconds)
    timings["pretrain_s"] = round(time.time() - t0, 1)
    spent.add("pretrain_s", timings["pretrain_s"])

    # --- what the pretrained models do as policies, on their own pretraining tasks
    t0 = time.time()
    acting = _acting(cfg, run, pre_seeds, data, names)
    timings["acting_s"] = round(time.time() - t0, 1)
    spent.add("acting_s", timings["acting_s"])

    # --- finetuning + evaluation, one cell per (seed, task, method, PT); a finished cell is reused
    table = ResultsTable()
    finetune_out: dict = {}
    t0 = time.time()
    main_n = cfg.collect.heldout_demos
    counts = [main_n] + [n for n in cfg.finetune_demos if n != main_n]
    cells = [(seed, task, m, pt, n) for n in counts for seed in cfg.seeds for task in held for m in cfg.methods
             for pt in (pts if m != "bc_untrained" else [0])]
    log.info("skills-pipeline stage 3/4: %d finetuning cells (%d seeds x %d tasks), %d rollouts per evaluation",
             len(cells), len(cfg.seeds), len(held), cfg.eval.num_rollouts)
    missing, jobs, keys_, main_labels = [], [], [], set()
    for seed, task, method, pt, n in cells:
        pt = _method_pt(cfg, method, pt, pts)
        pseed = seed if cfg.pretrain_per_seed else pre_seeds[0]
        ev = _eval_cfg(cfg, task, _dataset_name(task, names), ds_all)
        label = _label(method, pt, pts) + ("" if n == main_n else f"@{n}demos")
        if n == main_n:
            main_labels.add(label)
        top = "finetune" if n == main_n else f"finetune-n{n}"
        cell_dir = run / top / method / _short(task) / (f"pt{pt}" if method != "bc_untrained" else "") / f"seed{seed}"
        if cfg.report_only:
            if (cell_dir / "results.csv").exists():
                table.extend(ResultsTable.from_csv(cell_dir / "results.csv"))
            else:
                missing.append(f"{label}/{_short(task)}/seed{seed}")
            continue
        logcfg = LogConfig(run_dir=str(cell_dir), backend=cfg.log_backend)
        ft_data = data([task], cfg.finetune_batch_size, n)
        if method == "skills":
            jobs.append(("finetune-skills", finetune_skills.FinetuneSkillsConfig(
                pretrained=str(run / "pretrain-skills" / f"seed{pseed}"), pretrained_epoch=pt, data=ft_data,
                loss=copy.deepcopy(cfg.finetune_loss), optim=_optim(cfg.finetune, seed), eval=ev, log=logcfg,
                method=label,
            )))
        elif method == "prise":
            jobs.append(("finetune-prise", finetune_prise.FinetunePriseConfig(
                pretrained=str(run / "pretrain-prise" / f"seed{pseed}"), pretrained_epoch=pt, data=ft_data,
                optim=_optim(cfg.prise_finetune, seed), eval=ev, log=logcfg, method=label,
            )))
        else:
            jobs.append(("train-bc", train_bc.TrainBCConfig(
                stage="finetune", init_from=str(run / "pretrain-bc" / f"seed{pseed}") if method == "bc" else "",
                init_epoch=pt if method == "bc" else 0, data=ft_data, model=copy.deepcopy(cfg.bc_model),
                optim=_optim(cfg.finetune, seed), eval=ev, method=label, log=logcfg,
            )))
        keys_.append((seed, task, method, pt, label, n))
    # one line per cell (below); the epochs go to the log file
    done: dict = {}  # cells come back as they finish; the table keeps the cells' order (a rerun writes the same files)
    for j, out, seconds in run_jobs(jobs, cfg.workers, epoch_lines=False,
                                    names=[f"cell {k[4]}/{_short(k[1])}/seed{k[0]}" for k in keys_]):
        seed, task, method, pt, label, n = keys_[j]
        spent.add("finetune_eval_s", seconds)
        cell = ResultsTable.from_csv(out["results_csv"])
        done[j] = (out, cell)
        last = max(cell.records, key=lambda r: r.epoch) if len(cell) else None
        if last is not None:
            log.info("  cell %d/%d (%d done)  %-18s %-32s seed %d: success %.2f (%d rollouts) after epoch %d", j + 1,
                     len(jobs), len(done), label, _short(task), seed, last.success, last.num_rollouts, last.epoch)
    for j in sorted(done):
        seed, task, method, pt, label, n = keys_[j]
        if n == main_n:
            finetune_out[(seed, task, method, pt)] = done[j][0]
        table.extend(done[j][1])
    timings["finetune_eval_s"] = round(time.time() - t0, 1)
    table.to_csv(run / "results.csv")

    # --- statistics, figures and table
    log.info("skills-pipeline stage 4/4: statistics, figures, results.md")
    summary = table_summaries(table, cfg.bootstrap)
    pairs = [(_label(cfg.compare[0], pt, pts), _label(cfg.compare[1], pt, pts)) for pt in pts]
    paired = paired_tests(table, pairs + [(f"{a}@{n}demos", f"{b}@{n}demos") for n in counts[1:] for a, b in pairs])
    comparison = {}
    if cfg.compare_to and len(table):
        comparison = compare_to_reference(table, ResultsTable.from_csv(cfg.compare_to), n_boot=cfg.bootstrap)
        comparison["text"] = format_comparison(comparison)
        comparison["reference"] = cfg.compare_to
        log.info("skills-pipeline: against %s\n%s", cfg.compare_to, comparison["text"])
    demo_curve = _demo_curve(summary, cfg, pts, counts) if len(counts) > 1 else {}
    if len(table):
        main_rows = ResultsTable([r for r in table.records if r.method in main_labels])
        plot_success_curve(main_rows, run / "success_curve.png", title="Held-out tasks: success vs finetuning epoch")
        if demo_curve:
            from torchrl_skills.evaluation.plots import plot_demo_curve

            plot_demo_curve(demo_curve, run / "demo_curve.png")
    if missing:
        log.info("skills-pipeline: %d of %d cells have not finished: %s", len(missing), len(cells), ", ".join(missing))
    seg = {}
    if "skills" in cfg.methods and (run / "pretrain-skills" / f"seed{pre_seeds[0]}" / "checkpoints").exists():
        seg = _segmentation(run / "pretrain-skills" / f"seed{pre_seeds[0]}", demos, cfg, run / "segmentation.png", names)
    rollout_segments = {f"{_short(k[1])}/{k[3]}/{k[0]}": o.get("rollout_segments", {})
                        for k, o in finetune_out.items() if k[2] == "skills"}
    timings["total_s"] = round(time.time() - start, 1)
    text = results_markdown(table, summary, paired, train_tasks=cfg.collect.train_tasks,
                            heldout_tasks=cfg.collect.heldout_tasks, seeds=cfg.seeds, num_rollouts=cfg.eval.num_rollouts,
                            seg=seg, acting=acting, collected=collected, timings=timings, spent=spent.totals(),
                            comparison=comparison, missing=missing, num_cells=len(cells), demo_curve=demo_curve)
    tmp = run / "results.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, run / "results.md")
    log.info("skills-pipeline results:\n%s", format_table1(table, summary, paired) if len(table) else "(no evaluations)")
    if acting:
        log.info("skills-pipeline acting diagnostics (pretrained, no finetuning):\n%s", format_acting(acting))
    return {
        "summary": summary,
        "paired": paired,
        "table": ((format_table1(table, summary, paired) if len(table) else "")
                  + (f"\n\nacting diagnostics (pretrained, no finetuning):\n{format_acting(acting)}" if acting else "")),
        "pretrain_segments": seg,
        "acting": acting,
        "comparison": comparison,
        "rollout_segments": rollout_segments,
        "timings": timings,
        "missing_cells": missing,
        "demos": collected,
        "demo_curve": demo_curve,
        "outputs": {name: str(run / name) for name in ("results.csv", "results.md", "success_curve.png", "segmentation.png",
                                                        "demo_curve.png") if name != "demo_curve.png" or demo_curve},
    }


def _acting(cfg: SkillsPipelineConfig, run: Path, pre_seeds: list[int], data, names: set[str]) -> dict:
    """The acting diagnostics of the pretrained skill model and BC of every pretraining seed
    (:func:`~torchrl_skills.training.acting_report`), each seed's cached in ``<run>/acting/seed<s>.json``; the
    closed-loop counts are pooled over seeds (``"closed_loop"``), and ``"per_seed"`` keeps each report."""
    from torchrl_skills.utils.config import json_safe
    from torchrl_skills.training import acting_report, open_demos, open_validation_demos

    if not {"skills", "bc"} <= set(cfg.methods):
        return {}
    per_seed = {}
    for seed in pre_seeds:
        path = run / "acting" / f"seed{seed}.json"
        if path.is_file():
            per_seed[seed] = json.loads(path.read_text())
            continue
        skill_dir, bc_dir = run / "pretrain-skills" / f"seed{seed}", run / "pretrain-bc" / f"seed{seed}"
        if cfg.report_only or not (skill_dir / "checkpoints").is_dir() or not (bc_dir / "checkpoints").is_dir():
            continue
        dc = data(cfg.collect.train_tasks, cfg.pretrain_batch_size, cfg.train_demos)
        model, _ = finetune_skills.load_skill_model(skill_dir)
        bc, _ = train_bc.load_bc_model(bc_dir)
        acting = copy.deepcopy(cfg.acting)
        acting.cameras, acting.image_size = list(cfg.collect.cameras), cfg.collect.image_size
        acting.object_state_dim = 23 if cfg.collect.object_state_layout == "raw" else 0
        log.info("skills-pipeline: acting diagnostics of the seed-%d pretrained skills and BC on %s", seed,
                 acting.tasks or "(teacher-forced only)")
        report = acting_report(model, acting, open_demos(dc), open_validation_demos(dc), bc_actor=bc)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(json_safe(report)))
        os.replace(tmp, path)
        per_seed[seed] = report
    if not per_seed:
        return {}
    first = next(iter(per_seed.values()))
    out = {"per_seed": per_seed, "teacher_forced": first["teacher_forced"], "state_use": first["state_use"],
           "teacher_forced_on": first["teacher_forced_on"] + (f" (seed {next(iter(per_seed))})" if len(per_seed) > 1 else "")}
    if all("closed_loop" in r for r in per_seed.values()):
        from torchrl_skills.evaluation.stats import wilson_interval

        pooled = {}
        for name in first["closed_loop"]:
            tasks = {}
            for r in per_seed.values():
                for t, c in r["closed_loop"][name]["tasks"].items():
                    e = tasks.setdefault(t, {"successes": 0, "rollouts": 0, "max_steps": c["max_steps"]})
                    e["successes"] += c["successes"]
                    e["rollouts"] += c["rollouts"]
            for e in tasks.values():
                e["success"] = e["successes"] / e["rollouts"]
                e["ci"] = list(wilson_interval(e["successes"], e["rollouts"]))
            k, n = sum(e["successes"] for e in tasks.values()), sum(e["rollouts"] for e in tasks.values())
            pooled[name] = {"tasks": tasks, "pooled": {"successes": k, "rollouts": n, "success": k / n,
                                                       "ci": list(wilson_interval(k, n))}}
        out["closed_loop"] = pooled
        b = pooled["bc"]["pooled"]["success"]
        out["ratio"] = pooled["skills"]["pooled"]["success"] / b if b else math.nan
    return out


def _demo_curve(summary: dict, cfg: SkillsPipelineConfig, pts: list[int], counts: list[int]) -> dict:
    """``{method: {N demos: (mean success, low, high)}}`` of the rows that exist (the 95 % interval as the table
    shows it: bootstrap, or pooled Wilson for an all-equal row)."""
    out: dict = {}
    for m in cfg.methods:
        for pt in (pts if m != "bc_untrained" else [0]):
            base = _label(m, _method_pt(cfg, m, pt, pts), pts)
            for n in counts:
                s = summary.get(base if n == counts[0] else f"{base}@{n}demos")
                if s is None:
                    continue
                lo, hi = s["ci"]["mean_success"]
                if lo == hi:
                    lo, hi = s["ci_pooled_wilson"]
                out.setdefault(base, {})[n or cfg.collect.demos_per_task] = (s["mean_success"], lo, hi)
    return out


def _segmentation(pretrain_dir: Path, demos: Path, cfg: SkillsPipelineConfig, path: Path, names: set[str]) -> dict:
    """Figure 2 and the segmentation scores from the pretrained skill model, over the demos of every task (its
    validation demos when ``cfg.val_demos``)."""
    from torchrl_skills.data import DemoDataset

    model, _ = finetune_skills.load_skill_model(pretrain_dir)
    tasks = cfg.collect.train_tasks + cfg.collect.heldout_tasks
    ds = DemoDataset.open(demos).filter(tasks=[_dataset_name(t, names) for t in tasks])
    if cfg.val_demos:
        # finetuning and pretraining read the same number of demos per task in the presets; take the larger
        start = max(cfg.train_demos, cfg.collect.heldout_demos)
        ds = ds.demo_range(start, start + cfg.val_demos)
    n = len(tasks)
    return pretrain_skills.segmentation_report(model, ds, path.parent, num_demos=min(n, 8), name=path.name)


class _SpentTime:
    """Compute time per stage summed over every invocation on a run directory (``timings.json``, written
    atomically after each piece of work), so a rerun that reuses finished cells does not report ~0 s."""

    def __init__(self, path: Path, record: bool = True):
        self.path, self.record = path, record
        try:
            self.data = json.loads(path.read_text()) if path.is_file() else {}
        except json.JSONDecodeError:
            log.warning("%s is not valid JSON; starting the time tally again", path)
            self.data = {}

    def add(self, stage: str, seconds: float) -> None:
        if not self.record:  # report_only: nothing was computed
            return
        self.data[stage] = round(self.data.get(stage, 0.0) + float(seconds), 1)
        self.data["invocations"] = self.data.get("invocations", 0) + (stage == "collect_s")
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(self.data))
        os.replace(tmp, self.path)

    def totals(self) -> dict:
        return dict(self.data)


# the reporting moved to torchrl_skills.evaluation.report; the old private names stay for scripts that used them
_summaries = table_summaries
_format_table = format_table1
