"""Shared run plumbing: configs, checkpoints, seeding, loggers, progress bars."""
from torchrl_skills.utils.checkpoint import get_rng_state, latest_checkpoint, load_checkpoint, save_checkpoint, set_rng_state
from torchrl_skills.utils.config import apply_overrides, config_to_dict, save_config
from torchrl_skills.utils.run import NullLogger, make_logger, progress, seed_everything

__all__ = [
    "apply_overrides", "config_to_dict", "save_config",
    "save_checkpoint", "load_checkpoint", "latest_checkpoint", "get_rng_state", "set_rng_state",
    "seed_everything", "make_logger", "progress", "NullLogger",
]
