"""PRISE's networks, tensors in and tensors out: the vector quantiser, the causal history transformer, the action
encoder and the code-conditioned decoder."""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from torchrl_skills.modules.heads import GMMGripperDistribution, GMMGripperHead, make_mlp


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
