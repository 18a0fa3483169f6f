"""Tiny synthetic data and networks for tests (no simulator needed)."""
# --- data (helper C)
from torchrl_skills.testing.data import (
    default_lengths, flip_rows, make_dataset, make_episode, rotate_180, write_libero_hdf5, write_multitask_demos,
    write_robomimic_hdf5,
)

__all__ = [
    # --- data (helper C)
    "make_episode", "make_dataset", "default_lengths", "write_robomimic_hdf5", "write_libero_hdf5", "rotate_180",
    "flip_rows", "write_multitask_demos",
]

# --- paper A skills (helper E1)
from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config  # noqa: E402

__all__ += ["tiny_skill_config", "tiny_skill_batch"]

# --- smoke-sized recipe runs
from torchrl_skills.testing.runs import smoke_skill_runs  # noqa: E402

__all__ += ["smoke_skill_runs"]
