import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")
os.environ.setdefault("TORCHRL_SKILLS_NO_PROGRESS", "1")

import torch  # noqa: E402

# Tiny nets: one thread is faster than two (less sync overhead) and steadier on a shared 2-core box.
torch.set_num_threads(1)
