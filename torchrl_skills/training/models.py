"""Rebuilding the models of our checkpoints: the skill model and the BC policy (their configs are stored inside)."""
from __future__ import annotations

from torchrl_skills.training.run_dir import load_model_checkpoint, model_config_from

__all__ = ["load_skill_model", "load_bc_model"]


def load_skill_model(path, epoch: int = 0, device="cpu"):
    """Rebuild the skill model of a pretrain-skills / finetune-skills checkpoint (a file, or a run directory: its
    latest checkpoint or ``epoch``'s); returns ``(model, payload)``."""
    from torchrl_skills.modules.skills import SkillModelConfig, make_skill_model

    return load_model_checkpoint(path, "skills", lambda c: make_skill_model(model_config_from(SkillModelConfig, c)),
                                 epoch=epoch, device=device, recipe="pretrain-skills")


def load_bc_model(path, epoch: int = 0, device="cpu"):
    """Rebuild the BC actor of a train-bc checkpoint; returns ``(actor, payload)``."""
    from torchrl_skills.modules.bc import BCModelConfig, make_bc_model

    return load_model_checkpoint(path, "bc", lambda c: make_bc_model(model_config_from(BCModelConfig, c)),
                                 epoch=epoch, device=device, recipe="train-bc")
