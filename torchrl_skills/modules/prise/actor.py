"""PRISE's acting chain (:func:`make_prise_actor`): O(1) per step, its state carried in the tensordict."""
from __future__ import annotations

import torch
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential
from torch import distributions as D

from torchrl_skills import keys
from torchrl_skills.modules.heads import GMMGripperDistribution
from torchrl_skills.modules.prise.keys import PRISE_TOKEN
from torchrl_skills.modules.prise.model import PriseModel
from torchrl_skills.modules.prise.modules import (
    CodeBufferModule, CodeDecoderModule, HistoryModule, TokenPolicyModule, _primer,
)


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
        >>> from torchrl_skills.modules.prise import PRISE_CODE, CodeTokenizer, PriseModelConfig, _example_batch, make_prise_model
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
