"""Sizes and variants of the parameterized-skill model (:class:`SkillModelConfig`)."""
from __future__ import annotations

import dataclasses

from torchrl_skills import keys

__all__ = ["SkillModelConfig"]


@dataclasses.dataclass
class SkillModelConfig:
    """Sizes and variants of the skill model. Defaults are the paper's (Appendix C.1) / DEPS values, except two
    chosen on the pretraining tasks' closed-loop success (docs/results-skills.md): the LSTM π^A of the paper's text
    (DEPS's code has the Markov one) and Z = 8 (paper: 2)."""

    num_skills: int = 10
    """K, number of discrete skills (paper/DEPS: 10)."""
    param_dim: int = 8
    """Z, size of each skill's continuous parameter. 8 (chosen on the pretraining tasks' closed-loop success,
    docs/results-skills.md "Acting in distribution"; paper/DEPS: 2)."""
    n_param_sets: int = 1
    """Parameter sets per (skill, episode) in q; >1 splits each episode into that many contiguous chunks."""
    image_keys: tuple = (keys.IMAGE, keys.WRIST_IMAGE)
    """Image entries, one camera encoder each (empty = no pixels)."""
    camera: str = "resnet18"
    """Camera encoder: "resnet18" (LIBERO-style) or "conv" (small, for CPU)."""
    camera_dim: int = 64
    """Features per camera (LIBERO/DEPS: 64)."""
    norm: str = "group"
    """Norm layers of the ResNet trunk: "group" (DEPS) or "batch" (torchvision/LIBERO)."""
    film: bool = False
    """FiLM the camera trunks with the task vector (needs a task input)."""
    state_dim: int = 9
    """Proprio size in the step feature (joint 7 + gripper 2)."""
    object_state_dim: int = 0
    """Object-state size in the step feature (0 = not used)."""
    task_embedding_dim: int = 0
    """Size of a given task embedding read from keys.TASK_EMBEDDING (DEPS: 32-d language); 0 = not used."""
    num_tasks: int = 0
    """If > 0, learn an nn.Embedding of keys.TASK_ID instead (set to the number of tasks)."""
    task_embed_dim: int = 32
    """Size of the learned task embedding."""
    q_hidden: int = 1024
    """q: bidirectional GRU width per direction."""
    q_layers: int = 2
    """q: GRU layers."""
    q_head_hidden: tuple = (1024, 1024)
    """q: hidden layers of the skill and parameter heads."""
    prior_hidden: int = 1024
    """π^K/π^Z: causal GRU width."""
    prior_layers: int = 2
    """π^K/π^Z: GRU layers (DEPS: 2)."""
    prior_head_hidden: tuple = (1024, 1024)
    """π^K/π^Z: head hidden layers."""
    prior_memory: bool = True
    """π^K/π^Z carry a causal GRU over s_1:t (paper / DEPS); False makes them memoryless per-step MLPs of the same
    width on the step-t feature (a special case of π(k_t | s_1:t)): they cannot time a skill switch by counting
    steps, only by what they observe."""
    prior_prev_action: bool = False
    """π^K/π^Z also read a_{t-1} (zeros at t = 0), as the paper's a_1:t-1; DEPS (default) does not."""
    param_min_scale: float = 1e-3
    """Floor on the std of π^Z(z), and of q(z) with q_scale="learned"."""
    q_scale: str = "fixed"
    """q's z std: "fixed" (DEPS: q's mean z + N(0, 1)·q_fixed_scale) or "learned" (a head per skill)."""
    q_fixed_scale: float = 0.01
    """The std of q(z) with q_scale="fixed" (DEPS: 1/100)."""
    prior_task_after_rnn: bool = True
    """π^K/π^Z: the task embedding skips the GRU and joins its output before the head (DEPS); False feeds it to
    the GRU with the rest of the feature."""
    subpolicy: str = "lstm"
    """π^A variant: "lstm" (the paper's text: an LSTM over the proprio, head over [h; z]; the default, chosen on the
    pretraining tasks' closed-loop success) or "markov" (DEPS's code: c = tanh(W(z)·[s; 1]), head over [c; z],
    which cannot act here: docs/results-skills.md "Acting in distribution")."""
    subpolicy_key: object = keys.STATE
    """The compressed observation π^A reads (proprio only)."""
    subpolicy_state_dim: int = 9
    """Size of the compressed observation."""
    subpolicy_object_cue: bool = False
    """**A deviation from the paper's information constraint** (off by default): the LSTM π^A also reads the
    object state (``object_state_dim`` dims, standardised like the proprio), so it can see where the object is
    when it reaches and grasps. For the diagnosis of docs/results-skills.md ("Acting in distribution"); results
    with it must be labelled as such."""
    lstm_hidden: int = 1024
    """π^A LSTM width (paper: one layer of 1024)."""
    markov_dim: int = 1
    """Size of the Markov compressed state c (DEPS: 1)."""
    markov_w_hidden: int = 128
    """Hidden width of the 2-layer z → W(z) MLP of the Markov π^A (DEPS: 128; 0 = one Linear)."""
    markov_head_input: str = "c_z"
    """What the Markov π^A's head reads: "c_z" (DEPS: [c; z]) or "c" (c only)."""
    compression_hidden: tuple = (1024, 1024)
    """Markov π^A: tanh MLP over [c; z] before the GMM head (DEPS: 1024, 1024; () = none)."""
    subpolicy_mlp: tuple = (1024, 1024)
    """π^A GMM-head hidden layers (paper / DEPS: two of 1024)."""
    action_tanh_loc: bool = False
    """Squash π^A's GMM means with tanh (LIBERO's and DEPS's GMM head do; off = unbounded means)."""
    skill_embed_dim: int = 0
    """If > 0, π^A also gets a learned embedding of k (DEPS: 0, k reaches π^A only through z)."""
    n_components: int = 1
    """GMM components over the arm dims (DEPS: 1, LIBERO: 5)."""
    arm_dim: int = 6
    """Continuous action dims (robosuite OSC: 6)."""
    gripper: bool = True
    """Model the last action dim as a 2-way gripper categorical (actions in {-1, +1})."""
    action_min_scale: float = 1e-4
    """Floor on the GMM std (LIBERO: 1e-4)."""
    normalize_inputs: bool = True
    """Standardise every low-dimensional network input (the proprio and object state of the step feature that q,
    π^K and π^Z read, and π^A's compressed observation) per dimension with statistics of the training demos, stored
    in the checkpoint and kept when finetuning (as robomimic / LeRobot do). Off = raw inputs (the reference code),
    on which π^A's tanh compression saturates."""

    def __post_init__(self) -> None:
        from torchrl_skills.utils.config import check_model_sizes

        check_model_sizes(self)
        for name in ("num_skills", "param_dim", "n_param_sets", "q_hidden", "q_layers", "prior_hidden",
                     "prior_layers", "n_components", "arm_dim", "subpolicy_state_dim", "markov_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SkillModelConfig.{name} must be >= 1, got {getattr(self, name)}.")
        for name in ("param_min_scale", "q_fixed_scale", "action_min_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SkillModelConfig.{name} must be > 0, got {getattr(self, name)}.")
        if self.camera not in ("resnet18", "conv"):
            raise ValueError(f"SkillModelConfig.camera must be 'resnet18' or 'conv', got {self.camera!r}.")
        if self.norm not in ("batch", "group"):
            raise ValueError(f"SkillModelConfig.norm must be 'batch' or 'group', got {self.norm!r}.")
        if self.subpolicy not in ("lstm", "markov"):
            raise ValueError(f"SkillModelConfig.subpolicy must be 'lstm' or 'markov', got {self.subpolicy!r}.")
        if self.subpolicy_object_cue and (self.subpolicy != "lstm" or self.object_state_dim < 1):
            raise ValueError(f"SkillModelConfig.subpolicy_object_cue needs subpolicy='lstm' and object_state_dim > 0 "
                             f"(got subpolicy={self.subpolicy!r}, object_state_dim={self.object_state_dim}): the cue "
                             "is the object state, read by the LSTM π^A")
        if self.q_scale not in ("fixed", "learned"):
            raise ValueError(f"SkillModelConfig.q_scale must be 'fixed' or 'learned', got {self.q_scale!r}.")
        if self.markov_head_input not in ("c_z", "c"):
            raise ValueError(
                f"SkillModelConfig.markov_head_input must be 'c_z' or 'c', got {self.markov_head_input!r}."
            )
        if self.task_embedding_dim > 0 and self.num_tasks > 0:
            raise ValueError("SkillModelConfig: set task_embedding_dim or num_tasks, not both.")
        if self.film and self.task_embedding_dim == 0 and self.num_tasks == 0:
            raise ValueError("SkillModelConfig.film=True needs a task input (task_embedding_dim or num_tasks > 0).")
        self.image_keys = tuple(tuple(k) if isinstance(k, list) else k for k in self.image_keys)
        self.q_head_hidden = tuple(self.q_head_hidden)
        self.prior_head_hidden = tuple(self.prior_head_hidden)
        self.subpolicy_mlp = tuple(self.subpolicy_mlp)
        self.compression_hidden = tuple(self.compression_hidden)
        if isinstance(self.subpolicy_key, list):
            self.subpolicy_key = tuple(self.subpolicy_key)

    @property
    def action_dim(self) -> int:
        return self.arm_dim + (1 if self.gripper else 0)

    @property
    def task_dim(self) -> int:
        return self.task_embedding_dim if self.task_embedding_dim > 0 else (self.task_embed_dim if self.num_tasks else 0)


