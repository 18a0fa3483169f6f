"""PRISE's TensorDict modules: the history transformer, token policy, code buffer and decoder, keyed like torchrl's."""
from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.prise.keys import (
    PRISE_CODE, PRISE_CODE_BUFFER, PRISE_DIST, PRISE_HISTORY, PRISE_HISTORY_MASK, PRISE_LATENT, PRISE_REFILL,
    PRISE_TOKEN, PRISE_TOKEN_LOGITS,
)
from torchrl_skills.modules.prise.networks import CausalHistoryEncoder, CodeDecoder, VectorQuantizer
from torchrl_skills.modules.skills.modules import _is_sequence_mode, _KeyedModule, _next


def _primer(specs: dict):
    from torchrl.data import Unbounded
    from torchrl.envs import Compose, TensorDictPrimer

    if not specs:
        return Compose()
    return TensorDictPrimer({k: Unbounded(shape=s, dtype=dt) for k, (s, dt) in specs.items()}, expand_specs=True)


class HistoryModule(_KeyedModule):
    """TensorDict wrapper of :class:`CausalHistoryEncoder`: ``feature`` → ``latent`` (z_t).

    Under ``torchrl.modules.set_recurrent_mode(True)`` it reads ``[B, T]`` episodes starting at t = 0. Otherwise
    it makes one step: it reads the last ``history - 1`` features from ``history`` / ``history_mask`` (empty when
    absent or where ``is_init`` is True) and writes the shifted window to ``("next", ...)``.

    Examples:
        >>> from torchrl.modules import set_recurrent_mode
        >>> from torchrl_skills import keys
        >>> from tensordict import TensorDict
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
        >>> from tensordict import TensorDict
        >>> from torchrl_skills.modules.heads import make_mlp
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
        >>> from tensordict import TensorDict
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
        >>> from tensordict import TensorDict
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
