"""PRISE's model sizes (:class:`PriseModelConfig`)."""
from __future__ import annotations

import dataclasses

from torchrl_skills import keys


@dataclasses.dataclass
class PriseModelConfig:
    """Sizes of the PRISE model. Defaults are PRISE's (cfgs/prise_config.yaml) where it has one."""

    image_keys: tuple = (keys.IMAGE, keys.WRIST_IMAGE)
    """Image entries, one camera encoder each (empty = no pixels)."""
    camera: str = "resnet18"
    """Camera encoder: "resnet18" (LIBERO-style) or "conv" (small, for CPU)."""
    camera_dim: int = 64
    """Features per camera."""
    norm: str = "group"
    """Norm layers of the ResNet trunk: "group" or "batch"."""
    state_dim: int = 9
    """Proprio size (joint 7 + gripper 2)."""
    object_state_dim: int = 0
    """Object-state size in the feature (0 = not used)."""
    task_embedding_dim: int = 0
    """Size of a given task embedding (keys.TASK_EMBEDDING); 0 = not used."""
    num_tasks: int = 0
    """If > 0, learn an nn.Embedding of keys.TASK_ID (set to the number of tasks)."""
    task_embed_dim: int = 32
    """Size of the learned task embedding."""
    latent_dim: int = 64
    """D, the size of z and of the codes (PRISE feature_dim: 64)."""
    history: int = 10
    """Steps the causal transformer sees (PRISE nstep_history: 10)."""
    transformer_layers: int = 4
    """Transformer layers (PRISE: 4)."""
    transformer_heads: int = 8
    """Attention heads (PRISE: 8)."""
    transformer_ff: int = 256
    """Transformer feed-forward width (PRISE: 256)."""
    hidden_dim: int = 1024
    """Width of the action encoder, transition, projector and predictor MLPs (PRISE hidden_dim: 1024)."""
    num_codes: int = 10
    """C, action codes (PRISE n_code: 10)."""
    decoder_hidden: tuple = (1024, 1024)
    """Hidden layers of the GMM decoder head."""
    n_components: int = 5
    """GMM components over the arm dims (LIBERO / PRISE: 5)."""
    arm_dim: int = 6
    """Continuous action dims (robosuite OSC: 6)."""
    gripper: bool = True
    """Model the last action dim as a 2-way gripper categorical."""
    min_scale: float = 1e-4
    """Floor on the GMM std."""
    token_hidden: tuple = (1024, 1024)
    """Hidden layers of the token policy MLP."""
    normalize_inputs: bool = True
    """Standardise the proprio and object state per dimension with statistics of the training demos (stored in the
    checkpoint, kept when finetuning), as the skill model and BC do."""
    vq_normalize: bool = False
    """l2-normalise the pre-quantisation vectors and the codes (see VectorQuantizer)."""
    vq_ema_decay: float = 0.99
    """> 0: EMA codebook updates with this decay instead of gradient steps (VQ-VAE-2); 0 = PRISE's gradient codebook,
    which diverged on the cpu demos (total loss from -4.5 at its best to +16 to +20 at epoch 40 on 3 seeds, 6-7 of 10
    codes used, perplexity 3.6-3.8; docs/prise.md)."""
    vq_restart_dead: float = 0.01
    """> 0: restart codes whose EMA usage falls below this fraction of the mean usage (0 = never, PRISE)."""
    vocab_size: int = 0
    """V, the BPE vocabulary of the token policy (0 = no token policy yet; set by PriseModel.add_token_policy)."""
    max_token_length: int = 0
    """Longest token in codes (set with vocab_size)."""

    def __post_init__(self) -> None:
        from torchrl_skills.utils.config import check_model_sizes

        check_model_sizes(self)
        if not self.min_scale > 0:
            raise ValueError(f"PriseModelConfig.min_scale must be > 0, got {self.min_scale}")
        if not 0.0 <= self.vq_ema_decay < 1.0 or not 0.0 <= self.vq_restart_dead < 1.0:
            raise ValueError(f"PriseModelConfig.vq_ema_decay and vq_restart_dead must be in [0, 1), got "
                             f"{self.vq_ema_decay}, {self.vq_restart_dead}")
        for name in ("latent_dim", "history", "transformer_layers", "transformer_heads", "transformer_ff", "hidden_dim",
                     "num_codes", "n_components", "arm_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PriseModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.latent_dim % self.transformer_heads:
            raise ValueError(f"PriseModelConfig: latent_dim={self.latent_dim} must be a multiple of "
                             f"transformer_heads={self.transformer_heads}")
        if self.camera not in ("resnet18", "conv"):
            raise ValueError(f"PriseModelConfig.camera must be 'resnet18' or 'conv', got {self.camera!r}")
        if self.task_embedding_dim > 0 and self.num_tasks > 0:
            raise ValueError("PriseModelConfig: set task_embedding_dim or num_tasks, not both")
        if (self.vocab_size > 0) != (self.max_token_length > 0):
            raise ValueError(f"PriseModelConfig: vocab_size and max_token_length go together, got {self.vocab_size}, "
                             f"{self.max_token_length}")
        self.image_keys = tuple(tuple(k) if isinstance(k, list) else k for k in self.image_keys)
        self.decoder_hidden, self.token_hidden = tuple(self.decoder_hidden), tuple(self.token_hidden)

    @property
    def action_dim(self) -> int:
        return self.arm_dim + (1 if self.gripper else 0)
