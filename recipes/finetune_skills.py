"""Finetune a pretrained skill model on one held-out task and evaluate it in the real env after each epoch.

``torchrl-skills finetune-skills --preset cpu pretrained=runs/skills/pretrain data.tasks=[robosuite/Lift]``

Loads a pretrain-skills checkpoint (a file, or a run directory: its latest checkpoint or ``pretrained_epoch``),
trains with ``ParameterizedSkillLoss(finetune=True)``: (k, z) are sampled from π^K / π^Z rather than q (Paper A
§3.4); the KL weights default to 0 as in the reference code. After every ``eval.every`` epochs the skill actor
(encoder → π^K → k → π^Z → z → π^A, recurrent states carried step by step) runs ``eval.num_rollouts`` closed-loop
episodes. Results go to ``<run_dir>/results.csv`` (one row per evaluated epoch, Table-1 layout) and
``success_curve.png``. The skill segments the actor chose during the rollouts are summarised too.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.4, §4.3.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from torchrl_skills import keys
from torchrl_skills.recipes.pretrain_skills import SkillLossConfig, paper_optim
from torchrl_skills.utils import make_logger, seed_everything
from torchrl_skills.utils.distributed import is_main
from torchrl_skills.training import (
    DataConfig, EvalConfig, FinetuneRunConfig, LogConfig, OptimConfig, check_task_ids, evaluation_hook, fit_model,
    load_skill_model, open_demos, results_from_history, start_run, validation_loader,
)

log = logging.getLogger(__name__)


@dataclass
class FinetuneSkillsConfig(FinetuneRunConfig):
    """finetune-skills: a pretrained checkpoint + one held-out task in, success per epoch out (the shared fields:
    :class:`~torchrl_skills.training.FinetuneRunConfig`)."""

    _job: ClassVar[str] = "finetune-skills"

    loss: SkillLossConfig = field(default_factory=lambda: SkillLossConfig(kl_k_weight=0.0, kl_z_weight=0.0, norm_weight=0.0))
    """Loss weights while finetuning (DEPS: both KL weights 0, no norm penalty)."""


def smoke() -> FinetuneSkillsConfig:
    """Seconds: 2 epochs, 2 short rollouts in a state-only Lift."""
    return FinetuneSkillsConfig(
        pretrained="runs/smoke/pretrain-skills", data=DataConfig(root="runs/smoke/demos", tasks=["robosuite/Lift"], batch_size=2),
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1),
        eval=EvalConfig(task="robosuite/Lift", dataset_task="robosuite/Lift", num_rollouts=2, max_steps=10, cameras=[],
                        object_state_dim=23, every=2),
        log=LogConfig(run_dir="runs/smoke/finetune-skills", backend="none"),
    )


def cpu() -> FinetuneSkillsConfig:
    """Minutes on a 2-core CPU (the skills-pipeline cpu settings): Lift held out, state features, 150 epochs of
    batch 2 at lr 3e-3, 6 rollouts of <= 100 steps every 50 epochs."""
    return FinetuneSkillsConfig(
        pretrained="runs/skills/pretrain",
        data=DataConfig(root="runs/skills/demos", tasks=["robosuite/Lift"], batch_size=2),
        optim=OptimConfig(epochs=150, lr=3e-3, checkpoint_every=50, grad_clip=1.0, num_threads=1),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=6, max_steps=100, cameras=[], object_state_dim=23, every=50),
        log=LogConfig(run_dir="runs/skills/finetune"),
    )


def paper() -> FinetuneSkillsConfig:
    """Paper A: 20 epochs, batch 2, 20 rollouts of <= 600 steps after every epoch, two 128-px cameras."""
    return FinetuneSkillsConfig(
        data=DataConfig(root="runs/skills/demos", tasks=["robosuite/Lift"], batch_size=2, num_demos=50),
        optim=paper_optim(),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=20, max_steps=600, image_size=128, every=1),
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper}


def main(cfg: FinetuneSkillsConfig) -> dict:
    """Finetune + evaluate; returns success per evaluated epoch, its mean over epochs and skill statistics."""
    from torchrl_skills.evaluation.plots import plot_success_curve
    from torchrl_skills.modules.skills import make_skill_actor
    from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss

    start = time.time()
    run_dir = start_run(cfg)
    model, payload = load_skill_model(cfg.pretrained, cfg.pretrained_epoch, cfg.optim.device)
    seed_everything(cfg.optim.seed)  # the data order / sampling noise do not depend on what loading consumed
    ds = open_demos(cfg.data)
    check_task_ids(ds, model.config.num_tasks, "the pretrained model's config")
    task_name = cfg.eval.dataset_task or cfg.data.tasks[0]
    task_id = ds.task_id(task_name)
    loss = ParameterizedSkillLoss.from_model(model, finetune=True, **dataclasses.asdict(cfg.loss))
    loader = ds.episode_loader(cfg.data.batch_size, shuffle=True, seed=cfg.optim.seed)
    logger = make_logger(cfg.log.backend, run_dir, f"finetune-skills-{task_name}", project=cfg.log.project)
    skill_log: list = []

    def make_actor():
        return make_skill_actor(model, deterministic=cfg.eval.deterministic)

    hook, close = evaluation_hook(cfg.eval, make_actor, epochs=cfg.optim.epochs, task_id=task_id,
                                  record_key=keys.SKILL_INDEX, records=skill_log)
    try:
        out = fit_model(loss, model, loader, cfg.optim, run_dir, kind="skills", model_config=model.config, logger=logger,
                        on_epoch_end=hook, desc=f"finetune-skills {task_name}",
                        val_loader=validation_loader(cfg.data))
    finally:
        close()
    pt = int(payload.get("epoch", -1))
    table = results_from_history(out["history"], method=cfg.method, task=task_name, seed=cfg.optim.seed, pretrain_epochs=pt)
    if is_main():  # under torchrun rank 0 writes
        table.to_csv(run_dir / "results.csv")
    if len(table) and is_main():
        plot_success_curve(table, run_dir / "success_curve.png", title=f"{cfg.method} on {task_name}")
    return _summary(cfg, out, table, skill_log, model.config.num_skills, start, payload)


def _summary(cfg, out, table, skill_log, num_skills, start, payload) -> dict:
    from torchrl_skills.evaluation.metrics import segment_statistics

    success = {r.epoch: r.success for r in table.records}
    last = out["history"][-1] if out["history"] else {}
    stats = segment_statistics(skill_log, num_skills=num_skills) if skill_log else {}
    return {
        "method": cfg.method,
        "task": cfg.eval.dataset_task or cfg.data.tasks[0],
        "seed": cfg.optim.seed,
        "pretrained": payload.get("path"),
        "pretrain_epochs": int(payload.get("epoch", -1)),
        "success_by_epoch": success,
        "mean_success": sum(success.values()) / len(success) if success else float("nan"),
        "final_success": success[max(success)] if success else float("nan"),
        "train": {k: v for k, v in last.items() if isinstance(v, (int, float))},
        "rollout_segments": stats,
        "results_csv": str(Path(cfg.log.run_dir) / "results.csv"),
        "wall_time_s": round(time.time() - start, 1),
    }
