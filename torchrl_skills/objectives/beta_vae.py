"""beta-VAE reconstruction objective (Paper B §3).

Minimises the negative of

    L_vae = E_{I ~ D} [ E_{q(z|I)} log p(I_target | z) - beta * KL(q(z|I) || N(0, I)) ]

with ``I_target = I`` (reconstruction). The posterior is a diagonal Gaussian from the encoder's
``posterior(image) -> (loc, scale)`` (e.g. ``FitVidEncoder(variational=True)``), sampled with the
reparameterisation trick. The decoder maps ``z`` to per-pixel means in ``[0, 1]``; the likelihood
is an isotropic Gaussian, so ``-log p`` is a squared error up to constants:

* ``reconstruction="mean"`` (default): the per-pixel mean squared error of each frame
  (a Gaussian whose variance is folded into beta);
* ``reconstruction="sum"``: the squared error summed over pixels (``-log p`` for sigma^2 = 1/2).

The KL is the closed form ``0.5 * sum_d (scale^2 + loc^2 - 1 - log scale^2)``, summed over latent
dimensions. Both are averaged over valid frames (padded steps of a ``batch_time`` batch, marked by
``("collector", "mask")``, are dropped before encoding).

Paper B gives no value for beta. The default ``beta = 1e-6`` with the per-pixel mean error is our choice, made on
validation data: at 1e-4 the posterior kept 2-6 nats per frame and a frozen probe on it did worse than on a random
CNN (0.085-0.110 held-out MSE against 0.057-0.066 for random inits, not improving with steps); at 1e-6 the probe
fell steadily to 0.054 at 1000 steps on the same 20 videos (docs/results-shift.md). Set it per study.

Reference:
    Paper B, §3 (beta-VAE, Higgins et al. 2017); Kingma & Welling 2014 (reparameterisation).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.fitvid import to_float_image
from torchrl_skills.objectives._common import KeyedLoss, valid_mask

__all__ = ["BetaVAELoss", "gaussian_kl_standard_normal", "vae_terms"]

_RECON = ("mean", "sum")


def gaussian_kl_standard_normal(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Closed-form ``KL(N(loc, scale^2) || N(0, 1))`` summed over the last dimension.

    Examples:
        >>> gaussian_kl_standard_normal(torch.zeros(2, 3), torch.ones(2, 3))
        tensor([0., 0.])
    """
    return 0.5 * (scale.pow(2) + loc.pow(2) - 1.0 - 2.0 * scale.log()).sum(-1)


def _require_posterior(encoder: nn.Module) -> None:
    if not callable(getattr(encoder, "posterior", None)):
        raise TypeError(
            f"{type(encoder).__name__} has no posterior(image) -> (loc, scale) method; the beta-VAE objectives "
            "need a Gaussian encoder, e.g. FitVidEncoder(variational=True)"
        )


def _posterior_check(encoder: nn.Module) -> None:
    _require_posterior(encoder)
    if getattr(encoder, "variational", True) is False:
        raise TypeError(
            f"{type(encoder).__name__} was built with variational=False; build it with variational=True "
            "for BetaVAELoss / ForwardPredictionLoss"
        )


def vae_terms(
    encoder: nn.Module,
    decoder: nn.Module,
    source: torch.Tensor,
    target: torch.Tensor,
    cond: torch.Tensor | None = None,
    *,
    reconstruction: str = "mean",
) -> dict[str, torch.Tensor]:
    """Per-frame beta-VAE terms for source frames ``[N, C, H, W]`` and target frames ``[N, C, H, W]``.

    Returns a dict of ``[N]`` tensors: ``"recon"`` (the reconstruction error as configured),
    ``"mse"`` (per-pixel mean squared error) and ``"kl"`` (closed-form KL to N(0, I)), plus the
    ``"loc"`` / ``"scale"`` of the posterior ``[N, D]``.
    """
    _require_posterior(encoder)
    loc, scale = encoder.posterior(source)
    z = loc + scale * torch.randn_like(scale)
    pred = decoder(z) if cond is None else decoder(z, cond)
    target = to_float_image(target).to(pred.dtype)
    if pred.shape != target.shape:
        raise ValueError(f"decoder output {tuple(pred.shape)} does not match the target frames {tuple(target.shape)}")
    sq = (pred - target).pow(2).flatten(1)
    mse = sq.mean(-1)
    recon = mse if reconstruction == "mean" else sq.sum(-1)
    return {"recon": recon, "mse": mse, "kl": gaussian_kl_standard_normal(loc, scale), "loc": loc, "scale": scale}


class _VAELoss(KeyedLoss):
    """Shared part of :class:`BetaVAELoss` and ``ForwardPredictionLoss``: checks and stores ``beta`` /
    ``reconstruction``, makes the encoder and decoder functional, and turns source / target frames
    into the ``loss_reconstruction``, ``loss_kl``, ``kl``, ``mse`` entries."""

    out_keys = ["loss_reconstruction", "loss_kl", "kl", "mse"]

    encoder: nn.Module
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams
    decoder: nn.Module
    decoder_params: TensorDictParams
    target_decoder_params: TensorDictParams

    def __init__(self, encoder: nn.Module, decoder: nn.Module, *, beta: float, reconstruction: str) -> None:
        super().__init__()
        if beta < 0:
            raise ValueError(f"beta must be >= 0, got {beta}")
        if reconstruction not in _RECON:
            raise ValueError(f"reconstruction={reconstruction!r}; expected one of {_RECON}")
        _posterior_check(encoder)
        self.beta = float(beta)
        self.reconstruction = reconstruction
        self.convert_to_functional(encoder, "encoder")
        self.convert_to_functional(decoder, "decoder")

    def _vae_loss(self, source: torch.Tensor, target: torch.Tensor, cond: torch.Tensor | None = None) -> TensorDict:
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


class BetaVAELoss(_VAELoss):
    """beta-VAE reconstruction loss: ``loss_reconstruction + loss_kl`` (``loss_kl`` already has beta).

    Args:
        encoder (nn.Module): Gaussian encoder with ``posterior(image) -> (loc, scale)``.
        decoder (nn.Module): ``decoder(z) -> image`` in ``[0, 1]`` (e.g. ``FitVidDecoder``).

    Keyword Args:
        beta (float): KL weight. Defaults to 1e-6 (Paper B gives none; see the module docstring).
        reconstruction (str): ``"mean"`` (per-pixel mean squared error) or ``"sum"``. Defaults to ``"mean"``.

    Reads ``image`` (any batch shape; uint8 or float in [0, 1]) and, if present, ``mask``. Writes
    ``loss_reconstruction``, ``loss_kl`` and the detached metrics ``kl`` (unweighted) and ``mse``.

    Reference:
        Paper B, §3, L_vae with I_target = I_i.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules import FitVidEncoder, FitVidDecoder, FITVID_PRESETS
        >>> p = FITVID_PRESETS["smoke"]
        >>> loss = BetaVAELoss(FitVidEncoder(**p, variational=True), FitVidDecoder(**p))
        >>> td = TensorDict({keys.IMAGE: torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)}, [2, 3])
        >>> out = loss(td)
        >>> sorted(out.keys()), out["loss_kl"].shape
        (['kl', 'loss_kl', 'loss_reconstruction', 'mse'], torch.Size([]))
    """

    @dataclass
    class _AcceptedKeys:
        """Entries read by the loss.

        Attributes:
            image (NestedKey): frames to encode and reconstruct. Defaults to ``keys.IMAGE``.
            mask (NestedKey): valid-step mask (optional entry). Defaults to ``keys.MASK``.
        """

        image: NestedKey = keys.IMAGE
        mask: NestedKey = keys.MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, encoder: nn.Module, decoder: nn.Module, *, beta: float = 1e-6, reconstruction: str = "mean") -> None:
        super().__init__(encoder, decoder, beta=beta, reconstruction=reconstruction)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        image = self._entry(tensordict, "image")
        mask = valid_mask(tensordict, self.tensor_keys.mask, image.shape[:-3])
        frames = image[mask] if mask is not None else image.reshape(-1, *image.shape[-3:])
        if frames.shape[0] == 0:
            raise ValueError("BetaVAELoss: the batch has no valid frame (mask is all False)")
        return self._vae_loss(frames, frames)
