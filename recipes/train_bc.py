"""Paper A's BC baselines: multitask BC pretraining, finetuning on a held-out task, and BC without pretraining.

``torchrl-skills train-bc --preset cpu stage=pretrain``
``torchrl-skills train-bc --preset cpu stage=finetune init_from=runs/bc/pretrain data.tasks=[robosuite/Lift] optim.epochs=150 optim.lr=3e-3 data.batch_size=2``
``torchrl-skills train-bc --preset cpu stage=finetune data.tasks=[robosuite/Lift] ...`` (no init_from: "BC (untrained)")

The policy is the skill model's encoder on the *full* observation (+ task) → LSTM → GMM + gripper head
(:func:`~torchrl_skills.modules.bc.make_bc_model`), trained with the masked sequence NLL
(:class:`~torchrl_skills.objectives.bc.SequenceBCLoss`) on whole episodes. ``stage=pretrain`` trains on the
multi-task demos and checkpoints every ``optim.checkpoint_every`` epochs; ``stage=finetune`` starts from
``init_from`` (a checkpoint or run dir; empty = a fresh init, the "BC (untrained)" row of Table 1), trains on the
held-out task and evaluates closed loop after every ``eval.every`` epochs, writing ``results.csv``.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §4.2, Appendix C.2.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from torchrl_skills.modules.bc import BCModelConfig, make_bc_model
from torchrl_skills.recipes.pretrain_skills import paper_optim
from torchrl_skills.utils import make_logger, seed_everything
from torchrl_skills.utils.distributed import is_main
from torchrl_skills.training import (
    DataConfig, EvalConfig, LogConfig, OptimConfig, check_task_ids, evaluation_hook, fit_model, load_bc_model,
    model_config_from, open_demos, results_from_history, start_run, validation_loader,
)

log = logging.getLogger(__name__)


@dataclass
class TrainBCConfig:
    """train-bc: multitask BC pretraining (stage=pretrain) or finetuning + evaluation (stage=finetune)."""

    stage: str = "pretrain"
    """"pretrain" (multi-task demos, checkpoints) or "finetune" (one task, rollouts after each epoch)."""
    init_from: str = ""
    """stage=finetune: BC pretraining checkpoint or run dir; empty = fresh init ("BC (untrained)")."""
    init_epoch: int = 0
    """Which pretraining checkpoint of init_from (0 = the latest)."""
    data: DataConfig = field(default_factory=DataConfig)
    """Demos (all pretraining tasks, or the held-out task)."""
    model: BCModelConfig = field(default_factory=BCModelConfig)
    """Policy sizes/inputs (used when not loading a checkpoint, which carries its own)."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Epochs, lr, checkpoints, seed."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """stage=finetune: rollouts after each epoch."""
    log: LogConfig = field(default_factory=lambda: LogConfig(run_dir="runs/bc/pretrain"))
    """Run directory and logger."""
    method: str = ""
    """Name in results.csv (default: "bc", or "bc_untrained" without init_from)."""

    def __post_init__(self):
        if self.stage not in ("pretrain", "finetune"):
            raise ValueError(f"stage must be 'pretrain' or 'finetune', got {self.stage!r}")
        if self.stage == "finetune" and not self.data.tasks:
            raise ValueError("train-bc stage=finetune: set data.tasks=[<held-out task>]")
        if self.init_from and self.stage == "pretrain":
            raise ValueError("train-bc: init_from is for stage=finetune (pretraining starts from scratch)")

    @property
    def method_name(self) -> str:
        return self.method or ("bc" if self.init_from or self.stage == "pretrain" else "bc_untrained")


def _cpu_model() -> BCModelConfig:
    return BCModelConfig(image_keys=(), state_dim=9, object_state_dim=23, num_tasks=4, task_embed_dim=8,
                         lstm_hidden=64, head_hidden=(128,), n_components=1, min_scale=0.05)


def smoke() -> TrainBCConfig:
    """Seconds: tiny LSTM, 2 epochs (tests point data.root at a synthetic dataset)."""
    return TrainBCConfig(
        data=DataConfig(root="runs/smoke/demos", batch_size=2),
        model=BCModelConfig(image_keys=(), state_dim=9, object_state_dim=23, num_tasks=4, task_embed_dim=4,
                            lstm_hidden=16, head_hidden=(16,), n_components=1),
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=2, max_steps=10, cameras=[], object_state_dim=23, every=2),
        log=LogConfig(run_dir="runs/smoke/train-bc", backend="none"),
    )


def cpu() -> TrainBCConfig:
    """Minutes on a 2-core CPU: the skills-pipeline cpu sizes (pretraining: 30 epochs at lr 2e-3 on the pipeline's
    pretraining tasks; with stage=finetune use optim.epochs=150 optim.lr=3e-3 data.batch_size=2)."""
    return TrainBCConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=4,
                        tasks=["robosuite/Stack", "robosuite/PickPlaceCan", "robosuite/PickPlaceMilk"]),
        model=_cpu_model(),
        optim=OptimConfig(epochs=30, lr=2e-3, checkpoint_every=10, grad_clip=1.0, num_threads=1),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=6, max_steps=100, cameras=[], object_state_dim=23, every=50),
        log=LogConfig(run_dir="runs/bc/pretrain"),
    )


def paper() -> TrainBCConfig:
    """Paper A: ResNet-18 on two cameras, LSTM 1024, GMM head, 20 epochs at lr 3e-4 (batch 3 / 2 in finetuning)."""
    return TrainBCConfig(
        data=DataConfig(root="runs/skills/demos", batch_size=3), model=BCModelConfig(),
        optim=paper_optim(),
        eval=EvalConfig(task="robosuite/Lift", num_rollouts=20, max_steps=600, image_size=128, every=1),
        log=LogConfig(run_dir="runs/bc/pretrain"),
    )


def libero90() -> TrainBCConfig:
    """Paper A's multitask BC on LIBERO-90 (GPU): the 80 pretraining tasks (all but Appendix B's 10), demos 0-44
    (45-49: the validation loss after every epoch), ResNet-18 on two 128² cameras, LSTM 1024, GMM head, 20 epochs
    of batch 3 at lr 3e-4 (an import_libero dataset, docs/libero.md). stage=finetune: data.tasks=[<held-out task>]
    data.batch_size=2 init_from=...; eval.every=0 here, so its epochs are evaluated afterwards with
    `torchrl-skills eval --preset libero90` in the LIBERO profile (or, run in that profile, eval.every=1
    eval.seeding=offset eval.seed=0 evaluates during training; `skills-pipeline --preset libero90` does all of it)."""
    from torchrl_skills.envs.libero import PAPER_A_LIBERO_HELDOUT
    from torchrl_skills.recipes.pretrain_skills import LIBERO_90_TASKS, libero90_data

    first = PAPER_A_LIBERO_HELDOUT[0]  # the task a finetuning run on it evaluates
    return TrainBCConfig(
        data=libero90_data(), model=BCModelConfig(num_tasks=LIBERO_90_TASKS), optim=paper_optim(),
        eval=EvalConfig(task=f"libero/libero_90/{first}", dataset_task=first, num_rollouts=20, max_steps=600,
                        image_size=128, every=0),
        log=LogConfig(run_dir="runs/libero90/bc"),
    )


def libero_smoke() -> TrainBCConfig:
    """Seconds on CPU: libero90's inputs (two 128² cameras, 9-d state, task id) with a tiny conv LSTM policy, 2
    epochs on every task of runs/libero-smoke/demos."""
    from torchrl_skills.recipes.pretrain_skills import LIBERO_90_TASKS

    return TrainBCConfig(
        data=DataConfig(root="runs/libero-smoke/demos", batch_size=2),
        model=BCModelConfig(camera="conv", camera_dim=8, state_dim=9, num_tasks=LIBERO_90_TASKS, task_embed_dim=4,
                            lstm_hidden=16, head_hidden=(16,), n_components=1),
        optim=OptimConfig(epochs=2, lr=1e-3, checkpoint_every=1, num_threads=1),
        log=LogConfig(run_dir="runs/libero-smoke/bc", backend="none"),
    )


PRESETS = {"smoke": smoke, "cpu": cpu, "paper": paper, "libero90": libero90, "libero-smoke": libero_smoke}


def main(cfg: TrainBCConfig) -> dict:
    """Train (and, for stage=finetune, evaluate) the BC baseline; returns metrics and success per epoch."""
    from torchrl_skills.evaluation.plots import plot_success_curve
    from torchrl_skills.modules.normalization import fit_input_normalization
    from torchrl_skills.objectives.bc import SequenceBCLoss

    start = time.time()
    run_dir = start_run(cfg)
    payload: dict = {}
    if cfg.init_from:
        actor, payload = load_bc_model(cfg.init_from, cfg.init_epoch, cfg.optim.device)
        model_cfg = model_config_from(BCModelConfig, payload["model_config"])
    else:
        model_cfg = cfg.model
        actor = make_bc_model(model_cfg).to(cfg.optim.device)
    seed_everything(cfg.optim.seed)
    ds = open_demos(cfg.data)
    check_task_ids(ds, model_cfg.num_tasks, "model")
    fit_input_normalization(actor, ds)  # a pretrained actor keeps its pretraining statistics
    loss = SequenceBCLoss(actor, gripper_dim=-1 if model_cfg.gripper else None)
    loader = ds.episode_loader(cfg.data.batch_size, shuffle=True, seed=cfg.optim.seed)
    task_name = cfg.eval.dataset_task or (cfg.data.tasks[0] if cfg.data.tasks else "")
    logger = make_logger(cfg.log.backend, run_dir, f"train-bc-{cfg.stage}", project=cfg.log.project)
    hook, close = None, (lambda: None)
    if cfg.stage == "finetune":
        hook, close = evaluation_hook(cfg.eval, lambda: actor, epochs=cfg.optim.epochs, task_id=ds.task_id(task_name))
    try:
        out = fit_model(loss, actor, loader, cfg.optim, run_dir, kind="bc", model_config=model_cfg, logger=logger,
                        on_epoch_end=hook, desc=f"train-bc {cfg.stage}",
                        val_loader=validation_loader(cfg.data))
    finally:
        close()
    last = out["history"][-1] if out["history"] else {}
    result = {
        "method": cfg.method_name,
        "stage": cfg.stage,
        "epochs": out["epoch"],
        "resumed_from": out["resumed_from"],
        "checkpoint": str(out["ckpt"]),
        "train": {k: v for k, v in last.items() if isinstance(v, (int, float))},
    }
    if cfg.stage == "finetune":
        table = results_from_history(out["history"], method=cfg.method_name, task=task_name, seed=cfg.optim.seed,
                                     pretrain_epochs=int(payload.get("epoch", 0)))
        if is_main():  # under torchrun rank 0 writes
            table.to_csv(run_dir / "results.csv")
        if len(table) and is_main():
            plot_success_curve(table, run_dir / "success_curve.png", title=f"{cfg.method_name} on {task_name}")
        success = {r.epoch: r.success for r in table.records}
        result.update(
            task=task_name, seed=cfg.optim.seed, pretrained=payload.get("path"),
            success_by_epoch=success,
            mean_success=sum(success.values()) / len(success) if success else float("nan"),
            final_success=success[max(success)] if success else float("nan"),
            results_csv=str(run_dir / "results.csv"),
        )
    result["wall_time_s"] = round(time.time() - start, 1)
    return result
