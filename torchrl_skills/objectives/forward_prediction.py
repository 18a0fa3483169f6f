"""Forward-prediction objective: a beta-VAE that decodes the frame n steps ahead (Paper B §3, §5.1).

Same loss as :class:`~torchrl_skills.objectives.beta_vae.BetaVAELoss` with ``I_target = I_{t+n}``
(``n = 5`` in all of Paper B's forward-prediction runs). Input: a ``batch_time`` batch ``[B, T]``
of video windows (``T > n``). Every pair ``(t, t + n)`` with both steps valid
(``("collector", "mask")``, if present) is one sample.

Action conditioning (``condition_on_actions=True``, the "standard dynamics model" of §5.1): the
actions ``a_t, a_{t+1}, ..., a_{t+n-1}`` (the n actions taken between frame t and frame t + n)
are concatenated, in time order, into a ``[n * A]`` vector that is passed to the decoder as its
condition, i.e. the decoder sees ``[z_t; a_t; ...; a_{t+n-1}]`` (build it with
``FitVidDecoder(cond_dim=n * A)``). For n = 1 this is §5.1's ``(I_t, a_t) -> I_{t+1}``. Without
conditioning no action entry is read, so action-free videos work.

Reference:
    Paper B, §3 (forward prediction, n = 5) and §5.1 (action vs no action).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_skills import keys
from torchrl_skills.objectives.beta_vae import _VAELoss

__all__ = ["ForwardPredictionLoss", "action_chunks", "forward_pairs"]


def forward_pairs(mask: torch.Tensor, horizon: int) -> torch.Tensor:
    """Valid ``(t, t + horizon)`` pairs of a ``[B, T]`` mask: a ``[B, T - horizon]`` bool tensor.

    Examples:
        >>> m = torch.tensor([[True, True, True, False]])
        >>> forward_pairs(m, 1)
        tensor([[ True,  True, False]])
    """
    return mask[:, :-horizon] & mask[:, horizon:]


def action_chunks(action: torch.Tensor, horizon: int) -> torch.Tensor:
    """``[B, T, A] -> [B, T - horizon, horizon * A]``: row t holds ``a_t, ..., a_{t+horizon-1}``.

    Examples:
        >>> a = torch.arange(5.0).view(1, 5, 1)
        >>> action_chunks(a, 2)[0]
        tensor([[0., 1.],
                [1., 2.],
                [2., 3.]])
    """
    T = action.shape[1]
    chunks = action.unfold(1, horizon, 1)[:, : T - horizon]  # [B, T-h, A, h]
    return chunks.transpose(-1, -2).flatten(-2)


class ForwardPredictionLoss(_VAELoss):
    """Predict frame ``t + horizon`` from frame ``t`` through a beta-VAE bottleneck.

    Args:
        encoder (nn.Module): Gaussian encoder with ``posterior(image) -> (loc, scale)``.
        decoder (nn.Module): ``decoder(z)`` or, with actions, ``decoder(z, cond)`` -> image in ``[0, 1]``.

    Keyword Args:
        horizon (int): n, frames ahead. Defaults to 5 (Paper B §3).
        condition_on_actions (bool): feed ``a_t .. a_{t+n-1}`` to the decoder. Defaults to False.
        beta (float): KL weight. Defaults to 1e-6 (as :class:`BetaVAELoss`).
        reconstruction (str): ``"mean"`` or ``"sum"``. Defaults to ``"mean"``.

    Reads ``image`` ``[B, T, C, H, W]``, ``mask`` ``[B, T]`` (optional) and, with conditioning,
    ``action`` ``[B, T, A]``. Writes ``loss_reconstruction``, ``loss_kl`` and detached ``kl``, ``mse``.

    Reference:
        Paper B, §3 (I_target = I_{i+n}, n = 5) and §5.1.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules import FitVidEncoder, FitVidDecoder, FITVID_PRESETS
        >>> p = FITVID_PRESETS["smoke"]
        >>> loss = ForwardPredictionLoss(FitVidEncoder(**p, variational=True), FitVidDecoder(**p, cond_dim=5 * 4),
        ...                              condition_on_actions=True)
        >>> td = TensorDict({keys.IMAGE: torch.rand(2, 8, 3, 64, 64), keys.ACTION: torch.randn(2, 8, 4)}, [2, 8])
        >>> loss(td)["loss_reconstruction"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Entries read by the loss.

        Attributes:
            image (NestedKey): video frames ``[B, T, C, H, W]``. Defaults to ``keys.IMAGE``.
            action (NestedKey): actions ``[B, T, A]`` (only with conditioning). Defaults to ``keys.ACTION``.
            mask (NestedKey): valid-step mask (optional entry). Defaults to ``keys.MASK``.
        """

        image: NestedKey = keys.IMAGE
        action: NestedKey = keys.ACTION
        mask: NestedKey = keys.MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        encoder: nn.Module,
        decoder: nn.Module,
        *,
        horizon: int = 5,
        condition_on_actions: bool = False,
        beta: float = 1e-6,
        reconstruction: str = "mean",
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        super().__init__(encoder, decoder, beta=beta, reconstruction=reconstruction)
        cond_dim = getattr(decoder, "cond_dim", None)
        if cond_dim is not None and not condition_on_actions and cond_dim:
            raise ValueError(
                f"decoder has cond_dim={cond_dim} but condition_on_actions=False; build it with cond_dim=0"
            )
        if cond_dim is not None and condition_on_actions and (cond_dim == 0 or cond_dim % horizon):
            raise ValueError(
                f"condition_on_actions=True needs a decoder with cond_dim = horizon * action_dim "
                f"(horizon={horizon}), got cond_dim={cond_dim}"
            )
        self.horizon = int(horizon)
        self.condition_on_actions = bool(condition_on_actions)

    @property
    def in_keys(self):
        ks = [self.tensor_keys.image, self.tensor_keys.mask]
        return ks + [self.tensor_keys.action] if self.condition_on_actions else ks

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.horizon
        image, mask = self._videos(tensordict)
        T = image.shape[1]
        if T <= n:
            raise ValueError(f"windows of T={T} steps are too short for horizon={n}; sample slices of > {n} steps")
        pairs = forward_pairs(mask, n)
        if not pairs.any():
            raise ValueError(f"no valid (t, t+{n}) pair in the batch: every window has <= {n} valid steps")
        source = image[:, :-n][pairs]
        target = image[:, n:][pairs]
        cond = None
        if self.condition_on_actions:
            action = tensordict.get(self.tensor_keys.action, None)
            if action is None:
                raise KeyError(
                    f"ForwardPredictionLoss(condition_on_actions=True) needs actions at {self.tensor_keys.action!r}, "
                    "which this batch lacks (action-free videos: use condition_on_actions=False)"
                )
            cond = action_chunks(action, n)[pairs]
        return self._vae_loss(source, target, cond)
