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
#: Scripted demos only: the expert's phase per step (int64; the names are the dataset metadata's
#: ``"expert_phases"``), the ground truth that skill segmentations are scored against.
EXPERT_PHASE = ("expert", "phase")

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

# ------------------------------------------------- skill model (derived keys)
# Written by :mod:`torchrl_skills.modules.skills` (also importable from there under the same names).
#: q outputs (same inner keys as the prior).
POSTERIOR_LOGITS = (POSTERIOR, *SKILL_LOGITS)
POSTERIOR_LOC = (POSTERIOR, *SKILL_LOC)
POSTERIOR_SCALE = (POSTERIOR, *SKILL_SCALE)
#: Which of the n parameter sets each step uses (int64 [*B, T]).
POSTERIOR_SET_INDEX = (POSTERIOR, "skill", "set_index")
#: argmax_k q(k_t) and the posterior mean z of that skill (written by ``SkillModel.infer_skills``).
POSTERIOR_INDEX = (POSTERIOR, *SKILL_INDEX)
POSTERIOR_PARAM = (POSTERIOR, *SKILL_PARAM)
#: pi^K / pi^Z outputs.
PRIOR_LOGITS = (PRIOR, *SKILL_LOGITS)
PRIOR_LOC = (PRIOR, *SKILL_LOC)
PRIOR_SCALE = (PRIOR, *SKILL_SCALE)
#: Root of the pi^A head parameters (inputs of ``GMMGripperDistribution``).
ACTION_DIST = "action_dist"
#: GMM mixture logits, component means / scales and gripper logits of pi^A.
ACTION_LOGITS = (ACTION_DIST, "logits")
ACTION_LOC = (ACTION_DIST, "loc")
ACTION_SCALE = (ACTION_DIST, "scale")
ACTION_GRIPPER_LOGITS = (ACTION_DIST, "gripper_logits")
#: Recurrent states of pi^K, pi^Z and the pi^A LSTM (h, c) carried while acting ([*B, layers, H]).
HIDDEN_PI_K = (RECURRENT_STATE, "pi_k")
HIDDEN_PI_Z = (RECURRENT_STATE, "pi_z")
HIDDEN_PI_A_H = (RECURRENT_STATE, "pi_a_h")
HIDDEN_PI_A_C = (RECURRENT_STATE, "pi_a_c")
#: Previous action carried while acting when pi^K/pi^Z condition on a_{t-1} ([*B, action_dim]).
PREV_ACTION = (RECURRENT_STATE, "prev_action")

# ------------------------------------------------------------------ policies
#: Gaussian policy parameters (torchrl's conventional names, which ``torchrl.objectives.BCLoss`` also
#: recognises as a stochastic actor); written by :mod:`torchrl_skills.modules.policies`.
POLICY_LOC = "loc"
POLICY_SCALE = "scale"

# ---------------------------------------------------------------------- data
#: Flattened simulator state of each step (robomimic / LIBERO ``states``), float64, used to replay demos.
SIM_STATE = "sim_state"

# ------------------------------------------------------------ representations
#: A representation's output.
LATENT = ("encoder", "latent")
#: Per-step feature fed to skill / BC networks (camera features + proprio + task).
FEATURE = ("encoder", "feature")

__all__ = [name for name in dir() if name.isupper()]
