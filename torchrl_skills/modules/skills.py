"""Parameterized-skill networks (paper A): q, π^K, π^Z, π^A, the :class:`SkillModel` container and the actor.

Math lives in plain ``nn.Module``s (tensors in, tensors out):

* :class:`VariationalNetwork` — q(k, z | τ, l): a bidirectional GRU over ``[feature; action]`` (the feature
  already holds the task). Per-step skill logits ``[*B, T, K]``; for every skill the continuous parameter is
  a *masked mean over the valid steps* of a per-step head, i.e. one (loc, scale) per (skill, episode). With
  ``n_param_sets = n > 1`` the valid steps of each episode are split into ``n`` contiguous chunks of (almost)
  equal length; chunk ``j`` gets its own masked mean and step ``t`` of an episode of length ``L`` uses set
  ``floor(t * n / L)``. Outputs are given per step (``[*B, T, K, Z]``, equal within a set) plus the set index.
* :class:`DiscreteSkillPolicy` — π^K(k_t | s_1:t, l): causal GRU → MLP → logits ``[*B, T, K]``.
* :class:`ContinuousSkillPolicy` — π^Z(z_t | s_1:t, k_t, l): causal GRU → MLP → (loc, scale) ``[*B, T, K, Z]``
  (indexed by k afterwards).
  By default both read the per-step feature (observations + task) only, like the reference code (DEPS), so
  acting needs nothing but the observation. The paper also conditions on a_1:t-1: ``prior_prev_action=True``
  appends a_{t-1} (zeros at t = 0); the actor then carries it in ``("recurrent_state", "prev_action")``.
* :class:`Subpolicy` — π^A(a_t | s_1:t, k_t, z_t) on the *compressed* observation only (default: the proprio
  ``keys.STATE``); it never sees pixels or the task. ``variant="lstm"`` (the paper): LSTM over the proprio, z
  (and optionally a skill-index embedding) concatenated to its output, then the GMM + gripper head.
  ``variant="markov"`` (DEPS): compressed state ``c = tanh(W(z) · [s; 1])`` with ``W(z)`` a linear function of z,
  then the MLP + head (no recurrence).

TensorDict wrappers (keys from :mod:`torchrl_skills.keys`, changeable with ``set_keys``) follow torchrl's
recurrent convention: under ``torchrl.modules.set_recurrent_mode(True)`` they process ``[*B, T]`` sequences
(zero initial state); otherwise they make one step, reading their hidden state from
``("recurrent_state", <name>)`` (zeros when absent or where ``is_init`` is True) and writing the new one to
``("next", "recurrent_state", <name>)``. ``make_tensordict_primer()`` gives the env transform for the state.

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.5 and Appendix C.1.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModuleBase,
)
from torch import distributions as D, nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from torchrl_skills import keys
from torchrl_skills.modules.encoders import ObservationEncoder, make_camera_encoder
from torchrl_skills.modules.heads import GMMGripperDistribution, GMMGripperHead, make_mlp

__all__ = [
    "POSTERIOR_LOGITS",
    "POSTERIOR_LOC",
    "POSTERIOR_SCALE",
    "POSTERIOR_SET_INDEX",
    "POSTERIOR_INDEX",
    "POSTERIOR_PARAM",
    "PRIOR_LOGITS",
    "PRIOR_LOC",
    "PRIOR_SCALE",
    "ACTION_LOGITS",
    "ACTION_LOC",
    "ACTION_SCALE",
    "ACTION_GRIPPER_LOGITS",
    "HIDDEN_PI_K",
    "HIDDEN_PI_Z",
    "HIDDEN_PI_A_H",
    "HIDDEN_PI_A_C",
    "PREV_ACTION",
    "PrevActionWriter",
    "VariationalNetwork",
    "DiscreteSkillPolicy",
    "ContinuousSkillPolicy",
    "Subpolicy",
    "VariationalModule",
    "DiscreteSkillModule",
    "ContinuousSkillModule",
    "SelectSkillModule",
    "SubpolicyModule",
    "SkillModelConfig",
    "SkillModel",
    "SkillActor",
    "make_skill_model",
    "encoder_from_config",
    "make_skill_actor",
    "masked_mean",
]

# ----------------------------------------------------------------- derived keys
# Defined (and documented) in :mod:`torchrl_skills.keys`; re-exported here under their historical names.
POSTERIOR_LOGITS = keys.POSTERIOR_LOGITS
POSTERIOR_LOC = keys.POSTERIOR_LOC
POSTERIOR_SCALE = keys.POSTERIOR_SCALE
POSTERIOR_SET_INDEX = keys.POSTERIOR_SET_INDEX
POSTERIOR_INDEX = keys.POSTERIOR_INDEX
POSTERIOR_PARAM = keys.POSTERIOR_PARAM
PRIOR_LOGITS = keys.PRIOR_LOGITS
PRIOR_LOC = keys.PRIOR_LOC
PRIOR_SCALE = keys.PRIOR_SCALE
ACTION_LOGITS = keys.ACTION_LOGITS
ACTION_LOC = keys.ACTION_LOC
ACTION_SCALE = keys.ACTION_SCALE
ACTION_GRIPPER_LOGITS = keys.ACTION_GRIPPER_LOGITS
HIDDEN_PI_K = keys.HIDDEN_PI_K
HIDDEN_PI_Z = keys.HIDDEN_PI_Z
HIDDEN_PI_A_H = keys.HIDDEN_PI_A_H
HIDDEN_PI_A_C = keys.HIDDEN_PI_A_C
PREV_ACTION = keys.PREV_ACTION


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
        min_scale (float): floor on the posterior std.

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
    ) -> None:
        super().__init__()
        if n_param_sets < 1:
            raise ValueError(f"VariationalNetwork: n_param_sets must be >= 1, got {n_param_sets}.")
        self.num_skills, self.param_dim, self.n_param_sets, self.min_scale = num_skills, param_dim, n_param_sets, min_scale
        self.gru = nn.GRU(in_dim, hidden_size, num_layers, batch_first=True, bidirectional=True)
        self.logits_head = make_mlp(2 * hidden_size, num_skills, head_hidden)
        self.param_head = make_mlp(2 * hidden_size, num_skills * param_dim * 2, head_hidden)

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
        packed = pack_padded_sequence(xf, lengths.clamp_min(1).cpu(), batch_first=True, enforce_sorted=False)
        out, _ = self.gru(packed)
        h, _ = pad_packed_sequence(out, batch_first=True, total_length=T)
        K, Z, n = self.num_skills, self.param_dim, self.n_param_sets
        logits = self.logits_head(h)
        raw = self.param_head(h).unflatten(-1, (K, 2 * Z))  # [N, T, K, 2Z]
        ar = torch.arange(T, device=x.device)
        set_index = torch.div(ar.unsqueeze(0) * n, lengths.clamp_min(1).unsqueeze(-1), rounding_mode="floor")
        set_index = set_index.clamp_max(n - 1)
        onehot = F.one_hot(set_index, n).to(raw.dtype) * mf.unsqueeze(-1).to(raw.dtype)  # [N, T, n]
        counts = onehot.sum(1).clamp_min(1.0)  # [N, n]
        raw_valid = torch.where(mf[..., None, None], raw, torch.zeros_like(raw))
        set_raw = torch.einsum("btn,btkd->bnkd", onehot, raw_valid) / counts[..., None, None]  # [N, n, K, 2Z]
        step_raw = set_raw.gather(1, set_index[..., None, None].expand(N, T, K, 2 * Z))
        loc, scale = step_raw[..., :Z], _scale(step_raw[..., Z:], self.min_scale)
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
        out, hn = self.gru(xf, h0)
        return out.reshape(*lead, T, out.shape[-1]), hn.transpose(0, 1).reshape(*lead, *self.hidden_shape)


class _CausalGRUPolicy(nn.Module):
    """Shared trunk of π^K / π^Z: a causal GRU over ``x [*B, T, in_dim]`` followed by an MLP head."""

    def __init__(self, in_dim: int, out_dim: int, hidden_size: int, num_layers: int, head_hidden: Sequence[int]) -> None:
        super().__init__()
        self.rnn = _CausalGRU(in_dim, hidden_size, num_layers)
        self.head = make_mlp(hidden_size, out_dim, head_hidden)

    @property
    def hidden_shape(self) -> tuple[int, int]:
        return self.rnn.hidden_shape

    def _trunk(self, x: torch.Tensor, hidden: torch.Tensor | None):
        h, hn = self.rnn(x, hidden)
        return self.head(h), hn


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
        head_hidden: Sequence[int] = (1024, 1024),
    ) -> None:
        super().__init__(in_dim, num_skills, hidden_size, num_layers, head_hidden)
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
        head_hidden: Sequence[int] = (1024, 1024), min_scale: float = 1e-3,
    ) -> None:
        super().__init__(in_dim, num_skills * param_dim * 2, hidden_size, num_layers, head_hidden)
        self.num_skills, self.param_dim, self.min_scale = num_skills, param_dim, min_scale

    def forward(self, x: torch.Tensor, hidden: torch.Tensor | None = None):
        out, hn = self._trunk(x, hidden)
        out = out.unflatten(-1, (self.num_skills, 2 * self.param_dim))
        Z = self.param_dim
        return out[..., :Z], _scale(out[..., Z:], self.min_scale), hn


class Subpolicy(nn.Module):
    """π^A(a_t | s_1:t, k_t, z_t) on the compressed observation only.

    Args:
        state_dim (int): compressed observation size (proprio; 9 in LIBERO).
        param_dim (int): Z.

    Keyword Args:
        variant (str): ``"lstm"`` (paper) or ``"markov"`` (DEPS, ``c = tanh(W(z)·[s; 1])``).
        num_skills (int): K (only used by the optional skill embedding).
        skill_embed_dim (int): if > 0, a learned embedding of k is concatenated to the head input.
        lstm_hidden (int): LSTM width (paper: 1024; one layer).
        markov_dim (int): size of the compressed state c (DEPS: 1).
        mlp_hidden (sequence of int): head hidden layers (paper: 1024, 1024).
        arm_dim, n_components, gripper, min_scale: see :class:`~torchrl_skills.modules.heads.GMMGripperHead`.

    Forward:
        ``state [*B, T, S]``, ``z [*B, T, Z]`` or ``[*B, T, K, Z]`` (one z per skill, e.g. to marginalise k),
        ``skill`` int64 ``[*B, T]`` / ``[*B, T, K]`` (only with ``skill_embed_dim > 0``), ``hidden = (h, c)`` or
        None → ``(logits, loc, scale, gripper_logits), hidden``; head outputs get the extra K dim when z has it.

    Examples:
        >>> import torch
        >>> pia = Subpolicy(9, 2, variant="lstm", lstm_hidden=8, mlp_hidden=(8,), n_components=3)
        >>> (logits, loc, scale, grip), (h, c) = pia(torch.zeros(2, 5, 9), torch.zeros(2, 5, 4, 2))
        >>> logits.shape, loc.shape, grip.shape, h.shape
        (torch.Size([2, 5, 4, 3]), torch.Size([2, 5, 4, 3, 6]), torch.Size([2, 5, 4, 2]), torch.Size([2, 1, 8]))
    """

    def __init__(
        self,
        state_dim: int,
        param_dim: int,
        *,
        variant: str = "lstm",
        num_skills: int = 10,
        skill_embed_dim: int = 0,
        lstm_hidden: int = 1024,
        markov_dim: int = 1,
        mlp_hidden: Sequence[int] = (1024, 1024),
        arm_dim: int = 6,
        n_components: int = 5,
        gripper: bool = True,
        min_scale: float = 1e-4,
    ) -> None:
        super().__init__()
        if variant not in ("lstm", "markov"):
            raise ValueError(f"Subpolicy: variant must be 'lstm' or 'markov', got {variant!r}.")
        self.variant, self.state_dim, self.param_dim = variant, state_dim, param_dim
        self.skill_embed = nn.Embedding(num_skills, skill_embed_dim) if skill_embed_dim > 0 else None
        if variant == "lstm":
            self.lstm = nn.LSTM(state_dim, lstm_hidden, 1, batch_first=True)
            self.hidden_shape = (1, lstm_hidden)
            head_in = lstm_hidden + param_dim
        else:
            self.markov_dim = markov_dim
            self.w = nn.Linear(param_dim, markov_dim * (state_dim + 1))
            self.hidden_shape = None
            head_in = markov_dim
        head_in += skill_embed_dim
        self.head = GMMGripperHead(
            head_in, arm_dim=arm_dim, n_components=n_components, hidden=mlp_hidden, gripper=gripper, min_scale=min_scale
        )

    @property
    def recurrent(self) -> bool:
        return self.variant == "lstm"

    def forward(self, state: torch.Tensor, z: torch.Tensor, skill: torch.Tensor | None = None, hidden=None):
        per_skill = z.ndim == state.ndim + 1
        new_hidden = None
        if self.variant == "lstm":
            lead, (T, S) = state.shape[:-2], state.shape[-2:]
            h0 = None
            if hidden is not None:
                h0 = tuple(t.reshape(-1, *self.hidden_shape).transpose(0, 1).contiguous() for t in hidden)
            out, (hn, cn) = self.lstm(state.reshape(-1, T, S), h0)
            out = out.reshape(*lead, T, out.shape[-1])
            new_hidden = tuple(t.transpose(0, 1).reshape(*lead, *self.hidden_shape) for t in (hn, cn))
            if per_skill:
                out = out.unsqueeze(-2).expand(*z.shape[:-1], out.shape[-1])
            feat = torch.cat([out, z], -1)
        else:
            s = state.unsqueeze(-2) if per_skill else state
            s1 = torch.cat([s, torch.ones_like(s[..., :1])], -1)  # [..., S+1]
            w = self.w(z).unflatten(-1, (self.markov_dim, self.state_dim + 1))
            feat = torch.tanh((w * s1.unsqueeze(-2)).sum(-1))
        if self.skill_embed is not None:
            if skill is None:
                raise ValueError("Subpolicy: built with skill_embed_dim > 0 but no skill index was passed.")
            feat = torch.cat([feat, self.skill_embed(skill.long()).expand(*feat.shape[:-1], -1)], -1)
        return self.head(feat), new_hidden


# --------------------------------------------------------- TensorDict wrappers
def _is_sequence_mode() -> bool:
    from torchrl.modules import recurrent_mode

    return bool(recurrent_mode())


class _KeyedModule(TensorDictModuleBase):
    """Shared machinery: an ``_AcceptedKeys`` dataclass, ``set_keys`` and hidden-state handling."""

    _AcceptedKeys: type
    _hidden_names: tuple[str, ...] = ()

    def _init_keys(self) -> None:
        self._tensor_keys = self._AcceptedKeys()
        self._update_keys()

    @property
    def tensor_keys(self):
        return self._tensor_keys

    def set_keys(self, **kwargs):
        """Changes the keys read/written (names as in ``_AcceptedKeys``); returns self."""
        for name, value in kwargs.items():
            if name not in self._AcceptedKeys.__dataclass_fields__:
                raise KeyError(
                    f"{type(self).__name__}.set_keys: unknown key name {name!r}; accepted: "
                    f"{list(self._AcceptedKeys.__dataclass_fields__)}."
                )
            setattr(self._tensor_keys, name, value)
        self._update_keys()
        return self

    def _update_keys(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def _get(self, td: TensorDictBase, name: str) -> torch.Tensor:
        key = getattr(self._tensor_keys, name)
        value = td.get(key, default=None)
        if value is None:
            raise KeyError(
                f"{type(self).__name__}: the input has no {name!r} entry {key!r} (found: "
                f"{list(td.keys(True, True))[:16]}); change it with set_keys({name}=...)."
            )
        return value

    def _hidden(self, td: TensorDictBase, name: str, batch_shape, shape, like: torch.Tensor) -> torch.Tensor:
        key = getattr(self._tensor_keys, name)
        h = td.get(key, default=None)
        if h is None:
            h = like.new_zeros(*batch_shape, *shape)
        is_init = td.get(self._tensor_keys.is_init, default=None)
        if is_init is not None:
            h = torch.where(is_init.reshape(*batch_shape, *([1] * len(shape))), torch.zeros_like(h), h)
        return h

    def _prior_input(self, td: TensorDictBase, feat: torch.Tensor, sequence: bool) -> torch.Tensor:
        """The feature, with the previous action appended when ``prev_action_dim > 0`` (zeros at t = 0)."""
        dim = getattr(self, "prev_action_dim", 0)
        if not dim:
            return feat
        if sequence:
            a = self._get(td, "action").to(feat.dtype)
            prev = torch.cat([torch.zeros_like(a[..., :1, :]), a[..., :-1, :]], -2)
        else:
            prev = self._hidden(td, "prev_action", feat.shape[:-1], (dim,), feat)
        if prev.shape[-1] != dim:
            raise ValueError(
                f"{type(self).__name__}: previous action has {prev.shape[-1]} dims, expected prev_action_dim={dim}."
            )
        return torch.cat([feat, prev.to(feat.dtype)], -1)

    def hidden_specs(self) -> dict:
        """``{hidden key: shape}`` of the recurrent state this module carries while acting."""
        return {}

    def make_tensordict_primer(self):
        """A :class:`torchrl.envs.TensorDictPrimer` for the carried state (use with ``InitTracker()``)."""
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        specs = self.hidden_specs()
        if not specs:
            return None
        return TensorDictPrimer({k: Unbounded(shape=s) for k, s in specs.items()}, expand_specs=True)


def _next(key):
    return (keys.NEXT, *key) if isinstance(key, tuple) else (keys.NEXT, key)


class VariationalModule(_KeyedModule):
    """TensorDict wrapper of :class:`VariationalNetwork` (always over whole ``[*B, T]`` sequences).

    Reads ``feature``, ``action``, ``mask`` (optional); writes ``logits``, ``loc``, ``scale``, ``set_index``
    (defaults: ``POSTERIOR_*``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> q = VariationalModule(VariationalNetwork(7, 4, 2, hidden_size=8, num_layers=1, head_hidden=(8,)))
        >>> td = TensorDict({keys.FEATURE: torch.zeros(2, 5, 4), keys.ACTION: torch.zeros(2, 5, 3)}, [2, 5])
        >>> q(td)[POSTERIOR_LOC].shape
        torch.Size([2, 5, 4, 2])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (feature, action, mask) and written (logits, loc, scale, set_index)."""

        feature: object = keys.FEATURE
        action: object = keys.ACTION
        mask: object = keys.MASK
        is_init: object = keys.IS_INIT
        logits: object = POSTERIOR_LOGITS
        loc: object = POSTERIOR_LOC
        scale: object = POSTERIOR_SCALE
        set_index: object = POSTERIOR_SET_INDEX

    def __init__(self, net: VariationalNetwork) -> None:
        super().__init__()
        self.net = net
        self._init_keys()

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.feature, k.action, k.mask]
        self.out_keys = [k.logits, k.loc, k.scale, k.set_index]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        feat = self._get(tensordict, "feature")
        action = self._get(tensordict, "action").to(feat.dtype)
        mask = tensordict.get(k.mask, default=None)
        logits, loc, scale, set_index = self.net(torch.cat([feat, action], -1), mask)
        tensordict.set(k.logits, logits)
        tensordict.set(k.loc, loc)
        tensordict.set(k.scale, scale)
        tensordict.set(k.set_index, set_index)
        return tensordict


class _SkillPriorModule(_KeyedModule):
    """Shared by the π^K / π^Z wrappers: reads ``feature`` (+ a_{t-1}), runs the causal GRU policy over a whole
    sequence (recurrent mode) or one step (carrying ``hidden`` through ``("next", hidden)``).

    Subclasses name the net's outputs (``_out_names``, fields of their ``_AcceptedKeys``) and where the step mode's
    length-1 time dim sits in each (``_time_dims``).
    """

    _out_names: tuple[str, ...] = ()
    _time_dims: tuple[int, ...] = ()

    def __init__(self, net: _CausalGRUPolicy, *, prev_action_dim: int = 0) -> None:
        super().__init__()
        self.net = net
        self.prev_action_dim = prev_action_dim
        self._init_keys()

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.feature, k.is_init, k.hidden] + ([k.action, k.prev_action] if self.prev_action_dim else [])
        self.out_keys = [getattr(k, name) for name in self._out_names] + [_next(k.hidden)]

    def hidden_specs(self) -> dict:
        return {self._tensor_keys.hidden: self.net.hidden_shape}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        feat = self._get(tensordict, "feature")
        if _is_sequence_mode():
            *outs, _ = self.net(self._prior_input(tensordict, feat, True))
            for name, value in zip(self._out_names, outs):
                tensordict.set(getattr(k, name), value)
            return tensordict
        batch = feat.shape[:-1]
        h = self._hidden(tensordict, "hidden", batch, self.net.hidden_shape, feat)
        *outs, hn = self.net(self._prior_input(tensordict, feat, False).unsqueeze(-2), h)
        for name, dim, value in zip(self._out_names, self._time_dims, outs):
            tensordict.set(getattr(k, name), value.squeeze(dim))
        tensordict.set(_next(k.hidden), hn)
        return tensordict


class DiscreteSkillModule(_SkillPriorModule):
    """TensorDict wrapper of π^K (:class:`DiscreteSkillPolicy`), sequence or step mode (see module docstring).

    Reads ``feature`` (+ ``is_init``, ``hidden`` in step mode); writes ``logits`` (default ``PRIOR_LOGITS``) and
    ``("next", hidden)`` in step mode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import set_recurrent_mode
        >>> from torchrl_skills import keys
        >>> pik = DiscreteSkillModule(DiscreteSkillPolicy(4, 3, hidden_size=8, num_layers=1, head_hidden=()))
        >>> with set_recurrent_mode(True):
        ...     out = pik(TensorDict({keys.FEATURE: torch.zeros(2, 5, 4)}, [2, 5]))
        >>> out[PRIOR_LOGITS].shape
        torch.Size([2, 5, 3])
        >>> out = pik(TensorDict({keys.FEATURE: torch.zeros(2, 4)}, [2]))  # one step
        >>> out[PRIOR_LOGITS].shape, out["next", "recurrent_state", "pi_k"].shape
        (torch.Size([2, 3]), torch.Size([2, 1, 8]))
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (feature, is_init, hidden) and written (logits, ("next", hidden))."""

        feature: object = keys.FEATURE
        is_init: object = keys.IS_INIT
        hidden: object = HIDDEN_PI_K
        logits: object = PRIOR_LOGITS
        action: object = keys.ACTION
        prev_action: object = PREV_ACTION

    _out_names = ("logits",)
    _time_dims = (-2,)  # logits [*B, 1, K]

    def __init__(self, net: DiscreteSkillPolicy, *, prev_action_dim: int = 0) -> None:
        super().__init__(net, prev_action_dim=prev_action_dim)


class ContinuousSkillModule(_SkillPriorModule):
    """TensorDict wrapper of π^Z (:class:`ContinuousSkillPolicy`): (loc, scale) for every skill.

    Writes ``loc``/``scale`` ``[*B, (T,) K, Z]`` (defaults ``PRIOR_LOC``/``PRIOR_SCALE``); step mode as
    :class:`DiscreteSkillModule`. Use :class:`SelectSkillModule` to index them by the sampled skill.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> piz = ContinuousSkillModule(ContinuousSkillPolicy(4, 3, 2, hidden_size=8, num_layers=1, head_hidden=()))
        >>> piz(TensorDict({keys.FEATURE: torch.zeros(2, 4)}, [2]))[PRIOR_LOC].shape
        torch.Size([2, 3, 2])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (feature, is_init, hidden) and written (loc, scale, ("next", hidden))."""

        feature: object = keys.FEATURE
        is_init: object = keys.IS_INIT
        hidden: object = HIDDEN_PI_Z
        loc: object = PRIOR_LOC
        scale: object = PRIOR_SCALE
        action: object = keys.ACTION
        prev_action: object = PREV_ACTION

    _out_names = ("loc", "scale")
    _time_dims = (-3, -3)  # loc / scale [*B, 1, K, Z]

    def __init__(self, net: ContinuousSkillPolicy, *, prev_action_dim: int = 0) -> None:
        super().__init__(net, prev_action_dim=prev_action_dim)


class SelectSkillModule(_KeyedModule):
    """Indexes the per-skill π^Z outputs by the sampled skill: ``[*B, K, Z]`` → ``[*B, Z]``.

    Reads ``index`` (``keys.SKILL_INDEX``), ``loc``/``scale`` (``PRIOR_*``); writes ``out_loc``/``out_scale``
    (``keys.SKILL_LOC``/``keys.SKILL_SCALE``), the inputs of the z sampler.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> td = TensorDict({PRIOR_LOC: torch.arange(6.).view(1, 3, 2), PRIOR_SCALE: torch.ones(1, 3, 2),
        ...                  keys.SKILL_INDEX: torch.tensor([2])}, [1])
        >>> SelectSkillModule()(td)[keys.SKILL_LOC]
        tensor([[4., 5.]])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (index, loc, scale) and written (out_loc, out_scale)."""

        index: object = keys.SKILL_INDEX
        loc: object = PRIOR_LOC
        scale: object = PRIOR_SCALE
        out_loc: object = keys.SKILL_LOC
        out_scale: object = keys.SKILL_SCALE
        is_init: object = keys.IS_INIT

    def __init__(self) -> None:
        super().__init__()
        self._init_keys()

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.index, k.loc, k.scale]
        self.out_keys = [k.out_loc, k.out_scale]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        idx = self._get(tensordict, "index").long()
        loc, scale = self._get(tensordict, "loc"), self._get(tensordict, "scale")
        g = idx[..., None, None].expand(*idx.shape, 1, loc.shape[-1])
        tensordict.set(k.out_loc, loc.gather(-2, g).squeeze(-2))
        tensordict.set(k.out_scale, scale.gather(-2, g).squeeze(-2))
        return tensordict


class PrevActionWriter(_KeyedModule):
    """Last link of the acting chain when π^K/π^Z condition on a_{t-1}: copies ``action`` to
    ``("next", prev_action)`` so that the next step reads it (its primer initialises it to zeros).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> w = PrevActionWriter(7)
        >>> w(TensorDict({keys.ACTION: torch.ones(2, 7)}, [2]))["next", "recurrent_state", "prev_action"].shape
        torch.Size([2, 7])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (action) and written (("next", prev_action))."""

        action: object = keys.ACTION
        prev_action: object = PREV_ACTION
        is_init: object = keys.IS_INIT

    def __init__(self, action_dim: int) -> None:
        super().__init__()
        self.action_dim = action_dim
        self._init_keys()

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.action]
        self.out_keys = [_next(k.prev_action)]

    def hidden_specs(self) -> dict:
        return {self._tensor_keys.prev_action: (self.action_dim,)}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(_next(self._tensor_keys.prev_action), self._get(tensordict, "action"))
        return tensordict


class SubpolicyModule(_KeyedModule):
    """TensorDict wrapper of π^A (:class:`Subpolicy`): reads only the compressed observation, z and k.

    Reads ``state`` (default ``keys.STATE``), ``param`` (``keys.SKILL_PARAM``, ``[*B, (T,) Z]`` or with an extra
    K dim), ``index`` (``keys.SKILL_INDEX``, only with a skill embedding) and, in step mode with the LSTM variant,
    ``is_init``/``hidden_h``/``hidden_c``. Writes the head parameters ``logits``/``loc``/``scale``/
    ``gripper_logits`` (defaults ``ACTION_*``), the inputs of :class:`GMMGripperDistribution`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> pia = SubpolicyModule(Subpolicy(9, 2, variant="markov", mlp_hidden=(8,), n_components=1))
        >>> td = pia(TensorDict({keys.STATE: torch.zeros(4, 9), keys.SKILL_PARAM: torch.zeros(4, 2)}, [4]))
        >>> td[ACTION_LOC].shape, td[ACTION_GRIPPER_LOGITS].shape
        (torch.Size([4, 1, 6]), torch.Size([4, 2]))
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Keys read (state, param, index, is_init, hidden_h, hidden_c) and written (head parameters)."""

        state: object = keys.STATE
        param: object = keys.SKILL_PARAM
        index: object = keys.SKILL_INDEX
        is_init: object = keys.IS_INIT
        hidden_h: object = HIDDEN_PI_A_H
        hidden_c: object = HIDDEN_PI_A_C
        logits: object = ACTION_LOGITS
        loc: object = ACTION_LOC
        scale: object = ACTION_SCALE
        gripper_logits: object = ACTION_GRIPPER_LOGITS

    def __init__(self, net: Subpolicy) -> None:
        super().__init__()
        self.net = net
        self._init_keys()

    def _update_keys(self) -> None:
        k = self._tensor_keys
        self.in_keys = [k.state, k.param]
        if self.net.skill_embed is not None:
            self.in_keys.append(k.index)
        self.out_keys = [k.logits, k.loc, k.scale]
        if self.net.head.gripper:
            self.out_keys.append(k.gripper_logits)
        if self.net.recurrent:
            self.in_keys += [k.is_init, k.hidden_h, k.hidden_c]
            self.out_keys += [_next(k.hidden_h), _next(k.hidden_c)]

    def hidden_specs(self) -> dict:
        if not self.net.recurrent:
            return {}
        k = self._tensor_keys
        return {k.hidden_h: self.net.hidden_shape, k.hidden_c: self.net.hidden_shape}

    def dist_keys(self) -> dict:
        """``{distribution kwarg: key}`` for a ProbabilisticTensorDictModule over the action."""
        k = self._tensor_keys
        d = {"logits": k.logits, "loc": k.loc, "scale": k.scale}
        if self.net.head.gripper:
            d["gripper_logits"] = k.gripper_logits
        return d

    def _write(self, td: TensorDictBase, head) -> None:
        k = self._tensor_keys
        logits, loc, scale, grip = head
        td.set(k.logits, logits)
        td.set(k.loc, loc)
        td.set(k.scale, scale)
        if grip is not None:
            td.set(k.gripper_logits, grip)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        state = self._get(tensordict, "state")
        z = self._get(tensordict, "param").to(state.dtype)
        skill = self._get(tensordict, "index") if self.net.skill_embed is not None else None
        if _is_sequence_mode() or not self.net.recurrent:
            # whole sequences (or the Markov variant, which has no state): one call
            head, _ = self.net(state, z, skill)
            self._write(tensordict, head)
            return tensordict
        batch = state.shape[:-1]
        shape = self.net.hidden_shape
        h = self._hidden(tensordict, "hidden_h", batch, shape, state)
        c = self._hidden(tensordict, "hidden_c", batch, shape, state)
        per_skill = z.ndim == state.ndim + 1
        z_t = z.unsqueeze(-3 if per_skill else -2)
        s_t = None if skill is None else skill.unsqueeze(-2 if per_skill else -1)
        head, (hn, cn) = self.net(state.unsqueeze(-2), z_t, s_t, (h, c))
        self._write(tensordict, [None if t is None else t.squeeze(len(batch)) for t in head])
        tensordict.set(_next(k.hidden_h), hn)
        tensordict.set(_next(k.hidden_c), cn)
        return tensordict


# ------------------------------------------------------------------ container
@dataclasses.dataclass
class SkillModelConfig:
    """Sizes and variants of the skill model. Defaults are the paper's (Appendix C.1) / DEPS values."""

    num_skills: int = 10
    """K, number of discrete skills (paper/DEPS: 10)."""
    param_dim: int = 2
    """Z, size of each skill's continuous parameter (paper/DEPS: 2)."""
    n_param_sets: int = 1
    """Parameter sets per (skill, episode) in q; >1 splits each episode into that many contiguous chunks."""
    image_keys: tuple = (keys.IMAGE, keys.WRIST_IMAGE)
    """Image entries, one camera encoder each (empty = no pixels)."""
    camera: str = "resnet18"
    """Camera encoder: "resnet18" (LIBERO-style) or "conv" (small, for CPU)."""
    camera_dim: int = 64
    """Features per camera (LIBERO/DEPS: 64)."""
    norm: str = "group"
    """Norm layers of the ResNet trunk: "group" (DEPS) or "batch" (torchvision/LIBERO)."""
    film: bool = False
    """FiLM the camera trunks with the task vector (needs a task input)."""
    state_dim: int = 9
    """Proprio size in the step feature (joint 7 + gripper 2)."""
    object_state_dim: int = 0
    """Object-state size in the step feature (0 = not used)."""
    task_embedding_dim: int = 0
    """Size of a given task embedding read from keys.TASK_EMBEDDING (DEPS: 32-d language); 0 = not used."""
    num_tasks: int = 0
    """If > 0, learn an nn.Embedding of keys.TASK_ID instead (set to the number of tasks)."""
    task_embed_dim: int = 32
    """Size of the learned task embedding."""
    q_hidden: int = 1024
    """q: bidirectional GRU width per direction."""
    q_layers: int = 2
    """q: GRU layers."""
    q_head_hidden: tuple = (1024, 1024)
    """q: hidden layers of the skill and parameter heads."""
    prior_hidden: int = 1024
    """π^K/π^Z: causal GRU width."""
    prior_layers: int = 2
    """π^K/π^Z: GRU layers (DEPS: 2)."""
    prior_head_hidden: tuple = (1024, 1024)
    """π^K/π^Z: head hidden layers."""
    prior_prev_action: bool = False
    """π^K/π^Z also read a_{t-1} (zeros at t = 0), as the paper's a_1:t-1; DEPS (default) does not."""
    param_min_scale: float = 1e-3
    """Floor on the std of q(z) and π^Z(z)."""
    subpolicy: str = "lstm"
    """π^A variant: "lstm" (paper) or "markov" (DEPS tanh(w(z)·[s; 1]))."""
    subpolicy_key: object = keys.STATE
    """The compressed observation π^A reads (proprio only)."""
    subpolicy_state_dim: int = 9
    """Size of the compressed observation."""
    lstm_hidden: int = 1024
    """π^A LSTM width (paper: one layer of 1024)."""
    markov_dim: int = 1
    """Size of the Markov compressed state c (DEPS: 1)."""
    subpolicy_mlp: tuple = (1024, 1024)
    """π^A head hidden layers (paper: two of 1024; DEPS markov: one of 1024)."""
    skill_embed_dim: int = 0
    """If > 0, π^A also gets a learned embedding of k (DEPS: 0, k reaches π^A only through z)."""
    n_components: int = 5
    """GMM components over the arm dims (LIBERO: 5, DEPS: 1)."""
    arm_dim: int = 6
    """Continuous action dims (robosuite OSC: 6)."""
    gripper: bool = True
    """Model the last action dim as a 2-way gripper categorical (actions in {-1, +1})."""
    action_min_scale: float = 1e-4
    """Floor on the GMM std (LIBERO: 1e-4)."""

    def __post_init__(self) -> None:
        for name in ("num_skills", "param_dim", "n_param_sets", "q_hidden", "q_layers", "prior_hidden",
                     "prior_layers", "n_components", "arm_dim", "subpolicy_state_dim", "markov_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SkillModelConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if self.camera not in ("resnet18", "conv"):
            raise ValueError(f"SkillModelConfig.camera must be 'resnet18' or 'conv', got {self.camera!r}.")
        if self.norm not in ("batch", "group"):
            raise ValueError(f"SkillModelConfig.norm must be 'batch' or 'group', got {self.norm!r}.")
        if self.subpolicy not in ("lstm", "markov"):
            raise ValueError(f"SkillModelConfig.subpolicy must be 'lstm' or 'markov', got {self.subpolicy!r}.")
        if self.task_embedding_dim > 0 and self.num_tasks > 0:
            raise ValueError("SkillModelConfig: set task_embedding_dim or num_tasks, not both.")
        if self.film and self.task_embedding_dim == 0 and self.num_tasks == 0:
            raise ValueError("SkillModelConfig.film=True needs a task input (task_embedding_dim or num_tasks > 0).")
        self.image_keys = tuple(tuple(k) if isinstance(k, list) else k for k in self.image_keys)
        self.q_head_hidden = tuple(self.q_head_hidden)
        self.prior_head_hidden = tuple(self.prior_head_hidden)
        self.subpolicy_mlp = tuple(self.subpolicy_mlp)
        if isinstance(self.subpolicy_key, list):
            self.subpolicy_key = tuple(self.subpolicy_key)

    @property
    def action_dim(self) -> int:
        return self.arm_dim + (1 if self.gripper else 0)

    @property
    def task_dim(self) -> int:
        return self.task_embedding_dim if self.task_embedding_dim > 0 else (self.task_embed_dim if self.num_tasks else 0)


class SkillModel(nn.Module):
    """Container of the encoder, q, π^K, π^Z and π^A (each a TensorDict module).

    Attributes:
        encoder (ObservationEncoder), q (VariationalModule), pi_k (DiscreteSkillModule),
        pi_z (ContinuousSkillModule), pi_a (SubpolicyModule), config (SkillModelConfig).

    Examples:
        >>> from torchrl_skills.testing.nets import tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> sorted(name for name, _ in model.named_children())
        ['encoder', 'pi_a', 'pi_k', 'pi_z', 'q']
    """

    def __init__(self, encoder, q, pi_k, pi_z, pi_a, config: SkillModelConfig | None = None) -> None:
        super().__init__()
        self.encoder, self.q, self.pi_k, self.pi_z, self.pi_a = encoder, q, pi_k, pi_z, pi_a
        self.config = config

    @property
    def networks(self) -> dict:
        return {"encoder": self.encoder, "q": self.q, "pi_k": self.pi_k, "pi_z": self.pi_z, "pi_a": self.pi_a}

    def infer_skills(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Segments ``[B, T]`` demos with q (e.g. for the Figure-2 plot); no sampling.

        Runs the encoder and q, then writes ``POSTERIOR_INDEX`` = argmax_k q(k_t) (int64 [B, T]) and
        ``POSTERIOR_PARAM`` = the posterior mean z of that skill ([B, T, Z]). Wrap in ``torch.no_grad()`` for
        evaluation.

        Examples:
            >>> from torchrl_skills.testing.nets import tiny_skill_batch, tiny_skill_config
            >>> model = make_skill_model(tiny_skill_config())
            >>> td = model.infer_skills(tiny_skill_batch(2, 5, config=model.config))
            >>> td[POSTERIOR_INDEX].shape, td[POSTERIOR_PARAM].shape
            (torch.Size([2, 5]), torch.Size([2, 5, 2]))
        """
        self.encoder(tensordict)
        self.q(tensordict)
        qk = self.q.tensor_keys
        idx = tensordict.get(qk.logits).argmax(-1)
        loc = tensordict.get(qk.loc)
        tensordict.set(POSTERIOR_INDEX, idx)
        tensordict.set(POSTERIOR_PARAM, loc.gather(-2, idx[..., None, None].expand(*idx.shape, 1, loc.shape[-1])).squeeze(-2))
        return tensordict


def encoder_from_config(cfg, *, film_dim: int = 0) -> ObservationEncoder:
    """The :class:`~torchrl_skills.modules.encoders.ObservationEncoder` of a model config (skill or BC).

    Reads ``image_keys``, ``camera``, ``camera_dim``, ``norm``, ``state_dim``, ``object_state_dim``,
    ``task_embedding_dim``, ``num_tasks`` and ``task_embed_dim``; one camera encoder per image key, FiLM-ed by a
    ``film_dim``-d task vector when ``film_dim`` > 0.

    Examples:
        >>> enc = encoder_from_config(SkillModelConfig(image_keys=(), state_dim=9, num_tasks=3, task_embed_dim=4))
        >>> enc.feature_dim
        13
    """
    cams = [make_camera_encoder(cfg.camera, out_dim=cfg.camera_dim, norm=cfg.norm, film_dim=film_dim) for _ in cfg.image_keys]
    return ObservationEncoder(
        cams, image_keys=list(cfg.image_keys), state_dim=cfg.state_dim, object_state_dim=cfg.object_state_dim,
        task_embedding_dim=cfg.task_embedding_dim, num_tasks=cfg.num_tasks, task_embed_dim=cfg.task_embed_dim,
    )


def make_skill_model(cfg: SkillModelConfig | None = None) -> SkillModel:
    """Builds a :class:`SkillModel` from a config (default: paper sizes).

    Examples:
        >>> from torchrl_skills.testing.nets import tiny_skill_config
        >>> model = make_skill_model(tiny_skill_config())
        >>> model.encoder.feature_dim == model.q.net.gru.input_size - model.config.action_dim
        True
    """
    cfg = cfg or SkillModelConfig()
    encoder = encoder_from_config(cfg, film_dim=cfg.task_dim if cfg.film else 0)
    F_dim = encoder.feature_dim
    q = VariationalModule(VariationalNetwork(
        F_dim + cfg.action_dim, cfg.num_skills, cfg.param_dim, hidden_size=cfg.q_hidden, num_layers=cfg.q_layers,
        head_hidden=cfg.q_head_hidden, n_param_sets=cfg.n_param_sets, min_scale=cfg.param_min_scale,
    ))
    prev = cfg.action_dim if cfg.prior_prev_action else 0
    pi_k = DiscreteSkillModule(DiscreteSkillPolicy(
        F_dim + prev, cfg.num_skills, hidden_size=cfg.prior_hidden, num_layers=cfg.prior_layers,
        head_hidden=cfg.prior_head_hidden,
    ), prev_action_dim=prev)
    pi_z = ContinuousSkillModule(ContinuousSkillPolicy(
        F_dim + prev, cfg.num_skills, cfg.param_dim, hidden_size=cfg.prior_hidden, num_layers=cfg.prior_layers,
        head_hidden=cfg.prior_head_hidden, min_scale=cfg.param_min_scale,
    ), prev_action_dim=prev)
    pi_a = SubpolicyModule(Subpolicy(
        cfg.subpolicy_state_dim, cfg.param_dim, variant=cfg.subpolicy, num_skills=cfg.num_skills,
        skill_embed_dim=cfg.skill_embed_dim, lstm_hidden=cfg.lstm_hidden, markov_dim=cfg.markov_dim,
        mlp_hidden=cfg.subpolicy_mlp, arm_dim=cfg.arm_dim, n_components=cfg.n_components, gripper=cfg.gripper,
        min_scale=cfg.action_min_scale,
    )).set_keys(state=cfg.subpolicy_key)
    return SkillModel(encoder, q, pi_k, pi_z, pi_a, cfg)


class _IndependentNormal(D.Independent):
    """Diagonal Normal with ``deterministic_sample`` = loc."""

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__(D.Normal(loc, scale, validate_args=False), 1, validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.base_dist.loc


class _Categorical(D.Categorical):
    """Categorical with ``deterministic_sample`` = argmax."""

    def __init__(self, logits: torch.Tensor) -> None:
        super().__init__(logits=logits, validate_args=False)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return self.logits.argmax(-1)


class SkillActor(ProbabilisticTensorDictSequential):
    """The flat acting chain encoder → π^K → k → π^Z → z → π^A → action (see :func:`make_skill_actor`)."""

    def make_primers(self):
        """The env transforms the actor needs: ``Compose(InitTracker(), TensorDictPrimer(...))``.

        Append them to the env (``env.append_transform(actor.make_primers())``) so that ``env.rollout`` carries
        the recurrent states (``("recurrent_state", ...)``) and resets them at ``is_init``.
        """
        from torchrl.envs import Compose, InitTracker

        primers = [m.make_tensordict_primer() for m in self.modules() if isinstance(m, _KeyedModule)]
        return Compose(InitTracker(), *[p for p in primers if p is not None])


def make_skill_actor(model: SkillModel, *, deterministic: bool = False) -> SkillActor:
    """Builds the flat acting chain from a trained :class:`SkillModel`, O(1) per step.

    encoder → π^K (writes ``PRIOR_LOGITS``) → k ~ Categorical (``keys.SKILL_INDEX``) → π^Z (``PRIOR_LOC``/
    ``PRIOR_SCALE`` for all skills) → select k (``keys.SKILL_LOC``/``SKILL_SCALE``) → z ~ Normal
    (``keys.SKILL_PARAM``) → π^A (``ACTION_*``) → action ~ GMM + gripper (``keys.ACTION``). The recurrent states
    of π^K, π^Z and π^A travel in the tensordict (``("next", "recurrent_state", ...)``); append
    ``actor.make_primers()`` (InitTracker + TensorDictPrimer) to the env for ``env.rollout``.

    Args:
        model (SkillModel): the model.

    Keyword Args:
        deterministic (bool): default interaction type: argmax k, mean z, mode action (True) or sampling (False).
            ``tensordict.nn.set_interaction_type`` / ``torchrl.envs.utils.set_exploration_type`` override it.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_skills import keys
        >>> from torchrl_skills.testing.nets import tiny_skill_config, tiny_skill_batch
        >>> model = make_skill_model(tiny_skill_config())
        >>> actor = make_skill_actor(model, deterministic=True)
        >>> td = tiny_skill_batch(batch=2, time=1, config=model.config)[:, 0]
        >>> td = actor(td)
        >>> td[keys.ACTION].shape, td[keys.SKILL_INDEX].dtype, td["next", "recurrent_state", "pi_k"].shape
        (torch.Size([2, 7]), torch.int64, torch.Size([2, 1, 16]))
    """
    it = InteractionType.DETERMINISTIC if deterministic else InteractionType.RANDOM
    pik, piz, pia = model.pi_k, model.pi_z, model.pi_a
    select = SelectSkillModule().set_keys(loc=piz.tensor_keys.loc, scale=piz.tensor_keys.scale)
    sample_k = ProbabilisticTensorDictModule(
        in_keys={"logits": pik.tensor_keys.logits}, out_keys=[select.tensor_keys.index],
        distribution_class=_Categorical, default_interaction_type=it,
    )
    sample_z = ProbabilisticTensorDictModule(
        in_keys={"loc": select.tensor_keys.out_loc, "scale": select.tensor_keys.out_scale},
        out_keys=[pia.tensor_keys.param], distribution_class=_IndependentNormal, default_interaction_type=it,
    )
    sample_a = ProbabilisticTensorDictModule(
        in_keys=pia.dist_keys(), out_keys=[keys.ACTION], distribution_class=GMMGripperDistribution,
        default_interaction_type=it,
    )
    chain = [model.encoder, pik, sample_k, piz, select, sample_z, pia, sample_a]
    if pik.prev_action_dim or piz.prev_action_dim:
        if pik.tensor_keys.prev_action != piz.tensor_keys.prev_action:
            raise ValueError(
                f"make_skill_actor: π^K and π^Z read the previous action from different keys "
                f"({pik.tensor_keys.prev_action!r}, {piz.tensor_keys.prev_action!r}); use one key."
            )
        dim = max(pik.prev_action_dim, piz.prev_action_dim)
        chain.append(PrevActionWriter(dim).set_keys(prev_action=pik.tensor_keys.prev_action))
    return SkillActor(*chain, return_composite=True)
