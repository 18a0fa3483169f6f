"""The configs every training job shares: data, optimisation, logging, evaluation, acting, finetuning runs."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

__all__ = ["DataConfig", "OptimConfig", "LogConfig", "EvalConfig", "ActingConfig", "FinetuneRunConfig"]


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
