"""Multitask behaviour cloning baseline of Paper A: encoder → LSTM → GMM + gripper head, on the full observation.

The BC policy uses the same per-step :class:`~torchrl_skills.modules.encoders.ObservationEncoder` as the skill
model (cameras and/or object state, proprio and the task), but its LSTM sees that *uncompressed* feature and it
has no variational, discrete or continuous network (Paper A, Appendix C.2). "BC (untrained)" is the same model
finetuned from a fresh initialisation.

:func:`make_bc_actor` builds a flat :class:`~tensordict.nn.ProbabilisticTensorDictSequential`:

``ObservationEncoder`` (writes ``keys.FEATURE``) → ``LSTMModule`` (``hidden``) → ``TensorDictModule(GMMGripperHead)``
(the ``logits`` / ``loc`` / ``scale`` / ``gripper_logits`` entries) →
``ProbabilisticTensorDictModule(GMMGripperDistribution)`` (writes ``keys.ACTION``).

It runs whole ``[B, T]`` episodes under ``set_recurrent_mode(True)`` (training: ``keys.IS_INIT`` marks t = 0) and
one step at a time while acting, carrying its LSTM state in ``("next", "recurrent_state", "bc_h"/"bc_c")``; give the env
``InitTracker()`` and :func:`bc_primers` (or :func:`torchrl.modules.utils.get_primers_from_module`).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §4.2 and Appendix C.2;
    Liu et al., "LIBERO", NeurIPS 2023 (BCRNNPolicy).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.modules import set_recurrent_mode
    >>> from torchrl_skills import keys
    >>> from torchrl_skills.modules.encoders import ObservationEncoder
    >>> enc = ObservationEncoder(state_dim=9, object_state_dim=4, num_tasks=3, task_embed_dim=4)
    >>> actor = make_bc_actor(enc, hidden_size=16, n_components=2, head_hidden=(16,))
    >>> td = TensorDict({keys.STATE: torch.zeros(2, 5, 9), keys.OBJECT_STATE: torch.zeros(2, 5, 4),
    ...                  keys.TASK_ID: torch.zeros(2, 5, 1, dtype=torch.long),
    ...                  keys.IS_INIT: torch.zeros(2, 5, 1, dtype=torch.bool)}, batch_size=[2, 5])
    >>> with set_recurrent_mode(True):
    ...     dist = actor.get_dist(td)
    >>> dist.log_prob(torch.zeros(2, 5, 7)).shape
    torch.Size([2, 5])
    >>> actor(td[:, 0])[keys.ACTION].shape  # one acting step
    torch.Size([2, 7])
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
)
from torch import nn
from torchrl.modules import LSTMModule

from torchrl_skills import keys
from torchrl_skills.modules.heads import GMMGripperDistribution, GMMGripperHead

__all__ = ["BCModelConfig", "make_bc_model", "make_bc_actor", "bc_primers", "BC_HIDDEN", "BC_DIST", "BC_RECURRENT"]

#: The LSTM output of the BC policy.
BC_HIDDEN = ("bc", "hidden")
#: The LSTM (h, c) carried while acting (``("next", ...)`` holds the updated ones).
BC_RECURRENT = ((keys.RECURRENT_STATE, "bc_h"), (keys.RECURRENT_STATE, "bc_c"))
#: The distribution parameters written by the head, by GMMGripperDistribution argument name.
BC_DIST = {
    "logits": ("bc", "dist", "logits"),
    "loc": ("bc", "dist", "loc"),
    "scale": ("bc", "dist", "scale"),
    "gripper_logits": ("bc", "dist", "gripper_logits"),
}


@dataclasses.dataclass
class BCModelConfig:
    """Sizes of the multitask BC policy; defaults are Paper A's (Appendix C.2: same encoder, 1024-wide LSTM/head)."""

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
    lstm_hidden: int = 1024
    """LSTM width (paper: 1024)."""
    lstm_layers: int = 1
    """LSTM layers."""
    head_hidden: tuple = (1024, 1024)
    """GMM head hidden layers (paper: two of 1024)."""
    n_components: int = 5
    """GMM components over the arm dims (LIBERO: 5)."""
    arm_dim: int = 6
    """Continuous action dims (robosuite OSC: 6)."""
    gripper: bool = True
    """Model the last action dim as a 2-way gripper categorical."""
    min_scale: float = 1e-4
    """Floor on the GMM std (LIBERO: 1e-4). A larger floor (e.g. 0.05) keeps the NLL from being won by collapsing
    the scale of near-constant action dims, which small runs otherwise do instead of fitting the means."""
    normalize_inputs: bool = True
    """Standardise the proprio and object state per dimension with statistics of the training demos (stored in the
    checkpoint, kept when finetuning), as the skill model does."""

    def __post_init__(self) -> None:
        from torchrl_skills.utils.config import check_model_sizes

        check_model_sizes(self)
        if not self.min_scale > 0:
            raise ValueError(f"BCModelConfig.min_scale must be > 0, got {self.min_scale}")
        for name in ("lstm_hidden", "lstm_layers", "n_components", "arm_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"BCModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.camera not in ("resnet18", "conv"):
            raise ValueError(f"BCModelConfig.camera must be 'resnet18' or 'conv', got {self.camera!r}")
        if self.task_embedding_dim > 0 and self.num_tasks > 0:
            raise ValueError("BCModelConfig: set task_embedding_dim or num_tasks, not both")
        self.image_keys = tuple(tuple(k) if isinstance(k, list) else k for k in self.image_keys)
        self.head_hidden = tuple(self.head_hidden)

    @classmethod
    def like(cls, skill_config, **overrides) -> "BCModelConfig":
        """The BC config with the same inputs/encoder as a :class:`~torchrl_skills.modules.skills.SkillModelConfig`."""
        names = ("image_keys", "camera", "camera_dim", "norm", "state_dim", "object_state_dim", "task_embedding_dim",
                 "num_tasks", "task_embed_dim", "n_components", "arm_dim", "gripper", "normalize_inputs")
        values = {n: getattr(skill_config, n) for n in names if hasattr(skill_config, n)}
        if hasattr(skill_config, "lstm_hidden"):
            values["lstm_hidden"] = skill_config.lstm_hidden
        if hasattr(skill_config, "subpolicy_mlp"):
            values["head_hidden"] = tuple(skill_config.subpolicy_mlp)
        if hasattr(skill_config, "action_min_scale"):
            values["min_scale"] = skill_config.action_min_scale
        values.update(overrides)
        return cls(**values)


def make_bc_model(cfg: BCModelConfig | None = None) -> ProbabilisticTensorDictSequential:
    """The BC actor built from a config, with the skill model's encoder classes.

    Examples:
        >>> actor = make_bc_model(BCModelConfig(image_keys=(), lstm_hidden=8, head_hidden=(8,), num_tasks=2))
        >>> actor.in_keys
        [('observation', 'state'), 'task_id', ('recurrent_state', 'bc_h'), ('recurrent_state', 'bc_c'), 'is_init']
    """
    from torchrl_skills.modules.skills import encoder_from_config

    cfg = cfg or BCModelConfig()
    encoder = encoder_from_config(cfg)
    return make_bc_actor(
        encoder, action_dim=cfg.arm_dim + (1 if cfg.gripper else 0), gripper=cfg.gripper, hidden_size=cfg.lstm_hidden,
        num_layers=cfg.lstm_layers, n_components=cfg.n_components, head_hidden=cfg.head_hidden, min_scale=cfg.min_scale,
    )


def make_bc_actor(
    encoder: nn.Module,
    *,
    action_dim: int = 7,
    gripper: bool = True,
    hidden_size: int = 1024,
    num_layers: int = 1,
    n_components: int = 5,
    head_hidden: Sequence[int] = (1024, 1024),
    min_scale: float = 1e-4,
    action_key=keys.ACTION,
    feature_key=keys.FEATURE,
) -> ProbabilisticTensorDictSequential:
    """The multitask BC policy (encoder → LSTM → GMM + gripper head) as a probabilistic actor.

    Args:
        encoder: an :class:`~torchrl_skills.modules.encoders.ObservationEncoder` (anything writing ``feature_key``
            with a ``feature_dim`` attribute).

    Keyword Args:
        action_dim: full action size (robosuite: 6 arm + 1 gripper = 7).
        gripper: model the last action dim with a 2-way categorical (Paper A, App. C.1); else all dims are GMM.
        hidden_size: LSTM hidden size (paper: 1024).
        num_layers: LSTM layers (paper: 1).
        n_components: GMM components (LIBERO: 5).
        head_hidden: head MLP sizes (paper: two layers of 1024).
        min_scale: floor on the GMM std.
        action_key: where the action is written.
        feature_key: the encoder's output entry.

    Raises:
        ValueError: an encoder without ``feature_dim``, or ``action_dim`` too small.
    """
    feature_dim = getattr(encoder, "feature_dim", None)
    if feature_dim is None:
        raise ValueError(
            f"make_bc_actor: the encoder {type(encoder).__name__} has no feature_dim; pass an ObservationEncoder"
        )
    arm_dim = action_dim - (1 if gripper else 0)
    if arm_dim < 1:
        raise ValueError(f"make_bc_actor: action_dim={action_dim} leaves no continuous dims (gripper={gripper})")
    lstm = LSTMModule(
        input_size=int(feature_dim), hidden_size=hidden_size, num_layers=num_layers,
        in_keys=[feature_key, *BC_RECURRENT], out_keys=[BC_HIDDEN, *[("next", *k) for k in BC_RECURRENT]],
    )
    head = GMMGripperHead(hidden_size, arm_dim=arm_dim, n_components=n_components, hidden=tuple(head_hidden),
                          gripper=gripper, min_scale=min_scale)
    dist_keys = BC_DIST if gripper else {k: v for k, v in BC_DIST.items() if k != "gripper_logits"}
    head_module = TensorDictModule(head if gripper else _DropNone(head), in_keys=[BC_HIDDEN], out_keys=list(dist_keys.values()))
    prob = ProbabilisticTensorDictModule(
        in_keys=dict(dist_keys),
        out_keys=[action_key],
        distribution_class=GMMGripperDistribution,
        default_interaction_type=InteractionType.DETERMINISTIC,
        return_log_prob=False,
    )
    return ProbabilisticTensorDictSequential(encoder, lstm, head_module, prob)


class _DropNone(nn.Module):
    """GMMGripperHead without gripper returns a trailing None; TensorDictModule wants tensors only."""

    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head

    def forward(self, x):
        return self.head(x)[:3]


def bc_primers(actor: nn.Module) -> list:
    """The env transforms a recurrent BC actor needs: ``[InitTracker(), TensorDictPrimer of its LSTM state]``.

    Examples:
        >>> from torchrl_skills.modules.encoders import ObservationEncoder
        >>> actor = make_bc_actor(ObservationEncoder(state_dim=3), hidden_size=8, head_hidden=())
        >>> [type(t).__name__ for t in bc_primers(actor)]
        ['InitTracker', 'TensorDictPrimer']
    """
    from torchrl.envs import InitTracker

    primers = [m.make_tensordict_primer() for m in actor.modules() if isinstance(m, LSTMModule)]
    return [InitTracker(), *primers]
