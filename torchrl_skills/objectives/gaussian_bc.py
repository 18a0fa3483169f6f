"""Behaviour cloning for the Gaussian MLP policy (Paper B §3, A.1).

Paper B trains ``a_t = pi([q(I_t), s_t])`` by behaviour cloning with a policy that outputs the mean
and variance of a Gaussian; it does not write the loss out. For a Gaussian policy the maximum-
likelihood BC loss is the negative log-likelihood of the expert action, which is the default here
(``loss_function="nll"``); ``"mse"`` regresses the mean instead. Either way the detached metric
``action_mse`` is the mean squared error between the policy's deterministic action (the Gaussian
mean) and the expert action: the held-out quantity Paper B's offline checkpoint selection uses
(A.2; see :mod:`torchrl_skills.evaluation.selection`).

torchrl's :class:`~torchrl.objectives.BCLoss` also computes the NLL for our actor (it writes
``"loc"``/``"scale"``); this loss adds the per-element mask of padded ``batch_time`` samples, the
``action_mse`` metric, and the MSE-of-the-mean option.

Reference:
    Paper B, §3 (BC on D_demo) and Appendix A.1 / A.2.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.modules import ProbabilisticActor

from torchrl_skills import keys
from torchrl_skills.objectives._common import KeyedLoss, valid_mask

__all__ = ["GaussianBCLoss"]


def _deterministic(dist) -> torch.Tensor:
    sample = getattr(dist, "deterministic_sample", None)
    return sample if sample is not None else dist.mean


class GaussianBCLoss(KeyedLoss):
    """BC loss for a Gaussian ``ProbabilisticActor`` (e.g. from ``make_gaussian_policy``).

    Args:
        actor_network (ProbabilisticActor): a policy whose ``get_dist(td)`` is a distribution over
            ``[*B, A]`` actions with a per-sample ``log_prob`` (IndependentNormal / TanhNormal).

    Keyword Args:
        loss_function (str): ``"nll"`` (negative log-likelihood; default) or ``"mse"`` (squared
            error of the distribution's deterministic action, summed over action dims).
        tanh_eps (float): with a bounded (TanhNormal) actor, expert actions are clamped to
            ``[low + eps, high - eps]`` before the NLL (the density is infinite at the bounds).
            Defaults to 1e-4.

    Reads the actor's in_keys, ``action`` and, if present, ``mask``; writes ``loss_bc`` and the
    detached metrics ``action_mse`` (per action dimension) and ``nll``.

    Reference:
        Paper B, §3 and Appendix A.1.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules import GaussianMLP, make_gaussian_policy
        >>> actor = make_gaussian_policy(GaussianMLP(9, 4, num_cells=(16,)), obs_keys=[keys.STATE])
        >>> loss = GaussianBCLoss(actor)
        >>> td = TensorDict({keys.STATE: torch.randn(2, 5, 9), keys.ACTION: torch.rand(2, 5, 4),
        ...                  keys.MASK: torch.ones(2, 5, dtype=torch.bool)}, [2, 5])
        >>> out = loss(td)
        >>> sorted(out.keys()), out["loss_bc"].shape
        (['action_mse', 'loss_bc', 'nll'], torch.Size([]))
    """

    @dataclass
    class _AcceptedKeys:
        """Entries read by the loss.

        Attributes:
            action (NestedKey): expert action. Defaults to ``keys.ACTION``.
            mask (NestedKey): valid-step mask (optional entry). Defaults to ``keys.MASK``.
        """

        action: NestedKey = keys.ACTION
        mask: NestedKey = keys.MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_bc", "action_mse", "nll"]

    actor_network: ProbabilisticActor
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(self, actor_network: ProbabilisticActor, *, loss_function: str = "nll", tanh_eps: float = 1e-4) -> None:
        super().__init__()
        if loss_function not in ("nll", "mse"):
            raise ValueError(f"loss_function={loss_function!r}; expected 'nll' or 'mse'")
        if not hasattr(actor_network, "get_dist"):
            raise TypeError(f"actor_network must have get_dist (a ProbabilisticActor), got {type(actor_network).__name__}")
        self.loss_function = loss_function
        self.tanh_eps = float(tanh_eps)
        self.convert_to_functional(actor_network, "actor_network")

    @property
    def in_keys(self):
        return list({*self.actor_network.in_keys, self.tensor_keys.action, self.tensor_keys.mask})

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        expert = self._entry(tensordict, "action", what="expert action")
        mask = valid_mask(tensordict, self.tensor_keys.mask, tensordict.batch_size)
        td = tensordict.copy()
        with self.actor_network_params.to_module(self.actor_network):
            dist = self.actor_network.get_dist(td)
        mean = _deterministic(dist)
        if mean.shape != expert.shape:
            raise ValueError(f"policy actions {tuple(mean.shape)} do not match expert actions {tuple(expert.shape)}")
        target = expert.to(mean.dtype)
        low, high = getattr(dist, "low", None), getattr(dist, "high", None)
        if low is not None and high is not None:
            target_nll = torch.maximum(torch.minimum(target, high - self.tanh_eps), low + self.tanh_eps)
        else:
            target_nll = target
        nll = -dist.log_prob(target_nll)
        sq = (mean - target).pow(2)
        if nll.shape != sq.shape[:-1]:
            raise ValueError(
                f"log_prob has shape {tuple(nll.shape)}, expected the batch shape {tuple(sq.shape[:-1])}; "
                "use an actor whose distribution sums over action dims (IndependentNormal / TanhNormal)"
            )
        per_sample = nll if self.loss_function == "nll" else sq.sum(-1)
        if mask is not None:
            n = mask.sum().clamp_min(1)
            loss = torch.where(mask, per_sample, torch.zeros_like(per_sample)).sum() / n
            mse = torch.where(mask, sq.mean(-1), torch.zeros_like(nll)).sum() / n
            nll_m = torch.where(mask, nll, torch.zeros_like(nll)).sum() / n
        else:
            loss, mse, nll_m = per_sample.mean(), sq.mean(), nll.mean()
        return TensorDict({"loss_bc": loss, "action_mse": mse.detach(), "nll": nll_m.detach()})
