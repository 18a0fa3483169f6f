"""The training layer: what every job runs, above the pieces it joins (data, envs, modules, objectives, evaluation).

=============================  ========================================================================================
module                         what it holds
=============================  ========================================================================================
``training.loop``              :func:`fit` (epochs, checkpoints, resume, the evaluation hook) and :func:`fit_model`
``training.configs``           the shared configs: data, optimisation, logging, evaluation, acting, finetuning runs
``training.data``              the demos a job trains and validates on
``training.evaluation``        the evaluation env and hook, success tables, the acting diagnostics of a pretrained model
``training.run_dir``           starting a run (threads, seed, lock, config.json), rerun checks, reading checkpoints
``training.models``            rebuilding the skill model and the BC policy of a checkpoint
=============================  ========================================================================================

It replaces ``torchrl_skills.utils.training`` (which still re-exports every name, with a deprecation warning).
"""
from torchrl_skills.training.configs import (
    ActingConfig, DataConfig, EvalConfig, FinetuneRunConfig, LogConfig, OptimConfig,
)
from torchrl_skills.training.data import check_task_ids, open_demos, open_validation_demos, validation_loader
from torchrl_skills.training.evaluation import (
    acting_report, acting_tasks, closed_loop_success, demo_step_cap, evaluation_hook, make_eval_env,
    recurrent_env_transforms, results_from_history,
)
from torchrl_skills.training.loop import (
    checkpoint_path, epoch_batches, epoch_lines, fit, fit_model, log_metrics, sum_losses, validation_metrics,
)
from torchrl_skills.training.models import load_bc_model, load_skill_model
from torchrl_skills.training.run_dir import (
    LEGACY_MODEL_DEFAULTS, RERUN_MAY_CHANGE, check_config_devices, check_rerun_config, load_model_checkpoint,
    model_config_from, resolve_checkpoint, start_run,
)

__all__ = [
    "fit", "fit_model", "checkpoint_path", "sum_losses", "log_metrics", "epoch_lines", "validation_metrics",
    "epoch_batches", "DataConfig", "OptimConfig", "LogConfig", "EvalConfig", "ActingConfig", "FinetuneRunConfig",
    "open_demos", "open_validation_demos", "validation_loader", "check_task_ids", "recurrent_env_transforms",
    "make_eval_env", "evaluation_hook", "results_from_history", "demo_step_cap", "acting_tasks", "closed_loop_success",
    "acting_report", "start_run", "check_config_devices", "check_rerun_config", "RERUN_MAY_CHANGE",
    "resolve_checkpoint", "load_model_checkpoint", "model_config_from", "LEGACY_MODEL_DEFAULTS", "load_skill_model",
    "load_bc_model",
]
