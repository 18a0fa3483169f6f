"""Collect scripted-expert demos (optionally noisy / multi-operator) into a demo dataset on disk.

``torchrl-skills collect-demos --preset cpu`` (or ``--preset paper``, ``tasks=[robosuite/Lift,robosuite/Stack]``,
``noise=0.4``, ``variation=diverse``, ``out_dir=...``).

Each task's scripted expert (:func:`torchrl_skills.envs.experts.make_expert`) runs in the task's env
(:func:`torchrl_skills.envs.make_env`); the episodes go to a :class:`~torchrl_skills.data.DemoWriter`
dataset at ``out_dir`` whose ``metadata.json`` records the env, robot, cameras, noise, variation, the
expert's measured success per task, the per-episode seeds and operator styles, package versions and
this config. Attempt k of the j-th task uses the seed ``episode_seed(seed, j, k)``. A killed run leaves
the dataset marked incomplete; running the same command again resumes it. See ``docs/collect-demos.md``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

from torchrl_skills.utils import config_to_dict, make_logger, seed_everything

log = logging.getLogger(__name__)

__all__ = ["CollectDemosConfig", "PRESETS", "main", "smoke", "cpu", "paper"]

_VARIATIONS = ("none", "default", "diverse", "careful", "hasty", "hesitant", "sloppy")


@dataclass
class CollectDemosConfig:
    """collect-demos: which tasks, how many demos, which observations, which expert behaviour."""

    tasks: List[str] = field(default_factory=lambda: ["robosuite/Lift", "robosuite/PickPlaceCan"])
    """Registry task names (one suite per dataset), e.g. robosuite/Lift, metaworld/reach-v3."""
    episodes_per_task: int = 10
    """Episodes kept per task."""
    robot: str = "Panda"
    """robosuite robot (Panda, Sawyer, IIWA, Jaco, Kinova3, UR5e)."""
    cameras: List[str] = field(default_factory=lambda: ["agentview", "robot0_eye_in_hand"])
    """robosuite cameras ([] = state-only)."""
    metaworld_cameras: List[str] = field(default_factory=lambda: ["corner"])
    """MetaWorld cameras."""
    image_size: int = 84
    """Square image size (pixels)."""
    noise: float = 0.0
    """Std of Gaussian noise on every action dim (clipped to [-1, 1]); the noisy actions are recorded."""
    variation: str = "none"
    """Expert behaviour: none (one operator), diverse (a random operator style per episode) or a style name."""
    success_only: bool = True
    """Keep only successful episodes."""
    max_attempts: Optional[int] = None
    """Attempts per task (None: 3 x episodes_per_task with success_only, else episodes_per_task)."""
    seed: int = 0
    """Base seed of every episode (env placement, expert variation, noise)."""
    out_dir: str = "runs/demos/cpu"
    """Dataset directory."""
    render_quality: str = "fast"
    """fast (no MSAA/reflections) or default."""
    horizon: Optional[int] = None
    """Episode step budget (None: the task's registry horizon)."""
    object_state_layout: str = "slots"
    """robosuite object_state: "slots" (the 23-d task-agnostic layout) or "raw" (robosuite's per-task vector)."""
    object_state_dim: Optional[int] = None
    """"raw" only: pad object_state to this many dims (None: the largest over the tasks when they differ)."""
    resume: bool = True
    """Continue an interrupted collection in out_dir."""
    logger: str = "wandb"
    """wandb (offline unless configured), csv or none: final per-task success is logged."""

    def __post_init__(self):
        if isinstance(self.tasks, str):
            self.tasks = [self.tasks]
        if not self.tasks:
            raise ValueError("tasks is empty; e.g. tasks=[robosuite/Lift,robosuite/PickPlaceCan]")
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {self.image_size}")
        if not math.isfinite(self.noise) or self.noise < 0:
            raise ValueError(f"noise must be a finite std >= 0, got {self.noise}")
        if self.variation not in _VARIATIONS:
            raise ValueError(f"variation must be one of {_VARIATIONS}, got {self.variation!r}")
        if self.max_attempts is not None and self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1 or None, got {self.max_attempts}")
        if self.render_quality not in ("fast", "default"):
            raise ValueError(f"render_quality must be 'fast' or 'default', got {self.render_quality!r}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be >= 1 or None, got {self.horizon}")
        if self.logger not in ("wandb", "csv", "none"):
            raise ValueError(f"logger must be wandb, csv or none, got {self.logger!r}")


def smoke() -> CollectDemosConfig:
    """Seconds: 2 Lift demos with one 32x32 camera."""
    return CollectDemosConfig(
        tasks=["robosuite/Lift"], episodes_per_task=2, cameras=["agentview"], image_size=32,
        out_dir="runs/smoke/demos", logger="none",
    )


def cpu() -> CollectDemosConfig:
    """Minutes on a 2-core CPU: 4 robosuite tasks x 10 demos, two 64x64 cameras: the dataset that the cpu presets of
    pretrain-skills, finetune-skills, train-bc, pretrain-prise and finetune-prise read (runs/skills/demos)."""
    return CollectDemosConfig(
        tasks=["robosuite/Lift", "robosuite/Stack", "robosuite/PickPlaceCan", "robosuite/PickPlaceMilk"],
        episodes_per_task=10, image_size=64, out_dir="runs/skills/demos",
    )


def paper() -> CollectDemosConfig:
    """50 demos per task on every robosuite task with an expert, two 84x84 cameras."""
    from torchrl_skills.envs.experts import supported_tasks

    return CollectDemosConfig(tasks=supported_tasks("robosuite"), episodes_per_task=50, image_size=84,
                              out_dir="runs/demos/paper")


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def main(cfg: CollectDemosConfig) -> dict:
    """Collect the dataset; returns per-task expert success, counts, wall time and dataset size."""
    from torchrl_skills.envs.collect import collect_dataset

    seed_everything(cfg.seed)
    variation = None if cfg.variation in ("none", "default") else cfg.variation
    metrics = collect_dataset(
        cfg.out_dir, cfg.tasks, cfg.episodes_per_task, robot=cfg.robot, cameras=tuple(cfg.cameras),
        metaworld_cameras=tuple(cfg.metaworld_cameras), image_size=cfg.image_size, noise=cfg.noise,
        variation=variation, success_only=cfg.success_only, max_attempts=cfg.max_attempts, seed=cfg.seed,
        render_quality=cfg.render_quality, horizon=cfg.horizon, object_state_layout=cfg.object_state_layout,
        object_state_dim=cfg.object_state_dim,
        resume=cfg.resume, extra_metadata={"config": config_to_dict(cfg)},
    )
    logger = make_logger(cfg.logger, Path(cfg.out_dir) / "logs", exp_name="collect-demos", config=config_to_dict(cfg))
    for task, row in metrics["expert_success"].items():
        if row["success_rate"] is not None:
            logger.log_scalar(f"expert_success/{task}", row["success_rate"])
    logger.log_scalar("episodes", metrics["episodes"])
    logger.log_scalar("steps", metrics["steps"])
    log.info("collect-demos: %d episodes, %d steps in %s (%.1f s)", metrics["episodes"], metrics["steps"],
             metrics["root"], metrics["wall_time_s"])
    return metrics
