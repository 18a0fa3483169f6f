"""LossModules, one method per file."""
__all__ = []
# --- paper A ---
from torchrl_skills.objectives.bc import SequenceBCLoss  # noqa: E402

__all__ += ["SequenceBCLoss"]
# --- paper B ---
