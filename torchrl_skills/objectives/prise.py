"""PRISE losses: stage I (action codes, :class:`PriseLoss`) and stage III (token policy, :class:`PriseTokenLoss`).

**Stage I** (:class:`PriseLoss`), per valid step t of a padded ``[B, T]`` demo batch (mask ``keys.MASK``), with
z_t the history-transformer latent, u_t = f(sg[z_t], a_t) the action encoder's output, e_t its nearest code and
ũ_t = u_t + sg[e_t − u_t] the straight-through code:

* ``loss_vq`` = ``vq_weight`` · [ mean_d (sg[u_t] − e_t)² + β · mean_d (u_t − sg[e_t])² ] — the codebook and
  commitment terms of VQ-VAE, β = 0.25 (PRISE's code puts β on the codebook term instead; we keep VQ-VAE's
  form, where β weighs the commitment);
* ``loss_decoder`` = ``decoder_weight`` · − log p(a_t | z_t + ũ_t), the GMM + gripper decoder's NLL (PRISE's
  GMM head scales it by 0.01);
* ``loss_dynamics`` = ``dynamics_weight`` · Σ_{k=1..K} mean_t [2 − 2 cos(q(g(ẑ_{t,k})), sg[g(z_{t+k})])], the
  BYOL-style latent forward loss with ẑ_{t,0} = z_t, ẑ_{t,k} = h(ẑ_{t,k−1} + ũ_{t+k−1}) (``transition``),
  g the projector, q the predictor and a stop-gradient target; K = ``horizon`` (PRISE nstep: 3). A term counts
  only where step t + k is inside the episode.

Every term is a masked mean over valid steps; the other outputs are detached metrics.

**Stage III** (:class:`PriseTokenLoss`): the encoder, history transformer, action encoder and codebook are frozen.
Each step's code is the frozen quantiser's, its label the longest vocabulary token that is a prefix of the codes
from t on (:func:`~torchrl_skills.modules.prise.longest_prefix_tokens`; ``label="bpe"`` takes the first token of
the BPE encoding of that suffix, as PRISE's code does). ``loss_token`` is the cross-entropy of the token policy
over sg[z_t]; with ``finetune_decoder`` ``loss_decoder`` = ``decoder_weight`` · − log p(a_t | z_t + sg[e(code_t)])
(PRISE: α = 1; its code weighs every token's decoded actions by a Gumbel-softmax of the policy instead — decoding
the label token gives exactly these codes).

Reference:
    Zheng et al., "PRISE: LLM-Style Sequence Compression for Learning Temporal Action Abstractions in Control",
    ICML 2024, §4; van den Oord et al., "Neural Discrete Representation Learning", 2017 (VQ-VAE);
    Grill et al., "Bootstrap Your Own Latent", 2020 (BYOL).

Examples:
    >>> import torch
    >>> from torchrl_skills.modules.prise import PriseModelConfig, make_prise_model, _example_batch
    >>> model = make_prise_model(PriseModelConfig(image_keys=(), latent_dim=8, history=2, transformer_layers=1,
    ...                                           transformer_heads=2, hidden_dim=8, decoder_hidden=(8,), num_codes=3))
    >>> out = PriseLoss(model)(_example_batch(2, 5))
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_decoder', 'loss_dynamics', 'loss_vq']
    >>> out["loss_vq"].shape, out["code_perplexity"].requires_grad
    (torch.Size([]), False)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_skills import keys
from torchrl_skills.modules.prise import PriseModel, longest_prefix_tokens
from torchrl_skills.objectives._common import valid_mask

__all__ = ["PriseLoss", "PriseTokenLoss"]


def _mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (torch.where(mask, x, torch.zeros_like(x)) * m).sum() / m.sum().clamp_min(1.0)


def _shift(x: torch.Tensor, s: int, fill=0) -> torch.Tensor:
    """``x[:, s:]`` padded at the end with ``fill`` back to length T (dim 1)."""
    if s == 0:
        return x
    pad = torch.full_like(x[:, :s], fill)
    return torch.cat([x[:, s:], pad], 1)[:, : x.shape[1]]


class _PriseLossBase(LossModule):
    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            action: the demo action.
            mask: valid-step mask of padded batches (True = valid); optional in the data.
        """

        action: NestedKey = keys.ACTION
        mask: NestedKey = keys.MASK

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    prise_network: PriseModel
    prise_network_params: TensorDictParams
    target_prise_network_params: TensorDictParams

    def __init__(self, model: PriseModel) -> None:
        super().__init__()
        if not isinstance(model, PriseModel):
            raise TypeError(f"{type(self).__name__}: expected a PriseModel (make_prise_model), got {type(model).__name__}")
        self.convert_to_functional(model, "prise_network")
        self.model = model

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        k = self.tensor_keys
        return list(dict.fromkeys([k.action, k.mask, *self.model.encoder.in_keys]))

    def set_keys(self, **kwargs):
        """Changes the entries read (``action``, ``mask``); returns ``self``."""
        super().set_keys(**kwargs)
        return self

    def _inputs(self, tensordict: TensorDictBase):
        if tensordict.ndim != 2:
            raise ValueError(
                f"{type(self).__name__} expects padded [B, T] episodes, got batch_size={list(tensordict.batch_size)}; "
                "use DemoDataset.episode_loader(...)"
            )
        k = self.tensor_keys
        action = tensordict.get(k.action, None)
        if action is None:
            raise KeyError(f"{type(self).__name__}: the batch has no action entry {k.action!r}; set_keys(action=...)")
        if action.shape[-1] != self.model.config.action_dim:
            raise ValueError(f"{type(self).__name__}: actions have {action.shape[-1]} dims, the model expects "
                             f"{self.model.config.action_dim} (arm_dim + gripper)")
        mask = valid_mask(tensordict, k.mask, tensordict.batch_size)
        if mask is None:
            mask = torch.ones(tensordict.batch_size, dtype=torch.bool, device=action.device)
        return tensordict.copy(), action, mask

    @staticmethod
    def _action_mse(dist, action, mask) -> torch.Tensor:
        with torch.no_grad():
            return _mean((dist.deterministic_sample - action).pow(2).mean(-1), mask)


class PriseLoss(_PriseLossBase):
    """Stage I of PRISE: VQ action codes, decoder NLL and the latent forward (dynamics) loss (module docstring).

    Args:
        model (PriseModel): the model (:func:`~torchrl_skills.modules.prise.make_prise_model`).

    Keyword Args:
        horizon (int): K, steps of the latent forward model (PRISE nstep: 3).
        beta (float): commitment weight β (0.25; PRISE's code weighs the commitment by 1 and the codebook by 0.25).
        codebook_weight (float): weight of the codebook term (1, VQ-VAE's form).
        decoder_weight (float): weight of the decoder NLL (PRISE's GMM loss coefficient: 0.01).
        dynamics_weight (float): weight of the dynamics term (1).
        vq_weight (float): weight of the VQ term (1).

    Keys (change with :meth:`set_keys`): ``action``, ``mask``.

    Returns (from ``forward``): ``loss_vq``, ``loss_decoder``, ``loss_dynamics`` and the detached metrics
    ``decoder_nll`` (unweighted), ``action_mse`` (decoder mode vs demo), ``codebook``, ``commitment``,
    ``quantization_error`` (the mean squared distance of the vectors to their codes over the vectors' variance: the
    share of their spread the codebook leaves unexplained, scale-free), ``dynamics_cos`` (mean cosine of the 1-step
    prediction), ``code_perplexity`` and ``codes_used``.
    """

    out_keys = ["loss_vq", "loss_decoder", "loss_dynamics", "decoder_nll", "action_mse", "codebook", "commitment",
                "quantization_error", "dynamics_cos", "code_perplexity", "codes_used"]

    def __init__(self, model: PriseModel, *, horizon: int = 3, beta: float = 0.25, decoder_weight: float = 0.01,
                 dynamics_weight: float = 1.0, vq_weight: float = 1.0, codebook_weight: float = 1.0) -> None:
        super().__init__(model)
        if horizon < 0:
            raise ValueError(f"PriseLoss: horizon must be >= 0, got {horizon}")
        for name, value in (("beta", beta), ("decoder_weight", decoder_weight), ("dynamics_weight", dynamics_weight),
                            ("vq_weight", vq_weight), ("codebook_weight", codebook_weight)):
            if not value >= 0 or not math.isfinite(value):
                raise ValueError(f"PriseLoss: {name} must be finite and >= 0, got {value}")
        self.horizon, self.beta, self.codebook_weight = int(horizon), float(beta), float(codebook_weight)
        self.decoder_weight, self.dynamics_weight, self.vq_weight = float(decoder_weight), float(dynamics_weight), float(vq_weight)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        m = self.model
        td, action, mask = self._inputs(tensordict)
        z = m.latents(td)
        u = m.action_encoder(z, action)
        u_q, index, e = m.quantizer(u, mask)
        codebook, commitment = m.quantizer.losses(u, e)
        loss_vq = _mean(self.codebook_weight * codebook + self.beta * commitment, mask)

        dist = m.decoder.dist(z, u_q)
        nll = _mean(-dist.log_prob(action), mask)

        T = z.shape[1]
        dynamics, cos1 = z.new_zeros(()), z.new_full((), float("nan"))
        z_hat = z
        for k in range(1, min(self.horizon, T - 1) + 1):
            z_hat = m.transition(z_hat + _shift(u_q, k - 1))
            target = m.projector(_shift(z, k)).detach()
            pred = m.predictor(m.projector(z_hat))
            cos = F.cosine_similarity(pred, target, dim=-1)
            valid = mask & _shift(mask, k, fill=False)
            dynamics = dynamics + _mean(2 - 2 * cos, valid)
            if k == 1:
                cos1 = _mean(cos.detach(), valid)

        with torch.no_grad():
            counts = torch.bincount(index[mask], minlength=m.quantizer.num_codes).to(z.dtype)
            p = counts / counts.sum().clamp_min(1.0)
            perplexity = torch.exp(-(p * p.clamp_min(1e-10).log()).sum())
            uv = m.quantizer._unit(u.detach())[mask]  # [N, D]: the vectors the codes quantise
            spread = uv.var(0, unbiased=False).mean() if uv.shape[0] > 1 else uv.new_zeros(())
            out = {
                "decoder_nll": nll.detach(), "action_mse": self._action_mse(dist, action, mask),
                "codebook": _mean(codebook, mask).detach(), "commitment": _mean(commitment, mask).detach(),
                # the share of the vectors' spread the codes leave unexplained (1: one code for everything)
                "quantization_error": _mean(commitment.detach(), mask) / spread.clamp_min(1e-12),
                "dynamics_cos": cos1, "code_perplexity": perplexity, "codes_used": (counts > 0).sum().to(z.dtype),
            }
        out.update(loss_vq=self.vq_weight * loss_vq, loss_decoder=self.decoder_weight * nll,
                   loss_dynamics=self.dynamics_weight * dynamics)
        return TensorDict(out, batch_size=[])


class PriseTokenLoss(_PriseLossBase):
    """Stage III of PRISE: cross-entropy of the token policy on longest-prefix labels, optional decoder finetuning.

    Args:
        model (PriseModel): a pretrained model after :meth:`~torchrl_skills.modules.prise.PriseModel.add_token_policy`.

    Keyword Args:
        finetune_decoder (bool): also train the decoder on the demo's codes (PRISE: True).
        decoder_weight (float): α, the decoder NLL weight (PRISE: 1).
        label (str): ``"longest_prefix"`` (the longest vocabulary token that starts the codes from t on) or
            ``"bpe"`` (the first token of the BPE encoding of the codes from t on, PRISE's code; needs ``tokenizer``).
        tokenizer (CodeTokenizer, optional): for ``label="bpe"``.

    Keys (change with :meth:`set_keys`): ``action``, ``mask``.

    Returns (from ``forward``): ``loss_token``, ``loss_decoder`` (0 without decoder finetuning) and the detached
    metrics ``token_accuracy``, ``label_length`` (mean codes per label token), ``decoder_nll``, ``action_mse``.

    Raises:
        ValueError: the model has no token policy, an unknown ``label``, or ``label="bpe"`` without a tokenizer.

    Examples:
        >>> from torchrl_skills.modules.prise import CodeTokenizer, PriseModelConfig, make_prise_model, _example_batch
        >>> model = make_prise_model(PriseModelConfig(image_keys=(), latent_dim=8, history=2, transformer_layers=1,
        ...     transformer_heads=2, hidden_dim=8, decoder_hidden=(8,), token_hidden=(8,), num_codes=3))
        >>> model = model.add_token_policy(CodeTokenizer.train([[0, 1, 2] * 3], num_codes=3, vocab_size=5, min_frequency=1))
        >>> out = PriseTokenLoss(model)(_example_batch(2, 5))
        >>> out["loss_token"].requires_grad, out["token_accuracy"].shape
        (True, torch.Size([]))
    """

    out_keys = ["loss_token", "loss_decoder", "token_accuracy", "label_length", "decoder_nll", "action_mse"]

    def __init__(self, model: PriseModel, *, finetune_decoder: bool = True, decoder_weight: float = 1.0,
                 label: str = "longest_prefix", tokenizer=None) -> None:
        if getattr(model, "token_policy", None) is None:
            raise ValueError("PriseTokenLoss: the model has no token policy; call model.add_token_policy(tokenizer)")
        if label not in ("longest_prefix", "bpe"):
            raise ValueError(f"PriseTokenLoss: label must be 'longest_prefix' or 'bpe', got {label!r}")
        if label == "bpe" and tokenizer is None:
            raise ValueError("PriseTokenLoss: label='bpe' needs the tokenizer (tokenizer=CodeTokenizer.load(...))")
        if decoder_weight < 0:
            raise ValueError(f"PriseTokenLoss: decoder_weight must be >= 0, got {decoder_weight}")
        super().__init__(model)
        self.finetune_decoder, self.decoder_weight = bool(finetune_decoder), float(decoder_weight)
        self.label, self.tokenizer = label, tokenizer

    def labels(self, codes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Token labels ``[B, T]`` (-1 on padding) of code sequences ``[B, T]``."""
        m = self.model
        if self.label == "longest_prefix":
            return longest_prefix_tokens(codes, m.token_codes, m.token_lengths, mask)
        out = torch.full_like(codes, -1)
        for b in range(codes.shape[0]):
            n = int(mask[b].sum())  # padded steps come after the episode
            out[b, :n] = torch.tensor(self.tokenizer.first_tokens(codes[b, :n].tolist()), dtype=codes.dtype)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        m = self.model
        td, action, mask = self._inputs(tensordict)
        with torch.no_grad():
            z = m.latents(td)
            codes = m.quantizer.nearest(m.action_encoder(z, action))
            labels = self.labels(codes, mask)
        valid = mask & (labels >= 0)
        logits = m.token_policy(z)
        ce = F.cross_entropy(logits[valid], labels[valid]) if valid.any() else logits.sum() * 0.0
        out = {"loss_token": ce}
        with torch.no_grad():
            out["token_accuracy"] = _mean((logits.argmax(-1) == labels).to(z.dtype), valid)
            out["label_length"] = _mean(m.token_lengths[labels.clamp_min(0)].to(z.dtype), valid)
        dist = m.decoder.dist(z, m.quantizer.embed(codes).detach())
        nll = _mean(-dist.log_prob(action), mask)
        out["loss_decoder"] = self.decoder_weight * nll if self.finetune_decoder else nll.detach() * 0.0
        out["decoder_nll"] = nll.detach()
        out["action_mse"] = self._action_mse(dist, action, mask)
        return TensorDict(out, batch_size=[])
