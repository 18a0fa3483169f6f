"""LossModules, one method per file."""
__all__ = []
# --- paper A ---
from torchrl_skills.objectives.bc import SequenceBCLoss  # noqa: E402

__all__ += ["SequenceBCLoss"]
from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss, skill_diagnostics  # noqa: E402

__all__ += ["ParameterizedSkillLoss", "skill_diagnostics"]
# --- paper B ---
