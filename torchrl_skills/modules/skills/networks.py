"""The math of the parameterized-skill model (paper A): q, π^K, π^Z, π^A as plain ``nn.Module``s.

* :class:`VariationalNetwork` — q(k, z | τ, l): a bidirectional GRU over ``[feature; action]`` (the feature
  already holds the task). Per-step skill logits ``[*B, T, K]``; for every skill the continuous parameter is
  a *masked mean over the valid steps* of a per-step head, i.e. one z per (skill, episode). Its std is the
  constant 1/100 by default (the reference code adds N(0, 1)/100 to q's mean z) or learned. With
  ``n_param_sets = n > 1`` the valid steps of each episode are split into ``n`` contiguous chunks of (almost)
  equal length; chunk ``j`` gets its own masked mean and step ``t`` of an episode of length ``L`` uses set
  ``floor(t * n / L)``. Outputs are given per step (``[*B, T, K, Z]``, equal within a set) plus the set index.
* :class:`DiscreteSkillPolicy` — π^K(k_t | s_1:t, l): causal GRU → MLP → logits ``[*B, T, K]``.
* :class:`ContinuousSkillPolicy` — π^Z(z_t | s_1:t, k_t, l): causal GRU → MLP → (loc, scale) ``[*B, T, K, Z]``
  (indexed by k afterwards). Both can feed the task embedding after the GRU (``late_dim``) as DEPS does.
* :class:`Subpolicy` — π^A(a_t | s_t, k_t, z_t) on the *compressed* observation only (the proprio); it never
  sees pixels or the task. Default: DEPS's Markov compressed form; the paper's LSTM form is an option.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.5 and Appendix C.1;
    reference code guptbot/DEPS (``networks/networks.py``).
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from torchrl_skills.modules.heads import GMMGripperHead, make_mlp
from torchrl_skills.modules.normalization import InputNormalizer

__all__ = [
    "masked_mean", "VariationalNetwork", "DiscreteSkillPolicy", "ContinuousSkillPolicy", "Subpolicy",
]


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None, dim: int | Sequence[int]) -> torch.Tensor:
    """Mean of ``x`` over ``dim`` counting only entries where ``mask`` (broadcast to ``x``) is True.

    Masked entries are *selected out* (not multiplied by 0), so they may hold non-finite values.

    Examples:
        >>> import torch
        >>> masked_mean(torch.tensor([[1., 3., 100.]]), torch.tensor([[True, True, False]]), -1)
        tensor([2.])
    """
    if mask is None:
        return x.mean(dim)
    m = mask
    while m.ndim < x.ndim:
        m = m.unsqueeze(-1)
    m = m.expand_as(x)
    num = torch.where(m, x, torch.zeros_like(x)).sum(dim)
    return num / m.to(x.dtype).sum(dim).clamp_min(1.0)


def _scale(raw: torch.Tensor, min_scale: float) -> torch.Tensor:
    return F.softplus(raw) + min_scale


class _GRULayerFn(torch.autograd.Function):
    """One unidirectional GRU layer over ``x [N, T, D]`` from ``h0 [N, H]``, with a hand-written backward (CPU).

    The maths is ``nn.GRU``'s: ``r, z = σ(W_i{r,z} x + b_i{r,z} + W_h{r,z} h + b_h{r,z})``,
    ``n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))``, ``h' = (1 − z) ⊙ n + z ⊙ h``. Autograd over ``aten::gru`` on
    a CPU builds every weight gradient one time step at a time (a rank-N update of a 3H × H matrix and an ``add_``
    per step, the GRU backward's main cost at width 1024); here the time loop carries only the hidden-state
    gradient (one ``mm`` per step) and the input, weight and bias gradients are one GEMM (or sum) each over all
    steps. Returns the outputs ``[N, T, H]`` (a batch-first view of time-major storage).
    """

    @staticmethod
    def forward(ctx, x, h0, w_ih, w_hh, b_ih, b_hh):
        N, T, D = x.shape
        H = w_hh.shape[1]
        # time-major buffers, so that every step reads and writes contiguous rows
        gi = torch.addmm(b_ih, x.transpose(0, 1).reshape(T * N, D), w_ih.t()).view(T, N, 3 * H)
        gh = x.new_empty(T, N, 3 * H)
        rz = x.new_empty(T, N, 2 * H)
        n = x.new_empty(T, N, H)
        out = x.new_empty(T, N, H)
        h = h0
        w_hh_t = w_hh.t().contiguous()  # BLAS with M = N rows is ~2x faster on a row-major [H, 3H] than on a transposed view
        # per-step views made once (unbind), not sliced in the loop
        steps = zip(gi[..., : 2 * H].unbind(0), gi[..., 2 * H:].unbind(0), gh.unbind(0), gh[..., : 2 * H].unbind(0),
                    gh[..., 2 * H:].unbind(0), rz.unbind(0), rz[..., :H].unbind(0), rz[..., H:].unbind(0),
                    n.unbind(0), out.unbind(0))
        for gi_rz, gi_n, gh_t, gh_rz, gh_n, rz_t, r_t, z_t, n_t, out_t in steps:
            torch.addmm(b_hh, h, w_hh_t, out=gh_t)
            torch.sigmoid(gi_rz + gh_rz, out=rz_t)
            torch.tanh(torch.addcmul(gi_n, r_t, gh_n), out=n_t)
            h = torch.addcmul(n_t, z_t, h - n_t, out=out_t)
        ctx.save_for_backward(x, h0, w_ih, w_hh, out, gh, rz, n)
        return out.transpose(0, 1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_out):
        x, h0, w_ih, w_hh, out, gh, rz, n = ctx.saved_tensors
        N, T, D = x.shape
        H = w_hh.shape[1]
        h_prev = torch.cat([h0.unsqueeze(0), out[:-1]], 0)  # [T, N, H]
        r, z, ghn = rz[..., :H], rz[..., H:], gh[..., 2 * H:]
        a_n = (1 - n * n) * (1 - z)  # dh -> d(pre-activation of n)
        a_z = (h_prev - n) * z * (1 - z)  # dh -> d(pre-activation of z)
        a_r = ghn * r * (1 - r)  # d(pre-activation of n) -> d(pre-activation of r)
        d_out = d_out.transpose(0, 1)
        d_gi = x.new_empty(T, N, 3 * H)
        d_gh = x.new_empty(T, N, 3 * H)
        dh = torch.zeros_like(h0)
        steps = zip(d_out.unbind(0), a_n.unbind(0), a_r.unbind(0), a_z.unbind(0), r.unbind(0), z.unbind(0),
                    d_gi[..., 2 * H:].unbind(0), d_gh.unbind(0), d_gh[..., :H].unbind(0),
                    d_gh[..., H: 2 * H].unbind(0), d_gh[..., 2 * H:].unbind(0))
        for d_out_t, a_n_t, a_r_t, a_z_t, r_t, z_t, d_gi_n, d_gh_t, d_gh_r, d_gh_z, d_gh_n in reversed(list(steps)):
            dh = dh + d_out_t
            dpn = torch.mul(dh, a_n_t, out=d_gi_n)
            torch.mul(dpn, r_t, out=d_gh_n)
            torch.mul(dpn, a_r_t, out=d_gh_r)
            torch.mul(dh, a_z_t, out=d_gh_z)
            dh = torch.addmm(dh * z_t, d_gh_t, w_hh)
        d_gi[..., : 2 * H] = d_gh[..., : 2 * H]
        d_gi2, d_gh2 = d_gi.view(T * N, 3 * H), d_gh.view(T * N, 3 * H)
        dx = (d_gi2 @ w_ih).view(T, N, D).transpose(0, 1) if ctx.needs_input_grad[0] else None
        dw_ih = d_gi2.t() @ x.transpose(0, 1).reshape(T * N, D)
        dw_hh = d_gh2.t() @ h_prev.view(T * N, H)
        return dx, dh, dw_ih, dw_hh, d_gi2.sum(0), d_gh2.sum(0)


@torch.compiler.disable
def _gru_layer(x, h0, w_ih, w_hh, b_ih, b_hh):
    """One GRU layer (``nn.GRU``'s maths) over ``x [N, T, D]`` from ``h0 [N, H]`` → ``[N, T, H]``.

    On a CPU with gradients it runs :class:`_GRULayerFn`; otherwise one ``aten::gru`` call (cuDNN on a GPU).
    ``torch.compile`` runs it eagerly (tracing the time loops would unroll them: > 10 min at 8 × 150).
    """
    if b_ih is None:
        b_ih = w_ih.new_zeros(w_ih.shape[0])
        b_hh = w_hh.new_zeros(w_hh.shape[0])
    if x.device.type == "cpu" and torch.is_grad_enabled() and any(
        t.requires_grad for t in (x, h0, w_ih, w_hh, b_ih, b_hh)
    ):
        return _GRULayerFn.apply(x, h0, w_ih, w_hh, b_ih, b_hh)
    out, _ = torch._VF.gru(x, h0.unsqueeze(0), [w_ih, w_hh, b_ih, b_hh], True, 1, 0.0, False, False, True)
    return out


def _gru_weights(gru: nn.GRU, layer: int, suffix: str = "") -> list:
    names = ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
    return [getattr(gru, f"{n}_l{layer}{suffix}") if gru.bias or n.startswith("weight") else None for n in names]


def _run_gru(gru: nn.GRU, x: torch.Tensor, h0: torch.Tensor | None = None):
    """A unidirectional batch-first ``nn.GRU`` call, ``x [N, T, D]``, ``h0 [layers, N, H]`` or None → (out, hn).

    Same parameters and maths as ``gru(x, h0)``; on a CPU in training, each layer is :func:`_gru_layer`.
    """
    if x.device.type != "cpu" or not torch.is_grad_enabled():
        return gru(x, h0)
    N = x.shape[0]
    if h0 is None:
        h0 = x.new_zeros(gru.num_layers, N, gru.hidden_size)
    inp, hn = x, []
    for layer in range(gru.num_layers):
        if layer > 0 and gru.dropout > 0 and gru.training:
            inp = F.dropout(inp, gru.dropout, True)
        inp = _gru_layer(inp, h0[layer], *_gru_weights(gru, layer))
        hn.append(inp[:, -1])
    return inp, torch.stack(hn, 0)


def _masked_bigru(gru: nn.GRU, x: torch.Tensor, mask: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """A bidirectional ``nn.GRU`` over right-padded rows, as ``pack_padded_sequence`` would run it, without packing.

    The forward direction runs over the padded rows (padding comes after the valid steps, so it cannot reach
    them); the reverse direction runs forward over each row with its valid prefix reversed in place (padding then
    again comes last), and its outputs are reversed back. Padded inputs are zeroed first (so that non-finite
    padding cannot reach the gradients) and padded outputs are zero, as ``pad_packed_sequence`` writes them.
    Same parameters and the same maths as the packed call, but each direction is one dense GRU layer
    (:func:`_gru_layer`): on a CPU the packed call's per-step batch slicing costs several times the GRU itself.

    Shapes: ``x [N, T, D]``, ``mask [N, T]`` (bool, a prefix per row), ``lengths [N]`` → ``[N, T, 2H]``.
    """
    N, T, _ = x.shape
    H = gru.hidden_size
    ar = torch.arange(T, device=x.device)
    L = lengths.clamp_min(1).unsqueeze(-1)
    rev = torch.where(ar < L, L - 1 - ar, ar).unsqueeze(-1)  # [N, T, 1]: reverses each valid prefix (an involution)
    m = mask.unsqueeze(-1)
    inp = torch.where(m, x, torch.zeros((), dtype=x.dtype, device=x.device))
    h0 = x.new_zeros(N, H)
    for layer in range(gru.num_layers):
        if layer > 0 and gru.dropout > 0 and gru.training:
            inp = F.dropout(inp, gru.dropout, True)
        fwd = _gru_layer(inp, h0, *_gru_weights(gru, layer))
        bwd = _gru_layer(inp.gather(1, rev.expand(N, T, inp.shape[-1])), h0, *_gru_weights(gru, layer, "_reverse"))
        inp = torch.cat([fwd, bwd.gather(1, rev.expand(N, T, H))], -1)
    return torch.where(m, inp, torch.zeros((), dtype=inp.dtype, device=inp.device))


# ------------------------------------------------------------------- networks
class VariationalNetwork(nn.Module):
    """q(k, z | τ, l): bidirectional GRU, per-step skill logits, per-(skill, episode[, set]) parameters.

    Args:
        in_dim (int): size of ``[feature; action]``.
        num_skills (int): K.
        param_dim (int): Z.

    Keyword Args:
        hidden_size (int): GRU width per direction (paper: 1024).
        num_layers (int): GRU layers (paper: 2).
        head_hidden (sequence of int): hidden sizes of both heads (paper: 1024, 1024).
        n_param_sets (int): parameter sets per skill and episode (see the module docstring).
        min_scale (float): floor on the posterior std (``scale="learned"``).
        scale (str): ``"fixed"`` (DEPS: q emits a mean z and the std is the constant ``fixed_scale``, i.e. the
            reference code's z + N(0, 1)/100) or ``"learned"`` (a per-(skill, episode) std from a head).
        fixed_scale (float): the std with ``scale="fixed"`` (DEPS: 1/100).

    Forward:
        ``x [*B, T, in_dim]``, ``mask [*B, T]`` (bool, valid steps first; None = all valid) →
        ``logits [*B, T, K], loc [*B, T, K, Z], scale [*B, T, K, Z], set_index [*B, T]``.

    Examples:
        >>> import torch
        >>> q = VariationalNetwork(5, 4, 2, hidden_size=8, num_layers=1, head_hidden=(8,))
        >>> logits, loc, scale, idx = q(torch.zeros(3, 6, 5), torch.ones(3, 6, dtype=torch.bool))
        >>> logits.shape, loc.shape, idx.dtype
        (torch.Size([3, 6, 4]), torch.Size([3, 6, 4, 2]), torch.int64)
    """

    def __init__(
        self,
        in_dim: int,
        num_skills: int,
        param_dim: int,
        *,
        hidden_size: int = 1024,
        num_layers: int = 2,
        head_hidden: Sequence[int] = (1024, 1024),
        n_param_sets: int = 1,
        min_scale: float = 1e-3,
        scale: str = "fixed",
        fixed_scale: float = 0.01,
    ) -> None:
        super().__init__()
        if n_param_sets < 1:
            raise ValueError(f"VariationalNetwork: n_param_sets must be >= 1, got {n_param_sets}.")
        if scale not in ("fixed", "learned"):
            raise ValueError(f"VariationalNetwork: scale must be 'fixed' or 'learned', got {scale!r}.")
        if scale == "fixed" and not fixed_scale > 0:
            raise ValueError(f"VariationalNetwork: fixed_scale must be > 0, got {fixed_scale}.")
        self.num_skills, self.param_dim, self.n_param_sets, self.min_scale = num_skills, param_dim, n_param_sets, min_scale
        self.scale_mode, self.fixed_scale = scale, float(fixed_scale)
        self.gru = nn.GRU(in_dim, hidden_size, num_layers, batch_first=True, bidirectional=True)
        self.logits_head = make_mlp(2 * hidden_size, num_skills, head_hidden)
        self._raw_per_skill = param_dim * (2 if scale == "learned" else 1)
        self.param_head = make_mlp(2 * hidden_size, num_skills * self._raw_per_skill, head_hidden)

    @staticmethod
    def lengths_from_mask(mask: torch.Tensor) -> torch.Tensor:
        """Valid lengths of right-padded rows; raises if a row has a valid step after a padded one."""
        lengths = mask.sum(-1)
        ar = torch.arange(mask.shape[-1], device=mask.device)
        if not torch.equal(ar < lengths.unsqueeze(-1), mask):
            raise ValueError(
                "VariationalNetwork: the mask must mark a prefix of each row (valid steps first, then padding), "
                "as SliceSampler(strict_length=False, output_layout='batch_time') writes it."
            )
        return lengths

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None):
        lead, (T, D_in) = x.shape[:-2], x.shape[-2:]
        xf = x.reshape(-1, T, D_in)
        N = xf.shape[0]
        if mask is None:
            mf = torch.ones(N, T, dtype=torch.bool, device=x.device)
        else:
            mf = mask.reshape(N, T).bool()
        lengths = self.lengths_from_mask(mf)
        if xf.device.type == "cpu":
            h = _masked_bigru(self.gru, xf, mf, lengths)
        else:  # cuDNN runs packed sequences natively, both directions in one call
            packed = pack_padded_sequence(xf, lengths.clamp_min(1).cpu(), batch_first=True, enforce_sorted=False)
            out, _ = self.gru(packed)
            h, _ = pad_packed_sequence(out, batch_first=True, total_length=T)
        K, Z, n, R = self.num_skills, self.param_dim, self.n_param_sets, self._raw_per_skill
        logits = self.logits_head(h)
        raw = self.param_head(h).unflatten(-1, (K, R))  # [N, T, K, R]: loc (and raw scale)
        ar = torch.arange(T, device=x.device)
        set_index = torch.div(ar.unsqueeze(0) * n, lengths.clamp_min(1).unsqueeze(-1), rounding_mode="floor")
        set_index = set_index.clamp_max(n - 1)
        onehot = F.one_hot(set_index, n).to(raw.dtype) * mf.unsqueeze(-1).to(raw.dtype)  # [N, T, n]
        counts = onehot.sum(1).clamp_min(1.0)  # [N, n]
        raw_valid = torch.where(mf[..., None, None], raw, torch.zeros_like(raw))
        set_raw = torch.einsum("btn,btkd->bnkd", onehot, raw_valid) / counts[..., None, None]  # [N, n, K, R]
        step_raw = set_raw.gather(1, set_index[..., None, None].expand(N, T, K, R))
        loc = step_raw[..., :Z]
        if self.scale_mode == "learned":
            scale = _scale(step_raw[..., Z:], self.min_scale)
        else:
            scale = torch.full_like(loc, self.fixed_scale)
        return (
            logits.reshape(*lead, T, K),
            loc.reshape(*lead, T, K, Z),
            scale.reshape(*lead, T, K, Z),
            set_index.reshape(*lead, T),
        )


class _CausalGRU(nn.Module):
    def __init__(self, in_dim: int, hidden_size: int, num_layers: int) -> None:
        super().__init__()
        self.gru = nn.GRU(in_dim, hidden_size, num_layers, batch_first=True)
        self.hidden_shape = (num_layers, hidden_size)

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None):
        lead, (T, D_in) = x.shape[:-2], x.shape[-2:]
        xf = x.reshape(-1, T, D_in)
        h0 = None if hidden is None else hidden.reshape(-1, *self.hidden_shape).transpose(0, 1).contiguous()
        out, hn = _run_gru(self.gru, xf, h0)
        return out.reshape(*lead, T, out.shape[-1]), hn.transpose(0, 1).reshape(*lead, *self.hidden_shape)


class _MarkovTrunk(nn.Module):
    """The memoryless stand-in for :class:`_CausalGRU`: one ``Linear + ReLU`` per "layer" on the current step only,
    so the output at t depends on x_t alone (no hidden state; ``hidden`` is ignored and returned as None)."""

    hidden_shape = None

    def __init__(self, in_dim: int, hidden_size: int, num_layers: int) -> None:
        super().__init__()
        layers, last = [], in_dim
        for _ in range(num_layers):
            layers += [nn.Linear(last, hidden_size), nn.ReLU()]
            last = hidden_size
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None):
        return self.net(x), None


class _CausalGRUPolicy(nn.Module):
    """Shared trunk of π^K / π^Z: a causal GRU over ``x [*B, T, in_dim]`` followed by an MLP head.

    With ``late_dim > 0`` the last ``late_dim`` input features (the task embedding) skip the GRU and are
    concatenated to its output before the head, as the reference code (DEPS) feeds the language embedding.
    With ``memory=False`` the GRU is replaced by a per-step MLP of the same width (:class:`_MarkovTrunk`): the
    prediction at t reads only the step-t feature, so it cannot time the skill switches by counting steps.
    """

    def __init__(
        self, in_dim: int, out_dim: int, hidden_size: int, num_layers: int, head_hidden: Sequence[int], late_dim: int = 0,
        memory: bool = True,
    ) -> None:
        super().__init__()
        if not 0 <= late_dim < in_dim:
            raise ValueError(f"{type(self).__name__}: late_dim must be in [0, in_dim={in_dim}), got {late_dim}.")
        self.late_dim = late_dim
        trunk = _CausalGRU if memory else _MarkovTrunk
        self.rnn = trunk(in_dim - late_dim, hidden_size, num_layers)
        self.head = make_mlp(hidden_size + late_dim, out_dim, head_hidden)

    @property
    def hidden_shape(self) -> tuple[int, int] | None:
        """``(layers, width)`` of the carried GRU state; None for the memoryless trunk."""
        return self.rnn.hidden_shape

    def _trunk(self, x: torch.Tensor, hidden: torch.Tensor | None):
        if not self.late_dim:
            h, hn = self.rnn(x, hidden)
            return self.head(h), hn
        h, hn = self.rnn(x[..., : -self.late_dim], hidden)
        return self.head(torch.cat([h, x[..., -self.late_dim:]], -1)), hn


class DiscreteSkillPolicy(_CausalGRUPolicy):
    """π^K(k_t | s_1:t, l): causal GRU → MLP → skill logits.

    Forward: ``x [*B, T, in_dim]``, ``hidden [*B, layers, H]`` or None → ``logits [*B, T, K], hidden``.

    Examples:
        >>> import torch
        >>> pik = DiscreteSkillPolicy(5, 4, hidden_size=8, num_layers=2, head_hidden=(8,))
        >>> logits, h = pik(torch.zeros(3, 6, 5))
        >>> logits.shape, h.shape
        (torch.Size([3, 6, 4]), torch.Size([3, 2, 8]))
    """

    def __init__(
        self, in_dim: int, num_skills: int, *, hidden_size: int = 1024, num_layers: int = 2,
        head_hidden: Sequence[int] = (1024, 1024), late_dim: int = 0, memory: bool = True,
    ) -> None:
        super().__init__(in_dim, num_skills, hidden_size, num_layers, head_hidden, late_dim, memory)
        self.num_skills = num_skills

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None):
        return self._trunk(x, hidden)


class ContinuousSkillPolicy(_CausalGRUPolicy):
    """π^Z(z_t | s_1:t, k_t, l): causal GRU → MLP → (loc, scale) for every skill, ``[*B, T, K, Z]``.

    Forward: ``x [*B, T, in_dim]``, ``hidden`` or None → ``loc, scale, hidden``.

    Examples:
        >>> import torch
        >>> piz = ContinuousSkillPolicy(5, 4, 2, hidden_size=8, num_layers=1, head_hidden=(8,))
        >>> loc, scale, h = piz(torch.zeros(3, 6, 5))
        >>> loc.shape, h.shape
        (torch.Size([3, 6, 4, 2]), torch.Size([3, 1, 8]))
    """

    def __init__(
        self, in_dim: int, num_skills: int, param_dim: int, *, hidden_size: int = 1024, num_layers: int = 2,
        head_hidden: Sequence[int] = (1024, 1024), min_scale: float = 1e-3, late_dim: int = 0, memory: bool = True,
    ) -> None:
        super().__init__(in_dim, num_skills * param_dim * 2, hidden_size, num_layers, head_hidden, late_dim, memory)
        self.num_skills, self.param_dim, self.min_scale = num_skills, param_dim, min_scale

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None):
        out, hn = self._trunk(x, hidden)
        out = out.unflatten(-1, (self.num_skills, 2 * self.param_dim))
        Z = self.param_dim
        return out[..., :Z], _scale(out[..., Z:], self.min_scale), hn


class Subpolicy(nn.Module):
    """π^A(a_t | s_1:t, k_t, z_t) on the compressed observation only.

    ``variant="markov"`` (default; the reference code's compressed subpolicy, DEPS
    ``StochasticLowLevelPolicyNetworkWithCompression``): a 2-layer MLP maps z to the weights
    ``W(z) [markov_dim, S + 1]`` (``markov_w_hidden`` wide, ReLU; 0 = one Linear), the compressed state is
    ``c = tanh(W(z) · [s; 1])`` (DEPS: 1-d), and the head reads ``[c; z]`` (``markov_head_input="c"`` reads c
    only): a tanh MLP of ``compression_hidden`` (DEPS: 1024, 1024; no activation after its last layer), then the
    GMM + gripper head with ``mlp_hidden`` ReLU layers (DEPS: 1024, 1024). π^A has no memory, so it cannot infer
    the phase of a demo from the proprio history: the skill (through z) must tell it what to do.

    ``variant="lstm"`` (the paper's text, §3.5): an LSTM over the proprio, z (and optionally a skill-index
    embedding) concatenated to its output, then the GMM + gripper head. On scripted demos the LSTM can read the
    phase from the history and ignore z (degenerate mode (ii) of §3.5; measured in docs/skills-model.md).

    Args:
        state_dim (int): compressed observation size (proprio; 9 in LIBERO).
        param_dim (int): Z.

    Keyword Args:
        variant (str): ``"markov"`` (DEPS) or ``"lstm"`` (paper).
        num_skills (int): K (only used by the optional skill embedding).
        skill_embed_dim (int): if > 0, a learned embedding of k is concatenated to the head input.
        lstm_hidden (int): LSTM width (paper: 1024; one layer).
        markov_dim (int): size of the compressed state c (DEPS: 1).
        markov_w_hidden (int): hidden width of the z → W(z) MLP (DEPS: 128; 0 = a single Linear).
        markov_head_input (str): ``"c_z"`` (DEPS: the head sees [c; z]) or ``"c"`` (c only).
        compression_hidden (sequence of int): the tanh MLP over [c; z] before the GMM head (DEPS: 1024, 1024;
            empty = none). Unused by the LSTM variant.
        mlp_hidden (sequence of int): GMM head hidden layers (paper / DEPS: 1024, 1024).
        tanh_loc (bool): squash the GMM means with tanh (LIBERO's / DEPS's GMM head does).
        arm_dim, n_components, gripper, min_scale: see :class:`~torchrl_skills.modules.heads.GMMGripperHead`.
        normalize_state (bool): standardise the compressed observation per dimension first (an
            :class:`~torchrl_skills.modules.normalization.InputNormalizer`, fitted from the training demos; raw
            robosuite proprio saturates the Markov compression's tanh).
        cue_dim (int): if > 0 (LSTM variant only), π^A also reads a ``cue [*B, T, cue_dim]`` (the object state)
            concatenated to the proprio, standardised the same way: a **deviation** from the paper's information
            constraint, for the diagnosis of docs/results-skills.md; 0 = the paper's π^A.

    Forward:
        ``state [*B, T, S]``, ``z [*B, T, Z]`` or ``[*B, T, K, Z]`` (one z per skill, e.g. to marginalise k),
        ``skill`` int64 ``[*B, T]`` / ``[*B, T, K]`` (only with ``skill_embed_dim > 0``), ``hidden = (h, c)`` or
        None → ``(logits, loc, scale, gripper_logits), hidden``; head outputs get the extra K dim when z has it.
        :meth:`compress` gives the Markov variant's c alone.

    Examples:
        >>> import torch
        >>> pia = Subpolicy(9, 2, markov_w_hidden=8, compression_hidden=(8, 8), mlp_hidden=(8,), n_components=1)
        >>> (logits, loc, scale, grip), hidden = pia(torch.zeros(2, 5, 9), torch.zeros(2, 5, 4, 2))
        >>> loc.shape, grip.shape, hidden, pia.compress(torch.zeros(2, 5, 9), torch.zeros(2, 5, 2)).shape
        (torch.Size([2, 5, 4, 1, 6]), torch.Size([2, 5, 4, 2]), None, torch.Size([2, 5, 1]))
        >>> lstm = Subpolicy(9, 2, variant="lstm", lstm_hidden=8, mlp_hidden=(8,), n_components=3)
        >>> (logits, loc, scale, grip), (h, c) = lstm(torch.zeros(2, 5, 9), torch.zeros(2, 5, 4, 2))
        >>> logits.shape, h.shape
        (torch.Size([2, 5, 4, 3]), torch.Size([2, 1, 8]))
    """

    def __init__(
        self,
        state_dim: int,
        param_dim: int,
        *,
        variant: str = "markov",
        num_skills: int = 10,
        skill_embed_dim: int = 0,
        lstm_hidden: int = 1024,
        markov_dim: int = 1,
        markov_w_hidden: int = 128,
        markov_head_input: str = "c_z",
        compression_hidden: Sequence[int] = (1024, 1024),
        mlp_hidden: Sequence[int] = (1024, 1024),
        tanh_loc: bool = False,
        arm_dim: int = 6,
        n_components: int = 1,
        gripper: bool = True,
        min_scale: float = 1e-4,
        normalize_state: bool = False,
        cue_dim: int = 0,
    ) -> None:
        super().__init__()
        if variant not in ("lstm", "markov"):
            raise ValueError(f"Subpolicy: variant must be 'lstm' or 'markov', got {variant!r}.")
        if cue_dim and variant != "lstm":
            raise ValueError(f"Subpolicy: a cue (cue_dim={cue_dim}) needs variant='lstm'; the Markov variant's "
                             "compression reads the proprio only")
        self.cue_dim = int(cue_dim)
        self.cue_norm = InputNormalizer(cue_dim) if cue_dim and normalize_state else None
        if markov_head_input not in ("c_z", "c"):
            raise ValueError(f"Subpolicy: markov_head_input must be 'c_z' or 'c', got {markov_head_input!r}.")
        self.variant, self.state_dim, self.param_dim = variant, state_dim, param_dim
        self.markov_head_input = markov_head_input
        self.state_norm = InputNormalizer(state_dim) if normalize_state else None
        self.skill_embed = nn.Embedding(num_skills, skill_embed_dim) if skill_embed_dim > 0 else None
        self.compression = None
        if variant == "lstm":
            self.lstm = nn.LSTM(state_dim + self.cue_dim, lstm_hidden, 1, batch_first=True)
            self.hidden_shape = (1, lstm_hidden)
            head_in = lstm_hidden + param_dim + skill_embed_dim
        else:
            self.markov_dim = markov_dim
            w_out = markov_dim * (state_dim + 1)
            self.w = make_mlp(param_dim, w_out, (markov_w_hidden,) if markov_w_hidden > 0 else ())
            self.hidden_shape = None
            head_in = markov_dim + (param_dim if markov_head_input == "c_z" else 0) + skill_embed_dim
            compression_hidden = tuple(int(h) for h in compression_hidden)
            if compression_hidden:
                self.compression = make_mlp(head_in, compression_hidden[-1], compression_hidden[:-1], activation=nn.Tanh)
                if len(compression_hidden) == 1:  # one layer: keep DEPS's tanh after the first layer
                    self.compression = nn.Sequential(*self.compression, nn.Tanh())
                head_in = compression_hidden[-1]
        self.head = GMMGripperHead(
            head_in, arm_dim=arm_dim, n_components=n_components, hidden=mlp_hidden, gripper=gripper,
            min_scale=min_scale, tanh_loc=tanh_loc,
        )

    @property
    def recurrent(self) -> bool:
        return self.variant == "lstm"

    def compress(self, state: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The Markov variant's compressed state ``c = tanh(W(z)·[s; 1])``, ``[..., markov_dim]``.

        ``z`` is ``[..., Z]`` aligned with ``state [..., S]``, or ``[..., K, Z]`` (then c gets the K dim).
        """
        if self.variant != "markov":
            raise ValueError("Subpolicy.compress: only the 'markov' variant has a compressed state.")
        state = self._normalized(state)
        s = state.unsqueeze(-2) if z.ndim == state.ndim + 1 else state
        s1 = torch.cat([s, torch.ones_like(s[..., :1])], -1)  # [..., S+1]
        w = self.w(z).unflatten(-1, (self.markov_dim, self.state_dim + 1))
        return torch.tanh((w * s1.unsqueeze(-2)).sum(-1))

    def _normalized(self, state: torch.Tensor) -> torch.Tensor:
        return self.state_norm(state) if self.state_norm is not None else state

    def forward(self, state: torch.Tensor, z: torch.Tensor, skill: torch.Tensor | None = None, hidden=None,
                cue: torch.Tensor | None = None):
        per_skill = z.ndim == state.ndim + 1
        new_hidden = None
        if self.cue_dim and cue is None:
            raise ValueError(f"Subpolicy: built with cue_dim={self.cue_dim} but called without a cue")
        if self.variant == "lstm":
            x = self._normalized(state)
            if self.cue_dim:
                x = torch.cat([x, self.cue_norm(cue) if self.cue_norm is not None else cue.to(x.dtype)], -1)
            lead, (T, S) = x.shape[:-2], x.shape[-2:]
            h0 = None
            if hidden is not None:
                h0 = tuple(t.reshape(-1, *self.hidden_shape).transpose(0, 1).contiguous() for t in hidden)
            out, (hn, cn) = self.lstm(x.reshape(-1, T, S), h0)
            out = out.reshape(*lead, T, out.shape[-1])
            new_hidden = tuple(t.transpose(0, 1).reshape(*lead, *self.hidden_shape) for t in (hn, cn))
            if per_skill:
                out = out.unsqueeze(-2).expand(*z.shape[:-1], out.shape[-1])
            feat = torch.cat([out, z], -1)
        else:
            c = self.compress(state, z)
            feat = torch.cat([c, z], -1) if self.markov_head_input == "c_z" else c
        if self.skill_embed is not None:
            if skill is None:
                raise ValueError("Subpolicy: built with skill_embed_dim > 0 but no skill index was passed.")
            feat = torch.cat([feat, self.skill_embed(skill.long()).expand(*feat.shape[:-1], -1)], -1)
        if self.compression is not None:
            feat = self.compression(feat)
        return self.head(feat), new_hidden
