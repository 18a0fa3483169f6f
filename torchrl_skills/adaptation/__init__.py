"""Adapting pretrained models: freezing, LP-FT schedules, prior-sampled skill finetuning."""
__all__ = []
# --- paper B: freezing, adaptation modes, LP-FT ---
from torchrl_skills.adaptation.freeze import freeze, is_frozen, unfreeze  # noqa: E402
from torchrl_skills.adaptation.lpft import ADAPTATION_MODES, AdaptationSchedule, make_optimizer  # noqa: E402

__all__ += ["freeze", "unfreeze", "is_frozen", "ADAPTATION_MODES", "AdaptationSchedule", "make_optimizer"]
# --- paper A: prior-sampled skill finetuning ---
from torchrl_skills.adaptation.skills import make_skill_finetune_loss, skill_finetune_parameters  # noqa: E402

__all__ += ["make_skill_finetune_loss", "skill_finetune_parameters"]
