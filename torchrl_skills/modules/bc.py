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
one step at a time while acting, carrying its LSTM state in ``("next", "recurrent_state_*")``; give the env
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

__all__ = ["make_bc_actor", "bc_primers", "BC_HIDDEN", "BC_DIST"]

#: The LSTM output of the BC policy.
BC_HIDDEN = ("bc", "hidden")
#: The distribution parameters written by the head, by GMMGripperDistribution argument name.
BC_DIST = {
    "logits": ("bc", "dist", "logits"),
    "loc": ("bc", "dist", "loc"),
    "scale": ("bc", "dist", "scale"),
    "gripper_logits": ("bc", "dist", "gripper_logits"),
}


def make_bc_actor(
    encoder: nn.Module,
    *,
    action_dim: int = 7,
    gripper: bool = True,
    hidden_size: int = 1024,
    num_layers: int = 1,
    n_components: int = 5,
    head_hidden: Sequence[int] = (1024, 1024),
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
        input_size=int(feature_dim), hidden_size=hidden_size, num_layers=num_layers, in_key=feature_key, out_key=BC_HIDDEN
    )
    head = GMMGripperHead(hidden_size, arm_dim=arm_dim, n_components=n_components, hidden=tuple(head_hidden), gripper=gripper)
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
