"""LossModules, one method per file."""
__all__ = []
# --- paper A ---
from torchrl_skills.objectives.bc import SequenceBCLoss  # noqa: E402

__all__ += ["SequenceBCLoss"]
from torchrl_skills.objectives.parameterized_skills import ParameterizedSkillLoss, skill_diagnostics  # noqa: E402

__all__ += ["ParameterizedSkillLoss", "skill_diagnostics"]
# --- paper B ---
from torchrl_skills.objectives.beta_vae import BetaVAELoss  # noqa: E402
from torchrl_skills.objectives.forward_prediction import ForwardPredictionLoss  # noqa: E402
from torchrl_skills.objectives.gaussian_bc import GaussianBCLoss  # noqa: E402
from torchrl_skills.objectives.tcn import TCNLoss, sample_tcn_triplets  # noqa: E402

__all__ += ["BetaVAELoss", "ForwardPredictionLoss", "TCNLoss", "sample_tcn_triplets", "GaussianBCLoss"]
# --- paper A: PRISE baseline ---
from torchrl_skills.objectives.prise import PriseLoss, PriseTokenLoss  # noqa: E402

__all__ += ["PriseLoss", "PriseTokenLoss"]
