"""Masked sequence behaviour cloning: the NLL of demo actions under a recurrent policy run over whole episodes.

``loss_bc = - Σ_{b,t} m_{b,t} log π(a_{b,t} | s_{b,1:t}, l) / Σ_{b,t} m_{b,t}`` where ``m`` is the valid-step mask of
padded ``[B, T]`` batches (``keys.MASK``; all ones when absent). The actor runs under
``set_recurrent_mode(True)``; when the batch has no ``keys.IS_INIT`` entry one is added (True at t = 0), so the
recurrent state starts fresh on each episode.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §4.2 / Appendix C.2 (the
    multitask BC baseline trained on full trajectories).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_skills import keys
    >>> from torchrl_skills.modules.bc import make_bc_actor
    >>> from torchrl_skills.modules.encoders import ObservationEncoder
    >>> actor = make_bc_actor(ObservationEncoder(state_dim=9), hidden_size=16, n_components=2, head_hidden=(16,))
    >>> loss = SequenceBCLoss(actor)
    >>> mask = torch.ones(2, 5, dtype=torch.bool); mask[1, 3:] = False
    >>> td = TensorDict({keys.STATE: torch.zeros(2, 5, 9), keys.ACTION: torch.zeros(2, 5, 7), keys.MASK: mask},
    ...                 batch_size=[2, 5])
    >>> out = loss(td)
    >>> sorted(out.keys())
    ['action_mse', 'gripper_accuracy', 'loss_bc', 'num_steps']
    >>> out["loss_bc"].requires_grad, out["action_mse"].requires_grad
    (True, False)
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.modules import set_recurrent_mode
from torchrl.objectives.common import LossModule

from torchrl_skills import keys

__all__ = ["SequenceBCLoss"]


class SequenceBCLoss(LossModule):
    """Masked NLL of demo actions for a recurrent probabilistic actor over padded ``[B, T]`` episodes.

    Args:
        actor_network: a probabilistic actor with ``get_dist`` (e.g. :func:`~torchrl_skills.modules.bc.make_bc_actor`).

    Keyword Args:
        gripper_dim: index of the binary gripper dim used for the ``gripper_accuracy`` metric (None: skip it).

    Keys (change with :meth:`set_keys`): ``action``, ``mask``, ``is_init``.

    Returns (from ``forward``): ``loss_bc`` and the detached metrics ``action_mse`` (of the deterministic action),
    ``gripper_accuracy`` (sign agreement of the gripper dim) and ``num_steps`` (valid steps in the batch).
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            action: the demo action.
            mask: valid-step mask of padded batches (True = valid); optional in the data.
            is_init: first-step flag that resets the recurrent state.
        """

        action: NestedKey = keys.ACTION
        mask: NestedKey = keys.MASK
        is_init: NestedKey = keys.IS_INIT

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_bc", "action_mse", "gripper_accuracy", "num_steps"]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(self, actor_network: TensorDictModule, *, gripper_dim: int | None = -1) -> None:
        super().__init__()
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(
                f"SequenceBCLoss: actor_network must be a probabilistic module with get_dist "
                f"(got {type(actor_network).__name__}); build it with make_bc_actor(...)"
            )
        self.convert_to_functional(actor_network, "actor_network")
        self.gripper_dim = gripper_dim
        self._in_keys = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        if self._in_keys is None:
            k = self.tensor_keys
            self._in_keys = list(dict.fromkeys([k.action, k.mask, k.is_init, *self.actor_network.in_keys]))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def set_keys(self, **kwargs):
        super().set_keys(**kwargs)
        self._in_keys = None
        return self

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        if tensordict.ndim != 2:
            raise ValueError(
                f"SequenceBCLoss expects padded [B, T] episodes, got batch_size={list(tensordict.batch_size)}; "
                "use DemoDataset.episode_loader(...) or unsqueeze a single episode"
            )
        action = tensordict.get(k.action, None)
        if action is None:
            raise KeyError(f"SequenceBCLoss: the batch has no action entry {k.action!r}; pass set_keys(action=...)")
        B, T = tensordict.shape
        mask = tensordict.get(k.mask, None)
        mask = torch.ones(B, T, dtype=torch.bool, device=action.device) if mask is None else mask.reshape(B, T).bool()
        td = tensordict.copy()
        if td.get(k.is_init, None) is None:
            is_init = torch.zeros(B, T, 1, dtype=torch.bool, device=action.device)
            is_init[:, 0] = True
            td.set(k.is_init, is_init)
        with self.actor_network_params.to_module(self.actor_network), set_recurrent_mode(True):
            dist = self.actor_network.get_dist(td)
        log_prob = dist.log_prob(action)
        if log_prob.shape != (B, T):
            raise ValueError(f"SequenceBCLoss: log_prob has shape {tuple(log_prob.shape)}, expected {(B, T)}")
        maskf = mask.to(log_prob.dtype)
        count = maskf.sum().clamp_min(1.0)
        loss = -(log_prob * maskf).sum() / count
        with torch.no_grad():
            pred = dist.deterministic_sample if hasattr(dist, "deterministic_sample") else dist.mode
            mse = (((pred - action) ** 2).mean(-1) * maskf).sum() / count
            out = {"loss_bc": loss, "action_mse": mse, "num_steps": maskf.sum()}
            if self.gripper_dim is not None:
                agree = ((pred[..., self.gripper_dim] > 0) == (action[..., self.gripper_dim] > 0)).to(maskf.dtype)
                out["gripper_accuracy"] = (agree * maskf).sum() / count
            else:
                out["gripper_accuracy"] = torch.full((), float("nan"))
        return TensorDict(out, batch_size=[])
