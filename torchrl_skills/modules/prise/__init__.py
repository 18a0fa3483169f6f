"""PRISE (Paper A's third Table-1 method): VQ action codes, BPE over code sequences, a token policy.

Three stages, all driven by the networks of this package:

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

Layout (every name below is importable from ``torchrl_skills.modules.prise``):

* :mod:`~torchrl_skills.modules.prise.networks` — the math (plain ``nn.Module``s): quantiser, history transformer,
  action encoder, decoder.
* :mod:`~torchrl_skills.modules.prise.modules` — their TensorDict wrappers (sequence / step mode, carried state).
* :mod:`~torchrl_skills.modules.prise.config` / :mod:`~torchrl_skills.modules.prise.model` — :class:`PriseModelConfig`,
  :class:`PriseModel` and :func:`make_prise_model`.
* :mod:`~torchrl_skills.modules.prise.actor` — :func:`make_prise_actor`, the O(1)-per-step acting chain.
* :mod:`~torchrl_skills.modules.prise.tokenizer` — stage II's :class:`CodeTokenizer` and stage III's labels.
* :mod:`~torchrl_skills.modules.prise.keys` — the tensordict keys.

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

from torchrl_skills.modules.prise.actor import PriseActor, _TokenCategorical, codes_per_token, make_prise_actor  # noqa: F401
from torchrl_skills.modules.prise.config import PriseModelConfig
from torchrl_skills.modules.prise.keys import (
    PRISE_CODE, PRISE_CODE_BUFFER, PRISE_DIST, PRISE_HISTORY, PRISE_HISTORY_MASK, PRISE_LATENT, PRISE_REFILL,
    PRISE_TOKEN, PRISE_TOKEN_LOGITS,
)
from torchrl_skills.modules.prise.model import PriseModel, _example_batch, make_prise_model  # noqa: F401
from torchrl_skills.modules.prise.modules import (  # noqa: F401
    CodeBufferModule, CodeDecoderModule, HistoryModule, TokenPolicyModule, _primer,
)
from torchrl_skills.modules.prise.networks import ActionEncoder, CausalHistoryEncoder, CodeDecoder, VectorQuantizer
from torchrl_skills.modules.prise.tokenizer import (  # noqa: F401
    _CHAR0, CodeTokenizer, _require_tokenizers, demo_code_sequences, longest_prefix_tokens,
)

__all__ = [
    "PRISE_LATENT", "PRISE_CODE", "PRISE_TOKEN_LOGITS", "PRISE_TOKEN", "PRISE_REFILL", "PRISE_DIST",
    "PRISE_HISTORY", "PRISE_HISTORY_MASK", "PRISE_CODE_BUFFER",
    "VectorQuantizer", "CausalHistoryEncoder", "ActionEncoder", "CodeDecoder", "PriseModelConfig", "PriseModel",
    "make_prise_model", "HistoryModule", "TokenPolicyModule", "CodeBufferModule", "CodeDecoderModule", "PriseActor",
    "make_prise_actor", "CodeTokenizer", "longest_prefix_tokens", "demo_code_sequences", "codes_per_token",
]
