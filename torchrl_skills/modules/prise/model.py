"""The :class:`PriseModel` container (encoder, history transformer, quantiser, decoder, forward model, token policy)."""
from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_skills import keys
from torchrl_skills.modules.heads import make_mlp
from torchrl_skills.modules.prise.config import PriseModelConfig
from torchrl_skills.modules.prise.keys import PRISE_CODE
from torchrl_skills.modules.prise.modules import HistoryModule
from torchrl_skills.modules.prise.networks import ActionEncoder, CausalHistoryEncoder, CodeDecoder, VectorQuantizer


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

    def add_token_policy(self, tokenizer) -> "PriseModel":
        """Builds the token policy for the tokenizer's vocabulary and stores its token → codes table; returns self.

        Args:
            tokenizer (CodeTokenizer): stage II's tokenizer (:mod:`~torchrl_skills.modules.prise.tokenizer`).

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


def _example_batch(batch: int, time: int, *, state_dim: int = 9, num_tasks: int = 0) -> TensorDict:
    """A zero ``[batch, time]`` batch with proprio, actions, mask and is_init (for the docstring examples)."""
    is_init = torch.zeros(batch, time, 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict({keys.STATE: torch.zeros(batch, time, state_dim), keys.ACTION: torch.zeros(batch, time, 7),
                     keys.MASK: torch.ones(batch, time, dtype=torch.bool), keys.IS_INIT: is_init}, [batch, time])
    if num_tasks:
        td.set(keys.TASK_ID, torch.zeros(batch, time, 1, dtype=torch.long))
    return td
