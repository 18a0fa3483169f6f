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
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from torchrl_skills import keys
from torchrl_skills.objectives.beta_vae import _RECON, _posterior_check, _valid_mask, vae_terms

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


class ForwardPredictionLoss(LossModule):
    """Predict frame ``t + horizon`` from frame ``t`` through a beta-VAE bottleneck.

    Args:
        encoder (nn.Module): Gaussian encoder with ``posterior(image) -> (loc, scale)``.
        decoder (nn.Module): ``decoder(z)`` or, with actions, ``decoder(z, cond)`` -> image in ``[0, 1]``.

    Keyword Args:
        horizon (int): n, frames ahead. Defaults to 5 (Paper B §3).
        condition_on_actions (bool): feed ``a_t .. a_{t+n-1}`` to the decoder. Defaults to False.
        beta (float): KL weight. Defaults to 1e-4 (as :class:`BetaVAELoss`).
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
    out_keys = ["loss_reconstruction", "loss_kl", "kl", "mse"]

    encoder: nn.Module
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams
    decoder: nn.Module
    decoder_params: TensorDictParams
    target_decoder_params: TensorDictParams

    def __init__(
        self,
        encoder: nn.Module,
        decoder: nn.Module,
        *,
        horizon: int = 5,
        condition_on_actions: bool = False,
        beta: float = 1e-4,
        reconstruction: str = "mean",
    ) -> None:
        super().__init__()
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if beta < 0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        if reconstruction not in _RECON:
            raise ValueError(f"reconstruction={reconstruction!r}; expected one of {_RECON}")
        _posterior_check(encoder)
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
        self.beta = float(beta)
        self.reconstruction = reconstruction
        self.convert_to_functional(encoder, "encoder")
        self.convert_to_functional(decoder, "decoder")

    def set_keys(self, **kwargs) -> "LossModule":
        """Changes the entries read (names of ``_AcceptedKeys``); returns ``self``."""
        super().set_keys(**kwargs)
        return self

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        ks = [self.tensor_keys.image, self.tensor_keys.mask]
        return ks + [self.tensor_keys.action] if self.condition_on_actions else ks

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.horizon
        image = tensordict.get(self.tensor_keys.image, None)
        if image is None:
            raise KeyError(f"ForwardPredictionLoss: no {self.tensor_keys.image!r} entry; set_keys(image=...)")
        if image.ndim != 5:
            raise ValueError(
                f"ForwardPredictionLoss needs video windows [B, T, C, H, W] (a batch_time sample), "
                f"got {self.tensor_keys.image!r} with shape {tuple(image.shape)}"
            )
        B, T = image.shape[:2]
        if T <= n:
            raise ValueError(f"windows of T={T} steps are too short for horizon={n}; sample slices of > {n} steps")
        mask = _valid_mask(tensordict, self.tensor_keys.mask, image.shape[:2])
        if mask is None:
            mask = torch.ones(B, T, dtype=torch.bool, device=image.device)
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
        with self.encoder_params.to_module(self.encoder), self.decoder_params.to_module(self.decoder):
            terms = vae_terms(self.encoder, self.decoder, source, target, cond, reconstruction=self.reconstruction)
        return TensorDict(
            {
                "loss_reconstruction": terms["recon"].mean(),
                "loss_kl": self.beta * terms["kl"].mean(),
                "kl": terms["kl"].mean().detach(),
                "mse": terms["mse"].mean().detach(),
            }
        )
