"""PRISE (Paper A's third Table-1 method): VQ action codes, BPE over code sequences, a token policy.

Three stages, all driven by the networks of this file:

* **Stage I, action codes.** The per-step :class:`~torchrl_skills.modules.encoders.ObservationEncoder` feature
  (the skill model's inputs: proprio, object state, task, optional cameras) goes through a small causal
  transformer over the last ``history`` steps (:class:`CausalHistoryEncoder`) and gives the latent z_t. An
  :class:`ActionEncoder` maps (z_t, a_t) to a vector u_t that a :class:`VectorQuantizer` snaps to one of C codes
  (straight-through gradient). The decoder, our GMM + gripper head, reconstructs a_t from z_t + e(code_t), and a
  latent forward model (``transition``) predicts z a few steps ahead from the codes, BYOL-style
  (:class:`~torchrl_skills.objectives.prise.PriseLoss`).
* **Stage II, BPE.** Each demo becomes a code sequence, each code a character, and Hugging Face ``tokenizers``
  learns a byte-pair vocabulary over them (:class:`CodeTokenizer`).
* **Stage III, token policy.** At step t the label is the vocabulary token that is the longest prefix of the
  code sequence from t on (:func:`longest_prefix_tokens`); an MLP over z_t predicts it
  (:class:`~torchrl_skills.objectives.prise.PriseTokenLoss`). Acting (:func:`make_prise_actor`), whenever the
  code buffer is empty the policy's token is decoded into its codes, and one code per step goes to the decoder.

The acting chain carries its state in the tensordict, as torchrl recurrent modules do: the feature history in
``PRISE_HISTORY`` / ``PRISE_HISTORY_MASK`` and the codes still to play in ``PRISE_CODE_BUFFER`` (read at
``("recurrent_state", ...)``, written at ``("next", "recurrent_state", ...)``, reset where ``is_init`` is True).
``actor.make_tensordict_primer()`` gives the env transform for them.

Reference:
    Zheng et al., "PRISE: LLM-Style Sequence Compression for Learning Temporal Action Abstractions in Control",
    ICML 2024 (https://arxiv.org/abs/2402.10450), §4; code: github.com/FrankZheng2022/PRISE.

Examples:
    >>> cfg = PriseModelConfig(image_keys=(), latent_dim=8, history=3, transformer_layers=1, transformer_heads=2,
    ...                        transformer_ff=16, hidden_dim=16, decoder_hidden=(16,), n_components=1, num_codes=4)
    >>> model = make_prise_model(cfg)
    >>> td = model.infer_codes(_example_batch(2, 5))  # stage I codes of [B, T] episodes
    >>> td[PRISE_LATENT].shape, td[PRISE_CODE].shape, td[PRISE_CODE].dtype
    (torch.Size([2, 5, 8]), torch.Size([2, 5]), torch.int64)
    >>> tok = CodeTokenizer.train(td[PRISE_CODE].tolist(), num_codes=4, vocab_size=8, min_frequency=1)  # stage II
    >>> actor = make_prise_actor(model.add_token_policy(tok))  # stage III (after training the token policy)
    >>> actor(_example_batch(2, 1)[:, 0])["action"].shape
    torch.Size([2, 7])
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from pathlib import Path
from typing import Iterable, Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential
from torch import distributions as D, nn

from torchrl_skills import keys
from torchrl_skills.modules.heads import GMMGripperDistribution, GMMGripperHead, make_mlp
from torchrl_skills.modules.skill_modules import _KeyedModule, _is_sequence_mode, _next

__all__ = [
    "PRISE_LATENT", "PRISE_CODE", "PRISE_TOKEN_LOGITS", "PRISE_TOKEN", "PRISE_REFILL", "PRISE_DIST",
    "PRISE_HISTORY", "PRISE_HISTORY_MASK", "PRISE_CODE_BUFFER",
    "VectorQuantizer", "CausalHistoryEncoder", "ActionEncoder", "CodeDecoder", "PriseModelConfig", "PriseModel",
    "make_prise_model", "HistoryModule", "TokenPolicyModule", "CodeBufferModule", "CodeDecoderModule", "PriseActor",
    "make_prise_actor", "CodeTokenizer", "longest_prefix_tokens", "demo_code_sequences", "codes_per_token",
]

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- keys
#: z_t, the transformer latent of the observation history ([*B, (T,) D]).
PRISE_LATENT = ("prise", "latent")
#: The action code of each step (int64 [*B, (T,)]): the quantiser's in training, the buffer's while acting.
PRISE_CODE = ("prise", "code")
#: Token-policy logits over the BPE vocabulary ([*B, (T,) V]).
PRISE_TOKEN_LOGITS = ("prise", "token_logits")
#: The token the policy picks at each step (int64 [*B]); played only where :data:`PRISE_REFILL` is True.
PRISE_TOKEN = ("prise", "token")
#: True where the code buffer was empty and refilled from :data:`PRISE_TOKEN` (bool [*B]).
PRISE_REFILL = ("prise", "refill")
#: Decoder head parameters, by :class:`~torchrl_skills.modules.heads.GMMGripperDistribution` argument name.
PRISE_DIST = {
    "logits": ("prise", "dist", "logits"),
    "loc": ("prise", "dist", "loc"),
    "scale": ("prise", "dist", "scale"),
    "gripper_logits": ("prise", "dist", "gripper_logits"),
}
#: The last ``history - 1`` step features carried while acting ([*B, history - 1, F]) and which are real ([*B, history - 1]).
PRISE_HISTORY = (keys.RECURRENT_STATE, "prise_history")
PRISE_HISTORY_MASK = (keys.RECURRENT_STATE, "prise_history_mask")
#: Codes still to play, as code + 1 with 0 = empty slot (int64 [*B, max_token_length]); all zeros = empty buffer.
PRISE_CODE_BUFFER = (keys.RECURRENT_STATE, "prise_codes")


# ============================================================================ networks (tensors in, tensors out)
class VectorQuantizer(nn.Module):
    """Nearest-code vector quantiser with a straight-through gradient (VQ-VAE), with the usual stabilisers as options.

    ``forward(u)`` returns ``(u_q, index, e)``: ``e`` = the nearest codebook vector (gradient to the codebook only),
    ``u_q = u + sg[e - u]`` (value ``e``, gradient passed straight to ``u``). :meth:`losses` gives the per-vector
    codebook term ``mean_d (sg[u] − e)²`` and commitment term ``mean_d (u − sg[e])²``; the loss weights them.

    Options (all off by default, as PRISE's quantiser):

    * ``normalize``: ``u`` and the codes are l2-normalised (times ``sqrt(dim)``, so a unit-variance vector keeps its
      scale) before the nearest-code search and in what the codes feed on: the quantisation error cannot grow
      with the scale of ``u``, which is what a diverging codebook does.
    * ``ema_decay`` > 0: the codebook is the exponential moving average of the vectors assigned to each code
      (VQ-VAE-2's update, in training mode, within :meth:`forward`) instead of a gradient step; the codebook term
      then has no gradient to give.
    * ``restart_dead`` > 0: in training mode, a code whose EMA usage falls below ``restart_dead`` x the mean usage
      is moved onto a random vector of the batch (dead-code restart).

    Args:
        num_codes (int): C, the codebook size (PRISE: 10).
        dim (int): code size.

    Examples:
        >>> vq = VectorQuantizer(4, 3)
        >>> u_q, idx, e = vq(torch.randn(2, 5, 3))
        >>> u_q.shape, idx.shape, idx.dtype
        (torch.Size([2, 5, 3]), torch.Size([2, 5]), torch.int64)
        >>> [t.shape for t in vq.losses(torch.randn(2, 5, 3), e)]
        [torch.Size([2, 5]), torch.Size([2, 5])]
        >>> VectorQuantizer(4, 3, normalize=True, ema_decay=0.99, restart_dead=0.01)(torch.randn(6, 3))[0].shape
        torch.Size([6, 3])
    """

    def __init__(self, num_codes: int, dim: int, *, normalize: bool = False, ema_decay: float = 0.0,
                 restart_dead: float = 0.0) -> None:
        super().__init__()
        if num_codes < 1 or dim < 1:
            raise ValueError(f"VectorQuantizer: num_codes and dim must be >= 1, got {num_codes}, {dim}")
        if not 0.0 <= ema_decay < 1.0 or not 0.0 <= restart_dead < 1.0:
            raise ValueError(f"VectorQuantizer: ema_decay and restart_dead must be in [0, 1), got {ema_decay}, "
                             f"{restart_dead}")
        self.num_codes, self.dim = int(num_codes), int(dim)
        self.normalize, self.ema_decay, self.restart_dead = bool(normalize), float(ema_decay), float(restart_dead)
        self.codebook = nn.Embedding(self.num_codes, self.dim)
        nn.init.uniform_(self.codebook.weight, -1.0 / self.num_codes, 1.0 / self.num_codes)
        if self.ema_decay > 0 or self.restart_dead > 0:
            self.register_buffer("ema_count", torch.full((self.num_codes,), 1.0 / self.num_codes))
            self.register_buffer("ema_sum", self.codebook.weight.detach().clone() / self.num_codes)
        if self.ema_decay > 0:
            self.codebook.weight.requires_grad_(False)

    def _unit(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, dim=-1) * math.sqrt(self.dim) if self.normalize else x

    def nearest(self, u: torch.Tensor) -> torch.Tensor:
        """Index of the nearest code (squared Euclidean distance) of each vector ``[..., dim]``."""
        if u.shape[-1] != self.dim:
            raise ValueError(f"VectorQuantizer: expected vectors [..., {self.dim}], got {tuple(u.shape)}")
        u, w = self._unit(u), self._unit(self.codebook.weight)
        d = u.pow(2).sum(-1, keepdim=True) - 2 * u @ w.t() + w.pow(2).sum(-1)
        return d.argmin(-1)

    def embed(self, index: torch.Tensor) -> torch.Tensor:
        """Codebook vectors of ``index`` (normalised with ``normalize``)."""
        return self._unit(self.codebook(index.long()))

    @torch.no_grad()
    def _update(self, u: torch.Tensor, index: torch.Tensor) -> None:
        """EMA codebook update and dead-code restart from the batch's vectors ``u [N, dim]`` and codes ``[N]``."""
        onehot = F.one_hot(index, self.num_codes).to(u.dtype)
        count, total = onehot.sum(0), onehot.t() @ u
        d = self.ema_decay if self.ema_decay > 0 else 0.99
        self.ema_count.mul_(d).add_(count, alpha=1 - d)
        self.ema_sum.mul_(d).add_(total, alpha=1 - d)
        if self.ema_decay > 0:
            n = self.ema_count.sum()
            smoothed = (self.ema_count + 1e-5) / (n + self.num_codes * 1e-5) * n  # Laplace smoothing (VQ-VAE-2)
            self.codebook.weight.copy_(self.ema_sum / smoothed.unsqueeze(-1))
        if self.restart_dead > 0 and u.shape[0]:
            dead = self.ema_count < self.restart_dead * self.ema_count.mean()
            if dead.any():
                pick = torch.randint(0, u.shape[0], (int(dead.sum()),), device=u.device)
                self.codebook.weight[dead] = u[pick]
                self.ema_sum[dead] = u[pick] * self.ema_count.mean()
                self.ema_count[dead] = self.ema_count.mean()

    def forward(self, u: torch.Tensor, mask: torch.Tensor | None = None):
        """``(u_q, index, e)``; in training mode with EMA or restarts, also updates the codebook from the vectors
        where ``mask`` (broadcast over ``u``'s leading dims) is True."""
        index = self.nearest(u.detach())
        if self.training and (self.ema_decay > 0 or self.restart_dead > 0):
            flat_u, flat_i = self._unit(u.detach()).reshape(-1, self.dim), index.reshape(-1)
            if mask is not None:
                keep = mask.reshape(-1).bool()
                flat_u, flat_i = flat_u[keep], flat_i[keep]
            self._update(flat_u, flat_i)
        e = self.embed(index)
        u = self._unit(u)
        u_q = u + (e - u).detach()
        return u_q, index, e

    def losses(self, u: torch.Tensor, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(codebook, commitment)`` per vector: ``mean_d (sg[u] − e)²`` and ``mean_d (u − sg[e])²``, with ``u``
        normalised as the codes are."""
        u = self._unit(u)
        return (u.detach() - e).pow(2).mean(-1), (u - e.detach()).pow(2).mean(-1)


class CausalHistoryEncoder(nn.Module):
    """z_t from the features of the last ``history`` steps: Linear → + position embedding → causal transformer.

    One token per step (PRISE uses one per modality); z_t is the output at the newest step. A window position
    that lies before the episode start (``valid`` False) is masked out of attention; it attends to itself only,
    so its (unused) output stays finite. Dropout is 0, so training and acting compute the same function.

    Args:
        in_dim (int): per-step feature size.
        latent_dim (int): D, the size of z (PRISE: 64).

    Keyword Args:
        history (int): window length (PRISE: 10).
        num_layers, num_heads, ff_dim (int): transformer sizes (PRISE: 4, 8, 256).

    Examples:
        >>> net = CausalHistoryEncoder(5, 8, history=3, num_layers=1, num_heads=2, ff_dim=16)
        >>> net(torch.zeros(4, 3, 5), torch.ones(4, 3, dtype=torch.bool)).shape
        torch.Size([4, 8])
        >>> net.sequence(torch.zeros(2, 6, 5)).shape  # every step of [B, T] episodes
        torch.Size([2, 6, 8])
    """

    def __init__(self, in_dim: int, latent_dim: int, *, history: int = 10, num_layers: int = 4, num_heads: int = 8,
                 ff_dim: int = 256) -> None:
        super().__init__()
        if history < 1:
            raise ValueError(f"CausalHistoryEncoder: history must be >= 1, got {history}")
        if latent_dim % num_heads:
            raise ValueError(f"CausalHistoryEncoder: latent_dim={latent_dim} is not a multiple of num_heads={num_heads}")
        self.in_dim, self.latent_dim, self.history, self.num_heads = int(in_dim), int(latent_dim), int(history), int(num_heads)
        self.proj = nn.Linear(in_dim, latent_dim)
        self.position = nn.Parameter(torch.zeros(history, latent_dim))
        nn.init.normal_(self.position, std=0.02)
        layer = nn.TransformerEncoderLayer(latent_dim, num_heads, dim_feedforward=ff_dim, dropout=0.0, batch_first=True)
        self.transformer = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)

    def forward(self, window: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """z of the newest step of each window ``[N, history, F]`` (``valid`` bool ``[N, history]``) → ``[N, D]``."""
        N, H, _ = window.shape
        if H != self.history or valid.shape != (N, H):
            raise ValueError(
                f"CausalHistoryEncoder: expected window [N, {self.history}, {self.in_dim}] and valid [N, {self.history}], "
                f"got {tuple(window.shape)} and {tuple(valid.shape)}"
            )
        x = self.proj(window) + self.position
        eye = torch.eye(H, dtype=torch.bool, device=x.device)
        causal = torch.ones(H, H, dtype=torch.bool, device=x.device).tril()
        allowed = (causal & valid.bool()[:, None, :]) | eye  # [N, H(query), H(key)]
        mask = torch.zeros(N, H, H, dtype=x.dtype, device=x.device).masked_fill(~allowed, float("-inf"))
        out = self.transformer(x, mask=mask.repeat_interleave(self.num_heads, 0))
        return out[:, -1]

    def sequence(self, features: torch.Tensor) -> torch.Tensor:
        """z_t for every step of ``[B, T, F]`` episodes that start at t = 0 → ``[B, T, D]``."""
        B, T, F_ = features.shape
        H = self.history
        padded = torch.cat([features.new_zeros(B, H - 1, F_), features], 1)
        window = padded.unfold(1, H, 1).transpose(-1, -2)  # [B, T, H, F]
        t = torch.arange(T, device=features.device)[:, None] - (H - 1) + torch.arange(H, device=features.device)
        valid = (t >= 0).expand(B, T, H)
        return self(window.reshape(B * T, H, F_), valid.reshape(B * T, H)).reshape(B, T, -1)


class ActionEncoder(nn.Module):
    """u_t = MLP([sg[z_t]; a_t]), the pre-quantisation action vector (PRISE: z is detached here too).

    Examples:
        >>> ActionEncoder(8, 7, hidden=(16,))(torch.zeros(2, 8), torch.zeros(2, 7)).shape
        torch.Size([2, 8])
    """

    def __init__(self, latent_dim: int, action_dim: int, hidden: Sequence[int] = (1024, 1024), *,
                 detach_latent: bool = True) -> None:
        super().__init__()
        self.net = make_mlp(latent_dim + action_dim, latent_dim, hidden)
        self.detach_latent = detach_latent

    def forward(self, z: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        z = z.detach() if self.detach_latent else z
        return self.net(torch.cat([z, action.to(z.dtype)], -1))


class CodeDecoder(nn.Module):
    """The action decoder: :class:`~torchrl_skills.modules.heads.GMMGripperHead` over z_t + e(code_t).

    Returns the head's ``(logits, loc, scale, gripper_logits)``.

    Examples:
        >>> dec = CodeDecoder(8, hidden=(16,), n_components=2)
        >>> [t.shape for t in dec(torch.zeros(3, 8), torch.zeros(3, 8))]
        [torch.Size([3, 2]), torch.Size([3, 2, 6]), torch.Size([3, 2, 6]), torch.Size([3, 2])]
    """

    def __init__(self, latent_dim: int, *, hidden: Sequence[int] = (1024, 1024), arm_dim: int = 6, n_components: int = 5,
                 gripper: bool = True, min_scale: float = 1e-4) -> None:
        super().__init__()
        self.head = GMMGripperHead(latent_dim, arm_dim=arm_dim, n_components=n_components, hidden=tuple(hidden),
                                   gripper=gripper, min_scale=min_scale)

    def forward(self, z: torch.Tensor, code_embedding: torch.Tensor):
        return self.head(z + code_embedding)

    def dist(self, z: torch.Tensor, code_embedding: torch.Tensor) -> GMMGripperDistribution:
        """The action distribution of (z, e)."""
        logits, loc, scale, grip = self(z, code_embedding)
        return GMMGripperDistribution(logits, loc, scale, grip)


# ============================================================================ the model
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


class PriseModel(nn.Module):
    """Container of the PRISE networks.

    Attributes:
        encoder (ObservationEncoder): per-step features (writes ``keys.FEATURE``).
        history (HistoryModule): z_t (writes :data:`PRISE_LATENT`), around a :class:`CausalHistoryEncoder`.
        action_encoder (ActionEncoder), quantizer (VectorQuantizer), decoder (CodeDecoder).
        transition, projector, predictor (nn.Sequential): the latent forward model and BYOL heads.
        token_policy (nn.Sequential or None): z_t → token logits, after :meth:`add_token_policy`.
        token_codes (Tensor): int64 ``[V, max_token_length]`` codes of each token, padded with -1.
        token_lengths (Tensor): int64 ``[V]``.
        config (PriseModelConfig).
    """

    def __init__(self, cfg: PriseModelConfig, encoder: nn.Module) -> None:
        super().__init__()
        self.config = cfg
        D_, Hd = cfg.latent_dim, cfg.hidden_dim
        self.encoder = encoder
        self.history = HistoryModule(CausalHistoryEncoder(
            encoder.feature_dim, D_, history=cfg.history, num_layers=cfg.transformer_layers,
            num_heads=cfg.transformer_heads, ff_dim=cfg.transformer_ff,
        )).set_keys(feature=encoder.tensor_keys.feature)
        self.action_encoder = ActionEncoder(D_, cfg.action_dim, (Hd, Hd))
        self.quantizer = VectorQuantizer(cfg.num_codes, D_, normalize=cfg.vq_normalize, ema_decay=cfg.vq_ema_decay,
                                         restart_dead=cfg.vq_restart_dead)
        self.decoder = CodeDecoder(D_, hidden=cfg.decoder_hidden, arm_dim=cfg.arm_dim, n_components=cfg.n_components,
                                   gripper=cfg.gripper, min_scale=cfg.min_scale)
        self.transition = make_mlp(D_, D_, (Hd, Hd))
        self.projector = make_mlp(D_, D_, (Hd,))
        self.predictor = make_mlp(D_, D_, (Hd,))
        self.token_policy = None
        V, L = cfg.vocab_size, cfg.max_token_length
        self.register_buffer("token_codes", torch.full((V, L), -1, dtype=torch.long))
        self.register_buffer("token_lengths", torch.zeros(V, dtype=torch.long))
        if V:
            self.token_policy = make_mlp(D_, V, cfg.token_hidden)

    def latents(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Runs the encoder and the history transformer over ``[B, T]`` episodes; returns z ``[B, T, D]``."""
        from torchrl.modules import set_recurrent_mode

        if tensordict.ndim != 2:
            raise ValueError(f"PriseModel: expected padded [B, T] episodes, got batch_size={list(tensordict.batch_size)}")
        self.encoder(tensordict)
        with set_recurrent_mode(True):
            self.history(tensordict)
        return tensordict.get(self.history.tensor_keys.latent)

    def infer_codes(self, tensordict: TensorDictBase, action_key=keys.ACTION) -> TensorDictBase:
        """Writes z (:data:`PRISE_LATENT`) and the code of every step (:data:`PRISE_CODE`, int64 ``[B, T]``)."""
        z = self.latents(tensordict)
        action = tensordict.get(action_key, None)
        if action is None:
            raise KeyError(f"PriseModel.infer_codes: the batch has no action entry {action_key!r}")
        tensordict.set(PRISE_CODE, self.quantizer.nearest(self.action_encoder(z, action)))
        return tensordict

    def add_token_policy(self, tokenizer: "CodeTokenizer") -> "PriseModel":
        """Builds the token policy for the tokenizer's vocabulary and stores its token → codes table; returns self.

        Raises:
            ValueError: the tokenizer's codes are not this model's (``num_codes`` differs).
        """
        if tokenizer.num_codes != self.config.num_codes:
            raise ValueError(f"PriseModel.add_token_policy: the tokenizer has {tokenizer.num_codes} codes, the model "
                             f"{self.config.num_codes}; train the tokenizer on this model's codes")
        codes, lengths = tokenizer.token_table()
        V, L = codes.shape
        self.config = dataclasses.replace(self.config, vocab_size=V, max_token_length=L)
        device = self.token_codes.device
        self.token_codes = codes.to(device)
        self.token_lengths = lengths.to(device)
        self.token_policy = make_mlp(self.config.latent_dim, V, self.config.token_hidden).to(device)
        return self


def make_prise_model(cfg: PriseModelConfig | None = None) -> PriseModel:
    """Builds a :class:`PriseModel` (the encoder comes from :func:`~torchrl_skills.modules.skills.encoder_from_config`).

    Examples:
        >>> model = make_prise_model(PriseModelConfig(image_keys=(), latent_dim=8, transformer_heads=2, hidden_dim=8,
        ...                                           decoder_hidden=(8,)))
        >>> model.encoder.feature_dim, model.quantizer.num_codes, model.token_policy is None
        (9, 10, True)
    """
    from torchrl_skills.modules.skills import encoder_from_config

    cfg = cfg or PriseModelConfig()
    return PriseModel(cfg, encoder_from_config(cfg))


# ============================================================================ TensorDict wrappers (acting chain)
class HistoryModule(_KeyedModule):
    """TensorDict wrapper of :class:`CausalHistoryEncoder`: ``feature`` → ``latent`` (z_t).

    Under ``torchrl.modules.set_recurrent_mode(True)`` it reads ``[B, T]`` episodes starting at t = 0. Otherwise
    it makes one step: it reads the last ``history - 1`` features from ``history`` / ``history_mask`` (empty when
    absent or where ``is_init`` is True) and writes the shifted window to ``("next", ...)``.

    Examples:
        >>> from torchrl.modules import set_recurrent_mode
        >>> from torchrl_skills import keys
        >>> h = HistoryModule(CausalHistoryEncoder(4, 8, history=3, num_layers=1, num_heads=2, ff_dim=8))
        >>> with set_recurrent_mode(True):
        ...     h(TensorDict({keys.FEATURE: torch.zeros(2, 5, 4)}, [2, 5]))[PRISE_LATENT].shape
        torch.Size([2, 5, 8])
        >>> td = h(TensorDict({keys.FEATURE: torch.zeros(2, 4)}, [2]))  # one step
        >>> td[PRISE_LATENT].shape, td["next", "recurrent_state", "prise_history"].shape
        (torch.Size([2, 8]), torch.Size([2, 2, 4]))
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (feature, is_init, history, history_mask) and written (latent, ("next", history...))."""

        feature: object = keys.FEATURE
        is_init: object = keys.IS_INIT
        history: object = PRISE_HISTORY
        history_mask: object = PRISE_HISTORY_MASK
        latent: object = PRISE_LATENT

    def __init__(self, net: CausalHistoryEncoder) -> None:
        super().__init__()
        self.net = net
        self._init_keys()

    def _update_keys(self) -> None:
        k = self._tensor_keys
        carried = [k.history, k.history_mask] if self.net.history > 1 else []
        self.in_keys = [k.feature, k.is_init, *carried]
        self.out_keys = [k.latent, *[_next(c) for c in carried]]

    def hidden_specs(self) -> dict:
        H = self.net.history
        if H == 1:
            return {}
        return {self._tensor_keys.history: ((H - 1, self.net.in_dim), torch.float32),
                self._tensor_keys.history_mask: ((H - 1,), torch.float32)}

    def make_tensordict_primer(self):
        """A :class:`torchrl.envs.TensorDictPrimer` of the feature history (an empty ``Compose()`` if history = 1)."""
        return _primer(self.hidden_specs())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        feat = self._get(tensordict, "feature")
        if _is_sequence_mode():
            if feat.ndim != 3:
                raise ValueError(f"HistoryModule: recurrent mode expects features [B, T, F], got {tuple(feat.shape)}")
            tensordict.set(k.latent, self.net.sequence(feat))
            return tensordict
        H = self.net.history
        batch = feat.shape[:-1]
        if H > 1:
            past = self._hidden(tensordict, "history", batch, (H - 1, feat.shape[-1]), feat).to(feat.dtype)
            past_valid = self._hidden(tensordict, "history_mask", batch, (H - 1,), feat)
            window = torch.cat([past, feat.unsqueeze(-2)], -2)
            valid = torch.cat([past_valid > 0.5, torch.ones_like(past_valid[..., :1], dtype=torch.bool)], -1)
        else:
            window, valid = feat.unsqueeze(-2), torch.ones(*batch, 1, dtype=torch.bool, device=feat.device)
        z = self.net(window.reshape(-1, H, feat.shape[-1]), valid.reshape(-1, H)).reshape(*batch, -1)
        tensordict.set(k.latent, z)
        if H > 1:
            tensordict.set(_next(k.history), window[..., 1:, :])
            tensordict.set(_next(k.history_mask), valid[..., 1:].to(feat.dtype))
        return tensordict


class TokenPolicyModule(_KeyedModule):
    """TensorDict wrapper of the token policy MLP: ``latent`` (z_t) → ``logits`` over the BPE vocabulary.

    Examples:
        >>> m = TokenPolicyModule(make_mlp(8, 5))
        >>> m(TensorDict({PRISE_LATENT: torch.zeros(3, 8)}, [3]))[PRISE_TOKEN_LOGITS].shape
        torch.Size([3, 5])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (latent) and written (logits)."""

        latent: object = PRISE_LATENT
        logits: object = PRISE_TOKEN_LOGITS
        is_init: object = keys.IS_INIT

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net
        self._init_keys()

    def _update_keys(self) -> None:
        self.in_keys = [self._tensor_keys.latent]
        self.out_keys = [self._tensor_keys.logits]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self._tensor_keys.logits, self.net(self._get(tensordict, "latent")))
        return tensordict


class CodeBufferModule(_KeyedModule):
    """The code buffer of PRISE's acting loop: pops one code per step, refills from the token when empty.

    Reads ``token`` (int64 ``[*B]``, the token policy's choice this step), ``buffer`` (the codes left, as
    code + 1 with 0 = empty, ``[*B, L]``; empty when absent or where ``is_init`` is True). Where the buffer is
    empty it is refilled with the token's codes. Writes ``code`` (the first code, int64 ``[*B]``), ``refill``
    (bool ``[*B]``) and ``("next", buffer)`` (the rest, shifted left).

    Args:
        token_codes (Tensor): int64 ``[V, L]`` codes of each token, padded with -1 (:meth:`CodeTokenizer.token_table`).

    Examples:
        >>> buf = CodeBufferModule(torch.tensor([[0, -1], [1, 2]]))
        >>> td = buf(TensorDict({PRISE_TOKEN: torch.tensor([1])}, [1]))
        >>> td[PRISE_CODE].tolist(), td[PRISE_REFILL].tolist(), td["next", "recurrent_state", "prise_codes"].tolist()
        ([1], [True], [[3, 0]])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (token, buffer, is_init) and written (code, refill, ("next", buffer))."""

        token: object = PRISE_TOKEN
        buffer: object = PRISE_CODE_BUFFER
        is_init: object = keys.IS_INIT
        code: object = PRISE_CODE
        refill: object = PRISE_REFILL

    def __init__(self, token_codes: torch.Tensor) -> None:
        super().__init__()
        if token_codes.ndim != 2 or token_codes.shape[1] < 1:
            raise ValueError(f"CodeBufferModule: token_codes must be [V, L >= 1], got {tuple(token_codes.shape)}")
        self.register_buffer("token_codes", token_codes.long().clone())
        self._init_keys()

    @property
    def max_token_length(self) -> int:
        return int(self.token_codes.shape[1])

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.token, k.buffer, k.is_init]
        self.out_keys = [k.code, k.refill, _next(k.buffer)]

    def hidden_specs(self) -> dict:
        return {self._tensor_keys.buffer: ((self.max_token_length,), torch.int64)}

    def make_tensordict_primer(self):
        """A :class:`torchrl.envs.TensorDictPrimer` of the code buffer (zeros = empty)."""
        return _primer(self.hidden_specs())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        token = self._get(tensordict, "token").long()
        L = self.max_token_length
        buf = tensordict.get(k.buffer, default=None)
        buf = torch.zeros(*token.shape, L, dtype=torch.long, device=token.device) if buf is None else buf.long()
        is_init = tensordict.get(k.is_init, default=None)
        if is_init is not None:
            buf = torch.where(is_init.reshape(*token.shape, 1), torch.zeros_like(buf), buf)
        refill = buf[..., 0] == 0
        fresh = self.token_codes[token] + 1  # -1 padding -> 0 = empty
        buf = torch.where(refill.unsqueeze(-1), fresh, buf)
        tensordict.set(k.code, buf[..., 0] - 1)
        tensordict.set(k.refill, refill)
        tensordict.set(_next(k.buffer), torch.cat([buf[..., 1:], torch.zeros_like(buf[..., :1])], -1))
        return tensordict


class CodeDecoderModule(_KeyedModule):
    """TensorDict wrapper of :class:`CodeDecoder`: (``latent``, ``code``) → GMM + gripper head parameters.

    Examples:
        >>> m = CodeDecoderModule(CodeDecoder(8, hidden=(8,), n_components=2), VectorQuantizer(4, 8))
        >>> td = m(TensorDict({PRISE_LATENT: torch.zeros(3, 8), PRISE_CODE: torch.zeros(3, dtype=torch.long)}, [3]))
        >>> td[PRISE_DIST["loc"]].shape, td[PRISE_DIST["gripper_logits"]].shape
        (torch.Size([3, 2, 6]), torch.Size([3, 2]))
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (latent, code) and written (logits, loc, scale, gripper_logits)."""

        latent: object = PRISE_LATENT
        code: object = PRISE_CODE
        is_init: object = keys.IS_INIT
        logits: object = PRISE_DIST["logits"]
        loc: object = PRISE_DIST["loc"]
        scale: object = PRISE_DIST["scale"]
        gripper_logits: object = PRISE_DIST["gripper_logits"]

    def __init__(self, decoder: CodeDecoder, quantizer: VectorQuantizer) -> None:
        super().__init__()
        self.decoder, self.quantizer = decoder, quantizer
        self._init_keys()

    def dist_keys(self) -> dict:
        """``{distribution kwarg: key}`` for a ProbabilisticTensorDictModule over the action."""
        k = self._tensor_keys
        d = {"logits": k.logits, "loc": k.loc, "scale": k.scale}
        if self.decoder.head.gripper:
            d["gripper_logits"] = k.gripper_logits
        return d

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.latent, k.code]
        self.out_keys = list(self.dist_keys().values())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        z = self._get(tensordict, "latent")
        e = self.quantizer.embed(self._get(tensordict, "code")).to(z.dtype)
        for (name, key), value in zip(self.dist_keys().items(), self.decoder(z, e)):
            tensordict.set(key, value)
        return tensordict


def _primer(specs: dict):
    from torchrl.data import Unbounded
    from torchrl.envs import Compose, TensorDictPrimer

    if not specs:
        return Compose()
    return TensorDictPrimer({k: Unbounded(shape=s, dtype=dt) for k, (s, dt) in specs.items()}, expand_specs=True)


class _TokenCategorical(D.Categorical):
    """Categorical with ``deterministic_sample`` = argmax."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__(logits=logits, validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.logits.argmax(-1)


class PriseActor(ProbabilisticTensorDictSequential):
    """The PRISE acting chain (see :func:`make_prise_actor`)."""

    def _carriers(self) -> list:
        return [m for m in self.modules() if isinstance(m, (HistoryModule, CodeBufferModule))]

    def make_tensordict_primer(self):
        """One :class:`torchrl.envs.TensorDictPrimer` for every carried entry (feature history, code buffer)."""
        specs: dict = {}
        for m in self._carriers():
            specs.update(m.hidden_specs())
        return _primer(specs)

    def make_primers(self):
        """``Compose(InitTracker(), TensorDictPrimer(...))``: append it to the env before ``env.rollout``."""
        from torchrl.envs import Compose, InitTracker

        return Compose(InitTracker(), self.make_tensordict_primer())


def make_prise_actor(model: PriseModel, *, deterministic: bool = True) -> PriseActor:
    """The acting chain of a PRISE model with a token policy, O(1) per step.

    encoder (``keys.FEATURE``) → history transformer (:data:`PRISE_LATENT`) → token policy
    (:data:`PRISE_TOKEN_LOGITS`) → token ~ Categorical (:data:`PRISE_TOKEN`; argmax when deterministic) → code
    buffer (:data:`PRISE_CODE`, :data:`PRISE_REFILL`) → decoder (:data:`PRISE_DIST`) → action ~ GMM + gripper
    (``keys.ACTION``). The feature history and the code buffer travel in ``("next", "recurrent_state", ...)``;
    append ``actor.make_primers()`` to the env for ``env.rollout`` / collectors.

    Args:
        model (PriseModel): a model after :meth:`PriseModel.add_token_policy`.

    Keyword Args:
        deterministic (bool): default interaction type: argmax token and GMM mode (True) or sampling (False).

    Raises:
        ValueError: the model has no token policy.

    Examples:
        >>> model = make_prise_model(PriseModelConfig(image_keys=(), latent_dim=8, history=2, transformer_layers=1,
        ...     transformer_heads=2, hidden_dim=8, decoder_hidden=(8,), token_hidden=(8,), num_codes=3))
        >>> model.add_token_policy(CodeTokenizer.train([[0, 1, 2, 0, 1, 2]], num_codes=3, vocab_size=5, min_frequency=1))
        PriseModel(...)
        >>> actor = make_prise_actor(model)
        >>> td = actor(_example_batch(2, 1)[:, 0])
        >>> td["action"].shape, td[PRISE_CODE].dtype, td["next", "recurrent_state", "prise_codes"].shape
        (torch.Size([2, 7]), torch.int64, torch.Size([2, 3]))
    """
    if model.token_policy is None:
        raise ValueError("make_prise_actor: the model has no token policy; call model.add_token_policy(tokenizer) "
                         "and train it (finetune-prise)")
    it = InteractionType.DETERMINISTIC if deterministic else InteractionType.RANDOM
    policy = TokenPolicyModule(model.token_policy).set_keys(latent=model.history.tensor_keys.latent)
    sample_token = ProbabilisticTensorDictModule(
        in_keys={"logits": policy.tensor_keys.logits}, out_keys=[PRISE_TOKEN], distribution_class=_TokenCategorical,
        default_interaction_type=it,
    )
    buffer = CodeBufferModule(model.token_codes)
    decoder = CodeDecoderModule(model.decoder, model.quantizer).set_keys(latent=model.history.tensor_keys.latent)
    sample_action = ProbabilisticTensorDictModule(
        in_keys=decoder.dist_keys(), out_keys=[keys.ACTION], distribution_class=GMMGripperDistribution,
        default_interaction_type=it,
    )
    return PriseActor(model.encoder, model.history, policy, sample_token, buffer, decoder, sample_action,
                      return_composite=True)


# ============================================================================ stage II: BPE over code sequences
_CHAR0 = 0x4E00  # code c <-> chr(_CHAR0 + c): CJK ideographs, never whitespace or punctuation


def _require_tokenizers():
    try:
        import tokenizers  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError("PRISE's BPE needs Hugging Face tokenizers: pip install tokenizers") from err
    return tokenizers


class CodeTokenizer:
    """Byte-pair encoding of action-code sequences with Hugging Face ``tokenizers`` (PRISE stage II).

    Code c is the character ``chr(0x4E00 + c)``; each demo is one word. Every single code is in the vocabulary
    (the trainer's initial alphabet), so any code sequence encodes, and ``decode(encode(codes)) == codes``.

    Args:
        tokenizer (tokenizers.Tokenizer): a trained BPE tokenizer over these characters.
        num_codes (int): C.

    Examples:
        >>> tok = CodeTokenizer.train([[0, 1, 2, 0, 1, 2, 0, 1], [2, 0, 1, 2]], num_codes=3, vocab_size=6, min_frequency=2)
        >>> ids = tok.encode([0, 1, 2, 0, 1])
        >>> tok.decode(ids), 3 < tok.vocab_size <= 6  # the 3 codes + merges of pairs seen >= 2 times
        ([0, 1, 2, 0, 1], True)
        >>> codes, lengths = tok.token_table()
        >>> codes.shape[0] == tok.vocab_size, codes.dtype
        (True, torch.int64)
    """

    def __init__(self, tokenizer, num_codes: int) -> None:
        self.tokenizer = tokenizer
        self.num_codes = int(num_codes)
        vocab = tokenizer.get_vocab()
        missing = [c for c in range(self.num_codes) if chr(_CHAR0 + c) not in vocab]
        if missing:
            raise ValueError(f"CodeTokenizer: codes {missing} are not in the vocabulary; is num_codes={num_codes} right?")
        for tok in vocab:
            bad = [ch for ch in tok if not 0 <= ord(ch) - _CHAR0 < self.num_codes]
            if bad:
                raise ValueError(f"CodeTokenizer: token {tok!r} is not made of the {num_codes} code characters")

    @staticmethod
    def to_text(codes: Iterable[int]) -> str:
        """The characters of a code sequence."""
        return "".join(chr(_CHAR0 + int(c)) for c in codes)

    @staticmethod
    def from_text(text: str) -> list[int]:
        """The codes of a string of code characters."""
        return [ord(ch) - _CHAR0 for ch in text]

    @classmethod
    def train(cls, sequences: Sequence[Sequence[int]], *, num_codes: int, vocab_size: int = 200, min_frequency: int = 5,
              max_token_length: int = 20) -> "CodeTokenizer":
        """Learns the BPE vocabulary of ``sequences`` (one list of codes per demo).

        Keyword Args:
            num_codes: C (every code joins the vocabulary, seen or not).
            vocab_size: the largest vocabulary, codes included (PRISE: 200); fewer when merges run out.
            min_frequency: a pair is merged only if it occurs at least this often (PRISE: 5).
            max_token_length: longest token, in codes (PRISE: 20).

        Raises:
            ValueError: ``vocab_size < num_codes``, a code out of range, or no sequence.
        """
        tk = _require_tokenizers()
        if vocab_size < num_codes:
            raise ValueError(f"CodeTokenizer.train: vocab_size={vocab_size} must be >= num_codes={num_codes}")
        if max_token_length < 1 or min_frequency < 0:
            raise ValueError(f"CodeTokenizer.train: max_token_length must be >= 1 and min_frequency >= 0, got "
                             f"{max_token_length}, {min_frequency}")
        sequences = [[int(c) for c in s] for s in sequences if len(s)]
        if not sequences:
            raise ValueError("CodeTokenizer.train: no code sequence to learn from")
        bad = sorted({c for s in sequences for c in s if not 0 <= c < num_codes})
        if bad:
            raise ValueError(f"CodeTokenizer.train: codes {bad[:8]} are outside [0, {num_codes})")
        tokenizer = tk.Tokenizer(tk.models.BPE())
        tokenizer.pre_tokenizer = tk.pre_tokenizers.WhitespaceSplit()
        trainer = tk.trainers.BpeTrainer(
            vocab_size=vocab_size, min_frequency=min_frequency, max_token_length=max_token_length, special_tokens=[],
            initial_alphabet=[chr(_CHAR0 + c) for c in range(num_codes)], limit_alphabet=num_codes, show_progress=False,
        )
        tokenizer.train_from_iterator([cls.to_text(s) for s in sequences], trainer=trainer)
        return cls(tokenizer, num_codes)

    @property
    def vocab_size(self) -> int:
        return int(self.tokenizer.get_vocab_size())

    def encode(self, codes: Sequence[int]) -> list[int]:
        """BPE token ids of a code sequence."""
        if not len(codes):
            return []
        return list(self.tokenizer.encode(self.to_text(codes)).ids)

    def decode(self, ids: Sequence[int]) -> list[int]:
        """The code sequence of token ids (exact inverse of :meth:`encode`)."""
        return [c for i in ids for c in self.from_text(self.tokenizer.id_to_token(int(i)))]

    def token_table(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(codes int64 [V, L], lengths int64 [V])``: the codes of token v in ``codes[v, :lengths[v]]``, -1 after."""
        toks = [self.tokenizer.id_to_token(v) for v in range(self.vocab_size)]
        L = max(len(t) for t in toks)
        codes = torch.full((len(toks), L), -1, dtype=torch.long)
        for v, t in enumerate(toks):
            codes[v, : len(t)] = torch.tensor(self.from_text(t))
        return codes, torch.tensor([len(t) for t in toks], dtype=torch.long)

    def first_tokens(self, codes: Sequence[int]) -> list[int]:
        """The reference code's labels: the first token of the BPE encoding of ``codes[t:]``, for every t."""
        if not len(codes):
            return []
        text = self.to_text(codes)
        return [e.ids[0] for e in self.tokenizer.encode_batch([text[t:] for t in range(len(text))])]

    def save(self, path: str | os.PathLike) -> Path:
        """Writes the tokenizer JSON (Hugging Face format) plus ``num_codes``; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {"num_codes": self.num_codes, "tokenizer": json.loads(self.tokenizer.to_str())}
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(payload))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "CodeTokenizer":
        """Reads a tokenizer written by :meth:`save`.

        Raises:
            FileNotFoundError: no file at ``path`` (run pretrain-prise first).
        """
        tk = _require_tokenizers()
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no PRISE tokenizer at {path}; run `torchrl-skills pretrain-prise` first")
        payload = json.loads(path.read_text())
        if "num_codes" not in payload or "tokenizer" not in payload:
            raise ValueError(f"{path} is not a PRISE tokenizer file (keys: {sorted(payload)})")
        return cls(tk.Tokenizer.from_str(json.dumps(payload["tokenizer"])), payload["num_codes"])


def longest_prefix_tokens(codes: torch.Tensor, token_codes: torch.Tensor, token_lengths: torch.Tensor,
                          mask: torch.Tensor | None = None) -> torch.Tensor:
    """Stage III labels: at every step, the longest vocabulary token that is a prefix of the codes from t on.

    Args:
        codes (Tensor): int64 ``[B, T]`` code sequences.
        token_codes (Tensor): int64 ``[V, L]`` codes per token, padded with -1 (:meth:`CodeTokenizer.token_table`).
        token_lengths (Tensor): int64 ``[V]``.
        mask (Tensor, optional): bool ``[B, T]``, False on padding (a token never runs past the episode end).

    Returns:
        int64 ``[B, T]`` token ids (-1 on padded steps, or where no token matches).

    Examples:
        >>> table = torch.tensor([[0, -1], [1, -1], [0, 1]])
        >>> longest_prefix_tokens(torch.tensor([[0, 1, 1, 0]]), table, torch.tensor([1, 1, 2])).tolist()
        [[2, 1, 1, 0]]
    """
    B, T = codes.shape
    V, L = token_codes.shape
    valid = torch.ones(B, T, dtype=torch.bool, device=codes.device) if mask is None else mask.bool()
    seq = torch.where(valid, codes.long(), torch.full_like(codes.long(), -2))
    seq = torch.cat([seq, seq.new_full((B, L), -2)], 1)
    windows = seq.unfold(1, L, 1)[:, :T]  # [B, T, L]
    table = token_codes.to(codes.device)
    match = ((windows[:, :, None, :] == table) | (table < 0)).all(-1)  # [B, T, V]
    score = torch.where(match, token_lengths.to(codes.device), torch.full_like(token_lengths.to(codes.device), -1))
    best, label = score.max(-1)
    return torch.where(valid & (best > 0), label, torch.full_like(label, -1))


def _example_batch(batch: int, time: int, *, state_dim: int = 9, num_tasks: int = 0) -> TensorDict:
    """A zero ``[batch, time]`` batch with proprio, actions, mask and is_init (for the docstring examples)."""
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict({keys.STATE: torch.zeros(batch, time, state_dim), keys.ACTION: torch.zeros(batch, time, 7),
                     keys.MASK: torch.ones(batch, time, dtype=torch.bool), keys.IS_INIT: is_init}, [batch, time])
    if num_tasks:
        td.set(keys.TASK_ID, torch.zeros(batch, time, 1, dtype=torch.long))
    return td


def demo_code_sequences(model: PriseModel, dataset, *, batch_size: int = 8, device=None) -> list[list[int]]:
    """Stage II input: the code sequence of every demo of a :class:`~torchrl_skills.data.DemoDataset`, in order.

    Runs :meth:`PriseModel.infer_codes` without gradient over whole episodes (``dataset.episode_loader``, no
    shuffling) and cuts each at its length.
    """
    device = device if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval()
    out: list[list[int]] = []
    with torch.no_grad():
        for batch in dataset.episode_loader(batch_size, shuffle=False):
            td = model.infer_codes(batch.to(device))
            codes = td.get(PRISE_CODE)
            mask = td.get(keys.MASK, None)
            lengths = mask.reshape(codes.shape).sum(-1).tolist() if mask is not None else [codes.shape[1]] * codes.shape[0]
            out += [codes[b, : int(n)].tolist() for b, n in enumerate(lengths)]
    model.train(was_training)
    return out


def codes_per_token(refills) -> float:
    """Codes played per token the policy chose, over rollouts: steps / refill steps.

    Args:
        refills: per rollout, its :data:`PRISE_REFILL` entry (``[T]`` or ``[T, 1]`` bool).

    Returns:
        The ratio (1.0 when every step picks a token), NaN when no step did.

    Examples:
        >>> codes_per_token([torch.tensor([True, False, False]), torch.tensor([[True], [True]])])
        1.6666666666666667
    """
    steps = tokens = 0
    for r in refills:
        r = r.reshape(r.shape[0], -1)[:, 0]
        steps += int(r.shape[0])
        tokens += int(r.sum())
    return steps / tokens if tokens else float("nan")
