"""Default TensorDict keys, the one source of truth for every component.

They follow TorchRL's VLA schema (:mod:`torchrl.data.vla.schema`, the keys that
``LiberoEnv``, ``BCLoss`` and ``ACTLoss`` use), so our envs, buffers and modules
plug into other TorchRL agents without renaming. Every component that reads or
writes one of these lets callers change it with ``set_keys(...)``.

Nested keys are tuples, exactly as TensorDict expects them.
"""
from __future__ import annotations

# ---------------------------------------------------------------- observations
#: Main camera, uint8 CHW on disk and from the env (upright); float [0, 1] after ToTensorImage.
IMAGE = ("observation", "image")
#: Wrist camera, same convention as :data:`IMAGE`.
WRIST_IMAGE = ("observation", "wrist_image")
#: Robot proprio; by default joint positions (7) + gripper qpos (2), as LIBERO and DEPS.
STATE = ("observation", "state")
#: Low-dimensional object poses (the "oracle state" input).
OBJECT_STATE = ("observation", "object_state")
#: Root of all observation entries.
OBSERVATION = "observation"

# ---------------------------------------------------------------------- task
#: Task text (NonTensorData).
LANGUAGE = "language_instruction"
#: Integer task index (int64, shape (1,)).
TASK_ID = "task_id"
#: Fixed-size task embedding (float).
TASK_EMBEDDING = "task_embedding"

# ---------------------------------------------------------- action / episode
#: robosuite: 6 arm deltas in [-1, 1] + gripper in {-1, +1}.
ACTION = "action"
NEXT = "next"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
#: Task success (bool, shape (1,)), present at every step.
SUCCESS = "success"
#: First step of an episode; store it in demos so recurrent modules reset at slice starts.
IS_INIT = "is_init"
#: Episode id in a buffer (int64).
EPISODE = "episode"
#: Step index inside the episode (int64).
STEP = "step_count"
#: Valid-step mask of ``batch_time`` padded batches (what SliceSampler writes).
MASK = ("collector", "mask")

# --------------------------------------------------------------------- skills
#: Discrete skill distribution parameters / sample.
SKILL_LOGITS = ("skill", "logits")
SKILL_INDEX = ("skill", "index")
#: Continuous skill parameter distribution / sample.
SKILL_LOC = ("skill", "loc")
SKILL_SCALE = ("skill", "scale")
SKILL_PARAM = ("skill", "param")
#: Sub-tensordicts holding the variational (q) outputs vs the pi^K/pi^Z outputs, same inner keys.
POSTERIOR = "posterior"
PRIOR = "prior"
#: Recurrent hidden states carried while acting.
RECURRENT_STATE = "recurrent_state"

# ------------------------------------------------------------ representations
#: A representation's output.
LATENT = ("encoder", "latent")
#: Per-step feature fed to skill / BC networks (camera features + proprio + task).
FEATURE = ("encoder", "feature")

__all__ = [name for name in dir() if name.isupper()]
