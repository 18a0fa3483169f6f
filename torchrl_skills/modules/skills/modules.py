"""TensorDict wrappers of the skill networks (keys from :mod:`torchrl_skills.keys`, changeable with ``set_keys``).

They follow torchrl's recurrent convention: under ``torchrl.modules.set_recurrent_mode(True)`` they process
``[*B, T]`` sequences (zero initial state); otherwise they make one step, reading their hidden state from
``("recurrent_state", <name>)`` (zeros when absent or where ``is_init`` is True) and writing the new one to
``("next", "recurrent_state", <name>)``. ``make_tensordict_primer()`` gives the env transform for the state
(a no-op transform when a module carries none, so torchrl's ``Collector`` can always compose them).

Reference:
    Gupta et al., "Learning Parameterized Skills from Demonstrations", NeurIPS 2025, §3.5.
"""
from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_skills import keys
from torchrl_skills.modules.skills.networks import (
    ContinuousSkillPolicy, DiscreteSkillPolicy, Subpolicy, VariationalNetwork, _CausalGRUPolicy,
)

__all__ = [
    "VariationalModule", "DiscreteSkillModule", "ContinuousSkillModule", "SelectSkillModule", "PrevActionWriter",
    "SubpolicyModule",
]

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
        """The feature, with the previous action appended when ``prev_action_dim > 0`` (zeros at t = 0), before the
        net's late (task) features if it has any."""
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
        late = getattr(getattr(self, "net", None), "late_dim", 0)
        if late:  # keep the late (task) features last: they skip the GRU
            return torch.cat([feat[..., :-late], prev.to(feat.dtype), feat[..., -late:]], -1)
        return torch.cat([feat, prev.to(feat.dtype)], -1)

    def hidden_specs(self) -> dict:
        """``{hidden key: shape}`` of the recurrent state this module carries while acting."""
        return {}

    def make_tensordict_primer(self):
        """A :class:`torchrl.envs.TensorDictPrimer` for the carried state (use with ``InitTracker()``); an empty
        ``Compose()`` when the module carries none."""
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        specs = self.hidden_specs()
        if not specs:  # nothing carried: an empty Compose, so that torchrl's Collector can compose every module's
            from torchrl.envs import Compose  # primer (it rejects None)

            return Compose()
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
        carried = self.net.hidden_shape is not None
        self.in_keys = [k.feature] + ([k.is_init, k.hidden] if carried else []) + (
            [k.action, k.prev_action] if self.prev_action_dim else [])
        self.out_keys = [getattr(k, name) for name in self._out_names] + ([_next(k.hidden)] if carried else [])

    def hidden_specs(self) -> dict:
        shape = self.net.hidden_shape
        return {} if shape is None else {self._tensor_keys.hidden: shape}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self._tensor_keys
        feat = self._get(tensordict, "feature")
        if _is_sequence_mode():
            *outs, _ = self.net(self._prior_input(tensordict, feat, True))
            for name, value in zip(self._out_names, outs):
                tensordict.set(getattr(k, name), value)
            return tensordict
        batch = feat.shape[:-1]
        shape = self.net.hidden_shape
        h = None if shape is None else self._hidden(tensordict, "hidden", batch, shape, feat)
        *outs, hn = self.net(self._prior_input(tensordict, feat, False).unsqueeze(-2), h)
        for name, dim, value in zip(self._out_names, self._time_dims, outs):
            tensordict.set(getattr(k, name), value.squeeze(dim))
        if hn is not None:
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
        cue: object = keys.OBJECT_STATE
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
        if self.net.cue_dim:
            self.in_keys.append(k.cue)
        self.out_keys = [k.logits, k.loc, k.scale]
        if self.net.head.gripper:
            self.out_keys.append(k.gripper_logits)
        if self.net.recurrent:
            self.in_keys += [k.is_init, k.hidden_h, k.hidden_c]
            self.out_keys += [_next(k.hidden_h), _next(k.hidden_c)]
        if self.net.state_norm is not None:
            self.net.state_norm.key = k.state
        if self.net.cue_norm is not None:
            self.net.cue_norm.key = k.cue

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
        cue = self._get(tensordict, "cue").to(state.dtype) if self.net.cue_dim else None
        if _is_sequence_mode() or not self.net.recurrent:
            # whole sequences (or the Markov variant, which has no state): one call
            head, _ = self.net(state, z, skill, cue=cue)
            self._write(tensordict, head)
            return tensordict
        batch = state.shape[:-1]
        shape = self.net.hidden_shape
        h = self._hidden(tensordict, "hidden_h", batch, shape, state)
        c = self._hidden(tensordict, "hidden_c", batch, shape, state)
        per_skill = z.ndim == state.ndim + 1
        z_t = z.unsqueeze(-3 if per_skill else -2)
        s_t = None if skill is None else skill.unsqueeze(-2 if per_skill else -1)
        head, (hn, cn) = self.net(state.unsqueeze(-2), z_t, s_t, (h, c),
                                  cue=None if cue is None else cue.unsqueeze(-2))
        self._write(tensordict, [None if t is None else t.squeeze(len(batch)) for t in head])
        tensordict.set(_next(k.hidden_h), hn)
        tensordict.set(_next(k.hidden_c), cn)
        return tensordict


